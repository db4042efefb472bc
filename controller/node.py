"""The controller process: one Zenoh session around a :class:`Controller`.

It blocks on one queue fed by Zenoh's callbacks: no polling loop, no periodic timer. A state
that finds the controller idle is answered in the callback itself (no thread
hand-off on the round trip); whatever arrives while it is busy goes through the queue. Every
answer in the callback and every return from that blocking get with something to do is a
wake-up and is counted; per trigger it logs one JSON line on stderr with the solve time and
the interval chosen.

Rules:

* Nothing a peer sends can stop this process: every decoded state is range-checked before use
  (:func:`plausible`), and a state the controller cannot answer (an exception anywhere in the
  solve or the encoding) is counted in ``refused`` and dropped.
* Each answer names the vehicle (``target_system``), the run and the request it answers. The
  controller follows one run at a time: a state naming a new run_id (the vehicle restarted)
  gets a fresh :class:`Controller`.
* The lead comes from each state (``lead_ms``: the vehicle sized it, or was told with its own
  ``--lead-ms``); the controller's ``--lead-ms`` applies only to a state that carries none.
* Load is shed explicitly: states queued while the controller solved are coalesced and only
  the newest is answered (``coalesced`` counts the rest; one ``overload`` line on stderr).
* The vehicle is gone when its token goes away after its END status or its ``ended`` token
  (liveliness: never lost to the emulated link), or when no token has come back within
  ``vehicle_grace_s`` (a frozen or cut-off vehicle may return).
* A verified END status ends the run whatever the tokens say: the controller leaves
  ``END_LINGER_S`` after it even if a token on the vehicle's key stays (anyone may declare
  one: 10 000 keyless tokens must not keep a controller alive).
* The session's close never raises (a frozen peer makes Zenoh's close time out).
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import queue
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from stmpc.bus.args import CliError
from stmpc.bus.identity import vehicle_sysid
from stmpc.bus.transport import (
    CONTROLLER_SYSID,
    Keys,
    TransportOptions,
    close_quietly,
    stream_age_window_s,
    zenoh_config,
)
from stmpc.controller.controller import Controller
from stmpc.controller.ocp import Ocp
from stmpc.controller.policies import make_policy
from stmpc.model.link import MAX_LEAD_PERIODS, EmulatedSender, LinkProfile
from stmpc.model.scenario import Scenario
from stmpc.protocol import (
    Codec,
    ContentLimits,
    ProtocolError,
    Reason,
    VehicleState,
    VehicleStatus,
)
from stmpc.protocol.attest import Attester
from stmpc.protocol.errors import LocalProtocolError
from stmpc.protocol.keyring import load_controller_keyring

__all__ = ["ControllerOptions", "ControllerReport", "InlineGate", "plausible", "run_controller"]


RECORDER_WAIT_S = 30.0  # at most this long for a recorder on the bus to hear attestations


def _await_recorder(session: Any, keys: Keys, attest_pub: Any) -> None:
    """Before the vehicle can start (the controller's token): if a recorder's token is on the
    bus, wait until it matches the attestation publisher (it may reach this node only through
    gossip, later than the vehicle), at most RECORDER_WAIT_S; else an attestation of the first
    frames would reach no one, and the recorder would call them unattested."""
    import threading as _threading

    try:
        replies = session.liveliness().get(f"stmpc/{keys.vehicle_id}/alive/recorder",
                                           timeout=0.5)
        if not any(r.ok is not None for r in replies):
            return
        matched = _threading.Event()
        listener = attest_pub.declare_matching_listener(
            lambda s: matched.set() if s.matching else None)
        if not (attest_pub.matching_status.matching or matched.wait(RECORDER_WAIT_S)):
            print(f"controller: a recorder is on the bus but hears no attestation after "
                  f"{RECORDER_WAIT_S:g} s", file=sys.stderr, flush=True)
        listener.undeclare()
    except Exception as exc:  # noqa: BLE001 - a session in trouble: the run goes on
        print(f"controller: {exc}", file=sys.stderr, flush=True)


def _is_status(msg: Any, stream: Any) -> str | None:
    return None if isinstance(msg, VehicleStatus) else "wrong_kind"
END_LINGER_S = 2.0  # after a verified END status, the longest wait for the token to go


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
    vehicle_grace_s: float = 30.0  # wait this long for a vanished vehicle (no END) to return
    inline_answers: bool = True  # answer an idle controller's state in Zenoh's callback thread


@dataclass
class ControllerReport:
    policy: str = ""
    wakeups: int = 0  # batches that held a new request (a state to decide on)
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
    coalesced: int = 0
    runs: int = 0
    status_wakeups: int = 0  # wake-ups for a status frame only (LOCAL_ENTERED, END), apart
    repeats: int = 0  # copies of a request already answered (the vehicle repeats retries)
    inline_answers: int = 0  # states handled in Zenoh's callback thread (the rest: main thread)
    promises_voided: int = 0  # eq. 24 promises not checked: the prediction's current moved
    promises_superseded: int = 0  # not checked either: re-planned at another instant
    # per run: the bounds each plan and tracked lead was certified with
    # (Controller.bound_record), for whoever holds the vehicle's deviations
    bounds: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self))


# A state outside these is not from a vehicle running this scenario: refused, never solved
# (the lead's limit is the one the vehicle's flags are checked against: model.link).


def plausible(state: VehicleState, scenario: Scenario) -> str | None:
    """None if ``state`` can be planned from, else why not (a reason for ``refused``)."""
    period = scenario.run.period_ms
    if state.time_ms > 2 * scenario.run.samples * period:
        return "time_range"
    if state.lead_ms > MAX_LEAD_PERIODS * period:
        return "lead_range"
    reach = 1e4 + float(max(abs(v) for v in scenario.run.initial_state))
    values = (state.x_m, state.y_m, state.heading_rad)
    if not all(math.isfinite(v) for v in values) or max(abs(state.x_m), abs(state.y_m)) > reach:
        return "state_range"
    if abs(state.heading_rad) > 1e3:
        return "state_range"
    return None


def set_lead(controller: Controller, lead_ms: int, period_ms: int) -> None:
    """Plan from the state predicted ``lead_ms`` ahead (what Controller(lead_ms=) sets)."""
    controller.lead_ms = lead_ms
    controller.min_interval = max(1, -(-lead_ms // period_ms))


class InlineGate:
    """Who handles a frame: Zenoh's callback thread (inline) or the main thread.

    A state that finds the controller idle is answered in the callback itself, one thread
    hand-off fewer on the round trip; anything else goes through the inbox to the main thread.
    Rules: one thread at a time handles frames (``busy``); a state never overtakes an item
    queued before it (``queued`` counts items put and not yet handled); after an answer in
    the callback, states go through the inbox until the main thread has drained it: Zenoh
    hands the callback the frames that arrived during a solve only once it returns, one at a
    time, and only the main thread sees them together to coalesce them (load shed). The main
    thread re-arms inline answers when a batch leaves nothing queued.
    """

    def __init__(self, inbox: queue.Queue[tuple[str, Any]], inline: bool = True) -> None:
        self.inbox = inbox
        self.inline = inline
        self._cv = threading.Condition()
        self.busy = False
        self.armed = inline
        self.queued = 0
        self.closed = False

    def put(self, item: tuple[str, Any]) -> None:
        """Queue an item for the main thread."""
        with self._cv:
            self.queued += 1
            self.inbox.put(item)

    def take_inline(self, item: tuple[str, Any]) -> bool:
        """True: the caller handles ``item`` now and then calls :meth:`inline_done`; False:
        it was queued."""
        with self._cv:
            if self.armed and not (self.busy or self.queued or self.closed):
                self.busy, self.armed = True, False
                return True
            self.queued += 1
            self.inbox.put(item)
            return False

    def inline_done(self) -> None:
        with self._cv:
            self.busy = False
            self.queued += 1
            self.inbox.put(("rearm", None))  # wakes the main thread: drain, then re-arm
            self._cv.notify_all()

    def begin_batch(self, items: list[tuple[str, Any]]) -> None:
        """Main thread, holding ``items`` taken from the inbox: wait for an inline answer to
        finish, then take whatever else is queued (appended to ``items``)."""
        with self._cv:
            while self.busy:
                self._cv.wait()
            self.busy = True
            while True:
                try:
                    items.append(self.inbox.get_nowait())
                except queue.Empty:
                    break

    def end_batch(self, handled: int) -> None:
        with self._cv:
            self.busy = False
            self.queued -= handled
            self.armed = self.inline and not (self.queued or self.closed)
            self._cv.notify_all()

    def close(self) -> None:
        """No inline answer from now on; returns when none is running."""
        with self._cv:
            self.closed, self.armed = True, False
            while self.busy:
                self._cv.wait()


def run_controller(scenario: Scenario, transport: TransportOptions, keys: Keys,
                   opts: ControllerOptions, stop: threading.Event | None = None,
                   ready: threading.Event | None = None) -> ControllerReport:
    import zenoh

    stop = stop or threading.Event()
    try:  # the fleet key, or the key file of member "" (protocol.keyring)
        ring = (None if opts.unsigned or not opts.key_path
                else load_controller_keyring(opts.key_path, None))
        if ring is not None and ring.member_id:
            raise CliError(f"{opts.key_path}: the key file of member {ring.member_id}; the "
                           "lone controller is member '-' (serve it with controller --fleet "
                           f"--controller-id {ring.member_id})")
    except LocalProtocolError as exc:
        raise CliError(str(exc)) from None
    if ring is None and not opts.unsigned:
        raise SystemExit("controller: a signing key is required (--key FILE, or --unsigned)")
    # it signs trajectories with the downlink key and verifies states with the uplink key
    key = None if ring is None else ring.downlink(keys.vehicle_id, "")
    uplink = None if ring is None else ring.uplink(keys.vehicle_id)
    if ring is not None and (key is None or uplink is None):
        raise CliError(f"{opts.key_path}: holds no keys for vehicle {keys.vehicle_id}")
    # and vouches, shore-side, for what it signed and verified (protocol.attest)
    attester = None if ring is None else Attester(None, seed=ring.attest_seed(""))
    limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
    codec = Codec(system_id=CONTROLLER_SYSID, key=key, verify_key=uplink, clock=time.time,
                  require_signed=key is not None, limits=limits,
                  new_stream_max_age_s=stream_age_window_s(opts.link, opts.time_scale))
    # statuses on a codec of their own: the vehicle sends them through another emulated
    # link, so they may overtake states, and one replay window would refuse the later one
    status_codec = Codec(system_id=CONTROLLER_SYSID, key=key, verify_key=uplink,
                         clock=time.time, require_signed=key is not None, limits=limits,
                         new_stream_max_age_s=codec.new_stream_max_age_s)
    policy = make_policy(opts.policy, scenario, opts.fixed_interval)
    period = scenario.run.period_ms

    # one Ocp built (~50 ms of CasADi), never solved: each run's Controller gets a shallow
    # copy (its own warm-start state, the same functions), as the fleet controller does
    proto = Ocp(scenario, opts.solver)

    target = vehicle_sysid(keys.vehicle_id)

    def new_controller() -> Controller:
        c = Controller(scenario, policy, opts.solver, lead_ms=opts.lead_ms,
                       ocp=copy.copy(proto))
        c.target_system = target  # its answers name the vehicle
        return c

    controller = new_controller()
    run_id = 0
    report = ControllerReport(policy=policy.name)
    refused: Counter[str] = Counter()
    records: list[Any] = []  # of the controllers of earlier runs
    run_ids: list[int] = []  # theirs, in the same order
    inbox: queue.Queue[tuple[str, Any]] = queue.Queue()

    gate = InlineGate(inbox, opts.inline_answers)
    ended = False  # the vehicle's END status was seen
    answered: list[tuple[int, int]] = []  # (run_id, request_id) of the last answers
    gone_since: float | None = None
    end_attested = [False]  # the vehicle's END status was verified (and attested)

    def in_range(msg: Any, stream: Any) -> str | None:
        return plausible(msg, scenario) if isinstance(msg, VehicleState) else "wrong_kind"

    def attest(key_expr: str, frame: bytes) -> None:
        if attester is not None:  # a status goes with it: a recorder may miss the END one
            attest_pub.put(attester.attest(key_expr, frame, carry=key_expr == keys.status))

    verified: list[bytes] = []  # state frames verified, not yet attested

    def attest_states() -> None:
        while verified:
            attest(keys.state, verified.pop(0))

    def on_frame(sample: Any) -> None:
        # One subscriber for state and status: they share the vehicle's signing stream, and
        # two subscribers' callbacks may interleave them out of order (refused as replays).
        key = str(sample.key_expr)
        if key == keys.status:
            gate.put(("status", sample.payload.to_bytes()))
        elif key == keys.state:
            item = ("frame", sample.payload.to_bytes())
            if gate.take_inline(item):  # the controller is idle: answer here (InlineGate)
                try:
                    report.inline_answers += 1
                    handle([item])
                finally:
                    gate.inline_done()

    def on_vehicle(sample: Any) -> None:
        gate.put(("vehicle", sample.kind == zenoh.SampleKind.PUT))

    def answer(state: VehicleState) -> None:
        nonlocal controller, run_id
        if state.run_id != run_id:
            if run_id:  # the vehicle started a new run: plan it from scratch
                records.append(controller)
                run_ids.append(run_id)
                controller = new_controller()
            run_id = state.run_id
            report.runs += 1
        lead = state.lead_ms or opts.lead_ms  # the state's own lead; --lead-ms for v1 states
        if lead != controller.lead_ms:
            set_lead(controller, lead, period)
        before = len(controller.records)
        try:
            reply = controller.on_state(state)
            if reply is None:
                return
            if (reply.target_system, reply.run_id, reply.request_id) != (
                    target, state.run_id, state.request_id):  # a repeat's answer: rename it
                reply = replace(reply, target_system=target, run_id=state.run_id,
                                request_id=state.request_id)
            out = codec.encode(reply)
        except Exception as exc:  # noqa: BLE001 - no state may stop the controller
            refused["unanswerable"] += 1
            print(json.dumps({"refused_state": type(exc).__name__, "detail": str(exc)[:200]}),
                  file=sys.stderr, flush=True)
            return
        report.trajectories_sent += 1
        report.bytes_sent += len(out)
        sender.send(out)
        attest_states()  # after the send, before the answer's own: a verifier sees the state
        attest(keys.trajectory, out)
        if state.reason in (Reason.RETRY, Reason.FAILSAFE_ENTERED):
            # the vehicle lost an answer or a request: the answer goes out twice (a fresh
            # signature each, so the second is no replay); a clean link never pays for it
            again = codec.encode(reply)
            report.trajectories_sent += 1
            report.bytes_sent += len(again)
            sender.send(again)
            attest(keys.trajectory, again)
        controller.settle()  # the answer is on its way: the rest of its work now
        if opts.log_triggers and len(controller.records) > before:
            rec = controller.records[-1]
            line = {"t_s": rec.time_ms / 1000, "solved": rec.solved,
                    "solve_ms": round(rec.solve_ms, 3), "interval_samples":
                    rec.interval_samples, "cost": round(rec.cost, 3)}
            print(json.dumps(line), file=sys.stderr, flush=True)

    def handle(items: list[tuple[str, Any]]) -> bool:
        """Handle one batch of inbox items (or one state, in the callback); True: stop."""
        nonlocal ended, gone_since
        items = [item for item in items if item[0] != "rearm"]
        if not items:
            return False  # only the main thread's re-arm after an answer in the callback
        states: list[VehicleState] = []
        stop_now = False
        for kind, value in items:
            if kind == "stop":
                stop_now = True
            elif kind == "ended":
                if value:  # the vehicle's run is over (its END status may have been lost)
                    ended = True
                    if gone_since is not None and opts.exit_on_end:
                        report.ended = stop_now = True
            elif kind == "vehicle":
                if value and not ended:  # after END, a token (anyone's) holds nothing off
                    gone_since = None
                elif opts.exit_on_end:
                    gone_since = time.monotonic()
                    if ended:
                        report.ended = stop_now = True
            else:
                report.bytes_received += len(value)
                try:
                    if kind == "status":
                        msg = status_codec.decode(value, context=_is_status)
                    else:  # a state out of the scenario's range is refused, never planned
                        msg = codec.decode(value, context=in_range)
                except ProtocolError:
                    continue
                if kind == "status":
                    attest(keys.status, value)
                else:  # attested once answered: the recorder's, not the round trip's
                    verified.append(value)
                if kind == "status":
                    if isinstance(msg, VehicleStatus) and msg.reason == Reason.END:
                        ended = end_attested[0] = True
                        if gone_since is not None and opts.exit_on_end:
                            report.ended = stop_now = True
                        elif opts.exit_on_end:  # its token may be held up by a stranger's
                            gone_since = time.monotonic() - opts.vehicle_grace_s + END_LINGER_S
                elif isinstance(msg, VehicleState):
                    ask = (msg.run_id, msg.request_id)
                    if msg.request_id and ask in answered:
                        report.repeats += 1  # a copy of a request: answered already
                    else:
                        states.append(msg)
        # a wake-up is a batch holding a new request; a batch of statuses only is counted
        # apart, and a token, an END or a stop wakes nothing: counts that do not depend on
        # how the inbox happened to batch its items
        if states:
            report.wakeups += 1
        elif any(kind == "status" for kind, _ in items):
            report.status_wakeups += 1
        try:
            if stop_now:
                return True
            if len(states) > 1:
                report.coalesced += len(states) - 1
                print(json.dumps({"overload": {"coalesced": len(states) - 1,
                                               "coalesced_total": report.coalesced}}),
                      file=sys.stderr, flush=True)
            if states:
                answer(states[-1])
                answered.append((states[-1].run_id, states[-1].request_id))
                del answered[:-8]
            return False
        finally:
            attest_states()

    session = zenoh.open(zenoh_config(transport))
    try:
        # REMOTE: the subscriber below (stmpc/<id>/*) matches this key too; without it every
        # answer was also delivered to our own on_frame, inline in put
        pub = session.declare_publisher(
            keys.trajectory, express=True, congestion_control=zenoh.CongestionControl.BLOCK,
            allowed_destination=zenoh.Locality.REMOTE)
        # attestations stay shore-side: no vehicle subscribes to them
        attest_pub = session.declare_publisher(
            keys.attest, congestion_control=zenoh.CongestionControl.BLOCK,
            allowed_destination=zenoh.Locality.REMOTE)
        sender = EmulatedSender(lambda b: pub.put(b, timestamp=session.new_timestamp()),
                                opts.link, seed=opts.link_seed, time_scale=opts.time_scale)
        session.declare_subscriber(f"stmpc/{keys.vehicle_id}/*", on_frame)
        session.liveliness().declare_subscriber(keys.vehicle_alive, on_vehicle, history=True)
        session.liveliness().declare_subscriber(
            keys.vehicle_ended, lambda smp: gate.put(("ended", smp.kind == zenoh.SampleKind.PUT)))
        # Declared after the subscribers: a vehicle that sees this token can be heard.
        if attester is not None:
            _await_recorder(session, keys, attest_pub)
        token = session.liveliness().declare_token(keys.controller_alive)

        def wake_on_stop() -> None:
            stop.wait()
            gate.put(("stop", None))

        stopper = threading.Thread(target=wake_on_stop, daemon=True)
        stopper.start()
        if ready is not None:
            ready.set()
        while True:
            timeout = None
            if gone_since is not None:
                timeout = max(0.0, gone_since + opts.vehicle_grace_s - time.monotonic())
            try:
                items = [inbox.get(timeout=timeout)]  # the only place the main thread waits
            except queue.Empty:
                report.ended = True  # the vehicle did not come back
                break
            gate.begin_batch(items)  # and whatever queued meanwhile: answer only the newest
            try:
                stop_now = handle(items)
            finally:
                gate.end_batch(len(items))
            if stop_now:
                break
        gate.close()  # no answer in the callback from here on, and none still running
        if attester is not None and report.ended and not end_attested[0]:
            # the run ended on the vehicle's tokens, which may overtake its END status on
            # the link: attest that status too (the recorder waits for it), within 1 s
            until = time.monotonic() + 1.0
            while not end_attested[0] and (left := until - time.monotonic()) > 0:
                try:
                    kind, value = inbox.get(timeout=left)
                except queue.Empty:
                    break
                if kind == "status":
                    handle([(kind, value)])
        sender.close(flush_s=(opts.link.delay_s + opts.link.jitter_s) * opts.time_scale + 0.5)
        report.link_dropped = sender.dropped
        with contextlib.suppress(Exception):  # a session in trouble: close says why
            token.undeclare()
    finally:
        gate.close()  # also when the loop raised: no answer in the callback past this point
        close_quietly(session)
    runs = [*records, controller]
    report.solves = sum(c.solves for c in runs)
    report.refused = dict(codec.refused + status_codec.refused + refused)
    report.trigger_times_s = [r.time_ms / 1000 for c in runs for r in c.records if r.solved]
    report.solve_ms = [r.solve_ms for c in runs for r in c.records]
    report.intervals = [r.interval_samples for c in runs for r in c.records]
    report.lyapunov_violations = sum(c.lyapunov_violations for c in runs)
    report.lyapunov_checks = sum(c.lyapunov_checks for c in runs)
    report.promises_voided = sum(c.promises_voided for c in runs)
    report.promises_superseded = sum(c.promises_superseded for c in runs)
    report.bounds = [c.bound_record(r) for c, r in zip(runs, [*run_ids, run_id], strict=True)]
    return report
