"""`stmpc controller --fleet`: one process, ONE Zenoh session, every vehicle that announces
itself (a liveliness token on ``stmpc/<id>/alive/vehicle``) and proves its id (a signed whois
answer) served by its own sans-IO :class:`Controller` and its own :class:`Codec` (the
vehicle's key, derived from the fleet key).

Scheduling (rules, stated once):
- Earliest deadline first. A request's deadline is the wall-clock instant of the plan's start
  t_{n+1} (the state's time plus the lead, onto the sample grid, scaled by ``time_scale``);
  in lockstep it is the arrival. Requests that can no longer be on time wait behind those that
  still can (no domino of late answers under overload). Workers (threads, one per core) take the vehicle whose
  request is due first. One solve per vehicle at a time: its Controller is not shared.
- Load is shed explicitly: a vehicle's requests queued while it waits are coalesced, and only
  the newest is answered (the older ones are superseded: counted as ``coalesced``). An answer
  published after its deadline is counted as ``late``; both are reported per vehicle, in the
  totals, and on stderr once a second while they grow (``fleet: overload ...``).
- Proof before anything: a token is no proof (any peer on the bus declares one, with no
  key). On a vehicle's token the controller keeps a cheap record (its id) and sweeps: one
  query on ``stmpc/*/whois`` (bus.identity.sweep_whois) that every vehicle answers on its
  own key; only an answer that verifies with the key derived for the id (a freshly signed
  VehicleStatus, within the new-stream age window) admits the vehicle: Controller, codec,
  publisher, a place in the admission queue. Never one query per id: a query keyed on an
  id a stranger chose costs the router work that grows with the tokens it holds (measured:
  200 a second beside 10 000 keyless tokens delayed every frame through the router by 2-15 s,
  and no vehicle got a plan). A sweep goes out at once on a new id (at most every
  ``SWEEP_MIN_S``) and again every ``SWEEP_EVERY_S`` while an id stays unproved, because
  liveliness aggregates tokens by key: a vehicle whose id a stranger's token claimed first
  brings no new token event, only answers. Unproved ids cost a record: at most
  ``MAX_UNVERIFIED`` of them (the oldest dropped beyond it), forgotten when their token goes.
  Counted in the report (``unverified_ids``, ``unverified_dropped``, ``unverified_waiting``).
  Unsigned (``--unsigned``): nothing can be proved; the token admits.
- Admission: a vehicle is told a controller is there (its controller token, which it waits
  for before it begins its run) at a bounded rate: a token bucket of ``admit_rate`` vehicles
  per second, bursts of an eighth of a second's worth; the others wait in the order they
  proved their ids. Unless set, the rate is ``ADMIT_SHARE`` (half) of what the workers
  can answer, measured: workers / (mean wall time of an answer, an EWMA from a 15 ms prior;
  ~64 /s on 2 cores with the tube rule), so a loaded machine admits more slowly. Every first
  request is a cold solve with under a second to its deadline, so a fleet launched at once
  (hundreds of STARTs in one period) would otherwise ask for more than the workers can
  answer in time; the vehicles started together also re-plan together (the trigger rule's
  intervals are alike), and a late first plan inflates that vehicle's measured round trip,
  so its lead, for the rest of its run. A vehicle not yet admitted has not begun its run (it
  waits, as a vehicle waits for its controller). The wait is counted (``admission_waits``,
  ``admission_wait_max_s``, ``admission_wait_mean_s``) and said on stderr.
- A vehicle's token going away suspends its state; a vehicle not back within
  ``forget_after_s`` is forgotten (its figures are kept in the report). A new run_id on the
  same id starts a fresh Controller. The process ends only when told: a signal, ``runs`` END
  statuses seen, or ``until_idle_s`` seconds with no vehicle while the bus is connected
  (in client mode: a router is reachable), so a router outage is waited out.

Why threads: measured on this 2-core machine, two threads solving the seed OCP take 0.62 x
the time of one thread doing both (CasADi releases the GIL inside the solve; the Python
around it does not). See docs and /README "Fleet".
"""

from __future__ import annotations

import collections
import copy
import hashlib
import heapq
import json
import math
import os
import queue
import resource
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from stmpc.bus.args import CliError
from stmpc.bus.identity import sweep_whois, validate_vehicle_id, verify_signed, verify_whois
from stmpc.bus.membership import Announcer, Membership, new_incarnation, subscribe_members
from stmpc.bus.timeouts import CHECK_S, SERVE_S, LinkTimeouts
from stmpc.bus.transport import CONTROLLER_SYSID, TransportOptions, quiet_session, zenoh_config
from stmpc.controller.bounds_log import BoundsLog
from stmpc.controller.controller import Controller
from stmpc.controller.ocp import Ocp
from stmpc.controller.policies import make_policy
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
from stmpc.protocol.member import assign, controller_link_id, validate_controller_id

__all__ = ["DEFAULT_FLEET_POLICY", "FleetOptions", "FleetReport", "bind_ocp", "pop_feasible_first", "run_fleet_controller",
           "set_lead"]


DEFAULT_FLEET_POLICY = "tube"  # the project's best sound rule (docs/theory.md)
# Admission: vehicles admitted per second, as a share of the answers per second the workers
# can give (measured); docs/fleet.md has what was measured.
ADMIT_SHARE = 0.5
SERVICE_PRIOR_S = 0.015  # the wall time of an answer before any was measured
MAX_UNVERIFIED = 4096  # ids announced by a token and not (yet) proved, kept at once
SWEEP_MIN_S = 0.2  # a whois sweep goes out on a new unproved id at most this often
SWEEP_EVERY_S = 1.0  # ... and this often while any id stays unproved
HELLO_RATE = 500.0  # offered proofs (statuses of vehicles not served) checked a second
MAX_PROOFS_KEPT = 8  # statuses of one vehicle kept while its Controller is built
MAX_BAD_IDS = 20  # malformed ids listed in the report and said on stderr (all are counted)


@dataclass(frozen=True)
class FleetOptions:
    policy: str = DEFAULT_FLEET_POLICY
    solver: str | None = None
    fixed_interval: int | None = None
    lead_ms: int | None = None  # None: each vehicle's own (the state's lead_ms field)
    key_path: str | None = None  # the FLEET key: each vehicle's key is derived from it
    unsigned: bool = False
    workers: int = 0  # 0: one per core
    runs: int = 0  # exit after this many END statuses (0: not on a count)
    until_idle_s: float | None = None
    forget_after_s: float = 30.0
    time_scale: float = 1.0
    log_overload: bool = True
    prebuild: int = 0  # Controllers built ahead, before vehicles announce themselves
    admit_rate: float = 0.0  # vehicles admitted per second (0: ADMIT_SHARE of the measured
    # answer rate; see the module docstring, "Admission")
    processes: bool = True  # solve in one process per worker (no GIL between them)
    controller_id: str = ""  # this member's id (protocol.member); "" the default, lone one
    standby: bool = False  # a member that serves only when no other member is live
    link_rtt_s: float = 0.0  # the link's round trip: whois and lease timeouts (bus.timeouts)
    lease_s: float | None = None  # the lease timeout, configured (None: derived)
    bounds_log: str | None = None  # stream each answer's bounds here (controller.bounds_log)


