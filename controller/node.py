"""The controller process: one Zenoh session around a :class:`Controller`.

It blocks on one queue fed by Zenoh's callbacks: no polling loop, no periodic timer. Every
return from that blocking get is a wake-up and is counted; per trigger it logs one JSON line
on stderr with the solve time and the interval chosen.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any

from bus.transport import CONTROLLER_SYSID, Keys, TransportOptions, zenoh_config
from controller.controller import Controller
from controller.policies import make_policy
from model.link import EmulatedSender, LinkProfile
from model.scenario import Scenario
from protocol import Codec, ContentLimits, ProtocolError, VehicleState, load_key

__all__ = ["ControllerOptions", "ControllerReport", "run_controller"]


@dataclass(frozen=True)
class ControllerOptions:
    policy: str = "structured"
    solver: str | None = None
    fixed_interval: int | None = None
    lead_ms: int = 0
    key_path: str | None = None
    unsigned: bool = False
    exit_on_end: bool = True
    log_triggers: bool = True
    link: LinkProfile = field(default_factory=LinkProfile)
    link_seed: int = 1
    time_scale: float = 1.0  # of the link emulator, to match a time-scaled real-time vehicle


@dataclass
class ControllerReport:
    policy: str = ""
    wakeups: int = 0
    solves: int = 0
    trajectories_sent: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    trigger_times_s: list[float] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    intervals: list[int] = field(default_factory=list)
    lyapunov_violations: int = 0
    lyapunov_checks: int = 0
    link_dropped: int = 0
    ended: bool = False

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def run_controller(scenario: Scenario, transport: TransportOptions, keys: Keys,
                   opts: ControllerOptions, stop: threading.Event | None = None,
                   ready: threading.Event | None = None) -> ControllerReport:
    import zenoh

    stop = stop or threading.Event()
    key = None if opts.unsigned else load_key(opts.key_path) if opts.key_path else None
    if key is None and not opts.unsigned:
        raise SystemExit("controller: a signing key is required (--key FILE, or --unsigned)")
    limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
    codec = Codec(system_id=CONTROLLER_SYSID, key=key, clock=time.time,
                  require_signed=key is not None, limits=limits)
    policy = make_policy(opts.policy, scenario, opts.fixed_interval)
    controller = Controller(scenario, policy, opts.solver, lead_ms=opts.lead_ms)
    report = ControllerReport(policy=policy.name)
    inbox: queue.Queue[tuple[str, Any]] = queue.Queue()

    def on_frame(sample: Any) -> None:
        inbox.put(("frame", sample.payload.to_bytes()))

    def on_vehicle(sample: Any) -> None:
        inbox.put(("vehicle", sample.kind == zenoh.SampleKind.PUT))

    with zenoh.open(zenoh_config(transport)) as session:
        pub = session.declare_publisher(
            keys.trajectory, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        sender = EmulatedSender(lambda b: pub.put(b, timestamp=session.new_timestamp()),
                                opts.link, seed=opts.link_seed, time_scale=opts.time_scale)
        session.declare_subscriber(keys.state, on_frame)
        session.liveliness().declare_subscriber(keys.vehicle_alive, on_vehicle, history=True)
        # Declared after the subscribers: a vehicle that sees this token can be heard.
        token = session.liveliness().declare_token(keys.controller_alive)
        def wake_on_stop() -> None:
            stop.wait()
            inbox.put(("stop", None))

        stopper = threading.Thread(target=wake_on_stop, daemon=True)
        stopper.start()
        if ready is not None:
            ready.set()
        while True:
            kind, frame = inbox.get()  # the only place the controller waits
            report.wakeups += 1
            if kind == "stop":
                break
            if kind == "vehicle":
                report.wakeups -= 1 if frame else 0  # the vehicle's arrival is not a wake-up
                if not frame and opts.exit_on_end:
                    report.ended = True  # the vehicle finished (or died): shut down
                    break
                continue
            report.bytes_received += len(frame)
            try:
                msg = codec.decode(frame)
            except ProtocolError:
                continue
            if not isinstance(msg, VehicleState):
                continue
            before = controller.solves
            reply = controller.on_state(msg)
            if reply is None:
                continue
            out = codec.encode(reply)
            report.trajectories_sent += 1
            report.bytes_sent += len(out)
            sender.send(out)
            if opts.log_triggers and controller.records:
                rec = controller.records[-1]
                line = {"t_s": rec.time_ms / 1000, "solved": controller.solves > before,
                        "solve_ms": round(rec.solve_ms, 3), "interval_samples":
                        rec.interval_samples, "cost": round(rec.cost, 3)}
                print(json.dumps(line), file=sys.stderr, flush=True)
        sender.close(flush_s=(opts.link.delay_s + opts.link.jitter_s) * opts.time_scale + 0.5)
        report.link_dropped = sender.dropped
        token.undeclare()
    report.solves = controller.solves
    report.refused = dict(codec.refused)
    report.trigger_times_s = [r.time_ms / 1000 for r in controller.records if r.solved]
    report.solve_ms = [r.solve_ms for r in controller.records]
    report.intervals = [r.interval_samples for r in controller.records]
    report.lyapunov_violations = controller.lyapunov_violations
    report.lyapunov_checks = controller.lyapunov_checks
    return report
