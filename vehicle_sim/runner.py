"""The loop around one sans-IO :class:`Vehicle`, without any I/O of its own.

A host (the one-vehicle process in :mod:`vehicle_sim.node`, or a fleet simulator hosting many
vehicles in one Zenoh session and one thread) feeds a :class:`VehicleRunner` what arrives —
trajectory frames as bytes (:meth:`VehicleRunner.frame`), the controller's liveliness
(:meth:`VehicleRunner.controller_alive`) — and calls :meth:`VehicleRunner.poll` with its clock
whenever :meth:`VehicleRunner.deadline` has come. The runner never blocks and never sleeps:
everything it sends goes out through the ``send(message, frame)`` callable it was given.

Lockstep (simulated time): at a trigger the vehicle publishes its state and waits for the
answer; on a timeout it publishes again (``retries`` times), then goes on without one, which
means its buffer runs dry and the failsafe acts. Real time: one substep per substep of wall
clock (times ``time_scale``); it never waits.

Rules:

* Safety comes from the vehicle's own state, never from the link's noise: a refused frame
  changes nothing but a counter (no "untrusted link" failsafe: garbage from a keyless peer
  must not stop the mission). Failsafe only when the buffer runs dry, or when the host says
  the controller is gone (no controller token left on the bus).
* A frame is bound to its context: a trajectory must name this vehicle (``target_system``),
  this run (``run_id``) and a state this run sent (``request_id``), and come from the pinned
  stream (the controller whose plan was accepted first, until no controller token is left),
  else it is refused and counted in ``refused`` by reason (``wrong_vehicle``, ``wrong_run``,
  ``unknown_request``, ``not_pinned``); the codec makes that check the last one before a
  stream's timestamp moves, so a refused frame moves nothing.
* The audit (:mod:`protocol.audit`): every plan that passed every check is counted once; the
  END status carries their number and digest, the report their ids.
* While a request is outstanding, or in failsafe, the vehicle keeps asking: real time retries
  back off exponentially with jitter (seeded), from the measured retransmission timeout
  (before any measurement ``lead + period / 2``) up to 3 periods. A retry (and the failsafe
  state) goes out ``repeat_retries`` (2) times, each copy signed anew: after a loss, one answer
  per round trip is what counts (the first request of each trigger goes out once, so a clean
  link pays nothing).
* A vehicle that never got its first plan is flagged, not left waiting: once its first
  request (START) is ``first_plan_periods`` sample periods past the start of the plan it
  asked for (simulated time; and at least ``answer_timeout_s`` of wall clock after it was
  sent), or in lockstep once its retries are used up, it enters failsafe
  (``Vehicle.controller_lost``: the WAITING row of the mode table), counted in
  ``failsafe_entries`` and ``first_plan_timeouts`` and on its status, and keeps asking with
  backoff like any vehicle in failsafe; the first plan that comes takes it to MPC. (WAITING
  and failsafe both hold a zero command: the flag changes what the fleet is told, not what
  the thrusters do.)
* Real time, unless ``opts.adapt_lead`` is off (an explicit ``--lead-ms``): the vehicle
  measures each request's round trip (state sent -> answer accepted, wall clock) and sizes its
  lead to ``srtt + 2 rttvar`` (the RFC 6298 estimators; 2, not the RTO's 4, since a lead too
  long costs prediction error and a lower trigger rate), in whole substeps of simulated time;
  an answer that came within the lead it was asked with never lengthens it (``_measured``);
  the state carries the lead, and the controller plans over it.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from stmpc.bus.transport import VEHICLE_SYSID, stream_age_window_s
from stmpc.model.link import LinkProfile, lead_for
from stmpc.model.packed import pack
from stmpc.model.scenario import Scenario
from stmpc.protocol import (
    Codec,
    ContentLimits,
    InputTrajectory,
    Message,
    Mode,
    ProtocolError,
    Reason,
    VehicleState,
    VehicleStatus,
    saturate,
)
from stmpc.protocol.audit import PlanAudit
from stmpc.vehicle_sim.lease import Lease
from stmpc.vehicle_sim.vehicle import Vehicle

__all__ = ["MAX_BACKOFF_PERIODS", "VehicleOptions", "VehicleReport", "VehicleRunner"]

# the longest wait between two requests of a vehicle that gets no answer, in sample periods
MAX_BACKOFF_PERIODS = 3
MAX_LEAD_PERIODS = 5  # the adaptive lead never exceeds this (then plans are late: counted)

_REQUESTS = ("START", "TRIGGER", "EVENT", "RETRY", "TERMINAL_LEFT")
_ASKS = (*_REQUESTS, "FAILSAFE_ENTERED")  # every state the vehicle wants an answer to
_REPEATED = ("RETRY", "FAILSAFE_ENTERED")  # sent repeat_retries times (a loss happened)


@dataclass(frozen=True)
class VehicleOptions:
    seed: int = 0
    realtime: bool = False
    lead_ms: int = 0
    key_path: str | None = None
    unsigned: bool = False
    wait_controller_s: float = 30.0
    answer_timeout_s: float = 2.0
    retries: int = 3
    link: LinkProfile = field(default_factory=LinkProfile)
    time_scale: float = 1.0  # real time only: wall seconds per simulated second
    adapt_lead: bool = True  # real time: size the lead from measured round trips
    repeat_retries: int = 2  # frames per retry (and failsafe) request: a lossy link's answer
    pause_after_s: float | None = None  # real time: a stall this long is a pause (None: the
    # larger of 1 s and two sample periods of wall clock; 0: never, always catch up)
    first_plan_periods: int = 3  # no first plan this many periods past its start: failsafe
    # (0: never; see the module docstring)
    autopilot: Any = None  # vehicle_sim.autopilot.AutopilotOptions: command one over MAVLink
    link_rtt_s: float = 0.0  # the link's round trip: the fleet members' lease timeout
    lease_s: float | None = None  # ... or that timeout, configured


@dataclass
class VehicleReport:
    samples: int = 0
    solves_requested: int = 0
    frames_sent: int = 0
    bytes_sent: int = 0
    frames_received: int = 0
    bytes_received: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    accepted: int = 0
    ignored: int = 0
    dry_samples: int = 0
    late_trajectories: int = 0
    unmatched_trajectories: int = 0
    failsafe_entries: int = 0
    retries: int = 0
    wall_s: float = 0.0
    final_state: list[float] = field(default_factory=list)
    in_terminal_set: bool = False
    modes: list[int] = field(default_factory=list)
    states: list[list[float]] = field(default_factory=list)
    inputs: list[list[float]] = field(default_factory=list)
    link_dropped: int = 0
    transitions: list[list[Any]] = field(default_factory=list)
    run_id: int = 0
    lead_ms: int = 0  # at the end of the run (adaptive in real time)
    round_trip_ms: list[float] = field(default_factory=list)  # wall ms, per answered request
    paused_s: float = 0.0  # real time: wall seconds the process was stopped (not simulated)
    first_plan_timeouts: int = 0  # times the first plan did not come in time: failsafe
    max_lag_ms: float = 0.0  # real time: the most the host polled behind the schedule (wall)
    plans_accepted: int = 0  # the audit (protocol.audit): distinct plans that passed every check
    plans_digest: str = ""  # its digest, hex, as in the END status
    plan_ids: list[str] = field(default_factory=list)  # each plan's id, hex, sorted
    autopilot: dict[str, Any] | None = None  # --autopilot: what the companion sent and saw
    lease: dict[str, Any] | None = None  # under a lease (vehicle_sim.lease): holder, epoch,
    # changes, plans accepted per controller, double_control
    # the deviations the certificate's bounds are checked against, at every substep
    # (deviation_record): the controller's bounds are in its own report, and whoever holds
    # both checks them (stmpc.simulate.check_reported)
    deviations: dict[str, Any] | None = None

    def to_json(self) -> str:
        return json.dumps(asdict(self))


class VehicleRunner:
    """Drives one :class:`Vehicle` (lockstep or real time) from frames, liveliness and a clock.

    Parameters
    ----------
    scenario, opts : what to run, and how (``opts.realtime``, ``opts.lead_ms``, timeouts).
    send : ``send(message, frame)``: put one encoded frame on the bus (the host picks the
        publisher by the message's type, and may wrap it in a link emulator).
    key : the vehicle's signing key, or None (unsigned).
    clock : monotonic seconds (wall clock of the host); read only in :meth:`start` and
        :meth:`poll`, whose ``now`` arguments default to it.
    system_id : the vehicle's MAVLink system id.
    plant : what the vehicle drives (default: the simulated plant; an autopilot's,
        vehicle_sim.autopilot.AutopilotPlant).

    Use: ``start()`` once the controller is there; then, until ``done``: feed what arrives,
    and call ``poll()`` whenever ``deadline()`` (a time on ``clock``) has passed; ``finish()``.
    """

    def __init__(self, scenario: Scenario, opts: VehicleOptions,
                 send: Callable[[Message, bytes], None], *, key: bytes | None,
                 verify_key: bytes | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 system_id: int = VEHICLE_SYSID, plant: Any = None) -> None:
        self.scenario = scenario
        self.opts = opts
        self._send = send
        self._clock = clock
        limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
        self.codec = Codec(system_id=system_id, key=key, verify_key=verify_key,
                           clock=time.time, require_signed=key is not None, limits=limits,
                           new_stream_max_age_s=stream_age_window_s(opts.link, opts.time_scale))
        # the controller's stream (system, component, link id) whose plan was accepted
        # first: until no controller token is left, plans from any other stream are refused
        self.pinned: tuple[int, int, int] | None = None
        self.audit = PlanAudit()
        self.system_id = system_id
        self.vehicle = Vehicle(scenario, opts.seed, lead_ms=opts.lead_ms, plant=plant)
        self.report = VehicleReport()
        self.lease: Lease | None = None  # use_lease(): plans from the lease holder only
        self._limits = limits
        self.stopped = False
        self._lost = False
        self._wanting_since: float | None = None  # unix s of the first request not answered
        self._rng = random.Random(opts.seed * 7919 + 13)  # retry jitter, seeded
        self._attempt = 0  # retries since the last fresh request
        self._retry_at_ms: int | None = None  # vehicle time of the next retry
        self._sent_wall: dict[int, float] = {}  # request_id -> clock() when sent
        self._sent_lead: dict[int, float] = {}  # request_id -> its lead, wall s
        self._srtt: float | None = None
        self._rttvar = 0.0
        self._started_at: float | None = None
        # the first plan: due by this vehicle time (ms) and wall clock, else failsafe
        self._first_due: tuple[int, float] | None = None
        # lockstep: when the wait for the outstanding answer ends, and retries used so far
        self._wait_until: float | None = None
        self._tries = 0
        # real time
        substeps = scenario.disturbance.substeps
        self._substeps = substeps
        self._h = scenario.dt / substeps * opts.time_scale
        # an answer over an emulated link takes its round trip (wall clock) in lockstep too
        self._timeout_s = max(opts.answer_timeout_s, 1.5 * opts.link.round_trip_s() + 0.5)
        # real time: a wall-clock gap this long behind the schedule is a pause, not a lag
        self._pause_after_s = (max(1.0, 2 * scenario.dt * opts.time_scale)
                               if opts.pause_after_s is None else
                               opts.pause_after_s or float("inf"))

    # -- the lease -------------------------------------------------------------------------
    def use_lease(self, downlink: Callable[[str], bytes | None]) -> None:
        """Accept plans from the lease holder only (vehicle_sim.lease); ``downlink(cid)`` is
        this vehicle's downlink key for controller ``cid``."""
        codec = self.codec

        def make(verify_key: bytes) -> Codec:  # decodes only: signs nothing it sends
            return Codec(system_id=self.system_id, key=verify_key, verify_key=verify_key,
                         clock=time.time, require_signed=True, limits=self._limits,
                         new_stream_max_age_s=codec.new_stream_max_age_s)

        self.lease = Lease(downlink, make, codec)

    def set_holder(self, holder: str, members: frozenset[str]) -> None:
        """The host's view of the members changed: ``holder`` now holds this vehicle's lease.
        A new holder is asked at once when a plan is wanted (vehicle_sim.lease rules)."""
        assert self.lease is not None
        if not self.lease.set(holder, members):
            return
        self.pinned = None  # the new holder signs on its own stream
        v = self.vehicle
        if self._started_at is not None and not self.done and (
                v.awaiting_ms is not None or v.mode.name == "FAILSAFE"):
            self.publish(v.retry())

    # -- state -----------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.vehicle.done or self.stopped

    # -- out -------------------------------------------------------------------------------
    def publish(self, messages: list[Any]) -> None:
        vehicle, report = self.vehicle, self.report
        for msg in messages:
            vehicle.refused_frames = sum(self.codec.refused.values()) + (  # context ones too
                0 if self.lease is None else sum(self.lease.refused().values()))
            if isinstance(msg, VehicleStatus) and msg.reason == Reason.END:
                msg = replace(msg, plans_accepted=saturate(self.audit.count),
                              plans_digest=self.audit.digest())  # the audit (protocol.audit)
            frame = self.codec.encode(msg)
            report.frames_sent += 1
            report.bytes_sent += len(frame)
            if isinstance(msg, VehicleState):
                if self.lease is not None:
                    self.lease.sent(msg.request_id)
                if msg.reason.name in _REQUESTS:
                    report.solves_requested += 1
                if msg.reason.name in _ASKS:
                    self._asked(msg)
                    if self._wanting_since is None:
                        self._wanting_since = time.time()  # asking for a plan since then
            self._send(msg, frame)
            if isinstance(msg, VehicleState) and msg.reason.name in _REPEATED:
                # A request that follows a lost one goes out more than once (each copy signed
                # anew, so none is a replay): one answer in a lossy link's round trip is all
                # it needs. The controller answers a request once (twice over the link) and
                # counts the copies it skips as ``repeats``.
                for _ in range(self.opts.repeat_retries - 1):
                    copy = self.codec.encode(msg)
                    report.frames_sent += 1
                    report.bytes_sent += len(copy)
                    self._send(msg, copy)

    def _asked(self, msg: VehicleState) -> None:
        """A state that wants an answer left: time it, and set when to ask again."""
        if len(self._sent_wall) > 256:
            self._sent_wall.clear()
            self._sent_lead.clear()
        self._sent_wall[msg.request_id] = self._clock()
        self._sent_lead[msg.request_id] = msg.lead_ms / 1000 * self.opts.time_scale
        if msg.reason.name == "START" and self.opts.first_plan_periods:
            period = self.vehicle.period_ms
            start_ms = -(-(msg.time_ms + msg.lead_ms) // period) * period
            self._first_due = (start_ms + self.opts.first_plan_periods * period,
                               self._clock() + self.opts.answer_timeout_s)
        if msg.reason.name != "RETRY":
            self._attempt = 0  # a fresh request starts the backoff again
        period = self.vehicle.period_ms
        until_start = -(-(msg.time_ms + msg.lead_ms) // period) * period - msg.time_ms
        self._retry_at_ms = msg.time_ms + self._backoff_ms(self._attempt, until_start)

    def _backoff_ms(self, attempt: int, until_start_ms: int | None = None) -> int:
        """Wait before asking again (vehicle ms): once the round trip has been measured, the
        retransmission timeout srtt + 4 rttvar (RFC 6298) in simulated time, at least one
        substep; before that, half a sample past the start of the plan asked for
        (``until_start_ms`` after the request: the lead, rounded up to the sample grid; with
        nothing measured, an answer is not overdue before then: a first request asked again
        before its plan was due is load on a busy controller). Doubled per retry up to
        MAX_BACKOFF_PERIODS, times a seeded jitter in [1, 1.25) so vehicles that lost the same
        frame do not ask in step."""
        period = self.vehicle.period_ms
        if self._srtt is not None and self.opts.realtime:
            rto_ms = (self._srtt + 4 * self._rttvar) / self.opts.time_scale * 1000
            base = max(self.vehicle.substep_ms, int(rto_ms))
        else:
            until = self.vehicle.lead_ms if until_start_ms is None else until_start_ms
            base = max(self.vehicle.lead_ms, until) + period // 2
        wait = min(MAX_BACKOFF_PERIODS * period, base * 2 ** min(attempt, 16))
        return int(wait * (1.0 + 0.25 * self._rng.random()))

    # -- in --------------------------------------------------------------------------------
    def controller_alive(self, alive: bool) -> None:
        """The controller's liveliness token appeared (True), or no controller token is left
        on the bus (False: the host checks, e.g. with a liveliness get, that none remains).

        Rule: liveliness never makes a peer the controller (anyone may declare the token);
        only a signed answer naming our run and request is used. The token's return only
        makes the vehicle ask at once."""
        vehicle = self.vehicle
        if not alive:
            self.pinned = None  # its controller is gone: the next one to answer is pinned
            self._lost = True
            self.publish(vehicle.controller_lost())
        elif self._lost:
            self._lost = False
            if vehicle.awaiting_ms is not None or vehicle.mode.name == "FAILSAFE":
                self.publish(vehicle.retry())  # a new controller: ask it at once

    def frame(self, data: bytes) -> None:
        """One frame arrived on the trajectory key."""
        report = self.report
        report.frames_received += 1
        report.bytes_received += len(data)
        lease, codec, signer = self.lease, self.codec, ""
        if lease is not None:
            found = lease.signer(data)
            signer = lease.holder if found is None else found
            codec = lease.codec(signer)  # (none verifies: the holder's counts it)

        def context(msg: Message, stream: tuple[int, int, int]) -> str | None:
            why = self._context_error(msg, stream)
            if why is None and lease is not None:
                why = lease.refusal(msg.request_id, self.vehicle.k, signer)  # type: ignore[attr-defined]
            return why

        try:
            msg = codec.decode(data, context=context)
        except ProtocolError:
            return  # counted by the codec; the plan in the buffer stays in force
        assert isinstance(msg, InputTrajectory)  # (the context check refuses anything else)
        v = self.vehicle
        if self.pinned is None:
            self.pinned = codec.last_stream
        self.audit.accepted(data)
        if v.receive(msg):
            if lease is not None:
                lease.accepted(v.k, signer, self._wanting_since)
            sent = self._sent_wall.pop(msg.request_id, None)
            lead_s = self._sent_lead.pop(msg.request_id, None)
            if sent is not None:
                self._measured(self._clock() - sent, lead_s)
            if v.awaiting_ms is None:
                self._retry_at_ms, self._attempt = None, 0
                self._wanting_since = None

    def _context_error(self, msg: Message, stream: tuple[int, int, int]) -> str | None:
        """Why a verified frame is not for this vehicle now (None: it is). Refused frames
        move no stream's timestamp (protocol.Codec)."""
        if not isinstance(msg, InputTrajectory):
            return "wrong_kind"
        if self.pinned is not None and stream != self.pinned and stream[2] >= 0:
            return "not_pinned"
        if msg.target_system != self.system_id:
            return "wrong_vehicle"
        if msg.run_id != self.vehicle.run_id:
            return "wrong_run"
        if self.vehicle.sent_request(msg.request_id) is None:
            return "unknown_request"
        return None

    def _measured(self, rtt_s: float, lead_s: float | None = None) -> None:
        """One round trip (wall s): update the estimators, and the lead if it adapts.

        Rule: an answer that came within the lead it was asked with (``lead_s``, wall) never
        lengthens the lead (it may shorten it). A controller that schedules by deadline
        (the fleet's EDF) holds a request with a long lead until near its deadline when it is
        busy, so that round trip measures the lead, not what the answer needs; lengthening
        the lead from it fed back (measured, 256 vehicles: leads grew to 2 s, round trips to
        1.6 s). An answer later than its lead lengthens the lead as before."""
        self.report.round_trip_ms.append(round(rtt_s * 1000, 3))
        if self._srtt is None:
            self._srtt, self._rttvar = rtt_s, rtt_s / 4
        else:
            self._rttvar = 0.75 * self._rttvar + 0.25 * abs(self._srtt - rtt_s)
            self._srtt = 0.875 * self._srtt + 0.125 * rtt_s
        if not (self.opts.realtime and self.opts.adapt_lead):
            return
        v = self.vehicle
        step = v.substep_ms
        need_ms = (self._srtt + 2 * self._rttvar) / self.opts.time_scale * 1000
        if lead_s is not None and rtt_s <= lead_s:
            need_ms = min(need_ms, v.lead_ms)  # in time: no longer than it was
        # rounded after that rule (model.link.lead_for: whole samples beyond one), so a
        # starting lead that was not (fleet-sim --lead-ms 4400) becomes whole samples too
        v.lead_ms = min(lead_for(need_ms, step, v.period_ms),
                        (MAX_LEAD_PERIODS * v.period_ms) // step * step)

    # -- the clock -------------------------------------------------------------------------
    def start(self, now: float | None = None) -> None:
        """t = 0: publish the initial state and ask for the first trajectory."""
        now = self._clock() if now is None else now
        self._started_at = now
        self.publish(self.vehicle.begin())
        self._wait_until = now + self._timeout_s
        self._tries = 0

    def deadline(self) -> float:
        """When :meth:`poll` must next be called (on ``clock``); now or earlier: at once."""
        assert self._started_at is not None, "start() first"
        if self.opts.realtime:
            v = self.vehicle
            return self._started_at + (v.k * self._substeps + v.plant.j + 1) * self._h
        if self.vehicle.awaiting_ms is not None and self._wait_until is not None:
            return self._wait_until
        return self._started_at  # lockstep, nothing outstanding: tick at once

    def poll(self, now: float | None = None) -> None:
        """Advance the vehicle as far as the clock says (call it after handling what arrived)."""
        now = self._clock() if now is None else now
        if self.done:
            return
        if self.opts.realtime:
            self._poll_realtime(now)
        else:
            self._poll_lockstep(now)

    def _poll_lockstep(self, now: float) -> None:
        v = self.vehicle
        if v.awaiting_ms is not None and self._wait_until is not None:
            if now < self._wait_until:
                return  # still waiting for the answer
            if self._tries < self.opts.retries:
                self._tries += 1
                self.report.retries += 1
                self.publish(v.retry())
                self._wait_until = now + self._timeout_s
                return
            # go on without an answer: the buffer runs dry, failsafe acts; a vehicle that
            # never got its first plan is flagged the same way (it would wait unflagged)
            if v.mode == Mode.WAITING and v.accepted == 0 and self.opts.first_plan_periods:
                self._no_first_plan()
        self.publish(v.tick())
        # a new wait (for the request this tick made, or again for the one outstanding)
        self._wait_until = now + self._timeout_s
        self._tries = 0

    def _poll_realtime(self, now: float) -> None:
        v = self.vehicle
        lag = now - self.deadline()
        if lag > 0 and lag <= self._pause_after_s:
            self.report.max_lag_ms = max(self.report.max_lag_ms, round(lag * 1000, 1))
        if lag > self._pause_after_s and self._started_at is not None:
            # Rule: the plant is simulated in this process, so while the process was stopped
            # (SIGSTOP, a debugger) it did not move either: simulated time pauses, and the
            # pause is reported (paused_s), never caught up in one burst of substeps.
            self._started_at += lag
            self.report.paused_s = round(self.report.paused_s + lag, 3)
        while not v.done and now >= self.deadline():
            self.publish(v.substep())
            if v.done:
                break
            due = self._first_due
            if (due is not None and v.mode == Mode.WAITING and v.accepted == 0
                    and v.time_ms >= due[0] and now >= due[1]):
                self._no_first_plan()  # (its FAILSAFE_ENTERED request restarts the backoff)
                continue
            asking = v.awaiting_ms is not None or v.mode == Mode.FAILSAFE
            if not asking:
                self._retry_at_ms, self._attempt = None, 0
            elif self._retry_at_ms is None or v.time_ms >= self._retry_at_ms:
                # nothing outstanding in failsafe (it ran dry): ask at once; else back off
                self._attempt += 1
                self.report.retries += 1
                self.publish(v.retry())

    def _no_first_plan(self) -> None:
        """The first plan did not come in time: enter failsafe (flagged) and keep asking."""
        self._first_due = None
        self.report.first_plan_timeouts += 1
        self.publish(self.vehicle.no_first_plan())

    # -- the end ---------------------------------------------------------------------------
    def finish(self, wall_s: float | None = None) -> VehicleReport:
        """Fill the report from the vehicle (call once, after the run)."""
        vehicle, report, scenario = self.vehicle, self.report, self.scenario
        if wall_s is None and self._started_at is not None:
            wall_s = self._clock() - self._started_at
        report.wall_s = wall_s or 0.0
        h = vehicle.history
        report.samples = vehicle.k
        report.refused = dict(self.codec.refused)
        if self.lease is not None:
            for k, n in self.lease.refused().items():
                report.refused[k] = report.refused.get(k, 0) + n
            report.lease = self.lease.figures()
        report.accepted = vehicle.accepted
        report.ignored = vehicle.ignored
        report.dry_samples = vehicle.dry_samples
        report.late_trajectories = vehicle.late
        report.unmatched_trajectories = vehicle.unmatched
        report.failsafe_entries = vehicle.failsafe_entries
        report.run_id = vehicle.run_id
        report.lead_ms = vehicle.lead_ms
        report.final_state = [float(v) for v in h.states[vehicle.k]]
        report.in_terminal_set = scenario.in_terminal_set(h.states[vehicle.k])
        report.modes = [int(m) for m in h.modes[: vehicle.k]]
        report.states = np.asarray(h.states[: vehicle.k + 1]).tolist()
        report.inputs = np.asarray(h.inputs[: vehicle.k]).tolist()
        report.transitions = [[k, a.name, b.name, e] for k, a, b, e in vehicle.transitions]
        report.plans_accepted = self.audit.count
        report.plans_digest = self.audit.digest().hex()
        report.plan_ids = sorted(i.hex() for i in self.audit.ids)
        report.deviations = deviation_record(vehicle)
        return report


def deviation_record(vehicle: Vehicle) -> dict[str, Any]:
    """The vehicle's side of the bound checks, as JSON: per substep up to where the run got,
    the deviation from the plan (or tracked lead) it ran, on its estimate and on the truth,
    and the navigation's stated bound, NaN where there was none (no plan, no lead); the
    arrays packed (``model.packed``: float64, the substep counts int32)."""
    h = vehicle.history
    n = vehicle.k * vehicle.plant.substeps + 1

    def floats(a: np.ndarray | None) -> str:
        return pack(np.zeros(0) if a is None else a[:n])

    def ints(a: np.ndarray | None) -> str:
        return pack(np.zeros(0) if a is None else a[:n], "<i4")

    return {"run_id": vehicle.run_id, "navigated": vehicle.navigated,
            "late_starts": sorted(vehicle.late_starts),
            "plan_ids": {str(k): v for k, v in vehicle.plan_ids.items()},
            "nominals": {str(k): pack(v) for k, v in vehicle.nominals.items()},
            "deviation_sub_m": floats(h.deviation_sub_m), "elapsed_sub": ints(h.elapsed_sub),
            "lead_deviation_sub_m": floats(h.lead_deviation_sub_m),
            "lead_elapsed_sub": ints(h.lead_elapsed_sub),
            "truth_deviation_sub_m": floats(h.truth_deviation_sub_m),
            "nav_bound_sub_m": floats(h.nav_bound_sub_m)}
