"""The controller as a sans-IO object: a state in, a packed trajectory (or nothing) out.

Per trigger: solve the OCP from the measured state (warm-started from the shifted previous
plan), quantize the whole plan as the vehicle will receive it, let the trigger policy pick
t_{n+1} on that committed plan, and check the previous trigger's promise (eq. 24).
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from stmpc.controller.ocp import Ocp, OcpSolution, shared_ocp
from stmpc.controller.policies import (
    TriggerContext,
    TriggerDecision,
    TriggerPolicy,
    lq,
    unclaimed_decision,
)
from stmpc.model.buffer import TrajectoryBuffer
from stmpc.model.current import (
    prediction_current,
    residual_bound,
    rollout_current,
    rollout_pieces_current,
    step_current,
)
from stmpc.model.kinematics import local_law, wrap_angle
from stmpc.model.packed import pack
from stmpc.model.scenario import Scenario
from stmpc.model.tracking import rollout_tracked
from stmpc.protocol import (
    InputTrajectory,
    Mode,
    Reason,
    TrajectoryFlags,
    VehicleState,
    quantize_values,
)
from stmpc.protocol.messages import VELOCITY_ERROR

__all__ = ["Controller", "TriggerRecord", "measurement_error", "state_margin_m"]

_F32_HALF_ULP = 2.0**-24  # float32 round-to-nearest: |v - f32(v)| <= 2^-24 |v| (normal v)


def measurement_error(state: VehicleState) -> tuple[float, float]:
    """(position m, heading rad): how far the vehicle's own state (its estimate, which its
    tracking and its checks use) may be from the state as sent: the float32 rounding of the
    wire (round to nearest: the relative half-ulp bound, plus 1e-12 for the float64
    arithmetic around it). The navigation error between the estimate and the truth is not
    in it: the rules bound the estimate's motion (docs/theory.md 4.8)."""
    return (_F32_HALF_ULP * math.hypot(state.x_m, state.y_m) + 1e-12,
            _F32_HALF_ULP * abs(state.heading_rad) + 1e-12)


def state_margin_m(scenario: Scenario) -> np.ndarray | None:
    """Eq. 13 tightening of a state box, shape (N + 1,): the position deviation bound of
    docs/theory.md §4.4(a) at the largest planar speed, b(t) = alpha_bar int_0^t
    sqrt(1 + (v (t - r))^2) dr = alpha_bar (t/2 sqrt(1 + v^2 t^2) + asinh(v t) / (2 v)).
    None when the scenario sets no state box (the seed scenario)."""
    if scenario.ocp.state_box_m is None:
        return None
    lim = scenario.limits
    v = min(lim.input_norm_max, float(np.hypot(lim.surge_max_mps, lim.sway_max_mps)))
    t = np.arange(scenario.ocp.horizon_samples + 1) * scenario.dt
    return scenario.alpha_bar * (t / 2 * np.sqrt(1 + (v * t) ** 2)
                                         + np.arcsinh(v * t) / (2 * v))


@dataclass(frozen=True)
class TriggerRecord:
    """One wake-up that led to a solve. Times in ms of the vehicle clock; solve in wall ms."""

    time_ms: int
    solved: bool
    solve_ms: float
    interval_samples: int
    cost: float
    promise: float | None
    lq: float
    fallback: bool
    soft_terminal: bool = False
    candidate_sent: bool = False  # the quantized candidate cost less than the new plan


