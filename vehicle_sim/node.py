"""The vehicle process: one Zenoh session around a :class:`Vehicle`.

Lockstep (simulated time): at a trigger the vehicle publishes its state and waits for the
answer; on a timeout it publishes again (``retries`` times), then goes on without one, which
means its buffer runs dry and the failsafe acts. Real time: one sample per ``sample_period_s``
of wall clock; it never waits.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bus.transport import VEHICLE_SYSID, Keys, TransportOptions, zenoh_config
from model.link import EmulatedSender, LinkProfile
from model.scenario import Scenario
from protocol import (
    Codec,
    ContentLimits,
    InputTrajectory,
    ProtocolError,
    VehicleState,
    VehicleStatus,
    load_key,
)
from vehicle_sim.vehicle import Vehicle

__all__ = ["VehicleOptions", "VehicleReport", "run_vehicle"]

# Rule: this many refused frames in a row, with no verified one between, means the link can
# no longer be trusted (a single forgery must not stop the vehicle).
UNTRUSTED_AFTER = 3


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


def _key(opts: VehicleOptions) -> bytes | None:
    if opts.unsigned:
        return None
    if opts.key_path is None:
        raise SystemExit("vehicle: a signing key is required (--key FILE, or --unsigned)")
    return load_key(opts.key_path)


def run_vehicle(scenario: Scenario, transport: TransportOptions, keys: Keys,
                opts: VehicleOptions, stop: threading.Event | None = None) -> VehicleReport:
    import zenoh

    stop = stop or threading.Event()
    key = _key(opts)
    limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
    codec = Codec(system_id=VEHICLE_SYSID, key=key, clock=time.time,
                  require_signed=key is not None, limits=limits)
    vehicle = Vehicle(scenario, opts.seed, lead_ms=opts.lead_ms)
    report = VehicleReport()
    inbox: queue.Queue[tuple[str, Any]] = queue.Queue()
    controller_up = threading.Event()

    def on_frame(sample: Any) -> None:
        inbox.put(("frame", sample.payload.to_bytes()))

    def on_liveliness(sample: Any) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive:
            controller_up.set()
        inbox.put(("alive", alive))

    with zenoh.open(zenoh_config(transport)) as session:
        pubs = {
            # BLOCK: under CPU load the default DROP gives up on a frame after 1 ms queued
            VehicleState: session.declare_publisher(
                keys.state, express=True, congestion_control=zenoh.CongestionControl.BLOCK),
            VehicleStatus: session.declare_publisher(
                keys.status, express=True, congestion_control=zenoh.CongestionControl.BLOCK),
        }

        def putter(pub: Any) -> Callable[[bytes], None]:
            return lambda frame: pub.put(frame, timestamp=session.new_timestamp())

        senders = {
            kind: EmulatedSender(putter(pub), opts.link, seed=opts.seed * 2 + i,
                                 time_scale=opts.time_scale)
            for i, (kind, pub) in enumerate(pubs.items())
        }
        session.declare_subscriber(keys.trajectory, on_frame)
        session.liveliness().declare_subscriber(keys.controller_alive, on_liveliness,
                                                history=True)
        token = session.liveliness().declare_token(keys.vehicle_alive)

        def publish(messages: list[Any]) -> None:
            for msg in messages:
                vehicle.refused_frames = sum(codec.refused.values())
                frame = codec.encode(msg)
                report.frames_sent += 1
                report.bytes_sent += len(frame)
                if isinstance(msg, VehicleState) and msg.reason.name in (
                        "START", "TRIGGER", "EVENT", "RETRY", "TERMINAL_LEFT"):
                    report.solves_requested += 1
                senders[type(msg)].send(frame)

        refused_in_row = 0
        lost = False

        def handle(item: tuple[str, Any]) -> None:
            nonlocal refused_in_row, lost
            kind, value = item
            if kind == "alive":
                if not value:
                    lost = True
                    publish(vehicle.controller_lost())
                elif lost:
                    lost = False
                    if vehicle.awaiting_ms is not None or vehicle.mode.name == "FAILSAFE":
                        publish(vehicle.retry())  # a new controller: ask it at once
                return
            report.frames_received += 1
            report.bytes_received += len(value)
            try:
                msg = codec.decode(value)
            except ProtocolError:
                refused_in_row += 1
                if refused_in_row >= UNTRUSTED_AFTER:
                    publish(vehicle.link_untrusted())
                return
            refused_in_row = 0
            if isinstance(msg, InputTrajectory):
                vehicle.receive(msg)

        deadline = time.monotonic() + opts.wait_controller_s
        while not controller_up.wait(0.1) and not stop.is_set():  # bounded, stop-aware wait
            if time.monotonic() > deadline:
                break
        if not controller_up.is_set() and not stop.is_set():
            raise SystemExit(f"vehicle: no controller on {keys.controller_alive} after "
                             f"{opts.wait_controller_s} s")
        t0 = time.perf_counter()
        publish(vehicle.begin())
        if opts.realtime:
            _run_realtime(scenario, vehicle, opts, inbox, handle, publish, stop, report)
        else:
            _run_lockstep(vehicle, opts, inbox, handle, publish, stop, report)
        report.wall_s = time.perf_counter() - t0
        for s in senders.values():
            s.close(flush_s=(opts.link.delay_s + opts.link.jitter_s) * opts.time_scale + 1.0)
            report.link_dropped += s.dropped
        token.undeclare()
    h = vehicle.history
    report.samples = vehicle.k
    report.refused = dict(codec.refused)
    report.accepted = vehicle.accepted
    report.ignored = vehicle.ignored
    report.dry_samples = vehicle.dry_samples
    report.late_trajectories = vehicle.late
    report.unmatched_trajectories = vehicle.unmatched
    if vehicle.unmatched:
        print(f"vehicle: {vehicle.unmatched} trajectories answered no request of ours; "
              f"is --lead-ms ({opts.lead_ms}) the same on the controller?", file=sys.stderr)
    report.failsafe_entries = sum(1 for t in vehicle.transitions if t[2].name == "FAILSAFE")
    report.final_state = [float(v) for v in h.states[vehicle.k]]
    report.in_terminal_set = scenario.in_terminal_set(h.states[vehicle.k])
    report.modes = [int(m) for m in h.modes[: vehicle.k]]
    report.states = np.asarray(h.states[: vehicle.k + 1]).tolist()
    report.inputs = np.asarray(h.inputs[: vehicle.k]).tolist()
    report.transitions = [[k, a.name, b.name, e] for k, a, b, e in vehicle.transitions]
    return report


def _run_lockstep(vehicle: Vehicle, opts: VehicleOptions, inbox: queue.Queue, handle: Any,
                  publish: Any, stop: threading.Event, report: VehicleReport) -> None:
    # an answer over an emulated link takes its round trip (wall clock) in lockstep too
    timeout_s = max(opts.answer_timeout_s, 1.5 * opts.link.round_trip_s() + 0.5)
    while not vehicle.done and not stop.is_set():
        tries = 0
        while vehicle.awaiting_ms is not None and not stop.is_set():
            try:
                handle(inbox.get(timeout=timeout_s))
            except queue.Empty:
                if tries >= opts.retries:
                    break  # go on without an answer: the buffer runs dry, failsafe acts
                tries += 1
                report.retries += 1
                publish(vehicle.retry())
        while True:  # anything else that arrived meanwhile (duplicates, liveliness)
            try:
                handle(inbox.get_nowait())
            except queue.Empty:
                break
        publish(vehicle.tick())


def _run_realtime(scenario: Scenario, vehicle: Vehicle, opts: VehicleOptions,
                  inbox: queue.Queue, handle: Any, publish: Any, stop: threading.Event,
                  report: VehicleReport) -> None:
    """One substep per substep of wall clock (times time_scale); frames are handled as they
    come in between. Requests leave at the substep boundary lead_ms before t_{n+1}."""
    substeps = scenario.disturbance.substeps
    h = scenario.dt / substeps * opts.time_scale
    # The answer is due within the lead (sized to the link's round trip); half a sample
    # past that, it or the request was lost: ask again.
    patience_ms = opts.lead_ms + vehicle.period_ms // 2
    start = time.monotonic()
    while not vehicle.done and not stop.is_set():
        due = start + (vehicle.k * substeps + vehicle.plant.j + 1) * h
        while True:
            remaining = due - time.monotonic()
            if remaining <= 0:
                break
            try:
                handle(inbox.get(timeout=remaining))
            except queue.Empty:
                break
        publish(vehicle.substep())
        if vehicle.awaiting_ms is not None and vehicle.time_ms - vehicle.awaiting_ms >= patience_ms:
            report.retries += 1
            publish(vehicle.retry())


def main_vehicle(scenario: Scenario, transport: TransportOptions, keys: Keys,
                 opts: VehicleOptions, stop: threading.Event | None = None) -> int:
    report = run_vehicle(scenario, transport, keys, opts, stop)
    sys.stdout.write(report.to_json() + "\n")
    interrupted = stop is not None and stop.is_set() and report.samples < scenario.run.samples
    return 130 if interrupted else 0
