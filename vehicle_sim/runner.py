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
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bus.transport import VEHICLE_SYSID
from model.link import LinkProfile
from model.scenario import Scenario
from protocol import (
    Codec,
    ContentLimits,
    InputTrajectory,
    Message,
    ProtocolError,
    VehicleState,
)
from vehicle_sim.vehicle import Vehicle

__all__ = ["UNTRUSTED_AFTER", "VehicleOptions", "VehicleReport", "VehicleRunner"]

# Rule: this many refused frames in a row, with no verified one between, means the link can
# no longer be trusted (a single forgery must not stop the vehicle).
UNTRUSTED_AFTER = 3

_REQUESTS = ("START", "TRIGGER", "EVENT", "RETRY", "TERMINAL_LEFT")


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

    Use: ``start()`` once the controller is there; then, until ``done``: feed what arrives,
    and call ``poll()`` whenever ``deadline()`` (a time on ``clock``) has passed; ``finish()``.
    """

    def __init__(self, scenario: Scenario, opts: VehicleOptions,
                 send: Callable[[Message, bytes], None], *, key: bytes | None,
                 clock: Callable[[], float] = time.monotonic,
                 system_id: int = VEHICLE_SYSID) -> None:
        self.scenario = scenario
        self.opts = opts
        self._send = send
        self._clock = clock
        limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
        self.codec = Codec(system_id=system_id, key=key, clock=time.time,
                           require_signed=key is not None, limits=limits)
        self.vehicle = Vehicle(scenario, opts.seed, lead_ms=opts.lead_ms)
        self.report = VehicleReport()
        self.stopped = False
        self._refused_in_row = 0
        self._lost = False
        self._started_at: float | None = None
        # lockstep: when the wait for the outstanding answer ends, and retries used so far
        self._wait_until: float | None = None
        self._tries = 0
        # real time
        substeps = scenario.disturbance.substeps
        self._substeps = substeps
        self._h = scenario.dt / substeps * opts.time_scale
        # The answer is due within the lead (sized to the link's round trip); half a sample
        # past that, it or the request was lost: ask again.
        self._patience_ms = opts.lead_ms + self.vehicle.period_ms // 2
        # an answer over an emulated link takes its round trip (wall clock) in lockstep too
        self._timeout_s = max(opts.answer_timeout_s, 1.5 * opts.link.round_trip_s() + 0.5)

    # -- state -----------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.vehicle.done or self.stopped

    # -- out -------------------------------------------------------------------------------
    def publish(self, messages: list[Any]) -> None:
        vehicle, report = self.vehicle, self.report
        for msg in messages:
            vehicle.refused_frames = sum(self.codec.refused.values())
            frame = self.codec.encode(msg)
            report.frames_sent += 1
            report.bytes_sent += len(frame)
            if isinstance(msg, VehicleState) and msg.reason.name in _REQUESTS:
                report.solves_requested += 1
            self._send(msg, frame)

    # -- in --------------------------------------------------------------------------------
    def controller_alive(self, alive: bool) -> None:
        """The controller's liveliness token appeared (True) or went away (False)."""
        vehicle = self.vehicle
        if not alive:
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
        try:
            msg = self.codec.decode(data)
        except ProtocolError:
            self._refused_in_row += 1
            if self._refused_in_row >= UNTRUSTED_AFTER:
                self.publish(self.vehicle.link_untrusted())
            return
        self._refused_in_row = 0
        if isinstance(msg, InputTrajectory):
            self.vehicle.receive(msg)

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
            # go on without an answer: the buffer runs dry, failsafe acts
        self.publish(v.tick())
        # a new wait (for the request this tick made, or again for the one outstanding)
        self._wait_until = now + self._timeout_s
        self._tries = 0

    def _poll_realtime(self, now: float) -> None:
        v = self.vehicle
        while not v.done and now >= self.deadline():
            self.publish(v.substep())
            if v.awaiting_ms is not None and v.time_ms - v.awaiting_ms >= self._patience_ms:
                self.report.retries += 1
                self.publish(v.retry())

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
        report.accepted = vehicle.accepted
        report.ignored = vehicle.ignored
        report.dry_samples = vehicle.dry_samples
        report.late_trajectories = vehicle.late
        report.unmatched_trajectories = vehicle.unmatched
        report.failsafe_entries = sum(1 for t in vehicle.transitions if t[2].name == "FAILSAFE")
        report.final_state = [float(v) for v in h.states[vehicle.k]]
        report.in_terminal_set = scenario.in_terminal_set(h.states[vehicle.k])
        report.modes = [int(m) for m in h.modes[: vehicle.k]]
        report.states = np.asarray(h.states[: vehicle.k + 1]).tolist()
        report.inputs = np.asarray(h.inputs[: vehicle.k]).tolist()
        report.transitions = [[k, a.name, b.name, e] for k, a, b, e in vehicle.transitions]
        return report
