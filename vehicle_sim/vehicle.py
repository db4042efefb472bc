"""The vehicle as a sans-IO state machine: plant, buffer, local law, failsafe, trigger checks.

It takes decoded messages in and hands messages out; it owns the clock as a sample index.
The same object runs in the in-process simulation and inside the vehicle process, so the two
can only differ by what the link does to the frames.

Failsafe (stated once, here): zero velocity command — thrusters stop; the vehicle drifts with
the disturbance. It latches until a fresh trajectory (newer than any seen) is accepted.
"""

from __future__ import annotations

import math
import secrets
from dataclasses import dataclass

import numpy as np

from stmpc.model.current import prediction_current, rollout_current, rollout_pieces_current
from stmpc.model.kinematics import local_law, state_error, step_exact
from stmpc.model.lag import lag_alpha, world_lag_alpha
from stmpc.model.scenario import Scenario
from stmpc.protocol import (
    InputTrajectory,
    Mode,
    Reason,
    TrajectoryFlags,
    VehicleState,
    VehicleStatus,
    dequantize,
    saturate,
)
from stmpc.model.buffer import TrajectoryBuffer
from stmpc.vehicle_sim.estimator import CurrentEstimator
from stmpc.vehicle_sim.navigation import Navigator
from stmpc.vehicle_sim.plant import Plant, enforce_limits
from stmpc.model.tracking import WorldTrack, rollout_tracked, track_input, track_world

__all__ = ["TRANSITIONS", "Vehicle", "VehicleHistory"]

# Re-plan when the prediction's current would move by more than this (m/s and rad/s
# together): the size of the smallest current worth a solve (see docs/theory.md 4.5).
ESTIMATE_REPLAN = 0.05

# The mode table: (mode, event) -> next mode. Events not listed leave the mode unchanged.
TRANSITIONS: dict[tuple[Mode, str], Mode] = {
    (Mode.WAITING, "trajectory"): Mode.MPC,
    (Mode.MPC, "trajectory"): Mode.MPC,
    (Mode.FAILSAFE, "trajectory"): Mode.MPC,
    (Mode.LOCAL, "trajectory"): Mode.MPC,  # only when the vehicle asked (it left xi_f)
    (Mode.WAITING, "go_local"): Mode.LOCAL,
    (Mode.MPC, "go_local"): Mode.LOCAL,
    (Mode.FAILSAFE, "go_local"): Mode.LOCAL,
    (Mode.MPC, "terminal_set"): Mode.LOCAL,
    (Mode.LOCAL, "terminal_left"): Mode.MPC,
    (Mode.MPC, "dry"): Mode.FAILSAFE,
    (Mode.WAITING, "controller_lost"): Mode.FAILSAFE,
    (Mode.WAITING, "no_first_plan"): Mode.FAILSAFE,  # asked, and no first plan came in time
    (Mode.MPC, "controller_lost"): Mode.FAILSAFE,
    (Mode.WAITING, "untrusted"): Mode.FAILSAFE,
    (Mode.MPC, "untrusted"): Mode.FAILSAFE,
}


@dataclass
class VehicleHistory:
    """What happened, sample by sample (preallocated; ``n`` samples filled).

    states : ndarray, shape (samples + 1, 3)   true state at t_k
    inputs : ndarray, shape (samples, 3)       applied input over [t_k, t_k+1)
    modes : ndarray, shape (samples,)          mode in force over [t_k, t_k+1)
    deviation_m : ndarray, shape (samples + 1,)  ||x(t_k) - x_hat(t_k; t_n)||, NaN without a plan
    elapsed : ndarray, shape (samples + 1,)    k - n, samples since the plan's start (-1: none)
    """

    states: np.ndarray
    inputs: np.ndarray
    modes: np.ndarray
    deviation_m: np.ndarray
    elapsed: np.ndarray
    deviation_sub_m: np.ndarray | None = None  # (samples * substeps + 1,), NaN without a plan
    elapsed_sub: np.ndarray | None = None  # substeps since the plan's start (-1: none)
    # over a tracked lead: ||x - reference|| and substeps since the measurement (-1: none)
    lead_deviation_sub_m: np.ndarray | None = None
    lead_elapsed_sub: np.ndarray | None = None
    # beside every deviation above (measured on the estimate): the truth's, and the
    # navigation's stated bound (joint, position and heading) at that substep
    truth_deviation_sub_m: np.ndarray | None = None
    nav_bound_sub_m: np.ndarray | None = None

    @classmethod
    def empty(cls, samples: int, substeps: int = 1) -> VehicleHistory:
        return cls(
            states=np.full((samples + 1, 3), np.nan),
            inputs=np.zeros((samples, 3)),
            modes=np.zeros(samples, dtype=np.int8),
            deviation_m=np.full(samples + 1, np.nan),
            elapsed=np.full(samples + 1, -1, dtype=np.int32),
            deviation_sub_m=np.full(samples * substeps + 1, np.nan),
            elapsed_sub=np.full(samples * substeps + 1, -1, dtype=np.int32),
            lead_deviation_sub_m=np.full(samples * substeps + 1, np.nan),
            lead_elapsed_sub=np.full(samples * substeps + 1, -1, dtype=np.int32),
            truth_deviation_sub_m=np.full(samples * substeps + 1, np.nan),
            nav_bound_sub_m=np.full(samples * substeps + 1, np.nan),
        )


@dataclass(frozen=True)
class LeadReference:
    """What a vehicle tracks over a tracked lead (theory 4.6): the closed loop predicted from
    the state it sent (``model.tracking.rollout_tracked``): states at the lead's sample
    instants, the inputs between them, the sample the lead starts at, the current c_p."""

    states: np.ndarray
    inputs: np.ndarray
    first_k: int
    current: np.ndarray


class Vehicle:
    """One vehicle. Drive it with :meth:`begin`, :meth:`receive`, :meth:`tick`.

    In lockstep the runner calls ``tick()`` only once ``awaiting`` is None (or it gave up
    waiting); in real time it calls ``tick()`` once per sample period whatever has arrived.
    """

    def __init__(self, scenario: Scenario, seed: int, lead_ms: int = 0,
                 run_id: int | None = None, slotted: bool = False,
                 plant: Plant | None = None) -> None:
        self.scenario = scenario
        self.period_ms = scenario.run.period_ms
        self.substep_ms = self.period_ms // scenario.disturbance.substeps
        # Real time: ask lead_ms before t_{n+1} (a whole number of substeps), so the answer,
        # planned from the state predicted over the lead, is in the buffer when t_{n+1} comes.
        # Lockstep: 0.
        if lead_ms % self.substep_ms:
            raise ValueError(f"lead_ms must be a multiple of the substep, {self.substep_ms} ms")
        self.lead_ms = lead_ms
        # On a TDMA channel (slotted) the vehicle may speak only in the slot its last answer
        # reserved: no unscheduled (EVENT) request, which would wait for a polled slot and
        # be answered late; the next trigger re-plans with the moved estimate instead (the
        # plan's residual bound holds meanwhile: theory 4.6).
        self.slotted = slotted
        # the plant: the simulated one by default; anything with its interface (x, k, j,
        # substeps, h_s, substep(u)) drives the same way (vehicle_sim.autopilot.AutopilotPlant)
        self.plant = plant if plant is not None else Plant(scenario, seed)
        self.mode = Mode.WAITING
        self.buffer = TrajectoryBuffer(self.period_ms)
        # every plan loaded, never cleared: what the controller assumes the vehicle holds
        # when it predicts an untracked lead (Controller._buffer_input); with the mode each
        # state was sent in, the anchor of an answer is rolled out from it (not from the
        # buffer as it is when the answer lands: a failsafe meanwhile may have cleared it)
        self._shadow = TrajectoryBuffer(self.period_ms)
        self._sent_mode: dict[int, Mode] = {}
        self.flags = TrajectoryFlags.NONE
        self.event_threshold_m = 0.0
        self.next_trigger_ms: int | None = None
        self.awaiting_ms: int | None = None  # time of the state we asked a trajectory for
        self.trajectory_id = 0
        self._last_start_ms = -1
        self._seen_ids: set[int] = set()
        self._plan_start_k = -1
        self._plan: np.ndarray | None = None  # x_hat(t_k; t_n) for k >= n, shape (count+1, 3)
        self._sent: dict[int, np.ndarray] = {}  # time_ms -> state as published (float32)
        # Context (dialect v2): every state names this run and its own request id; an answer
        # must name both (checked by the runner, which also checks target_system), and it is
        # anchored to the state it names, planned over that state's lead.
        self.run_id = run_id if run_id is not None else (secrets.randbits(32) or 1)
        self.request_id = 0  # of the last state sent; 1..65535, wraps
        self._requests: dict[int, tuple[int, int]] = {}  # request_id -> (time_ms, lead_ms)
        self.history = VehicleHistory.empty(scenario.run.samples, scenario.disturbance.substeps)
        # the current: estimated from every substep; the plan's prediction uses
        # c_p of model.current, computed from the fields as sent (the controller does the same)
        self.estimator = CurrentEstimator(scenario)
        self._sent_current: dict[int, np.ndarray] = {}  # time_ms -> c_p of that state
        self._sent_fields: dict[int, dict[str, int]] = {}  # time_ms -> its estimate, as sent
        self._plan_fields: dict[str, int] | None = None  # the estimate the plan was made with
        # a tracked lead (docs/theory.md 4.6): per state sent, the reference both sides
        # predict over its lead (states, inputs, first sample); the one tracked now
        self._sent_start: dict[int, LeadReference] = {}
        self._lead_ref: LeadReference | None = None
        # an untracked lead in progress: (measured at ms, plan start ms, predicted state, c_p)
        self._open_lead: tuple[int, int, np.ndarray, np.ndarray] | None = None
        self._lead_sample: tuple[LeadReference, int] | None = None  # this sample's, and j
        self._plan_current = np.zeros(3)
        self._plan_inputs: np.ndarray | None = None
        self._nominal = np.zeros(3)  # x_hat at the current substep (for the deviation)
        self.track_scale: list[float] = []  # s of each tracked sample (feedback share)
        self._start_pending = False
        self.history.states[0] = self.plant.x
        # navigation (model.navigation): DVL and AHRS between acoustic fixes, or the truth
        self.navigated = not scenario.navigation.perfect
        self.nav = Navigator(scenario.navigation, seed, 0.0, self.plant.x)
        self._x_est = self.nav.estimate
        self.nav_bound = (self.nav.bound_pos_m, self.nav.bound_heading_rad)
        self.nav_checks = self.nav_exceedances = 0
        self.dry_samples = 0
        self.late = 0
        self.late_starts: set[int] = set()  # start_ms of the plans accepted late
        self.plan_ids: dict[int, int] = {}  # start_ms -> id of the plan run from there
        # start_ms -> x_hat of that plan, the vehicle's own rollout (for the desync check)
        self.nominals: dict[int, np.ndarray] = {}
        self.unmatched = 0
        self.accepted = 0
        self.ignored = 0
        self.refused_frames = 0  # set by the node from its codec's counters
        self.transitions: list[tuple[int, Mode, Mode, str]] = []
        self._u = np.zeros(3)  # input held over the current sample
        # a world-frame velocity loop tracking a plan sample: its law (model.tracking)
        self._world_track: WorldTrack | None = None

    @property
    def x(self) -> np.ndarray:
        """The state the vehicle knows: its navigation's estimate (the plant's truth itself
        with perfect navigation). Everything it decides and sends uses this; the truth is
        for scoring (``history.states``) and the truth checks only."""
        return self._x_est if self.navigated else self.plant.x

    def _truth_sub(self, i: int, x_ref: np.ndarray) -> None:
        """Beside a deviation measured on the estimate: the truth's, and the navigation's
        own bound and error, at substep i (docs/theory.md 4.8)."""
        h = self.history
        if not self.navigated or h.truth_deviation_sub_m is None or i >= len(
                h.truth_deviation_sub_m):
            return  # with perfect navigation the truth's deviation is the one measured
        h.truth_deviation_sub_m[i] = float(np.linalg.norm(state_error(self.plant.x, x_ref)))
        h.nav_bound_sub_m[i] = float(np.hypot(*self.nav_bound))

    @property
    def nominal(self) -> np.ndarray | None:
        """x_hat of the plan in force (the vehicle's own rollout), or None."""
        return self._plan

    # -- clock -----------------------------------------------------------------------------
    @property
    def k(self) -> int:
        return self.plant.k

    @property
    def time_ms(self) -> int:
        return self.k * self.period_ms + self.plant.j * self.substep_ms

    @property
    def done(self) -> bool:
        return self.k >= self.scenario.run.samples

    # -- mode table ------------------------------------------------------------------------
    def _event(self, event: str) -> bool:
        new = TRANSITIONS.get((self.mode, event))
        if new is None:
            return False
        if new != self.mode:
            self.transitions.append((self.k, self.mode, new, event))
        self.mode = new
        return True

    # -- messages out ----------------------------------------------------------------------
    def _state(self, reason: Reason) -> VehicleState:
        x = self.x
        msg = VehicleState(
            time_ms=self.time_ms,
            x_m=float(np.float32(x[0])),
            y_m=float(np.float32(x[1])),
            heading_rad=float(np.float32(x[2])),
            mode=self.mode,
            reason=reason,
            trajectory_id=self.trajectory_id,
            run_id=self.run_id,
            request_id=self._next_request_id(),
            lead_ms=self.lead_ms,
            **self._fields_to_send(),
            **(VehicleState.velocity_fields(self.plant.nu) if self.plant.lagged else {}),
            **(VehicleState.nav_fields(*self.nav_bound) if self.navigated else {}),
        )
        if len(self._sent) >= 1024:  # remember the last 1024 states sent, as _requests does
            for t in list(self._sent)[:256]:
                del self._sent[t]
                self._sent_current.pop(t, None)
                self._sent_fields.pop(t, None)
                self._sent_start.pop(t, None)
                self._sent_mode.pop(t, None)
        self._sent[msg.time_ms] = np.array([msg.x_m, msg.y_m, msg.heading_rad])
        self._sent_mode[msg.time_ms] = self.mode
        self._sent_current[msg.time_ms] = prediction_current(
            self.scenario, np.array(msg.current), msg.current_error_bound)
        self._sent_fields[msg.time_ms] = {} if not msg.current_error_bound_c else {
            k: getattr(msg, k) for k in ("current_x_cmps", "current_y_cmps",
                                         "current_heading_cradps", "current_error_bound_c")}
        self._requests[msg.request_id] = (msg.time_ms, msg.lead_ms)
        return msg

    def _current_fields(self) -> dict[str, int]:
        """The estimate as sent; nothing (still water's 53 B frame) where it cannot narrow
        the prior ||alpha|| <= alpha_bar (model.current: then c_p = 0 anyway)."""
        c_hat, bound = self.estimator.estimate()
        if self.estimator.count == 0 or bound > 2.5:
            return {}
        fields = VehicleState.current_fields(c_hat, bound)
        sent = np.array([fields["current_x_cmps"], fields["current_y_cmps"],
                         fields["current_heading_cradps"]]) / 100.0
        if not np.any(prediction_current(self.scenario, sent,
                                         fields["current_error_bound_c"] / 100.0)):
            return {}
        return fields

    def _fields_to_send(self) -> dict[str, int]:
        """The estimate a state carries: the one the plan in force was made with while the
        current is steady and the estimate has not moved by ESTIMATE_REPLAN, else the latest.

        Rule: in a steady current (no drift bound) an estimate's error bound stays valid, so
        re-sending the plan's own estimate is as sound as sending the new one, and both sides
        then predict with the plan's c_p: J keeps its meaning, and the eq. 24 promise made on
        that plan is checked instead of voided (theory 7). A drifting current would need
        the old bound widened by the drift since, which moves c_p: there the latest is sent."""
        new = self._current_fields()
        held = self._plan_fields
        if (held is None or self.mode != Mode.MPC or self._plan is None
                or self.scenario.disturbance.current_rate_bound > 0.0):
            return new
        return held if not self._estimate_moved(new) else new

    def _estimate_moved(self, f: dict[str, int] | None = None) -> bool:
        """The current the plan was predicted with is off the one we would send now by more
        than ESTIMATE_REPLAN: ask for a plan predicted with the new one (the first
        plan is made before anything was measured). In still water and the seed's random
        residual the sent estimate gives c_p = 0 throughout, so this never fires there."""
        f = self._current_fields() if f is None else f
        sent = np.array([f.get("current_x_cmps", 0), f.get("current_y_cmps", 0),
                         f.get("current_heading_cradps", 0)]) / 100.0
        c_p = prediction_current(self.scenario, sent, f.get("current_error_bound_c", 0) / 100)
        return float(np.linalg.norm(c_p - self._plan_current)) > ESTIMATE_REPLAN

    def current_now(self) -> np.ndarray:
        """c_p from the latest estimate (the local law's feed-forward)."""
        c_hat, bound = self.estimator.estimate()
        if self.estimator.count == 0:
            return np.zeros(3)
        return prediction_current(self.scenario, c_hat, bound)

    def _next_request_id(self) -> int:
        self.request_id = self.request_id % 65535 + 1
        if len(self._requests) >= 1024:  # remember the last 1024 states sent (ids wrap)
            for rid in list(self._requests)[:256]:
                del self._requests[rid]
        self._requests.pop(self.request_id, None)
        return self.request_id

    def sent_request(self, request_id: int) -> tuple[int, int] | None:
        """(time_ms, lead_ms) of the state this run sent with ``request_id``, or None."""
        return self._requests.get(request_id) if request_id else None

    def status(self, reason: Reason) -> VehicleStatus:
        return VehicleStatus(
            time_ms=self.time_ms,
            mode=self.mode,
            reason=reason,
            samples=saturate(self.k, 2**32 - 1),
            dry_samples=saturate(self.dry_samples, 2**32 - 1),
            refused_frames=saturate(self.refused_frames, 2**32 - 1),
            trajectories_accepted=saturate(self.accepted),
            trajectories_ignored=saturate(self.ignored),
            run_id=self.run_id,
            failsafe_entries=saturate(self.failsafe_entries),
        )

    @property
    def failsafe_entries(self) -> int:
        return sum(1 for t in self.transitions if t[2] == Mode.FAILSAFE)

    def _request(self, reason: Reason) -> VehicleState:
        self.awaiting_ms = self.time_ms
        if self.navigated:  # a held fix lands now: the next plan starts from it
            self._x_est, bp, bh = self.nav.absorb()
            self.nav_bound = (bp, bh)
        trackable = self._lead_trackable()
        msg = self._state(reason)
        self._lead_ref = None
        if trackable:
            # over a lead of whole samples the vehicle tracks the closed loop predicted from
            # this state on its plan (no residual); the answer starts at its end (controller:
            # the same function of the same numbers)
            assert self._plan is not None and self._plan_inputs is not None
            j = self.k - self._plan_start_k
            n = self.lead_ms // self.period_ms
            xs, us = rollout_tracked(
                self._sent[msg.time_ms], self._plan[j:j + n + 1], self._plan_inputs[j:j + n],
                self.scenario.limits, np.array(self.scenario.trigger.track_gain),
                self.scenario.dt, self._sent_current[msg.time_ms])
            self._lead_ref = self._sent_start[msg.time_ms] = LeadReference(
                xs, us, self.k, self._sent_current[msg.time_ms])
            return msg
        self._sent_start.pop(msg.time_ms, None)  # an earlier state of this instant's
        self._open_lead = None
        if self.lead_ms and self.mode == Mode.MPC:
            # an untracked lead: the vehicle applies its buffer as it is until the answer's
            # start; the controller bounds the deviation from that prediction (open loop),
            # and the deviation is measured against it at every substep
            end = -(-(msg.time_ms + self.lead_ms) // self.period_ms) * self.period_ms
            self._open_lead = (msg.time_ms, end, self._sent[msg.time_ms].copy(),
                               self._sent_current[msg.time_ms])
        if self.plant.j and self.mode == Mode.MPC:
            # asked within a sample: the rest of it runs the plan's input as it is, which is
            # what the controller predicts over an untracked lead
            u = self.buffer.input_at(self.time_ms)
            if u is not None:
                self._u = u
                self._world_track = None
        return msg

    def _lead_trackable(self) -> bool:
        """Track over this request's lead: a lead of whole samples > 0, asked at a sample
        boundary, in MPC under a TRACK plan whose inputs cover the lead (the controller
        applies the same test to the state it receives)."""
        if not self.lead_ms or self.lead_ms % self.period_ms or self.plant.j:
            return False
        if self.mode != Mode.MPC or not self.flags & TrajectoryFlags.TRACK:
            return False
        if self._plan is None or self._plan_inputs is None:
            return False
        j = self.k - self._plan_start_k
        return 0 <= j and j + self.lead_ms // self.period_ms <= len(self._plan_inputs)

    def begin(self) -> list[VehicleState]:
        """At t = 0: publish the initial state and ask for the first trajectory.

        Real time: where asking one substep later still gets the plan started at
        the same sample (the lead's rounding leaves room), the vehicle first measures the
        current over that substep, so that the first plan is predicted with it."""
        if self.lead_ms and self.mode == Mode.WAITING and (
                -(-(self.lead_ms + self.substep_ms) // self.period_ms)
                == -(-self.lead_ms // self.period_ms)):
            self._start_pending = True
            return []
        return [self._request(Reason.START)]

    def retry(self) -> list[VehicleState]:
        """The runner gave up waiting once: publish the current state again."""
        return [self._request(Reason.RETRY)]

    # -- messages in -----------------------------------------------------------------------
    def receive(self, traj: InputTrajectory) -> bool:
        """Accept a trajectory into the buffer, or ignore it (duplicate, stale, past).

        Rule: start times never go back, and at one start time an id is taken once, so a
        duplicated or reordered frame is recognised by (start, id) and ignored (ids may wrap).
        Rule: an answer that names a state of ours (request_id) is used wherever it is valid,
        even when a later request superseded it: it covers t >= now and is anchored to the
        state it names (a superseded answer dropped as stale is what made retries storm).
        """
        bound = self.sent_request(traj.request_id) is not None
        stale = (
            traj.start_ms < self._last_start_ms
            or (traj.start_ms == self._last_start_ms and traj.trajectory_id in self._seen_ids)
            or (not bound and self.awaiting_ms is not None and traj.start_ms < self.awaiting_ms)
            or traj.start_ms > self.time_ms + self.period_ms * 1000  # absurdly far ahead
            or (self.mode == Mode.LOCAL and self.awaiting_ms is None)  # xi_f: nothing asked
        )
        anchor = self._anchor(traj.start_ms, traj.request_id)
        if anchor is None:
            stale = True  # not an answer to any state we published
            if traj.start_ms >= self._last_start_ms:
                self.unmatched += 1  # new, yet no request of ours fits: a lead mismatch?
        count = len(traj.codes) // 3
        if not stale and count and traj.start_ms + count * self.period_ms <= self.time_ms:
            stale = True  # entirely in the past
        if stale:
            self.ignored += 1
            return False
        if traj.start_ms != self._last_start_ms:
            self._seen_ids.clear()  # only ids at the latest start time matter (ids wrap)
        self._seen_ids.add(traj.trajectory_id)
        self._last_start_ms = traj.start_ms
        if traj.start_ms < self.time_ms:
            self.late += 1  # its first samples have passed: skipped, the rest kept
            self.late_starts.add(traj.start_ms)  # its bound's premise did not hold
        self.accepted += 1
        self.trajectory_id = traj.trajectory_id
        self.plan_ids[traj.start_ms] = traj.trajectory_id  # the last one accepted runs
        self.flags = TrajectoryFlags(traj.flags)
        self.event_threshold_m = traj.event_threshold_cm / 100.0
        self.next_trigger_ms = traj.next_trigger_ms
        self.awaiting_ms = None
        if count == 0:
            self.nominals.pop(traj.start_ms, None)  # no rollout of its own: nothing to compare
            if traj.start_ms > self.time_ms and self.mode == Mode.MPC:
                # "xi_f by t_{n+1}", predicted over the lead: keep the plan in force; the check
                # at each sample switches to the local law on entering xi_f, and if that has
                # not happened by the predicted time, the vehicle asks again.
                self.next_trigger_ms = traj.start_ms + self.lead_ms
                return True
            self.buffer.clear()
            self._plan = None
            if self.flags & TrajectoryFlags.DUAL_MODE:
                self._event("go_local")
            return True
        inputs = dequantize(traj.codes, self.scenario.limits.box)
        assert anchor is not None
        anchor_ms, durations, prefix = anchor
        self.buffer.load(traj.start_ms, inputs)
        self._shadow.load(traj.start_ms, inputs)
        c_p = self._sent_current.get(anchor_ms, np.zeros(3))
        self._plan_fields = self._sent_fields.get(anchor_ms)
        # a tracked lead: the plan starts where its reference ends, and the rest of the
        # lead (an answer that came early) still tracks that reference
        self._lead_ref = self._sent_start.get(anchor_ms)
        if self._lead_ref is not None:
            start_x = self._lead_ref.states[-1]
        else:
            start_x = rollout_pieces_current(self._sent[anchor_ms], durations, prefix, c_p)[-1]
        self._plan = rollout_current(start_x, inputs, self.scenario.dt, c_p)
        self.nominals[traj.start_ms] = self._plan
        self._plan_inputs = inputs
        self._plan_current = c_p
        self._plan_start_k = traj.start_ms // self.period_ms
        self._event("trajectory")
        return True

    def _anchor(self, start_ms: int, request_id: int = 0
                ) -> tuple[int, np.ndarray, np.ndarray] | None:
        """The published state a trajectory was planned from, and the pieces of input the
        vehicle applies between that state and the trajectory's start (the lead), or None.

        With a request id, the state is the one it names, and the start must be where the
        controller puts it: the first sample boundary >= its time + its lead."""
        sent = self.sent_request(request_id)
        if sent is not None:
            t, lead = sent
            if start_ms != -(-(t + lead) // self.period_ms) * self.period_ms:
                return None
            if t == start_ms:
                return start_ms, np.zeros(0), np.zeros((0, 3))
        elif start_ms in self._sent:
            return start_ms, np.zeros(0), np.zeros((0, 3))
        else:
            # the controller starts the plan at the first sample boundary >= t + lead_ms
            earlier = [t for t in self._sent
                       if start_ms - self.lead_ms - self.period_ms < t <= start_ms - self.lead_ms]
            if not self.lead_ms or not earlier:
                return None
            t = max(earlier)
        durations, prefix = [], []
        now = t
        # the controller's model: the plans loaded, from the state's mode (MPC; or WAITING
        # with a plan of ours starting after it: a retry crossed it in flight)
        mode = self._sent_mode.get(t, self.mode)
        live = mode == Mode.MPC or (mode == Mode.WAITING and self._last_start_ms > t)
        while now < start_ms:
            end = min(start_ms, (now // self.period_ms + 1) * self.period_ms)
            u = self._shadow.input_at(now) if live else None
            durations.append((end - now) / 1000.0)
            prefix.append(np.zeros(3) if u is None else u)
            now = end
        return t, np.array(durations), np.array(prefix)

    def controller_lost(self) -> list[VehicleState]:
        return self._to_failsafe("controller_lost")

    def no_first_plan(self) -> list[VehicleState]:
        """The runner's first-plan timeout: failsafe, named for why."""
        return self._to_failsafe("no_first_plan")

    def link_untrusted(self) -> list[VehicleState]:
        return self._to_failsafe("untrusted")

    def _to_failsafe(self, event: str) -> list[VehicleState]:
        before = self.mode
        if self._event(event) and before != self.mode:
            self.buffer.clear()
            # a request: the runner keeps asking (backoff) until a fresh plan arrives
            return [self._request(Reason.FAILSAFE_ENTERED)]
        return []

    # -- the sample ------------------------------------------------------------------------
    def _lead_deviation_sub(self) -> None:
        """||x - reference|| at this substep of a tracked lead (the reference integrated
        exactly from its sample's start under its current)."""
        assert self._lead_sample is not None
        ref, j = self._lead_sample
        n = self.plant.substeps
        within = self.plant.j if self.plant.j else n  # substeps into the sample
        x_ref = step_exact(ref.states[j], ref.inputs[j], within * self.plant.h_s, ref.current)
        h = self.history
        k_start = self.k if self.plant.j else self.k - 1  # the sample these substeps are in
        i = k_start * n + within
        if h.lead_deviation_sub_m is not None and h.lead_elapsed_sub is not None and \
                i < len(h.lead_deviation_sub_m):
            h.lead_deviation_sub_m[i] = float(np.linalg.norm(state_error(self.x, x_ref)))
            self._truth_sub(i, x_ref)
            h.lead_elapsed_sub[i] = j * n + within

    def _deviation(self) -> None:
        k = self.k
        if self._plan is None or self.mode != Mode.MPC or self._lead_sample is not None:
            return
        j = k - self._plan_start_k
        if 0 <= j < len(self._plan):
            self.history.deviation_m[k] = float(np.linalg.norm(
                state_error(self.x, self._plan[j])))
            self.history.elapsed[k] = j

    def _open_lead_deviation_sub(self, t0_ms: int) -> bool:
        """Over an untracked lead: ||x - x_pred|| at this substep, x_pred the state predicted
        from the one sent under the buffer the controller models (``_shadow``), which the
        vehicle applies as it is until the answer's start. True while such a lead runs."""
        if self._open_lead is None:
            return False
        t_meas, end_ms, x_pred, c_p = self._open_lead
        if self.mode != Mode.MPC or t0_ms >= end_ms:
            self._open_lead = None
            return False
        u = self._shadow.input_at(t0_ms)
        x_pred = step_exact(x_pred, np.zeros(3) if u is None else u, self.plant.h_s, c_p)
        self._open_lead = (t_meas, end_ms, x_pred, c_p)
        h = self.history
        i = self.k * self.plant.substeps + self.plant.j
        if h.lead_deviation_sub_m is not None and h.lead_elapsed_sub is not None and \
                i < len(h.lead_deviation_sub_m):
            h.lead_deviation_sub_m[i] = float(np.linalg.norm(state_error(self.x, x_pred)))
            self._truth_sub(i, x_pred)
            h.lead_elapsed_sub[i] = (self.time_ms - t_meas) // self.substep_ms
        return True

    def _deviation_sub(self) -> None:
        """||x - x_hat|| (heading wrapped) at this substep, x_hat the plan's nominal state."""
        if self._plan is None or self.mode != Mode.MPC or self._plan_inputs is None:
            return
        if self._lead_sample is not None:
            self._lead_deviation_sub()
            return
        j = self.k - self._plan_start_k
        if not 0 <= j < len(self._plan_inputs):
            return
        tau = self.plant.j * self.plant.h_s
        x_hat = step_exact(self._plan[j], self._plan_inputs[j], tau, self._plan_current) \
            if self.plant.j else self._plan[j]
        i = self.k * self.plant.substeps + self.plant.j
        h = self.history
        if h.deviation_sub_m is not None and h.elapsed_sub is not None and i < len(
                h.deviation_sub_m):
            h.deviation_sub_m[i] = float(np.linalg.norm(state_error(self.x, x_hat)))
            self._truth_sub(i, x_hat)
            h.elapsed_sub[i] = i - self._plan_start_k * self.plant.substeps

    def _input(self) -> np.ndarray:
        self._lead_sample = None  # set by _tracked when this sample tracks a lead reference
        if self.mode == Mode.LOCAL:
            target = np.array(self.scenario.run.target_state)
            return local_law(self.x, self.scenario.K, target, self.current_now())
        if self.mode == Mode.MPC:
            u = self.buffer.input_at(self.time_ms)
            if u is not None:
                return self._tracked(u)
            if self.time_ms < self.buffer.start_ms:
                # engaged from rest with delay compensation: the plan starts lead samples on,
                # planned for zero velocity until then (see Controller._lead_inputs)
                return np.zeros(3)
            self.dry_samples += 1
            self._event("dry")
        elif self.mode == Mode.FAILSAFE and self.awaiting_ms is not None:
            self.dry_samples += 1
        return np.zeros(3)

    def _hand_over(self) -> bool:
        """In xi_f with dual mode: go local now? At once, unless the plan is TRACKed: then
        at its trigger time or its end (the plan, tracked, costs less than the local law)."""
        if not self.flags & TrajectoryFlags.TRACK:
            return True
        due = self.next_trigger_ms is not None and (
            self.time_ms + self.lead_ms >= self.next_trigger_ms)
        return due or self.buffer.input_at(self.time_ms) is None or self._estimate_moved()

    def _track(self, x_hat: np.ndarray, u: np.ndarray, current: np.ndarray
               ) -> tuple[np.ndarray, float]:
        """The tracking law for one sample of a reference predicted under ``current``: the
        body-frame one (model.tracking.track_input), or for a world-frame velocity loop its
        law (track_world), kept for the substeps, with substep 0's command in body axes as
        the sample's record."""
        gain = np.array(self.scenario.trigger.track_gain)
        if self.plant.world:
            wt = track_world(self.x, x_hat, u, self.scenario.limits, gain, self.plant.h_s,
                             float(current[2]))
            self._world_track = wt
            return wt.body_input(float(self.x[2])), wt.s_p
        out, scale, _ = track_input(self.x, x_hat, u, self.scenario.limits, gain,
                                    self.scenario.dt)
        return out, scale

    def _command(self) -> np.ndarray:
        """What the plant gets over this substep: the held body input, or for a world-frame
        loop the world command (the tracking law's, else the held input at this heading)."""
        if not self.plant.world:
            return self._u
        if self._world_track is not None:
            return self._world_track.command(self.plant.j)
        c, s = math.cos(float(self.x[2])), math.sin(float(self.x[2]))
        u = self._u
        return np.array([c * u[0] - s * u[1], s * u[0] + c * u[1], u[2]])

    def _tracked(self, u: np.ndarray) -> np.ndarray:
        """TRACK: the plan's input rotated by the heading error, plus feedback within the
        margin (vehicle_sim.tracking). Not while an answer is awaited over a lead: the
        controller predicts that stretch under the plan's inputs as they are."""
        ref = self._lead_ref
        if ref is not None:  # a tracked lead: track its reference
            j = self.k - ref.first_k
            if 0 <= j < len(ref.inputs) and (self.awaiting_ms is not None
                                             or self.k < self._plan_start_k):
                out, scale = self._track(ref.states[j], ref.inputs[j], ref.current)
                self.track_scale.append(scale)
                self._lead_sample = (ref, j)
                return out
        if not self.flags & TrajectoryFlags.TRACK or self._plan is None:
            return u
        if self.awaiting_ms is not None and self._lead_ref is None:
            return u  # an untracked lead: the plan's input as it is (what is predicted)
        j = self.k - self._plan_start_k
        if not 0 <= j < len(self._plan) - 1:
            return u
        out, scale = self._track(self._plan[j], u, self._plan_current)
        self.track_scale.append(scale)
        return out

    def tick(self) -> list[VehicleState | VehicleStatus]:
        """Advance one whole sample: apply the input for [t_k, t_k+1), then the checks."""
        out = self.substep()
        while self.plant.j and not self.done:
            out.extend(self.substep())
        return out

    def substep(self) -> list[VehicleState | VehicleStatus]:
        """Advance one substep. The input is chosen at the start of a sample and held over
        it; requests may leave at any substep boundary (lead), the other checks at t_k."""
        out: list[VehicleState | VehicleStatus] = []
        if self.plant.j == 0:
            before = self.mode
            self._world_track = None
            self._u = self._input()
            if self.mode == Mode.FAILSAFE and before != Mode.FAILSAFE:
                out.append(self._state(Reason.FAILSAFE_ENTERED))
            self.history.modes[self.k] = self.mode
            self.history.inputs[self.k] = self._u
        t0_ms = self.time_ms
        before_x = self.x.copy()
        before_nu = self.plant.nu
        before_v = self.plant.v_world
        command = self._command()
        self.plant.substep(command)
        if self.navigated:  # what the vehicle knows of where it is now
            # while a certified plan is flown a fix may be held for the next state sent
            self._x_est, bp, bh = self.nav.update(self.time_ms / 1000.0, self.plant.x,
                                                  hold=self.mode == Mode.MPC)
            self.nav_bound = (bp, bh)
            # the navigation's own claim, checked against the truth at every substep
            e = state_error(self.plant.x, self._x_est)
            self.nav_checks += 1
            self.nav_exceedances += int(math.hypot(e[0], e[1]) > bp + 1e-9
                                        or abs(e[2]) > bh + 1e-9)
        applied = enforce_limits(self._u, self.scenario.limits)
        if self.plant.world:  # the world-frame loop's step, inverted
            self.estimator.add(world_lag_alpha(before_x, before_v, self.plant.last_applied,
                                               self.x, self.plant.h_s,
                                               self.scenario.vehicle.tau))
        elif self.plant.lagged:  # the velocity is a state: invert the lagged step
            self.estimator.add(lag_alpha(before_x, before_nu, applied, self.x,
                                         self.plant.h_s, self.scenario.vehicle.tau))
        else:
            self.estimator.update(before_x, applied, self.x)
        if not self._open_lead_deviation_sub(t0_ms):
            self._deviation_sub()
        if self.plant.j:
            out.extend(self._request_check())
            return out
        self.history.states[self.k] = self.plant.x
        self._deviation()
        if self.done:
            out.append(self.status(Reason.END))
            return out
        out.extend(self._checks())
        return out

    def _request_check(self) -> list[VehicleState | VehicleStatus]:
        """Ask for the next plan lead_ms before the trigger time t_{n+1} (eq. 10)."""
        if self._start_pending:  # the first request, one substep in (see begin)
            self._start_pending = False
            return [self._request(Reason.START)]
        if self.mode == Mode.MPC and self.awaiting_ms is None and (
                self.next_trigger_ms is not None
                and self.time_ms + self.lead_ms >= self.next_trigger_ms):
            if (self.flags & TrajectoryFlags.TRACK and self.flags & TrajectoryFlags.DUAL_MODE
                    and self.scenario.in_terminal_set(self.x)):
                return []  # tracked into xi_f: the sample's check hands over (_hand_over)
            return [self._request(Reason.TRIGGER)]
        return []

    def _checks(self) -> list[VehicleState | VehicleStatus]:
        """At t_k: dual-mode switch, trigger time, event threshold (eqs. 10, 23-25, Alg. 1)."""
        s = self.scenario
        x = self.x
        dual = bool(self.flags & TrajectoryFlags.DUAL_MODE)
        if self.mode == Mode.MPC and dual and s.in_terminal_set(x) and self._hand_over():
            self._event("terminal_set")
            self.buffer.clear()
            self._plan = None
            # a request still in flight is moot: its answer (planned over a lead the local
            # law now runs) must not pull the vehicle back to MPC
            self.awaiting_ms = None
            self._lead_ref = None
            return [self.status(Reason.LOCAL_ENTERED)]  # on the status key: wakes no one
        if self.mode == Mode.LOCAL and not s.in_terminal_set(x):
            self._event("terminal_left")
            return [self._request(Reason.TERMINAL_LEFT)]
        if self.mode != Mode.MPC:
            return []
        request = self._request_check()
        if request:
            return request
        if self.slotted:
            return []
        if (self.flags & TrajectoryFlags.TRACK and self._plan is not None
                and self.awaiting_ms is None and self._estimate_moved()):
            return [self._request(Reason.EVENT)]
        if self.flags & TrajectoryFlags.EVENT_CHECK and self._plan is not None:
            j = self.k - self._plan_start_k
            if 0 <= j < len(self._plan):
                err = float(np.linalg.norm(state_error(x, self._plan[j])))
                if err > self.event_threshold_m and self.awaiting_ms is None:
                    return [self._request(Reason.EVENT)]
        return []