@dataclass
class VehicleFigures:
    vehicle_id: str
    sysid: int = 0
    runs: int = 0
    states: int = 0
    solves: int = 0
    trajectories_sent: int = 0
    coalesced: int = 0
    repeats: int = 0  # copies of a request in service or answered already
    covered: int = 0  # retries that came while an answer was being solved: it answers them
    late: int = 0
    ended: bool = False
    refused: dict[str, int] = field(default_factory=dict)
    lyapunov_violations: int = 0
    lyapunov_checks: int = 0
    promises_voided: int = 0  # eq. 24 promises not checked: the prediction's current moved
    unknown_leads: int = 0  # answers over a lead on a plan not this member's: nothing claimed
    # the bounds of each Controller that served it (Controller.bound_record), checked by
    # whoever holds the vehicle's deviations (stmpc.simulate.check_reported)
    bounds: list[dict[str, Any]] = field(default_factory=list)
    trigger_times_s: list[float] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)


@dataclass
class FleetReport:
    workers: int = 0
    vehicles: dict[str, VehicleFigures] = field(default_factory=dict)
    totals: dict[str, Any] = field(default_factory=dict)
    max_queue: int = 0
    duplicates_refused: list[str] = field(default_factory=list)
    bad_ids: list[str] = field(default_factory=list)  # the first MAX_BAD_IDS
    bad_id_count: int = 0
    unverified_ids: int = 0  # tokens whose id the first sweep after them did not prove
    unverified_dropped: int = 0  # unproved ids dropped past MAX_UNVERIFIED
    unverified_waiting: int = 0  # unproved ids with a token at the end
    not_in_key_file: int = 0  # ids this member's key file does not name: never served here
    cpu_s: float = 0.0
    rss_mb: float = 0.0
    wall_s: float = 0.0
    outages: int = 0
    admission_waits: int = 0  # vehicles that waited for a start slot
    admission_wait_max_s: float = 0.0
    admission_wait_mean_s: float = 0.0
    admit_rate_min: float = 0.0  # the lowest admission rate used (vehicles/s)
    controller_id: str = ""
    stopped_duplicate: str = ""  # why this member stepped aside (its id in use), or ""
    not_held_states: int = 0  # states of vehicles another member holds (not answered)
    taken_over_requests: int = 0  # of them, the last of a vehicle taken over, taken as its own
    held_at_end: int = 0  # vehicles this member held at the end
    members: list[list[Any]] = field(default_factory=list)  # [s, live members] per change
    membership: dict[str, int] = field(default_factory=dict)  # announcements counted
    proved_by_hello: int = 0  # vehicles proved by the proof they offered (no query)
    late_at_s: list[float] = field(default_factory=list)  # when each late answer went out
    answered_at_s: list[float] = field(default_factory=list)  # when each answer went out
    started_at_unix: float = 0.0  # time.time() at t = 0 of late_at_s and answered_at_s

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def pop_feasible_first(heap: list[tuple[float, int, str]], now: float) -> str:
    """Pop from an EDF heap of (deadline, seq, vehicle): the earliest deadline among the
    requests that can still be on time (deadline >= now); when none can, the earliest overdue
    one. Rule: plain EDF under overload serves the overdue first and makes every answer after
    them late too (the domino effect); an overdue request's vehicle asks again anyway."""
    if heap[0][0] >= now:
        return heapq.heappop(heap)[2]
    overdue = []
    while heap and heap[0][0] < now:
        overdue.append(heapq.heappop(heap))
    item = heapq.heappop(heap) if heap else overdue.pop(0)
    for e in overdue:
        heapq.heappush(heap, e)
    return item[2]


