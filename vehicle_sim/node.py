"""The vehicle process: one Zenoh session around one :class:`VehicleRunner`.

The loop (lockstep or real time) is in :mod:`vehicle_sim.runner`; here are only the session,
its publishers and subscribers, the link emulator, and the wait for the controller.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

from stmpc.bus.args import CliError
from stmpc.bus.identity import IdentityError, WhoisAnswerer, refuse_duplicate, vehicle_sysid, whois_key
from stmpc.bus.transport import Keys, TransportOptions, close_quietly, controllers_alive, zenoh_config
from stmpc.model.link import EmulatedSender
from stmpc.model.scenario import Scenario
from stmpc.protocol import Message, Mode, VehicleState, VehicleStatus
from stmpc.protocol.keyring import load_vehicle_lease
from stmpc.protocol.keys import load_vehicle_keys
from stmpc.protocol.member import assign
from stmpc.vehicle_sim.runner import VehicleOptions, VehicleReport, VehicleRunner

if TYPE_CHECKING:
    from stmpc.vehicle_sim.autopilot import AutopilotPlant

__all__ = ["VehicleOptions", "VehicleReport", "main_vehicle", "run_vehicle"]


class _Never(Exception):
    """Raised by nothing: what the loop catches when no autopilot is commanded."""


def _keys(opts: VehicleOptions, keys: Keys) -> tuple[bytes | None, bytes | None]:
    """The vehicle's two keys: the uplink key it signs with, and the downlink key its
    trajectories must verify with; from its own key file (``stmpc keygen --derive``), or
    derived from the fleet key file and its id (protocol.keys.load_vehicle_keys)."""
    if opts.unsigned:
        return None, None
    if opts.key_path is None:
        raise SystemExit("vehicle: a signing key is required (--key FILE, or --unsigned)")
    return load_vehicle_keys(opts.key_path, keys.vehicle_id)


def run_vehicle(scenario: Scenario, transport: TransportOptions, keys: Keys,
                opts: VehicleOptions, stop: threading.Event | None = None) -> VehicleReport:
    import zenoh

    stop = stop or threading.Event()
    key, downlink = _keys(opts, keys)
    inbox: queue.Queue[tuple[str, Any]] = queue.Queue()
    controller_up = threading.Event()

    def on_frame(sample: Any) -> None:
        inbox.put(("frame", sample.payload.to_bytes()))

    gone_logged = [-math.inf]  # when a token's loss was last logged (at most 1 line/s)

    def on_liveliness(sample: Any) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive:
            controller_up.set()
        elif time.monotonic() - gone_logged[0] >= 1.0:  # anyone may declare and drop one
            gone_logged[0] = time.monotonic()
            print(f"vehicle: a controller token went away ({sample.key_expr})",
                  file=sys.stderr, flush=True)
        inbox.put(("alive", alive))

    plant: AutopilotPlant | None = None  # --autopilot: the autopilot, once armed in GUIDED
    session = zenoh.open(zenoh_config(transport))
    try:
        pubs = {
            # BLOCK: under CPU load the default DROP gives up on a frame after 1 ms queued
            VehicleState: session.declare_publisher(
                keys.state, express=True, congestion_control=zenoh.CongestionControl.BLOCK),
            VehicleStatus: session.declare_publisher(
                keys.status, express=True, congestion_control=zenoh.CongestionControl.BLOCK),
        }

        def putter(pub: Any) -> Any:
            return lambda frame: pub.put(frame, timestamp=session.new_timestamp())

        senders = {
            kind: EmulatedSender(putter(pub), opts.link, seed=opts.seed * 2 + i,
                                 time_scale=opts.time_scale)
            for i, (kind, pub) in enumerate(pubs.items())
        }

        def send(msg: Message, frame: bytes) -> None:
            senders[type(msg)].send(frame)

        sysid = vehicle_sysid(keys.vehicle_id)
        session.declare_subscriber(keys.trajectory, on_frame)
        session.liveliness().declare_subscriber(keys.controller_alive, on_liveliness,
                                                history=True)
        try:  # a second vehicle with this id is refused before it says it is alive, on
            # proof only (a signed whois answer; bus.identity): a token alone is a warning
            refuse_duplicate(session, keys.vehicle_alive, keys.vehicle_id, vehicle_key=key)
        except IdentityError as exc:
            raise CliError(str(exc)) from None
        whois = WhoisAnswerer()  # before the token: whoever sees it can ask who holds it
        whois.add(keys.vehicle_id, key, sysid)
        whois.declare(session, whois_key(keys.vehicle_id))
        token = session.liveliness().declare_token(keys.vehicle_alive)
        plant = _autopilot_plant(scenario, opts)  # None: the simulated plant
        lost_error: type[Exception] = _Never
        if plant is not None:
            from stmpc.vehicle_sim.autopilot import AutopilotError as lost_error
        runner = VehicleRunner(scenario, opts, send, key=key, verify_key=downlink,
                               system_id=sysid, plant=plant)
        view = _lease(session, runner, opts, keys, inbox)  # None: the lone controller only
        live: list[frozenset[str]] = [frozenset()]

        def members() -> None:
            """The members' view may have changed (an announcement, a token, or a lease run
            out, which no event tells): the holder the rendezvous rule names now."""
            if view is None:
                return
            now_live = view.live()
            if now_live != live[0]:
                live[0] = now_live
                holder = assign(keys.vehicle_id, now_live) or ""
                print(f"vehicle: members {sorted(now_live)}; lease holder {holder or '-'}",
                      file=sys.stderr, flush=True)
                runner.set_holder(holder, now_live)
        if plant is not None:  # the velocity through the water: over ground less the current
            plant.current = runner.vehicle.current_now

        def handle(item: tuple[str, Any]) -> None:
            kind, value = item
            if kind == "members":
                members()
            elif kind == "alive":
                # Rule: the controller is gone only when no controller token is left (a
                # stranger's token going away proves nothing, and one staying proves nothing
                # either: the plan in the buffer runs on until it is dry).
                if value or not controllers_alive(session, keys):
                    runner.controller_alive(value)
            else:
                runner.frame(value)

        deadline = time.monotonic() + opts.wait_controller_s
        while not controller_up.wait(0.1) and not stop.is_set():  # bounded, stop-aware wait
            if plant is not None:
                plant.housekeeping()  # armed in GUIDED meanwhile: keep its failsafes fed
            if time.monotonic() > deadline:
                break
        if not controller_up.is_set() and not stop.is_set():
            raise SystemExit(f"vehicle: no controller on {keys.controller_alive} after "
                             f"{opts.wait_controller_s} s")
        t0 = time.perf_counter()
        runner.start()
        lost_autopilot = None
        while not runner.done and not stop.is_set():
            remaining = runner.deadline() - time.monotonic()
            if remaining > 0:
                try:
                    handle(inbox.get(timeout=min(remaining, 0.5)))  # 0.5: hear stop
                except queue.Empty:
                    pass
            # everything else that arrived meanwhile, before the clock moves; but a flood must
            # not stop the clock: in real time the drain ends when the next substep is due
            for _ in range(10_000):
                if opts.realtime and time.monotonic() >= runner.deadline():
                    break
                try:
                    handle(inbox.get_nowait())
                except queue.Empty:
                    break
            members()
            if plant is None:
                runner.poll()
                continue
            # while the vehicle waits: heartbeat and keep-alive; in failsafe also the zero
            # setpoint (a wait for a controller that is gone must not leave a yaw rate on)
            plant.housekeeping(hold=runner.vehicle.mode == Mode.FAILSAFE)
            try:
                runner.poll()
            except lost_error as exc:
                lost_autopilot = str(exc)
                print(f"vehicle: {exc}", file=sys.stderr, flush=True)
                break
        wall_s = time.perf_counter() - t0
        for s in senders.values():
            s.close(flush_s=(opts.link.delay_s + opts.link.jitter_s) * opts.time_scale
                    + 1.0)
            runner.report.link_dropped += s.dropped
        if runner.vehicle.done:  # the run is over (not interrupted): say so, then leave
            session.liveliness().declare_token(keys.vehicle_ended)
        token.undeclare()
    finally:
        close_quietly(session)
        if plant is not None:  # on every way out: nothing keeps it moving after the run
            plant.stop()
    report = runner.finish(wall_s)
    if plant is not None:
        report.autopilot = {**plant.companion.summary(), "lost": lost_autopilot,
                            "max_clock_lag_ms": plant.max_clock_lag_ms,
                            "frames_sent": plant.link.sent, "bad_frames": plant.link.bad}
        plant.link.close()
    if runner.vehicle.unmatched:
        print(f"vehicle: {runner.vehicle.unmatched} trajectories answered no request of ours; "
              f"is --lead-ms ({opts.lead_ms}) the same on the controller?", file=sys.stderr)
    return report


def _lease(session: Any, runner: VehicleRunner, opts: VehicleOptions, keys: Keys,
           inbox: queue.Queue[tuple[str, Any]]) -> Any:
    """Under the fleet's leases (vehicle_sim.lease) when its key file says who the members are
    (the fleet key: any; its own key file's ``member`` lines: those): the membership view,
    fed from the bus. None: plans from the lone default controller only."""
    if opts.unsigned or opts.key_path is None:
        return None
    held = load_vehicle_lease(opts.key_path, keys.vehicle_id)
    if held is None:
        return None
    from stmpc.bus.membership import Membership, subscribe_members
    from stmpc.bus.timeouts import LinkTimeouts

    downlink, member_keys = held
    runner.use_lease(downlink)
    timeouts = LinkTimeouts(opts.link_rtt_s, opts.lease_s)
    view = Membership(member_keys, timeouts)
    print(timeouts.describe(f"vehicle {keys.vehicle_id}"), file=sys.stderr, flush=True)
    subscribe_members(session, view, lambda: inbox.put(("members", None)))
    return view


def _autopilot_plant(scenario: Scenario, opts: VehicleOptions) -> AutopilotPlant | None:
    """--autopilot: the autopilot in GUIDED, armed, and its navigation in hand (or None)."""
    if opts.autopilot is None:
        return None
    from stmpc.vehicle_sim.autopilot import AutopilotError
    from stmpc.vehicle_sim.autopilot_link import connect

    try:
        return connect(scenario, opts.autopilot)  # type: ignore[no-any-return]
    except AutopilotError as exc:
        raise SystemExit(f"vehicle: autopilot: {exc}") from None


def main_vehicle(scenario: Scenario, transport: TransportOptions, keys: Keys,
                 opts: VehicleOptions, stop: threading.Event | None = None) -> int:
    report = run_vehicle(scenario, transport, keys, opts, stop)
    sys.stdout.write(report.to_json() + "\n")
    if report.autopilot is not None and report.autopilot.get("lost"):
        return 1  # the autopilot took control away (one line on stderr said how)
    interrupted = stop is not None and stop.is_set() and report.samples < scenario.run.samples
    return 130 if interrupted else 0
