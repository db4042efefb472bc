"""`stmpc fleet-sim --vehicles N`: many vehicles in one process, one Zenoh session, one thread.

Each vehicle is a :class:`vehicle_sim.runner.VehicleRunner` (the loop of the one-vehicle
process, which stays): id ``<prefix><i>`` (i = 1..N), MAVLink system id ``(i - 1) % 250 + 1``
(repeats past 250: see :mod:`bus.identity`), key ``derive_key(fleet key, id)``, disturbance
seed ``first_seed + i - 1``. One wildcard subscriber per key kind routes frames by the id in
the key; one heap of the runners' deadlines drives them all.

Start: a vehicle begins when its controller's token is up. In real time the starts are
staggered over the launch window, ``DEFAULT_LAUNCH_WINDOW_S`` (5 s) of simulated time unless
``launch_window_s`` says otherwise (vehicle i at (i - 1) / N of it after the first controller
appeared), as vehicles launched one after another would be; a window of one sample period is
the worst case short of ``--no-stagger``, which starts them together (every request at the
same instant).

Departures (``depart``: fraction f, at S simulated seconds after the first start): every
vehicle i with floor((i + 1) f) > floor(i f) (an even spread: f = 0.5 is every second one)
stops there and withdraws its token, as vehicles recovered from the water would; the load on
the controller falls, which is what the overload benchmark's recovery is measured against.
A departed vehicle's report says so (``departed``) and is kept out of the totals of those
that stayed.

Counting: ``retries`` are requests asked again (a RETRY state, counted once however many
copies went out), split into ``start_retries`` (before the first plan was accepted) and
``retries_after_start``; ``first_plan_timeouts`` counts vehicles that got no first plan in
time and were flagged in failsafe (vehicle_sim.runner).

Refused loudly at start-up (one line, exit 2): an id of ours a live vehicle proves it holds
(a signed whois answer, :mod:`bus.identity`); an id claimed by a token alone is one warning
line, and the fleet starts. Every vehicle answers whois (one queryable, ``stmpc/*/whois``,
declared before the tokens).
"""

from __future__ import annotations

import heapq
import queue
import resource
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from stmpc.bus.identity import (
    MAX_VEHICLE_SYSID,
    IdentityError,
    WhoisAnswerer,
    check_duplicates,
    validate_vehicle_id,
)
from stmpc.bus.membership import Membership, subscribe_members
from stmpc.bus.timeouts import LinkTimeouts
from stmpc.bus.transport import TransportOptions, quiet_session, zenoh_config
from stmpc.model.link import LinkProfile
from stmpc.model.scenario import Scenario
from stmpc.protocol import Message, Reason, VehicleState, VehicleStatus, derive_key, load_key
from stmpc.protocol.keys import DOWNLINK, UPLINK
from stmpc.protocol.member import assign
from stmpc.vehicle_sim.runner import VehicleOptions, VehicleRunner

__all__ = ["DEFAULT_LAUNCH_WINDOW_S", "FleetSimOptions", "fleet_ids", "fleet_sysid",
           "run_fleet_sim"]

DEFAULT_LAUNCH_WINDOW_S = 5.0  # simulated seconds over which a fleet's vehicles start


@dataclass(frozen=True)
class FleetSimOptions:
    vehicles: int = 4
    prefix: str = "auv"
    first_seed: int = 0
    realtime: bool = False
    time_scale: float = 1.0
    lead_ms: int = 0
    key_path: str | None = None  # the fleet key
    unsigned: bool = False
    stagger: bool = True
    launch_window_s: float | None = None  # simulated seconds; None: DEFAULT_LAUNCH_WINDOW_S
    depart: tuple[float, float] | None = None  # (fraction, simulated s after the first start)
    wait_controller_s: float = 30.0
    retries: int = 3
    full: bool = False  # per-vehicle states and inputs in the report
    link_rtt_s: float = 0.0  # the link's round trip: the lease timeout (bus.timeouts)
    lease_s: float | None = None  # the lease timeout, configured (None: derived)
    hello_s: float = 1.0  # a vehicle with no plan yet offers its proof (whois answer) this often


def fleet_ids(prefix: str, n: int) -> list[str]:
    return [validate_vehicle_id(f"{prefix}{i}") for i in range(1, n + 1)]


def fleet_sysid(index: int) -> int:
    """MAVLink system id of the fleet's vehicle number ``index`` (0-based)."""
    return index % MAX_VEHICLE_SYSID + 1