def _vmhwm_mb(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status").read().splitlines():  # noqa: SIM115
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def bind_ocp(ocp: Ocp, proto: Ocp) -> None:
    """Point ``ocp`` (a copy) at ``proto``'s CasADi functions (built once, per thread)."""
    import casadi as ca

    for name, value in vars(proto).items():
        if isinstance(value, ca.Function) or name == "_solvers":
            setattr(ocp, name, value)


def first_trajectory_id(cid: str) -> int:
    """Where a member's Controllers start their trajectory ids (1..65535), from its id: the
    members' ids for one vehicle then differ, so a plan of one (in a vehicle's state, or at
    one start time) is not taken for another's (controller.Controller: a lead over a plan it
    did not send claims nothing). The default id "" starts at 1, as a lone Controller."""
    if not cid:
        return 1
    return int.from_bytes(hashlib.sha256(b"stmpc-tid\0" + cid.encode()).digest()[:4],
                          "big") % 65535 + 1


def set_lead(controller: Controller, lead_ms: int) -> None:
    """Plan from the state predicted ``lead_ms`` ahead (what Controller(lead_ms=) sets)."""
    period = controller.scenario.run.period_ms
    controller.lead_ms = lead_ms
    controller.min_interval = max(1, -(-lead_ms // period))


def _die_with_parent(parent_pid: int, inherited: list[Any]) -> None:
    """A solver process ends with the controller (rules: a worker outlives no parent):
    SIGKILL when its parent dies (Linux ``PR_SET_PDEATHSIG``), gone at once if the parent
    died before that was set, SIGTERM ends it (the parent's handlers, inherited by fork, are
    put back to the default; Ctrl-C is left to the parent, which stops its workers), and the
    pipe ends it inherited that are not its own are closed, so its parent's death is also an
    EOF on its pipe."""
    import signal

    for c in inherited:
        c.close()
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass  # no prctl: the pipe's EOF and the parent check below remain
    if os.getppid() != parent_pid:
        os._exit(0)


def _shard_main(conn: Any, scenario: Scenario, policy: str, solver: str | None,
                fixed_interval: int | None, parent_pid: int = 0,
                inherited: list[Any] | None = None, first_id: int = 1,
                stream_bounds: bool = False) -> None:
    """A solver process: the Controllers of its vehicles, one state at a time (with
    ``stream_bounds``, each answer comes back with its bounds: controller.bounds_log)."""
    if parent_pid:
        _die_with_parent(parent_pid, inherited or [])
    proto = Ocp(scenario, solver)
    controllers: dict[str, tuple[int, Controller]] = {}
    totals: dict[str, list[int]] = {}  # vehicle -> _eq24_figures of its past runs
    retired: dict[str, list[dict[str, Any]]] = {}  # vehicle -> bounds of its past Controllers

    def retire(vid: str, run: int | None, c: Controller) -> None:
        totals[vid] = [a + b for a, b in zip(totals.get(vid, [0] * 4), _eq24_figures(c),
                                             strict=True)]
        retired.setdefault(vid, []).append(c.bound_record(run or 0))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the controller is gone
        if msg[0] == "stop":
            return
        if msg[0] == "bounds":  # at the end: every Controller's bounds, by vehicle
            conn.send({vid: [*retired.get(vid, []), c.bound_record(run or 0)]
                       for vid, (run, c) in controllers.items()}
                      | {vid: b for vid, b in retired.items() if vid not in controllers})
            continue
        _, vid, state, lead, reset = msg
        if reset and vid in controllers:  # regained after another member served it: fresh
            retire(vid, *controllers.pop(vid))
        run, c = controllers.get(vid, (None, None))
        if c is None or (state.run_id and run != state.run_id):
            if c is not None:
                retire(vid, run, c)
            c = Controller(scenario, make_policy(policy, scenario, fixed_interval), solver,
                           lead_ms=lead, ocp=copy.copy(proto), first_trajectory_id=first_id)
            controllers[vid] = (state.run_id, c)
        if lead != c.lead_ms:
            set_lead(c, lead)
        before = c.solves
        try:
            reply = c.on_state(state)
        except Exception as exc:  # noqa: BLE001 - a state we cannot answer is dropped, said
            conn.send((None, None, None, f"{type(exc).__name__}: {exc}", None))
            continue
        rec = (c.records[-1].time_ms, c.records[-1].solve_ms) if c.solves > before else None
        figs = [a + b for a, b in zip(totals.get(vid, [0] * 4), _eq24_figures(c), strict=True)]
        bound = (c.answer_bound_record(state.run_id or 0, reply, state)
                 if stream_bounds and reply is not None else None)
        conn.send((reply, rec, figs, None, bound))


def _eq24_figures(c: Controller) -> list[int]:
    """[violations, checks, voided, unknown leads] of one Controller (one run)."""
    return [c.lyapunov_violations, c.lyapunov_checks, c.promises_voided, c.unknown_leads]


def _retire(f: VehicleFigures, c: Controller, run_id: int | None) -> None:
    """A Controller of this process is done with the vehicle: keep its figures."""
    viol, checks, voided, unknown = _eq24_figures(c)
    f.lyapunov_violations += viol
    f.lyapunov_checks += checks
    f.promises_voided += voided
    f.unknown_leads += unknown
    f.bounds.append(c.bound_record(run_id or 0))


class _Shard:
    """The main process's end of one solver process (used by one worker thread only)."""

    def __init__(self, ctx: Any, scenario: Scenario, opts: FleetOptions,
                 others: list[_Shard] | None = None) -> None:
        self.conn, child = ctx.Pipe()
        # the child closes the ends it inherits and does not use: this pipe's parent end and
        # those of the shards started before it (fork copies them all)
        inherited = [self.conn, *(o.conn for o in others or [])]
        self.proc = ctx.Process(target=_shard_main, args=(child, scenario, opts.policy,
                                                          opts.solver, opts.fixed_interval,
                                                          os.getpid(), inherited,
                                                          first_trajectory_id(
                                                              opts.controller_id),
                                                          opts.bounds_log is not None),
                                daemon=True, name="stmpc-solver")
        self.proc.start()
        child.close()  # the parent's copy of the child's end: EOF reaches the parent too

    def solve(self, vid: str, state: VehicleState, lead: int,
              reset: bool = False) -> tuple[Any, ...]:
        self.conn.send(("state", vid, state, lead, reset))
        return self.conn.recv()

    def bounds(self) -> dict[str, list[dict[str, Any]]]:
        """Every Controller's bounds, by vehicle (at the end; {} if the process is gone)."""
        try:
            self.conn.send(("bounds",))
            return self.conn.recv()
        except (EOFError, OSError):
            return {}

    def close(self) -> None:
        try:
            self.conn.send(("stop",))
        except OSError:
            pass
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.kill()


class _Served:
    """One vehicle being served: its Controller, codec, publisher and token."""

    def __init__(self, vehicle_id: str, controller: Controller | None, codec: Codec, pub: Any,
                 token: Any) -> None:
        self.id = vehicle_id
        self.controller = controller
        self.codec = codec
        self.pub = pub
        self.token = token
        self.lock = threading.Lock()  # the codec (decode in the loop, encode in a worker)
        self.pending: tuple[VehicleState, float, float] | None = None  # state, arrival, due
        self.busy = False
        self.serving: tuple[int, int] | None = None  # (run_id, request_id) being solved
        self.answered: collections.deque[tuple[int, int]] = collections.deque(maxlen=8)
        self.queued = False
        self.present = True
        self.absent_since = 0.0
        self.run_id = 0
        self.lead = 0
        self.shard = 0
        self.ctrl_run = 0  # the run its Controller serves (thread mode)
        self.figures = VehicleFigures(vehicle_id)
        self.built_at = 0.0
        self.last_state_at = -1e18  # monotonic s of its last state this member took
        self.reset = False  # its Controller starts afresh on the next solve
        self.lost = False  # states came that another member held: it may have served them


def run_fleet_controller(scenario: Scenario, transport: TransportOptions, opts: FleetOptions,
                         stop: threading.Event | None = None,
                         ready: threading.Event | None = None) -> FleetReport:
    import zenoh

    stop = stop or threading.Event()
    cid = validate_controller_id(opts.controller_id)
    try:  # the fleet key, or this member's own key file (protocol.keyring)
        ring = (None if opts.unsigned or not opts.key_path
                else load_controller_keyring(opts.key_path, cid))
    except LocalProtocolError as exc:
        raise CliError(str(exc)) from None
    if ring is None and not opts.unsigned:
        raise SystemExit("stmpc: controller --fleet: a key is required (--key FILE)")
    limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
    attester = None if ring is None else Attester(None, cid, seed=ring.attest_seed(cid))
    timeouts = LinkTimeouts(opts.link_rtt_s, opts.lease_s)
    incarnation = new_incarnation()
    view = None if ring is None else Membership(ring.member_keys, timeouts, self_id=cid,
                                                      self_standby=opts.standby,
                                                      self_incarnation=incarnation)
    print(timeouts.describe(f"controller --fleet {cid or '-'}"), file=sys.stderr, flush=True)
    if view is not None and cid:
        # Rule: a member's plans carry a reserve past the next trigger that covers a
        # failover (bus.timeouts.failover_bound_s): a vehicle whose holder dies while it
        # waits runs on it, not dry. The lone default controller ("") keeps the scenario's.
        period_wall_s = scenario.run.period_ms / 1000 * opts.time_scale
        need = math.ceil(timeouts.failover_bound_s / period_wall_s - 1e-9)
        if need > scenario.trigger.reserve_samples:
            scenario = replace(scenario, trigger=replace(scenario.trigger,
                                                         reserve_samples=need))
        print(f"fleet: plans carry {scenario.trigger.reserve_samples} samples past the next "
              f"trigger (a failover takes up to {timeouts.failover_bound_s:.2f} s)",
              file=sys.stderr, flush=True)
    BLOCK = zenoh.CongestionControl.BLOCK  # attestations are reliable, as the node's are
    period = scenario.run.period_ms
    workers = opts.workers or os.cpu_count() or 1
    report = FleetReport(workers=workers, controller_id=cid)
    served: dict[str, _Served] = {}
    events: queue.Queue[tuple[str, str, Any, float]] = queue.Queue()
    # one EDF heap per worker: a vehicle is served by one worker (its shard), so its
    # Controller lives in one thread's (or one process's) hands
    heaps: list[list[tuple[float, int, str]]] = [[] for _ in range(workers)]
    cv = threading.Condition()
    shards: list[_Shard] = []
    if opts.processes:  # started before the Zenoh session exists (fork)
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        for _ in range(workers):
            shards.append(_Shard(ctx, scenario, opts, list(shards)))
    bounds_log = BoundsLog(opts.bounds_log) if opts.bounds_log else None  # (after the fork)
    admitted = [0]
    service = {"ewma_s": SERVICE_PRIOR_S}
    npending = [0]  # vehicles with a request waiting (under cv)
    seq = [0]
    closing = [False]
    t_start = time.monotonic()
    report.started_at_unix = time.time()
    cpu0 = time.process_time()

    def vid_of(key: Any) -> str:
        return str(key).split("/")[1]

    def on_state(sample: Any) -> None:
        events.put(("state", vid_of(sample.key_expr), sample.payload.to_bytes(),
                    time.monotonic()))

    def on_status(sample: Any) -> None:
        events.put(("status", vid_of(sample.key_expr), sample.payload.to_bytes(), 0.0))

    def on_alive(sample: Any) -> None:
        events.put(("alive", vid_of(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, 0.0))

    # ids announced by a token, not proved yet: id -> [sweeps that missed it, when it came]
    unverified: collections.OrderedDict[str, list[float]] = collections.OrderedDict()
    # the one whois sweep; the first goes out at start, for the vehicles already waiting
    sweep: dict[str, Any] = {"open": False, "at": -math.inf, "due": time.monotonic(),
                             "first": True, "budget": 0}

    def sweep_now(now: float) -> None:
        """One whois query for every unproved id at once (module rules)."""
        sweep.update(open=True, at=now, due=math.inf, budget=2 * len(unverified) + 1024)
        sweep_whois(session, lambda vid, frame: events.put(("whois", vid, frame, 0.0)),
                    lambda: events.put(("whois_done", "", None, 0.0)),
                    timeout_s=timeouts.whois_s)

    def want_sweep(now: float, soon: bool) -> None:
        """A sweep is wanted: at once on a new id (SWEEP_MIN_S apart), else SWEEP_EVERY_S."""
        gap = SWEEP_MIN_S if soon else SWEEP_EVERY_S
        sweep["due"] = min(sweep["due"], max(now, sweep["at"] + gap))

    def deadline(state: VehicleState, arrival: float, lead_ms: int) -> float:
        start_ms = -(-(state.time_ms + lead_ms) // period) * period
        return arrival + (start_ms - state.time_ms) / 1000.0 * opts.time_scale

    def worker(index: int) -> None:
        heap = heaps[index]
        while True:
            with cv:
                while not heap and not closing[0]:
                    cv.wait()
                if not heap:
                    return
                vid = _pop(heap)
                s = served.get(vid)
                if s is None or s.pending is None or s.busy:
                    if s is not None:
                        s.queued = False
                    continue
                state, _arrival, due = s.pending
                s.pending = None
                npending[0] -= 1
                s.serving = (state.run_id, state.request_id)
                s.queued = False
                s.busy = True
            try:
                _serve(s, state, due)
            except Exception as exc:  # noqa: BLE001 - one vehicle's failure is said, not fatal
                n = s.figures.refused.get("solve_error", 0) + 1
                s.figures.refused["solve_error"] = n
                if n == 1 or n % 100 == 0:
                    print(f"fleet: {s.id}: no answer, the solve failed ({n} so far): "
                          f"{type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
            finally:
                with cv:
                    if s.serving is not None:
                        s.answered.append(s.serving)
                    s.serving = None
                    s.busy = False
                    if s.pending is not None and not s.queued:
                        _push(s)

    def _pop(heap: list[tuple[float, int, str]]) -> str:  # under cv
        return pop_feasible_first(heap, time.monotonic())

    def _push(s: _Served) -> None:  # under cv
        assert s.pending is not None
        seq[0] += 1
        heapq.heappush(heaps[s.shard], (s.pending[2], seq[0], s.id))
        s.queued = True
        # vehicles with a request waiting
        report.max_queue = max(report.max_queue, npending[0])
        cv.notify_all()

    def _solve(s: _Served, state: VehicleState) -> tuple[Any, Any, Any]:
        """(reply or None, (time_ms, solve_ms) of a solve or None, (the answer's bounds,
        the eq. 24 figures) for the bounds log or None), here or in the shard."""
        reset, s.reset = s.reset, False
        if shards:
            reply, rec, figs, err, bound = shards[s.shard].solve(s.id, state, s.lead, reset)
            if err is not None:
                n = s.figures.refused.get("solve_error", 0) + 1
                s.figures.refused["solve_error"] = n
                if n == 1 or n % 100 == 0:  # said, not silently dropped
                    print(f"fleet: {s.id}: no answer, the solve failed ({n} so far): {err}",
                          file=sys.stderr, flush=True)
            if figs is not None:
                (s.figures.lyapunov_violations, s.figures.lyapunov_checks,
                 s.figures.promises_voided, s.figures.unknown_leads) = figs
            return reply, rec, None if bound is None else (bound, figs)
        if reset and s.controller is not None:
            _retire(s.figures, s.controller, s.ctrl_run)
            s.controller = new_controller(s.lead)
        if s.controller is None or (state.run_id and s.ctrl_run != state.run_id):
            if s.controller is not None and s.ctrl_run and not reset:  # a new run: fresh
                _retire(s.figures, s.controller, s.ctrl_run)
                s.controller = new_controller(s.lead)
            s.ctrl_run = state.run_id
        c = s.controller
        assert c is not None
        if c.lead_ms != s.lead:
            set_lead(c, s.lead)
        bind_ocp(c.ocp, protos[s.shard])
        before = c.solves
        reply = c.on_state(state)
        rec = (c.records[-1].time_ms, c.records[-1].solve_ms) if c.solves > before else None
        if bounds_log is None or reply is None:
            return reply, rec, None
        f = s.figures  # the retired Controllers' figures, and this one's so far
        figs = [a + b for a, b in zip([f.lyapunov_violations, f.lyapunov_checks,
                                       f.promises_voided, f.unknown_leads],
                                      _eq24_figures(c), strict=True)]
        return reply, rec, (c.answer_bound_record(s.ctrl_run or 0, reply, state), figs)

    def _serve(s: _Served, state: VehicleState, due: float) -> None:
        t0 = time.monotonic()
        reply, rec, stream = _solve(s, state)
        # the wall time of an answer, for admission (a float store: no lock needed)
        service["ewma_s"] = 0.9 * service["ewma_s"] + 0.1 * (time.monotonic() - t0)
        if reply is None:
            return
        reply = replace(reply, target_system=s.figures.sysid, run_id=state.run_id,
                        request_id=state.request_id)
        with s.lock:
            frame = s.codec.encode(reply)
        if bounds_log is not None and stream is not None:  # on disk before the plan leaves
            if not bounds_log.write(s.id, *stream):
                return  # shutting down: no plan goes out without its bound on disk
        s.pub.put(frame)
        if attester is not None:  # (s.pub: its own key and stream, see serve)
            session.put(f"stmpc/{s.id}/attest", attester.attest(f"stmpc/{s.id}/trajectory",
                                                                 frame), congestion_control=BLOCK)
        s.figures.trajectories_sent += 1
        report.answered_at_s.append(round(time.monotonic() - t_start, 3))
        if s.figures.trajectories_sent == 2:
            print(f"fleet: {s.id} under way (second plan sent)", file=sys.stderr, flush=True)
        if rec is not None:
            s.figures.solves += 1
            s.figures.trigger_times_s.append(rec[0] / 1000)
            s.figures.solve_ms.append(round(rec[1], 3))
        if (opts.lead_ms is not None or state.lead_ms) and time.monotonic() > due:
            s.figures.late += 1
            report.late_at_s.append(round(time.monotonic() - t_start, 3))

    # One Ocp built per worker (CasADi functions are not safe to call from two threads at
    # once: measured, a segfault); each vehicle's Controller holds a shallow copy (its own
    # warm-start state) and is bound to the functions of the worker that solves for it.
    protos = [] if shards else [Ocp(scenario, opts.solver) for _ in range(workers)]

    def new_controller(lead_ms: int) -> Controller | None:
        if shards:
            return None  # built in its shard, on its first state
        policy = make_policy(opts.policy, scenario, opts.fixed_interval)
        return Controller(scenario, policy, opts.solver, lead_ms=lead_ms,
                          ocp=copy.copy(protos[0]), first_trajectory_id=first_trajectory_id(cid))

    ended_runs = 0
    with quiet_session(zenoh_config(transport)) as session:
        session.declare_subscriber("stmpc/*/state", on_state)
        session.declare_subscriber("stmpc/*/status", on_status)
        # Rule: no history on the wildcard (it is a query matching every token: with 10 000
        # keyless tokens its replies held the router for tens of seconds, measured); a
        # vehicle already on the bus is learnt from its signed frames (prove_by_frame)
        session.liveliness().declare_subscriber("stmpc/*/alive/vehicle", on_alive)
        herald: Announcer | None = None  # announced joining until it serves (bus.membership)
        if view is not None:
            subscribe_members(session, view, lambda: events.put(("members", "", None, 0.0)))
            herald = Announcer(session, ring.member_keys, cid, opts.standby,
                               incarnation=incarnation,
                               joining=True)
        threads = [threading.Thread(target=worker, args=(i,), name=f"solve{i}", daemon=True)
                   for i in range(workers)]
        for t in threads:
            t.start()

        def wake_on_stop() -> None:
            stop.wait()
            events.put(("stop", "", None, 0.0))

        threading.Thread(target=wake_on_stop, daemon=True).start()
        if ready is not None:
            ready.set()

        building: set[str] = set()
        admitting: collections.deque[_Served] = collections.deque()  # built, no token yet
        def admit_rate() -> float:
            if opts.admit_rate:
                return opts.admit_rate
            return max(1.0, ADMIT_SHARE * workers / service["ewma_s"])

        bucket = {"tokens": max(1.0, admit_rate() / 8), "at": time.monotonic()}
        waits: list[float] = []  # s between built and admitted, where it waited
        build_q: queue.Queue[str] = queue.Queue()
        spares: list[Controller] = []

        def builder() -> None:
            """Controllers are built here, not in the loop (~30 ms of CasADi each): a vehicle
            is told a controller is there (its token) only once its Controller exists."""
            while not closing[0]:
                try:  # (polls fast only while it has spares to build: none with shards)
                    vid = build_q.get(timeout=0.02 if len(spares) < opts.prebuild
                                      and not shards else 0.5)
                except queue.Empty:
                    if len(spares) < opts.prebuild and not shards:
                        c0 = new_controller(opts.lead_ms or 0)
                        assert c0 is not None
                        spares.append(c0)
                    continue
                c = spares.pop() if spares else new_controller(opts.lead_ms or 0)
                events.put(("built", vid, c, 0.0))

        threading.Thread(target=builder, name="build", daemon=True).start()

        def admit(vid: str) -> None:
            """A vehicle announced itself: check its id, have its Controller built."""
            if vid in building:
                return
            # Rule: another controller's token for this vehicle is no reason to refuse it
            # (a keyless peer declares one in a line of code); which member drives it is
            # the lease's to say, and the vehicle fences (vehicle_sim.lease)
            building.add(vid)
            build_q.put(vid)

        def announced(vid: str) -> None:
            """A token for an id not served: a record, and a whois query (or, unsigned, the
            token admits)."""
            if vid in building or vid in unverified:
                return
            try:
                validate_vehicle_id(vid)
            except ValueError as exc:  # (IdentityError is one)
                report.bad_id_count += 1
                if len(report.bad_ids) < MAX_BAD_IDS:
                    report.bad_ids.append(vid)
                    print(f"stmpc: controller --fleet: {exc}; not served", file=sys.stderr)
                return
            if ring is None:
                admit(vid)
                return
            if len(unverified) >= MAX_UNVERIFIED:
                unverified.popitem(last=False)  # the oldest: it had the longest to answer
                report.unverified_dropped += 1
            now = time.monotonic()
            unverified[vid] = [0, now]
            want_sweep(now, soon=True)

        def whois(vid: str, frame: bytes) -> None:
            """An answer to a sweep: the vehicle is admitted if it verifies. Ids no token
            named are taken from the first sweep only (the vehicles already waiting when
            this member started: no token history is read); every sweep verifies a bounded
            number of answers (a stranger's queryable may answer a sweep without end)."""
            if ring is None or vid in served or vid in building:
                return
            if vid not in unverified and not sweep["first"]:
                return
            if sweep["budget"] <= 0:
                return
            sweep["budget"] -= 1
            try:
                validate_vehicle_id(vid)
            except ValueError:
                return
            uplink = ring.uplink(vid)
            if uplink is None:  # not a vehicle this member may serve: asked no more
                if unverified.pop(vid, None) is not None or sweep["first"]:
                    report.not_in_key_file += 1
                    if report.not_in_key_file <= MAX_BAD_IDS:
                        print(f"controller --fleet: vehicle {vid}: not in this member's key "
                              "file; not served here", file=sys.stderr, flush=True)
                return
            if verify_whois(frame, uplink):
                unverified.pop(vid, None)
                admit(vid)

        def whois_done(now: float) -> None:
            """The sweep is over: the ids it did not prove are swept again later."""
            sweep["open"] = sweep["first"] = False
            for entry in unverified.values():
                if entry[1] > sweep["at"]:
                    continue  # it came after this sweep went out: the next one asks it
                entry[0] += 1
                if entry[0] == 1:
                    report.unverified_ids += 1
            if unverified:
                want_sweep(now, soon=False)

        def serve(vid: str, controller: Controller) -> None:
            """Its Controller is built: publisher, codec, and the token the vehicle waits for."""
            building.discard(vid)
            key = None if ring is None else ring.downlink(vid, cid)
            codec = Codec(system_id=CONTROLLER_SYSID, key=key, clock=time.time,
                          link_id=controller_link_id(cid),
                          require_signed=ring is not None, limits=limits,
                          verify_key=None if ring is None else ring.uplink(vid))
            pub = session.declare_publisher(f"stmpc/{vid}/trajectory", express=True,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            s = _Served(vid, controller, codec, pub, None)
            s.built_at = time.monotonic()
            admitting.append(s)
            s.shard = admitted[0] % workers  # round robin: its worker (and process) for good
            admitted[0] += 1
            old = report.vehicles.get(vid)
            if old is not None:  # forgotten and back: its figures go on
                s.figures = old
            with cv:
                served[vid] = s
            report.vehicles[vid] = s.figures
            pump()
            for frame in proofs.pop(vid, []):  # checked and attested as a served one's now
                events.put(("status", vid, frame, 0.0))
            if vid in early:
                frame, arrival = early.pop(vid)
                events.put(("state", vid, frame, arrival))

        def pump() -> None:
            """Declare the tokens of waiting vehicles as fast as the bucket allows."""
            now = time.monotonic()
            rate = admit_rate()
            report.admit_rate_min = round(min(report.admit_rate_min or rate, rate), 1)
            burst = max(1.0, rate / 8)
            bucket["tokens"] = min(burst, bucket["tokens"] + (now - bucket["at"]) * rate)
            bucket["at"] = now
            if view is not None and announcer is None:
                return  # no vehicle starts before this member can serve it (announced)
            while admitting and bucket["tokens"] >= 1.0:
                s = admitting.popleft()
                if served.get(s.id) is not s:
                    continue  # forgotten meanwhile
                s.token = session.liveliness().declare_token(f"stmpc/{s.id}/alive/controller")
                bucket["tokens"] -= 1.0
                waited = now - s.built_at
                if waited > 0.05:
                    waits.append(waited)

        def forget(s: _Served) -> None:
            with cv:
                served.pop(s.id, None)
                if s.pending is not None:
                    s.pending = None
                    npending[0] -= 1
            heard.pop(s.id, None)
            if s.token is not None:
                s.token.undeclare()
            s.pub.undeclare()
            s.figures.refused = {**s.figures.refused, **s.codec.refused}
            if s.controller is not None:  # (in process mode the shard's figures are kept)
                _retire(s.figures, s.controller, s.ctrl_run)

        def connected() -> bool:
            if transport.mode != "client":
                return True
            return bool(list(session.info.routers_zid()))

        # Membership: this member announces itself once it has had the time to prove the
        # vehicles already on the bus (one whois timeout): a member that vehicles are
        # assigned to can answer them. Until then it serves nobody.
        announce_at = time.monotonic() + (timeouts.whois_s if view is not None else 0.0)
        announcer: Announcer | None = None
        live: frozenset[str] = frozenset()
        held_cache: dict[str, bool] = {}

        def holds(vid: str) -> bool:
            """This member holds vid's lease in its own view (the vehicle decides by its
            own; where they differ, the vehicle refuses the plan: vehicle_sim.lease)."""
            if view is None:
                return True
            h = held_cache.get(vid)
            if h is None:
                h = held_cache[vid] = announcer is not None and assign(vid, live) == cid
            return h

        def taken_over(before: frozenset[str], after: frozenset[str]) -> list[str]:
            """The vehicles whose lease this member takes over because their holder left the
            view (not a join's share), with a state heard from them while another held them:
            the new holder answers the last request it heard at once (vehicle_sim.lease takes
            the answer to an earlier epoch's request that nobody answered), so the failover
            does not wait for the vehicle's own ask (bus.timeouts: failover_bound_s). Only a
            state that may be unanswered: one that came after the old holder's last
            announcement less SERVE_S (it answered what came before, alive); one whose plan
            can no longer start in time is dropped when it is handled."""
            if announcer is None or view is None:
                return []
            took = []
            for v, (_f, arrival, _m) in heard.items():
                prev = assign(v, before)
                if prev is None or prev == cid or prev in after or assign(v, after) != cid:
                    continue  # (no holder before: this member's first view, not a failover)
                last = view.last_heard(prev)
                if last is None or arrival >= last - SERVE_S:
                    took.append(v)
            return took

        viewed = [0.0]  # when the view was last re-read

        def reread(now: float) -> None:
            """Re-read the view of the members (a lease that runs out sends no event): at
            every pass of the loop that reaches the checks, and at least every CHECK_S
            whatever the frames (bus.timeouts: a flood of states must not delay it)."""
            nonlocal live
            viewed[0] = now
            if view is None:
                return
            now_live = view.live(now) if announcer is not None else frozenset()
            if now_live == live:
                return
            took = taken_over(live, now_live)
            live = now_live
            held_cache.clear()
            for v in took:  # answered at once, before the vehicle's own ask comes
                value, arrival, msg = heard.pop(v)
                report.taken_over_requests += 1
                events.put(("heard", v, (value, msg), arrival))
            report.members.append([round(now - t_start, 3), sorted(live)])
            print(f"fleet: members {sorted(live)}", file=sys.stderr, flush=True)

        hello = {"tokens": HELLO_RATE, "at": time.monotonic()}

        early: dict[str, tuple[bytes, float]] = {}  # a state that proved its vehicle
        # per vehicle another member holds: the last state heard from it (frame, arrival,
        # the message if it was decoded), answered if this member takes over (failover)
        heard: dict[str, tuple[bytes, float, Any]] = {}
        proofs: dict[str, list[bytes]] = {}  # the statuses that proved it, and came since

        def prove_by_frame(vid: str, frame: bytes, arrival: float = 0.0) -> None:
            """A status or a state from a vehicle not served: a proof if it verifies with
            the vehicle's uplink key, fresh (a new stream's age window): a vehicle offers its
            whois answer as a status until its first plan; one under way sends states."""
            if ring is None or vid in served:
                return
            if vid in building:  # a status while its Controller is built: kept for serve
                if not arrival and len(proofs.get(vid, ())) < MAX_PROOFS_KEPT:
                    proofs.setdefault(vid, []).append(frame)
                return
            try:
                validate_vehicle_id(vid)
            except ValueError:
                return
            now = time.monotonic()  # a bounded CPU for keyless statuses: HELLO_RATE a second
            hello["tokens"] = min(HELLO_RATE, hello["tokens"] + (now - hello["at"]) * HELLO_RATE)
            hello["at"] = now
            if hello["tokens"] < 1.0:
                return
            hello["tokens"] -= 1.0
            uplink = ring.uplink(vid)
            if uplink is not None and verify_signed(frame, uplink):
                unverified.pop(vid, None)
                report.proved_by_hello += 1
                if arrival:  # a state (a vehicle under way): answered once it is served,
                    early[vid] = (frame, arrival)  # so a member that joins leaves no gap
                else:  # a status: decoded and attested once served, like every later one
                    proofs[vid] = [frame]
                admit(vid)

        last_log = last_check = time.monotonic()
        logged = (0, 0)
        idle_since: float | None = None
        was_connected = True
        while True:
            try:
                kind, vid, value, arrival = events.get(timeout=0.02 if admitting else CHECK_S)
            except queue.Empty:
                kind = "tick"
            now = time.monotonic()
            if kind == "stop":
                break
            if announcer is not None and now - viewed[0] >= CHECK_S:
                reread(now)
            if kind == "built":
                serve(vid, value)
            elif kind == "alive":
                s = served.get(vid)
                if value:
                    if s is None:
                        announced(vid)
                    else:
                        s.present = True
                elif s is not None:
                    s.present, s.absent_since = False, now
                else:
                    unverified.pop(vid, None)  # its token went: nothing left of it
            elif kind == "whois":
                whois(vid, value)
            elif kind == "whois_done":
                whois_done(now)
            elif kind == "members":
                pass  # re-read below

            elif kind in ("state", "status", "heard"):
                s = served.get(vid)
                if s is None:
                    if kind != "heard":
                        prove_by_frame(vid, value, arrival if kind == "state" else 0.0)
                    continue  # not (yet) admitted: its token comes first
                mine = holds(vid)
                msg, late_ok = None, True
                if kind == "heard":  # a state heard while another member held it: now ours
                    value, msg = value
                    kind, late_ok = "state", False
                    if not mine or s.last_state_at >= arrival or (
                            s.pending is not None and s.pending[1] >= arrival):
                        continue  # (a newer state of it came first: that one is answered)
                if kind == "state" and not mine and s.present:
                    # another member's to answer, and it is known to be there: not verified
                    # (K members would each spend a verify on every state of the fleet)
                    report.not_held_states += 1
                    heard[vid] = (value, arrival, None)
                    s.lost = True
                    continue
                if msg is None:
                    try:
                        with s.lock:
                            msg = s.codec.decode(value)
                    except ProtocolError:
                        continue
                if kind == "state" and not mine:
                    # a verified state says it is there better than a token (a session back
                    # from an outage gets no history of the tokens it lost)
                    s.present = True
                    report.not_held_states += 1
                    heard[vid] = (value, arrival, msg)
                    s.lost = True
                    continue  # another member's to answer
                if kind == "state":
                    heard.pop(vid, None)
                # a state by its holder only; a status by every member that verified it (before
                # the first view of the members none holds it, and a verifier wants each)
                if attester is not None and (mine or kind == "status"):  # (carried: attest)
                    session.put(f"stmpc/{vid}/attest", attester.attest(
                        f"stmpc/{vid}/{kind}", value, carry=kind == "status"),
                        congestion_control=BLOCK)  # never dropped: the recorder needs each
                if isinstance(msg, VehicleStatus):
                    if msg.reason == Reason.END and not s.figures.ended:
                        s.figures.ended = True
                        ended_runs += 1
                elif isinstance(msg, VehicleState):
                    s.figures.states += 1
                    # a verified state says it is there better than a token (a session back
                    # from an outage gets no history of the tokens it lost)
                    s.present = True
                    if s.lost:  # (re)gained: what its Controller held is another's
                        s.reset, s.lost = True, False
                    s.last_state_at = now
                    if s.figures.sysid == 0:
                        s.figures.sysid = value[5]  # MAVLink 2 header: the sender's system id
                    with cv:
                        if msg.run_id and msg.run_id != s.run_id:
                            if s.run_id:  # a new run on this id (its solver resets it)
                                s.figures.ended = False
                            s.run_id = msg.run_id
                            s.figures.runs += 1
                        lead = opts.lead_ms if opts.lead_ms is not None else msg.lead_ms
                        ask = (msg.run_id, msg.request_id)
                        if not late_ok and deadline(msg, arrival, lead) <= (
                                now + SERVE_S + timeouts.rtt_s / 2):
                            pass  # taken over too late for its plan to start in time
                        elif msg.request_id and (ask == s.serving or ask in s.answered or (
                                s.pending is not None and ask == (s.pending[0].run_id,
                                                                  s.pending[0].request_id))):
                            s.figures.repeats += 1  # a copy (retries go out twice)
                        elif (msg.reason == Reason.RETRY and s.serving is not None
                                and s.serving[0] == msg.run_id and s.pending is None):
                            # Rule: a retry that comes while this vehicle's answer is being
                            # solved is answered by it (the vehicle takes an answer to any
                            # request of its run); solving it again is load, not recovery.
                            # Should that answer be lost, the vehicle asks again (backoff).
                            s.figures.covered += 1
                        else:
                            if s.pending is not None:
                                s.figures.coalesced += 1  # superseded before it was served
                            else:
                                npending[0] += 1
                            s.pending = (msg, arrival, deadline(msg, arrival, lead))
                            s.lead = lead
                            if not s.busy:  # (queued already: again, under the new deadline;
                                _push(s)    # the older entry finds nothing pending)
            if admitting:
                pump()
            if view is not None:
                if view.duplicate is not None:
                    other, other_joining = view.duplicate
                    view.duplicate = None
                    # Rule (bus.membership): a joining process gives way to a member; of two
                    # alike, the higher incarnation does
                    if not (other_joining and announcer is not None) and (
                            incarnation > other or not other_joining and announcer is None):
                        report.stopped_duplicate = (
                            f"member id {cid or '-'} is in use by another controller process "
                            f"(incarnation {other:016x}, this one {incarnation:016x}); this "
                            "one stops")
                        break
                if announcer is None and now >= announce_at:
                    assert herald is not None
                    herald.join()
                    announcer = herald
                    print(f"fleet: member {cid or '-'} announced"
                          f"{' (standby)' if opts.standby else ''}", file=sys.stderr,
                          flush=True)
                    live = frozenset()  # (re-read now)
                reread(now)
            if (unverified or sweep["first"]) and not sweep["open"] and now >= sweep["due"] \
                    and ring is not None:
                sweep_now(now)
            if kind in ("state", "status") and now - last_check < 0.2:
                continue  # the checks below every 0.2 s, not per frame (O(N) each)
            last_check = now
            for s in list(served.values()):
                if not s.present and now - s.absent_since > opts.forget_after_s and not s.busy:
                    forget(s)
            is_connected = connected()
            if was_connected and not is_connected:
                report.outages += 1
                print("fleet: the router is unreachable; waiting for it", file=sys.stderr,
                      flush=True)
            elif is_connected and not was_connected:
                print("fleet: the router is back", file=sys.stderr, flush=True)
            was_connected = is_connected
            if now - last_log >= 1.0 and admitting:
                print(f"fleet: admission: {len(admitting)} vehicles wait to be admitted "
                      f"({admit_rate():.0f} a second: half what the workers answer)",
                      file=sys.stderr, flush=True)
                last_log = last_log if opts.log_overload else now
            if opts.log_overload and now - last_log >= 1.0:
                figs = list(report.vehicles.values())
                shed = (sum(f.coalesced for f in figs), sum(f.late for f in figs))
                if shed != logged:
                    print(f"fleet: overload: {shed[0] - logged[0]} requests coalesced, "
                          f"{shed[1] - logged[1]} late answers in the last second "
                          f"({sum(1 for s in served.values() if s.present)} vehicles)",
                          file=sys.stderr, flush=True)
                    logged = shed
                last_log = now
            if opts.runs and ended_runs >= opts.runs:
                break
            present = any(s.present for s in served.values())
            if opts.until_idle_s is not None and report.vehicles:
                if present or not is_connected:
                    idle_since = None
                elif idle_since is None:
                    idle_since = now
                elif now - idle_since >= opts.until_idle_s:
                    break
        with cv:
            closing[0] = True
            for h in heaps:
                h.clear()
            cv.notify_all()
        for t in threads:
            t.join(timeout=10.0)
        if herald is not None:
            herald.close()
        report.held_at_end = sum(1 for v in served if holds(v))
        if view is not None:
            report.membership = dict(view.counts)
        report.unverified_waiting = len(unverified)
        report.admission_waits = len(waits)
        report.admission_wait_max_s = round(max(waits, default=0.0), 3)
        report.admission_wait_mean_s = round(sum(waits) / len(waits), 3) if waits else 0.0
        for s in list(served.values()):
            forget(s)
    shard_rss = sum(_vmhwm_mb(sh.proc.pid) for sh in shards)
    for sh in shards:
        for vid, records in sh.bounds().items():
            if vid in report.vehicles:
                report.vehicles[vid].bounds += records
        sh.close()
    if bounds_log is not None:
        bounds_log.close()
    report.wall_s = time.monotonic() - t_start
    # this process and its solver processes (children's CPU counts once they are joined)
    report.cpu_s = time.process_time() - cpu0 + (
        resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
        + resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime if shards else 0.0)
    report.rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 + shard_rss
    figs = list(report.vehicles.values())
    report.totals = {
        "vehicles": len(figs),
        "runs": sum(f.runs for f in figs),
        "ended": sum(1 for f in figs if f.ended),
        "states": sum(f.states for f in figs),
        "solves": sum(f.solves for f in figs),
        "trajectories_sent": sum(f.trajectories_sent for f in figs),
        "coalesced": sum(f.coalesced for f in figs),
        "repeats": sum(f.repeats for f in figs),
        "covered": sum(f.covered for f in figs),
        "late": sum(f.late for f in figs),
        "lyapunov_violations": sum(f.lyapunov_violations for f in figs),
        "lyapunov_checks": sum(f.lyapunov_checks for f in figs),
        "promises_voided": sum(f.promises_voided for f in figs),
        "unknown_leads": sum(f.unknown_leads for f in figs),
    }
    return report


def fleet_main(a: Any) -> int:
    """`stmpc controller --fleet ...` (flags in controller.cli)."""
    from stmpc.bus.cli import refuse_link, scenario_arg, stop_on_signals
    from stmpc.bus.transport import options_from_args

    scenario = scenario_arg(a.scenario)
    refuse_link(a, scenario, "controller --fleet")
    if a.key is None and not a.unsigned:
        print("stmpc: controller: a fleet key is required (--key FILE, or --unsigned)",
              file=sys.stderr)
        return 2
    if a.bounds_log is not None:
        try:
            open(a.bounds_log, "w", encoding="utf-8").close()  # noqa: SIM115 - afresh
        except OSError as exc:
            print(f"stmpc: controller: --bounds-log: {exc.strerror or exc}", file=sys.stderr)
            return 2
    stop = stop_on_signals()
    opts = FleetOptions(policy=a.policy or DEFAULT_FLEET_POLICY, solver=a.solver,
                        fixed_interval=a.fixed_interval,
                        lead_ms=a.lead_ms or None, key_path=a.key, unsigned=a.unsigned,
                        workers=a.workers or 0, runs=a.runs or 0, until_idle_s=a.until_idle,
                        forget_after_s=a.forget_after, time_scale=a.time_scale,
                        prebuild=a.prebuild or 0, processes=not a.threads,
                        admit_rate=a.admit_rate or 0.0, controller_id=a.controller_id,
                        standby=a.standby, link_rtt_s=a.link_rtt_ms / 1000,
                        lease_s=a.lease_timeout, bounds_log=a.bounds_log)
    ready = threading.Event()
    if a.print_ready:  # a starter waits for this line before any vehicle publishes
        threading.Thread(target=lambda: ready.wait() and print(
            json.dumps({"ready": True}), flush=True), daemon=True).start()
    report = run_fleet_controller(scenario, options_from_args(a), opts, stop, ready)
    sys.stdout.write(report.to_json() + "\n")
    if report.stopped_duplicate:
        print(f"stmpc: controller --fleet: {report.stopped_duplicate}", file=sys.stderr)
        return 2
    return 0