class Controller:
    def __init__(self, scenario: Scenario, policy: TriggerPolicy, solver: str | None = None,
                 lead_ms: int = 0, ocp: Ocp | None = None, first_trajectory_id: int = 1):
        self.scenario = scenario
        # Delay compensation (real time): the vehicle measures lead_ms before t_{n+1}; plan
        # from the state predicted to t_{n+1} under the inputs the vehicle applies meanwhile.
        self.lead_ms = lead_ms
        self._margin = state_margin_m(scenario)
        period = scenario.run.period_ms
        # with one request in flight, the next cannot leave before this plan has started
        self.min_interval = max(1, -(-lead_ms // period))
        self.policy = policy
        # a rule may ask its plans to leave a norm margin (the tube rule on a world-frame
        # velocity loop, theory 4.9): the NLP is posed with it and the plans are quantized
        # inside it, so every plan sent (and every candidate) is feasible for that NLP
        m = float(getattr(policy, "norm_margin", 0.0))
        n = scenario.ocp.horizon_samples
        self._input_margin = (None if m == 0 else
                              np.column_stack([np.zeros((n, 3)), np.full(n, m)]))
        self._norm_max = scenario.limits.input_norm_max - m
        # one built Ocp per thread and problem, copied (its CasADi functions shared, its
        # warm-start state its own): a fleet's vehicles do not each build one
        self.ocp = shared_ocp(scenario, solver) if ocp is None else ocp
        self._records: list[TriggerRecord] = []
        self.lyapunov_violations = 0
        self.lyapunov_checks = 0
        self.promises_voided = 0  # the prediction's current changed: another J, no check
        self.promises_superseded = 0  # re-planned before (or after) the promised instant
        self.unknown_leads = 0  # answers over a lead on a plan not ours: nothing claimed
        self._prev_current = np.zeros(3)
        self.wakeups = 0
        self._prev: OcpSolution | None = None  # the committed (quantized) plan
        self._warm: OcpSolution | None = None
        self._answered: tuple[tuple[object, ...], InputTrajectory] | None = None
        self._warm_time_ms = 0
        self._prev_time_ms = 0
        self._prev_decision: TriggerDecision | None = None
        self._prev_cost = 0.0
        # trajectory ids 1..65535 from here (a fleet member starts its own: controller.fleet)
        self._next_id = (first_trajectory_id - 1) % 65535 + 1
        self.bounds: dict[int, tuple[float, ...]] = {}  # time_ms -> beta(j dt) relied on
        self.bounds_sub: dict[int, tuple[float, ...]] = {}  # time_ms -> beta per substep
        self.lead_bounds_sub: dict[int, tuple[float, ...]] = {}  # measured at -> per substep
        self.plan_ids: dict[int, int] = {}  # time_ms -> id of the plan bounds_sub is about
        # the last plans sent, by trajectory id: (start_ms, states, inputs sent, flags),
        # so a tracked lead is predicted against the plan the state says the vehicle runs
        self._committed: dict[int, tuple[int, np.ndarray, np.ndarray, int]] = {}
        # ids of the last empty ("xi_f by t_{n+1}") answers: the plan in force stays ours
        self._kept: collections.deque[int] = collections.deque(maxlen=8)
        self._vehicle_buffer = TrajectoryBuffer(scenario.run.period_ms)  # see _buffer_input
        self.target_system = 0  # the vehicle's MAVLink system id, named in every answer
        # what the last answer left to do once it is on its way (see settle), and the warm
        # start settle prepared for the trigger that answer scheduled: (start_ms, c_p, guess)
        self._unsettled: tuple[object, ...] | None = None
        self._next_warm: tuple[int, np.ndarray, object] | None = None

    @property
    def records(self) -> list[TriggerRecord]:
        """One record per answer that solved (or fell back), oldest first."""
        self.settle()
        return self._records

    @property
    def solves(self) -> int:
        return sum(1 for r in self.records if r.solved)

    def settle(self) -> None:
        """The part of the last answer's work that the answer itself does not need: its
        record (with L_Q), our model of the vehicle's buffer and of the plan sent, and the
        warm start of the trigger it scheduled (eq. 14's shift, prepared now, used if that
        trigger comes with the same c_p). The node calls it once the answer is sent, off the
        round trip; :meth:`on_state` and every reader of what it fills call it
        first, so results never depend on whether it was called."""
        if self._unsettled is None:
            return
        (record, ctx, tid, start_ms, states, applied, flags, next_ms, c_p,
         solved) = self._unsettled
        self._unsettled = None
        self._records.append(replace(record, lq=lq(ctx, record.interval_samples)))
        self._committed[tid] = (start_ms, states, applied, flags)
        self._vehicle_buffer.load(start_ms, applied)
        if len(self._committed) > 8:
            del self._committed[next(iter(self._committed))]
        shift = (next_ms - start_ms) // self.scenario.run.period_ms
        if solved and self._warm is not None and 0 < shift < self.scenario.ocp.horizon_samples:
            self._next_warm = (next_ms, c_p,
                               self.ocp.warm_start(self._warm, shift, current=c_p))

    def _trajectory(self, start_ms: int, codes: tuple[int, ...], decision: TriggerDecision,
                    next_ms: int, state: VehicleState) -> InputTrajectory:
        tid = self._next_id
        self._next_id = self._next_id % 65535 + 1
        return InputTrajectory(
            trajectory_id=tid,
            start_ms=start_ms,
            period_ms=self.scenario.run.period_ms,
            next_trigger_ms=next_ms,
            flags=decision.flags,
            event_threshold_cm=int(round(decision.event_threshold_m * 100)),
            codes=codes,
            target_system=self.target_system,
            run_id=state.run_id,
            request_id=state.request_id,
        )

    def on_state(self, state: VehicleState) -> InputTrajectory | None:
        """React to one state message; return the trajectory to publish, or None. The answer
        names ``target_system`` and the state's run and request."""
        self.settle()
        self.wakeups += 1
        if state.reason in (Reason.END, Reason.LOCAL_ENTERED) or state.mode == Mode.LOCAL:
            self._prev_decision = None  # xi_f reached: the local law takes over, nothing owed
            return None
        same = (state.time_ms, state.x_m, state.y_m, state.heading_rad, state.trajectory_id)
        if self._answered is not None and self._answered[0] == same:
            return self._answered[1]  # a retry of a state already answered: same answer, no solve
        reply = self._answer(state)
        self._answered = (same, reply) if reply is not None else None
        return reply

    def _answer(self, state: VehicleState) -> InputTrajectory | None:
        s = self.scenario
        period = s.run.period_ms
        measured = np.array([state.x_m, state.y_m, state.heading_rad], dtype=float)
        start_ms = -(-(state.time_ms + self.lead_ms) // period) * period  # onto the grid
        lead = self._lead_pieces(state, start_ms)
        # The vehicle runs a plan this Controller did not send (another member's, before a
        # failover; or one older than the last 8 sent): what it applies over the lead is not
        # known here (the lead is predicted with zero input), so the plan's start is not
        # bounded, and the promise made on our own last plan is void (theory 4.6)
        unknown = (bool(lead[0].size) and state.mode == Mode.MPC
                   and state.trajectory_id not in self._committed
                   and state.trajectory_id not in self._kept)
        if unknown:
            self._prev_decision = None
        # the current the vehicle measured (model.current: the same c_p on both sides)
        c_hat = np.array(state.current, dtype=float)
        c_bound = state.current_error_bound
        c_p = prediction_current(s, c_hat, c_bound)
        tracked = self._tracked_lead(state)
        if tracked is not None:
            # over a lead of whole samples the vehicle tracks the closed loop predicted from
            # this state on the plan it runs (theory 4.6): the plan starts at its end; the
            # lead's inputs are that prediction's, the reference the vehicle tracks
            plan_start, p_states, p_inputs, _ = tracked
            i = (state.time_ms - plan_start) // period
            n_lead = self.lead_ms // period
            xs, us = rollout_tracked(measured, p_states[i:i + n_lead + 1],
                                     p_inputs[i:i + n_lead], s.limits,
                                     np.array(s.trigger.track_gain), s.dt, c_p)
            x = xs[-1]
            lead = (np.full(n_lead, s.dt), us)
        else:
            x = rollout_pieces_current(measured, *lead, c_p)[-1] if len(lead[0]) else measured
        # A tracking policy plans inside xi_f too: its vehicle tracks the plan to its end
        # and only then hands over to the local law (cheaper than the local law at once).
        tracks = bool(getattr(self.policy, "tracks", False))
        if self.policy.dual_mode and s.in_terminal_set(x) and not tracks:
            self._prev_decision = None
            d = TriggerDecision(1, 0, None, TrajectoryFlags.DUAL_MODE)
            traj = self._trajectory(start_ms, (), d, start_ms, state)
            # an empty answer keeps the plan in force: a state that names it runs that plan
            self._kept.append(traj.trajectory_id)
            return traj
        warm = None
        ready, self._next_warm = self._next_warm, None
        if self._warm is not None:
            shift = (start_ms - self._warm_time_ms) // period
            if ready is not None and ready[0] == start_ms and np.array_equal(ready[1], c_p):
                warm = ready[2]  # settle prepared it: the trigger and c_p it was made for
            elif 0 < shift < s.ocp.horizon_samples:
                warm = self.ocp.warm_start(self._warm, shift, current=c_p)
        t0 = time.perf_counter()
        sol = self.ocp.solve(x, warm, self._margin, current=c_p,
                             input_margin=self._input_margin)
        solve_ms = (time.perf_counter() - t0) * 1e3
        fallback = not sol.success
        if not fallback:  # warm-start from the solver's own solution (primal and dual)
            self._warm, self._warm_time_ms = sol, start_ms
        if fallback:
            inputs = self._fallback_inputs(start_ms)
        else:
            inputs = sol.inputs
        codes, applied = quantize_values(inputs, s.limits.box, self._norm_max)
        states = rollout_current(x, applied, s.dt, c_p)
        cost = self.ocp.cost_of(states, applied)
        soft = bool(getattr(sol, "soft_terminal", False)) or not s.in_terminal_set(states[-1])
        # Quantization inside the proof: the decrease promised at t_n is checked on plans as
        # sent. The candidate of the promise (docs/theory.md 4.4 (b)), quantized, is a plan we
        # may send too: when it costs less than the new plan, send it instead.
        cand = self._quantized_candidate(x, start_ms, c_p)
        candidate_sent = False
        if cand is not None and (cand[3] < cost or fallback):
            codes, applied, states, cost = cand
            candidate_sent = True
            # quantized, the candidate may end a hair outside xi_f: then it is a soft plan
            soft = not s.in_terminal_set(states[-1])
        tau = self.lead_ms / 1000.0 + np.arange(len(applied) + 1) * s.dt
        residual = residual_bound(s, c_hat, c_bound, tau)
        ctx = TriggerContext(s, states, applied, cost, *lead, current=c_p, residual=residual,
                             soft_terminal=soft, measurement_error=measurement_error(state),
                             **self._velocity0(state))
        if tracked is not None:  # r(lead) bounds ||alpha - c_p|| over the whole lead
            ctx = replace(ctx, lead_tracked=True, lead_residual=float(residual[0]))
        decision = self.policy.decide(ctx)
        if unknown:  # nothing claimed; the next plan, from a state under this one, is certified
            # Sent without TRACK: this plan's nominal starts at our zero-input prediction of a
            # lead we do not know, so the vehicle's nominal differs from ours; tracked over
            # the next lead, the next plan would start from the closed loop on that nominal on
            # each side, and every later plan would inherit the difference (measured: 22 of
            # 55 plans desynced, 8 vehicles, a member frozen, 2 s each way, 5 s leads). Open
            # loop, the next lead is predicted from the plan's inputs, which both sides share.
            decision = unclaimed_decision(ctx, decision.flags & ~TrajectoryFlags.TRACK)
            self.unknown_leads += 1
        if decision.interval_samples < self.min_interval:
            # The next measurement cannot come before this plan starts: with one request in
            # flight, the link's round trip bounds the trigger rate. Say so, do not pretend.
            decision = replace(decision, interval_samples=self.min_interval, promise=None)
        if fallback and not candidate_sent:  # retry at the next sample; claim nothing
            decision = TriggerDecision(1, 1, None, decision.flags, decision.event_threshold_m)
        self._check_promise(cost, start_ms, c_p)
        record = TriggerRecord(start_ms, not fallback, solve_ms, decision.interval_samples,
                               cost, decision.promise, 0.0, fallback, soft, candidate_sent)
        self._prev = OcpSolution(True, "committed", states, applied, cost, solve_ms, 0)
        self._prev_time_ms = start_ms
        self._prev_decision = decision
        self._prev_cost = cost
        self._prev_current = c_p
        self.bounds[start_ms] = decision.bound_m
        if decision.bound_sub:
            self.bounds_sub[start_ms] = decision.bound_sub
        if decision.lead_bound_sub:
            self.lead_bounds_sub[state.time_ms] = decision.lead_bound_sub
        next_ms = start_ms + decision.interval_samples * period
        # Rule: the vehicle must be able to run a lead past t_{n+1} while it waits.
        send = min(max(decision.send_samples,
                       decision.interval_samples + self.min_interval), len(applied))
        traj = self._trajectory(start_ms, codes[: 3 * send], decision, next_ms, state)
        if decision.bound_sub:
            self.plan_ids[start_ms] = traj.trajectory_id
        self._unsettled = (record, ctx, traj.trajectory_id, start_ms, states, applied[:send],
                           int(decision.flags), next_ms, c_p, not fallback)
        return traj

    def _velocity0(self, state: VehicleState) -> dict[str, object]:
        """A lagged vehicle's velocity at the measurement, as sent, for the rules (theory
        4.7); nothing for a kinematic one (its velocity is its input: no lag terms)."""
        if not self.scenario.vehicle.lagged:
            return {}
        return {"velocity0": np.array(state.velocity, dtype=float),
                "velocity0_error": VELOCITY_ERROR}

    def bound_record(self, run_id: int) -> dict[str, Any]:
        """This run's bounds as JSON: per plan (by its start, ms, with the plan's id) and per
        tracked lead (by its measurement, ms), the bound at every substep the rule relied on,
        for whoever holds the vehicle's deviations (stmpc.simulate.check_reported)."""
        return self._bound_table(run_id, self.bounds_sub, self.plan_ids, self.lead_bounds_sub,
                                 self._held_states(self.plan_ids))

    def _held_states(self, ids: dict[int, int]) -> dict[int, np.ndarray]:
        """start -> x_hat the plan of that id was certified on, for those still held."""
        out = {}
        for start, tid in ids.items():
            states = self.committed_states(tid)
            if states is not None:
                out[start] = states
        return out

    def answer_bound_record(self, run_id: int, traj: InputTrajectory,
                            state: VehicleState) -> dict[str, Any]:
        """:meth:`bound_record` of one answer only: the bound of the plan ``traj`` (from its
        start) and of the lead measured at ``state`` (what a fleet member streams as it
        answers, so that the plans of a member killed later are checked too)."""
        start, meas, tid = traj.start_ms, state.time_ms, traj.trajectory_id
        keep = self.plan_ids.get(start) == tid and start in self.bounds_sub
        states: dict[int, np.ndarray] = {}
        if keep:
            # the answer just made, not settled: settling is for after the send (settle)
            u = self._unsettled
            held = u[4] if u is not None and u[2] == tid else self.committed_states(tid)
            if held is not None:
                states[start] = held
        return self._bound_table(
            run_id, {start: self.bounds_sub[start]} if keep else {},
            {start: tid} if keep else {},
            {meas: self.lead_bounds_sub[meas]} if meas in self.lead_bounds_sub else {},
            states)

    @staticmethod
    def _bound_table(run_id: int, plans: dict[int, tuple[float, ...]], ids: dict[int, int],
                     leads: dict[int, tuple[float, ...]],
                     states: dict[int, np.ndarray]) -> dict[str, Any]:
        def table(t: dict[int, Any]) -> dict[str, str]:
            return {str(k): pack(np.array(v)) for k, v in t.items()}  # (model.packed)

        return {"run_id": run_id, "bounds_sub": table(plans),
                "plan_ids": {str(k): v for k, v in ids.items()},
                "lead_bounds_sub": table(leads), "states": table(states)}

    def committed_states(self, trajectory_id: int) -> np.ndarray | None:
        """x_hat of a plan sent (one of the last 8), as the bounds assume it, or None."""
        self.settle()
        plan = self._committed.get(trajectory_id)
        return None if plan is None else plan[1]

    def _tracked_lead(self, state: VehicleState
                      ) -> tuple[int, np.ndarray, np.ndarray, int] | None:
        """The plan the vehicle tracks over this state's lead, or None where the lead is
        not tracked (the vehicle's own test, Vehicle._lead_trackable): a lead of whole
        samples > 0, a state at a sample boundary, in MPC under a TRACK plan of ours whose
        sent inputs cover the lead."""
        period = self.scenario.run.period_ms
        if not self.lead_ms or self.lead_ms % period or state.time_ms % period:
            return None
        if state.lead_ms != self.lead_ms:  # the vehicle tracks over its own lead only
            return None
        if state.mode != Mode.MPC:
            return None
        plan = self._committed.get(state.trajectory_id)
        if plan is None or not plan[3] & TrajectoryFlags.TRACK:
            return None
        i = (state.time_ms - plan[0]) // period
        if i < 0 or i + self.lead_ms // period > len(plan[2]):
            return None
        return plan

    def _quantized_candidate(self, x: np.ndarray, start_ms: int, c_p: np.ndarray
                             ) -> tuple[tuple[int, ...], np.ndarray, np.ndarray, float] | None:
        """At the trigger a promise scheduled: the committed plan's rest with (mu, nu) rotated
        by -e_heading, then the local law (current fed forward), quantized and rolled out
        from x; None elsewhere. (codes, inputs, states, cost)."""
        s = self.scenario
        d = self._prev_decision
        if d is None or d.promise is None or self._prev is None:
            return None
        m = (start_ms - self._prev_time_ms) // s.run.period_ms
        if m != d.interval_samples or not 0 < m < len(self._prev.inputs):
            return None
        if not np.allclose(c_p, self._prev_current):
            return None
        n = s.ocp.horizon_samples
        e_h = float(wrap_angle(x[2] - self._prev.states[m, 2]))
        co, si = np.cos(-e_h), np.sin(-e_h)
        kf = d.switch_sample if d.switch_sample is not None else len(self._prev.inputs)
        rest = self._prev.inputs[m:kf].copy()
        rest[:, :2] = np.column_stack([co * rest[:, 0] - si * rest[:, 1],
                                       si * rest[:, 0] + co * rest[:, 1]])
        if np.any(np.abs(rest) > s.limits.box + 1e-9):
            return None
        inputs = np.zeros((n, 3))
        inputs[: len(rest)] = rest
        xs = rollout_current(x, rest, s.dt, c_p)
        xk = xs[-1]
        target = np.array(s.run.target_state)
        gain = s.K  # built once (Scenario.K makes a new array)
        for k in range(len(rest), n):
            u = local_law(xk, gain, target, c_p)
            inputs[k] = u
            xk = np.array(step_current(xk, u, s.dt, c_p))  # rollout_current's one sample
        codes, applied = quantize_values(inputs, s.limits.box, self._norm_max)
        states = rollout_current(x, applied, s.dt, c_p)
        return codes, applied, states, self.ocp.cost_of(states, applied)

    def _lead_pieces(self, state: VehicleState, start_ms: int) -> tuple[np.ndarray, np.ndarray]:
        """What the vehicle applies from the measurement to the plan's start: durations (s)
        and inputs of each piece, cut at the sample boundaries — its buffer, or zero."""
        period = self.scenario.run.period_ms
        # WAITING with an answer of ours still to start (a retry crossed it in flight): the
        # vehicle will apply that plan from its start, as it does when it receives it.
        in_flight = state.mode == Mode.WAITING and self._prev_time_ms > state.time_ms
        live = state.mode == Mode.MPC or in_flight
        durations, inputs = [], []
        now = state.time_ms
        while now < start_ms:
            end = min(start_ms, (now // period + 1) * period)
            durations.append((end - now) / 1000.0)
            inputs.append(self._buffer_input(now) if live else np.zeros(3))
            now = end
        return np.array(durations), np.array(inputs).reshape(-1, 3)

    def _buffer_input(self, t_ms: int) -> np.ndarray:
        """The input at t_ms of our model of the vehicle's buffer (every plan we sent loaded
        in turn, model.buffer.TrajectoryBuffer: the vehicle's own class); zero where it holds
        none (the vehicle then applies zero)."""
        u = self._vehicle_buffer.input_at(t_ms)
        return np.zeros(3) if u is None else u

    def _check_promise(self, cost: float, start_ms: int, c_p: np.ndarray) -> None:
        """Eq. 24 at t_{n+1}: J(t_{n+1}) - J(t_n) <= -(promise), promise from t_n's decision,
        checked when this trigger is the one that decision scheduled; J of the plans as sent
        (quantized). Where the prediction's current changed, J itself changed: the promise
        is void (counted, not checked)."""
        d = self._prev_decision
        if d is None or self._prev is None:
            return
        if start_ms != self._prev_time_ms + d.interval_samples * self.scenario.run.period_ms:
            # an early (event, retry, new estimate) or late trigger: not the promised instant;
            # a promise made for it is neither checked nor void: superseded, counted
            self.promises_superseded += int(d.promise is not None)
            return
        promise = d.promise
        if promise is None:
            return
        if not np.allclose(c_p, self._prev_current):
            self.promises_voided += 1
            return
        self.lyapunov_checks += 1
        if cost - self._prev_cost > -promise + 1e-9 * max(1.0, abs(self._prev_cost)):
            self.lyapunov_violations += 1

    def _fallback_inputs(self, time_ms: int) -> np.ndarray:
        """A failed solve never reaches the vehicle: send the shifted previous plan (the
        feasible candidate of eq. 14) or, without one, zero velocity."""
        n = self.scenario.ocp.horizon_samples
        if self._prev is not None:
            shift = (time_ms - self._prev_time_ms) // self.scenario.run.period_ms
            if 0 <= shift < n:
                return (self.ocp.warm_start(self._prev, shift, current=self._prev_current)[1]
                        if shift else self._prev.inputs)
        return np.zeros((n, 3))