class _Hosted:
    def __init__(self, vid: str, runner: VehicleRunner, state_pub: Any, status_pub: Any,
                 token: Any) -> None:
        self.id = vid
        self.runner = runner
        self.pubs = {VehicleState: state_pub, VehicleStatus: status_pub}
        self.token = token
        self.controller_up = False
        self.started = False
        self.start_at: float | None = None
        self.start_retries = 0  # RETRY requests before the first plan was accepted
        self.retries = 0  # RETRY requests after the first plan was accepted
        self.last_retry = -1  # request_id of the last RETRY counted (copies count once)
        self.scheduled = float("inf")
        self.departs = False
        self.departed = False
        self.start_delay = 0.0  # wall s its start waited for its controller past its launch


def run_fleet_sim(scenario: Scenario, transport: TransportOptions, opts: FleetSimOptions,
                  stop: threading.Event | None = None) -> dict[str, Any]:
    import zenoh

    stop = stop or threading.Event()
    if opts.unsigned:
        fleet_key = None
    elif opts.key_path is None:
        raise IdentityError("a fleet key is required (--key FILE, or --unsigned)")
    else:
        fleet_key = load_key(opts.key_path)
    ids = fleet_ids(opts.prefix, opts.vehicles)
    index = {vid: i for i, vid in enumerate(ids)}
    inbox: queue.Queue[tuple[str, str, Any]] = queue.Queue()
    hosted: list[_Hosted] = []
    heap: list[tuple[float, int]] = []
    cpu0 = time.process_time()

    def vid_of(key: Any) -> str:
        return str(key).split("/")[1]

    def on_frame(sample: Any) -> None:
        inbox.put(("frame", vid_of(sample.key_expr), sample.payload.to_bytes()))

    def on_alive(sample: Any) -> None:
        inbox.put(("alive", vid_of(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def schedule(i: int) -> None:
        h = hosted[i]
        if not h.started or h.runner.done:
            return
        d = h.runner.deadline()
        if d < h.scheduled:
            h.scheduled = d
            heapq.heappush(heap, (d, i))

    timeouts = LinkTimeouts(opts.link_rtt_s, opts.lease_s)
    # the link's delay, as configured (not emulated here): how old a new stream's first
    # frame may be, and the lockstep answer timeout, grow with it (vehicle_sim.runner)
    link = LinkProfile(delay_s=opts.link_rtt_s / 2)
    view = None if fleet_key is None else Membership(fleet_key, timeouts)
    live: frozenset[str] = frozenset()
    member_log: list[list[Any]] = []  # [unix s, live members] at each change

    def members_changed() -> None:
        inbox.put(("members", "", None))

    with quiet_session(zenoh_config(transport)) as session:
        keys = None if fleet_key is None else {vid: derive_key(fleet_key, vid, UPLINK)
                                               for vid in ids}
        check_duplicates(session, sorted(ids), keys, "fleet-sim")
        if view is not None:  # (after the one-line refusal a duplicate gets)
            print(timeouts.describe("fleet-sim"), file=sys.stderr, flush=True)
        whois = WhoisAnswerer()  # every vehicle answers who holds its id (before its token)
        for i, vid in enumerate(ids):
            whois.add(vid, None if keys is None else keys[vid], fleet_sysid(i))
        whois.declare(session, "stmpc/*/whois")
        session.declare_subscriber("stmpc/*/trajectory", on_frame)
        for i, vid in enumerate(ids):
            lead = opts.lead_ms if opts.realtime else 0
            vopts = VehicleOptions(seed=opts.first_seed + i, realtime=opts.realtime,
                                   lead_ms=lead, unsigned=opts.unsigned,
                                   retries=opts.retries, time_scale=opts.time_scale,
                                   link=link)
            state_pub = session.declare_publisher(
                f"stmpc/{vid}/state", express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
            status_pub = session.declare_publisher(
                f"stmpc/{vid}/status", express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
            box: list[_Hosted] = []

            def send(msg: Message, frame: bytes, box: list[_Hosted] = box) -> None:
                h = box[0]
                if (isinstance(msg, VehicleState) and msg.reason == Reason.RETRY
                        and msg.request_id != h.last_retry):
                    h.last_retry = msg.request_id
                    if h.runner.vehicle.accepted == 0:
                        h.start_retries += 1  # the first request asked again: not a storm
                    else:
                        h.retries += 1  # a request after the first plan, asked again
                h.pubs[type(msg)].put(frame)

            key = None if keys is None else keys[vid]
            assert fleet_key is not None or key is None
            runner = VehicleRunner(scenario, vopts, send, key=key, verify_key=None if key is None
                                   else derive_key(fleet_key, vid, DOWNLINK),
                                   system_id=fleet_sysid(i))
            if fleet_key is not None:
                runner.use_lease(lambda cid, vid=vid: derive_key(fleet_key, vid, DOWNLINK, cid))
            token = session.liveliness().declare_token(f"stmpc/{vid}/alive/vehicle")
            box.append(_Hosted(vid, runner, state_pub, status_pub, token))
            hosted.append(box[0])
        if view is not None:
            subscribe_members(session, view, members_changed)
        hello_at = time.monotonic()
        # after our tokens: a controller that sees them can be heard
        # one exact subscription per vehicle, not a wildcard: its history is a query, and a
        # wildcard's would match every keyless token on the bus (bus.identity.alive_keys)
        for vid in ids:
            session.liveliness().declare_subscriber(f"stmpc/{vid}/alive/controller", on_alive,
                                                    history=True)
        window = DEFAULT_LAUNCH_WINDOW_S if opts.launch_window_s is None else \
            opts.launch_window_s
        period_s = window * (opts.time_scale if opts.realtime else 0.0)
        if opts.depart is not None:
            f = opts.depart[0]
            for i, h in enumerate(hosted):
                h.departs = int((i + 1) * f) > int(i * f)
        depart_at: float | None = None
        departed_at_unix: float | None = None
        first_up: float | None = None
        unstarted = len(hosted)  # vehicles not started yet
        start_heap: list[tuple[float, int]] = []  # (start_at, index) of those with a time
        give_up = time.monotonic() + opts.wait_controller_s
        t0 = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if all(h.runner.done for h in hosted):
                break
            if unstarted and now > give_up and first_up is None:
                waiting = next(h for h in hosted if not h.started)
                raise IdentityError(f"no controller for {waiting.id} after "
                                    f"{opts.wait_controller_s} s")
            timeout = 0.2
            if heap:
                timeout = min(timeout, max(0.0, heap[0][0] - now))
            if start_heap:
                timeout = min(timeout, max(0.0, start_heap[0][0] - now))
            if depart_at is not None:
                timeout = min(timeout, max(0.0, depart_at - now))
            try:
                item = inbox.get(timeout=timeout)
            except queue.Empty:
                item = None
            while item is not None:
                kind, vid, value = item
                if kind == "members":
                    item = None  # (re-read below, once per batch)
                    try:
                        item = inbox.get_nowait()
                    except queue.Empty:
                        pass
                    continue
                i = index.get(vid)
                if i is not None:
                    h = hosted[i]
                    if kind == "frame":
                        if h.started:
                            h.runner.frame(value)
                    elif h.started:
                        h.runner.controller_alive(value)
                    elif value and not h.controller_up:
                        h.controller_up = True
                        now = time.monotonic()
                        if first_up is None:
                            first_up = now
                        offset = (i / len(ids)) * period_s if opts.stagger else 0.0
                        h.start_at = max(now, first_up + offset)
                        # its controller came after its launch time (admission): a delay
                        h.start_delay = max(0.0, now - (first_up + offset))
                        heapq.heappush(start_heap, (h.start_at, i))
                    if h.started:
                        schedule(i)
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    item = None
            now = time.monotonic()
            if view is not None:
                now_live = view.live(now)
                if now_live != live:
                    live = now_live
                    member_log.append([round(time.time(), 3), sorted(live)])
                    for h in hosted:
                        if not h.runner.done:
                            h.runner.set_holder(assign(h.id, live) or "", live)
                if now >= hello_at and opts.hello_s > 0:
                    # Rule: a vehicle offers its proof (a fresh whois answer, signed with its
                    # key) until its first plan came, so no number of keyless tokens (ahead
                    # of it in a controller's queue of ids to ask, on its own key, or a
                    # controller token that starts it early) delays its admission
                    hello_at = now + opts.hello_s
                    for h in hosted:
                        if h.runner.vehicle.accepted == 0 and not h.departed:
                            frame = whois.answer(h.id)
                            if frame is not None:
                                h.pubs[VehicleStatus].put(frame)
            while start_heap and start_heap[0][0] <= now:
                _, i = heapq.heappop(start_heap)
                h = hosted[i]
                unstarted -= 1
                if h.departed:
                    continue  # left before its start
                h.started = True
                h.runner.start(now)
                schedule(i)
                if depart_at is None and opts.depart is not None:
                    depart_at = now + opts.depart[1] * (opts.time_scale if opts.realtime
                                                        else 0.0)
            if depart_at is not None and now >= depart_at:
                depart_at = float("inf")  # once
                departed_at_unix = time.time()
                for h in hosted:
                    if h.departs and not h.runner.done:
                        h.departed = True
                        h.runner.stopped = True
                        h.token.undeclare()
                        whois.remove(h.id)
            while heap and heap[0][0] <= now:
                d, i = heapq.heappop(heap)
                h = hosted[i]
                if d != h.scheduled:
                    continue  # superseded by an earlier entry
                h.scheduled = float("inf")
                h.runner.poll(now)
                schedule(i)
        wall_s = time.monotonic() - t0
        for h in hosted:
            if not h.departed:
                h.token.undeclare()
    vehicles = {}
    for i, h in enumerate(hosted):
        r = h.runner.finish() if h.started else None
        if r is None:
            vehicles[h.id] = {"started": False, "departed": h.departed,
                              "in_terminal_set": False}
            continue
        entry = {
            "started": True, "seed": opts.first_seed + i, "sysid": fleet_sysid(i),
            "departed": h.departed,
            "samples": r.samples, "in_terminal_set": r.in_terminal_set,
            "final_state": r.final_state, "late_trajectories": r.late_trajectories,
            "retries": h.start_retries + h.retries, "start_retries": h.start_retries,
            "retries_after_start": h.retries,
            "first_plan_timeouts": r.first_plan_timeouts,
            "start_delay_s": round(h.start_delay, 3),
            "lead_ms": r.lead_ms,  # at the end (adaptive)
            "max_lag_ms": r.max_lag_ms,  # the most this host polled it behind its schedule
            "round_trip_ms": r.round_trip_ms,  # wall ms, per answered request
            "failsafe_entries": r.failsafe_entries, "dry_samples": r.dry_samples,
            "accepted": r.accepted, "ignored": r.ignored,
            "unmatched_trajectories": r.unmatched_trajectories,
            "solves_requested": r.solves_requested, "refused": r.refused,
            "ended_in_failsafe": bool(r.modes) and r.modes[-1] == 3,
            "recovered": sum(1 for t in r.transitions if t[1] == "FAILSAFE" and t[2] == "MPC"),
            "lease": r.lease,
            "deviations": r.deviations,  # for the bound checks (stmpc.simulate.check_reported)
        }
        if opts.full:
            entry["states"] = r.states
            entry["inputs"] = r.inputs
            entry["transitions"] = r.transitions
        vehicles[h.id] = entry
    ran = [v for v in vehicles.values() if v["started"]]
    stayed = [v for v in ran if not v["departed"]]
    return {
        "vehicles": vehicles,
        "launch_window_s": window if opts.realtime and opts.stagger else 0.0,
        "departed_at_unix": departed_at_unix,
        "totals": {
            "vehicles": len(ids),
            "started": len(ran),
            "departed": sum(1 for v in vehicles.values() if v["departed"]),
            # the rest: of the vehicles that stayed to the end of their run
            "in_terminal_set": sum(1 for v in stayed if v["in_terminal_set"]),
            "late_plans": sum(v["late_trajectories"] for v in stayed),
            "retries": sum(v["retries"] for v in stayed),
            "start_retries": sum(v["start_retries"] for v in stayed),
            "retries_after_start": sum(v["retries_after_start"] for v in stayed),
            "failsafe_entries": sum(v["failsafe_entries"] for v in stayed),
            "flagged_failsafe": sum(1 for v in stayed if v["failsafe_entries"]),
            "first_plan_timeouts": sum(v["first_plan_timeouts"] for v in stayed),
            "ended_in_failsafe": sum(1 for v in stayed if v["ended_in_failsafe"]),
            # started later than launched: the controller admitted it later (wall s)
            "start_delayed": sum(1 for v in ran if v["start_delay_s"] > 0.05),
            "start_delay_max_s": max((v["start_delay_s"] for v in ran), default=0.0),
            "dry_samples": sum(v["dry_samples"] for v in stayed),
            "double_control": sum(v["lease"]["double_control"] for v in ran if v["lease"]),
            "lease_changes": sum(v["lease"]["changes"] for v in ran if v["lease"]),
            "not_holder": sum(v["refused"].get("not_holder", 0) for v in ran),
            "old_epoch": sum(v["refused"].get("old_epoch", 0) for v in ran),
            "handover": sum(v["refused"].get("handover", 0) for v in ran),
        },
        "members": member_log,
        "membership": None if view is None else dict(view.counts),
        "wall_s": wall_s,
        "cpu_s": time.process_time() - cpu0,
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }

