"""One acoustic channel run by real processes over Zenoh, in lockstep simulated time, on
either MAC (``stmpc.bench.tdma_link``, ``stmpc.bench.dtdma_link``):
- the shore, `stmpc channel-master`: the Controllers (and the fixed cycle's schedule);
- the water, `stmpc channel-sim`: the vehicles and the slotted medium (and dtdma's bookings);
- the recorder, `stmpc record`.

The medium decides what the shore hears and when. It sends each frame heard at the shore to the
master on ``emulator/channel/up`` and waits for the master's answer on
``emulator/channel/down``: what the master hears it answers at once, as in process. On dtdma
the master books the vehicle's next grant meanwhile, by asking the medium's bookings over the
same envelopes, and the medium asks the master to sign each answer when it broadcasts it.
Every frame the medium carries, both ways, it also publishes on the vehicle's own key
(``stmpc/<id>/state``, ``.../status``, ``.../trajectory``) at its arrival, and the recorder
records it there. So the recording holds what went over the water.

The envelopes are the emulator's own traffic (the schedule that travels with the downlink
broadcast, out of band), on keys outside ``stmpc/``, so the recording does not count them. They
are not signed: the emulator is a bench on loopback, and the frames inside them are. One that
does not parse is refused and counted (``malformed_envelopes``).

The same two halves run in one process in ``stmpc.bench.channel``, so the two runs agree frame
for frame (tests/test_channel_procs.py).
"""

from __future__ import annotations

import json
import queue
import signal
import struct
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

from stmpc.protocol.errors import RemoteProtocolError

if TYPE_CHECKING:  # (the command line registers these commands without importing CasADi)
    from stmpc.model.scenario import Scenario
    from stmpc.model.tdma import TdmaProfile

__all__ = ["master_main", "run_channel_procs", "sim_main"]

UP, DOWN, END = "emulator/channel/up", "emulator/channel/down", "emulator/channel/end"
ANSWER_TIMEOUT_S = 60.0  # the master's answer to one frame (a solve, on a loaded machine)
_LEN = struct.Struct("<I")


def _block() -> Any:
    """Zenoh's default for data is to drop a sample its queue has no room for; a loaded
    machine then loses frames. The medium's frames and the envelopes wait instead."""
    import zenoh

    return zenoh.CongestionControl.BLOCK


def _pack(head: dict[str, Any], data: bytes = b"") -> bytes:
    """An envelope: its header (JSON: floats round-trip exactly) and a frame."""
    h = json.dumps(head).encode()
    return _LEN.pack(len(h)) + h + data


def _unpack(env: bytes) -> tuple[dict[str, Any], bytes]:
    (n,) = _LEN.unpack_from(env)
    return json.loads(env[_LEN.size:_LEN.size + n]), env[_LEN.size + n:]


class _Link:
    """One side's end of the envelopes: put one, take the next (with a timeout)."""

    def __init__(self, session: Any, send_key: str, recv_key: str) -> None:
        self.inbox: queue.Queue[bytes | None] = queue.Queue()
        session.declare_subscriber(recv_key, lambda s: self.inbox.put(s.payload.to_bytes()))
        self.pub = session.declare_publisher(send_key, express=True,
                                             congestion_control=_block())

    def put(self, head: dict[str, Any], data: bytes = b"") -> None:
        self.pub.put(_pack(head, data))

    def await_peer(self, timeout_s: float) -> None:
        """Wait until the other side subscribes to what this end sends: a put before that
        would be dropped (a liveliness token can be seen before the subscription is)."""
        matched = threading.Event()
        listener = self.pub.declare_matching_listener(
            lambda st: matched.set() if getattr(st, "matching", st) else None)
        try:
            if getattr(self.pub.matching_status, "matching", False):
                matched.set()
            if not matched.wait(timeout_s):
                raise RuntimeError(f"no channel master on the bus within {timeout_s:g} s")
        finally:
            listener.undeclare()

    malformed = 0  # envelopes that did not parse: refused, counted

    def take(self, timeout_s: float | None = None) -> tuple[dict[str, Any], bytes] | None:
        while True:
            try:
                got = self.inbox.get(timeout=timeout_s)
            except queue.Empty:
                raise RuntimeError(f"no answer over the channel within {timeout_s:g} s"
                                   ) from None
            if got is None:
                return None
            try:
                head, data = _unpack(got)
            except (ValueError, struct.error, UnicodeDecodeError):
                head = None
            if isinstance(head, dict) and isinstance(head.get("t"), str):
                return head, data
            self.malformed += 1


class _RemoteBooking:
    """The medium's bookings (``dtdma_link.Booking``), asked over the envelopes while the
    medium waits for the master's answer."""

    def __init__(self, link: _Link) -> None:
        self.link = link

    def _ask(self, what: str, *args: Any) -> Any:
        self.link.put({"t": what, "args": list(args)})
        got = self.link.take(ANSWER_TIMEOUT_S)
        assert got is not None and got[0]["t"] == "booked", got
        return got[0]["value"]

    def grant(self, vehicle: int, due_s: float, part_bytes: int, not_before_s: float,
              max_lead_s: float, sample_s: float) -> float | None:
        return self._ask("grant", vehicle, due_s, part_bytes, not_before_s, max_lead_s,
                         sample_s)

    def poll(self, vehicle: int, at_s: float) -> float:
        return self._ask("poll", vehicle, at_s)


def master_main(scenario: Scenario, policy: str, vehicles: int, profile: TdmaProfile,
                fleet_key: bytes, conf: Any, mac: str = "tdma") -> dict[str, Any]:
    """Serve one channel's shore until the medium says the run is over; its report."""
    from stmpc.bench.dtdma_link import DemandMaster
    from stmpc.bench.tdma_link import TdmaMaster
    from stmpc.bus.transport import quiet_session

    master: Any = (TdmaMaster(scenario, policy, vehicles, profile, fleet_key) if mac == "tdma"
                   else DemandMaster(scenario, policy, vehicles, profile, fleet_key, 0.0))
    with quiet_session(conf) as session:
        link = _Link(session, DOWN, UP)
        session.declare_subscriber(END, lambda s: link.inbox.put(None))
        booking = _RemoteBooking(link)
        committed: list[dict[str, Any]] = [{} for _ in range(vehicles)]
        while (got := link.take()) is not None:
            try:
                _serve(master, mac, link, booking, committed, *got)
            except (KeyError, IndexError, TypeError, ValueError, RemoteProtocolError):
                link.malformed += 1  # an envelope that is not the medium's: refused, counted
    unreserved = master.unreserved if mac == "tdma" else master.unreserved[0]
    return {"unreserved": unreserved, "refused": getattr(master, "refused", 0),
            "malformed_envelopes": link.malformed,
            "snapped": sum(c.policy.snapped for c in master.controllers),
            "vehicles": [{"lyapunov_checks": c.lyapunov_checks,
                          "lyapunov_violations": c.lyapunov_violations,
                          "bounds": [c.bound_record(c_run)], "committed": mine}
                         for c, c_run, mine in zip(master.controllers, master.run_ids,
                                                   committed, strict=True)]}


def _commit(master: Any, committed: list[dict[str, Any]], owner: int, tid: int | None) -> None:
    """Keep the states a plan just sent is certified on (``Controller.committed_states``),
    for the plan-desync check across processes (``stmpc.simulate.plan_desync`` in one)."""
    states = None if tid is None else master.controllers[owner].committed_states(tid)
    if states is not None:
        committed[owner][str(tid)] = states.tolist()


def _serve(master: Any, mac: str, link: _Link, booking: _RemoteBooking,
           committed: list[dict[str, Any]], head: dict[str, Any], frame: bytes) -> None:
    """One envelope from the medium: a frame heard (answered), or an answer to sign."""
    if head["t"] == "hear" and mac == "tdma":
        owner = int(head["owner"])
        h = master.hear(owner, frame, int(head["next_slot"]))
        _commit(master, committed, owner, h.trajectory_id if h.answer else None)
        link.put({"t": "heard", "seq": head["seq"], "slot": h.slot, "tid": h.trajectory_id,
                  "lead": h.lead_ms}, h.answer or b"")
    elif head["t"] == "hear":
        owner = int(head["owner"])
        master.epoch = float(head["epoch"])
        placed = master.hear(owner, frame, float(head["arrival"]), booking)
        _commit(master, committed, owner,
                None if placed is None else master.answers[placed[0]].trajectory_id)
        link.put({"t": "heard", "seq": head["seq"], "placed": placed})
    elif head["t"] == "sign":
        master.epoch = float(head["epoch"])
        link.put({"t": "signed", "seq": head["seq"]},
                 master.sign(int(head["owner"]), int(head["ref"]), float(head["t_s"])))
    else:
        raise ValueError(head["t"])


def sim_main(scenario: Scenario, seeds: list[int], profile: TdmaProfile, fleet_key: bytes,
             conf: Any, mac: str = "tdma", wait_s: float = 60.0,
             hold: Any = None) -> dict[str, Any]:
    """Run the vehicles over the slotted medium, the master heard over Zenoh; the report.

    ``hold`` (an Event): print the report, then keep the session open until it is set. Zenoh's
    close may drop what the session has not sent yet, so whoever records the run stops this
    process only once the recording holds every frame published (``published_bytes``)."""
    from stmpc.bench.dtdma_link import DemandMedium
    from stmpc.bench.tdma_link import Heard, TdmaMedium
    from stmpc.bus.transport import quiet_session
    from stmpc.protocol import Mode
    from stmpc.vehicle_sim.runner import deviation_record

    epoch = time.time()  # dtdma's signing stamps: this epoch plus simulated time, both sides
    medium: Any = (TdmaMedium(scenario, seeds, profile, fleet_key) if mac == "tdma"
                   else DemandMedium(scenario, seeds, profile, fleet_key, epoch))
    seq = [0]
    with quiet_session(conf) as session:
        link = _Link(session, UP, DOWN)
        pubs = {(i, k): session.declare_publisher(f"stmpc/auv{i + 1}/{k}", express=True,
                                                  congestion_control=_block())
                for i in range(len(seeds)) for k in ("state", "status", "trajectory")}
        # listening now: a recorder started after this line connects at once, and so hears
        # the first frame (one that connected before would be retrying in the background)
        print(json.dumps({"ready": True}), flush=True)
        link.await_peer(wait_s)

        def ask(head: dict[str, Any], frame: bytes = b"") -> tuple[dict[str, Any], bytes]:
            """Send one request and wait for its answer, serving the master's questions about
            the bookings meanwhile (dtdma: the master grants through the medium's bookings)."""
            seq[0] += 1
            link.put({**head, "seq": seq[0]}, frame)
            while True:  # (a stale answer cannot come: one request in flight at a time)
                got = link.take(ANSWER_TIMEOUT_S)
                assert got is not None
                if got[0]["t"] in ("grant", "poll"):
                    value = getattr(medium.channel, got[0]["t"])(*got[0]["args"])
                    link.put({"t": "booked", "value": value})
                elif got[0].get("seq") == seq[0]:
                    return got

        published = [0] * len(seeds)

        def carried(i: int, kind: str, frame: bytes) -> None:
            pubs[(i, kind)].put(frame)  # what the water carried, for the recorder
            published[i] += len(frame)

        plans: list[list[Any]] = [[] for _ in seeds]  # per vehicle: [id, nominal] taken

        def accepted(i: int, traj: Any) -> None:
            nominal = medium.vehicles[i].nominal
            if traj.count and nominal is not None:
                plans[i].append([traj.trajectory_id, nominal.tolist()])

        if mac == "tdma":
            def hear(owner: int, frame: bytes, next_slot: int) -> Heard:
                h, answer = ask({"t": "hear", "owner": owner, "next_slot": next_slot}, frame)
                return Heard(answer or None, h["slot"], h["tid"], h["lead"])

            medium.run(hear, accepted, carried)
        else:
            def hear_d(owner: int, frame: bytes, arrival: float) -> tuple[int, int] | None:
                h, _ = ask({"t": "hear", "owner": owner, "arrival": arrival, "epoch": epoch},
                           frame)
                return None if h["placed"] is None else (h["placed"][0], h["placed"][1])

            def sign(owner: int, ref: int, t_s: float) -> bytes:
                return ask({"t": "sign", "owner": owner, "ref": ref, "t_s": t_s,
                            "epoch": epoch})[1]

            medium.run(hear_d, sign, accepted, carried)
        session.put(END, b"", congestion_control=_block())
        runs = []
        for v in medium.vehicles:
            first = next((t[0] for t in v.transitions if t[2] == Mode.MPC), None)
            runs.append({"in_terminal_set": bool(scenario.in_terminal_set(
                v.history.states[v.k])), "late": v.late, "dry_samples": v.dry_samples,
                "first_plan_sample": first, "deviations": deviation_record(v)})
        for r, taken in zip(runs, plans, strict=True):
            r["plans"] = taken
        out = {"runs": runs, **medium.figures(), "published_bytes": published,
               "malformed_envelopes": link.malformed}
        if hold is not None:
            print(json.dumps(out), flush=True)
            hold.wait()
    return out


def run_channel_procs(scenario: Scenario, policy: str, seeds: list[int],
                      profile: TdmaProfile, mac: str = "tdma") -> dict[str, Any]:
    """:func:`stmpc.bench.channel.run_shared_channel` (``mac`` tdma) or
    :func:`~stmpc.bench.channel.run_demand_channel` (dtdma) with the shore, the water and a
    recorder as three processes over Zenoh on loopback: the same figures, and per vehicle the
    bytes of the frames the water published (``published_bytes``: a broadcast's parts as the
    signed frames each vehicle rebuilds) beside what the recording holds
    (``recorded_bytes``)."""
    from stmpc.demo import Child, _await_ready, _finish, free_port, private_work_dir, spawn_node
    from stmpc.logs.reader import read_recording
    from stmpc.protocol import generate_key
    from stmpc.simulate import check_reported

    children: list[Child] = []
    with private_work_dir("stmpc-channel-") as work:
        key = work / "fleet.key"
        generate_key(key)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        common = ["--scenario", scenario.name, "--preset", profile.name, "--key", str(key),
                  "--mac", mac]
        mcap = work / "channel.mcap"
        try:
            sim = spawn_node("channel-sim", ["channel-sim", *common, "--seeds",
                                             ",".join(map(str, seeds)), "--listen", endpoint,
                                             "--hold"],
                             work, registry=children)
            _await_ready(sim, 60.0)
            rec = spawn_node("recorder", ["record", "--connect", endpoint, "--out", str(mcap),
                                          "--scenario", scenario.name, "--print-ready",
                                          "--max-unflushed-s", "0.1"],
                             work, registry=children)
            _await_ready(rec, 60.0, watch=(sim,))
            master = spawn_node("channel-master", ["channel-master", *common, "--policy",
                                                   policy, "--vehicles", str(len(seeds)),
                                                   "--connect", endpoint],
                                work, registry=children)
            s = _line(sim, 600.0)  # its report; it holds its session open meanwhile
            m = _finish(master, 60.0)
            # stop the water only once the recording holds every frame it published (or
            # after 60 s, and the figures say so)
            _await_recorded(mcap, sum(s["published_bytes"]), 60.0)
            for child in (sim, rec):
                child.proc.send_signal(signal.SIGINT)
                _finish(child, 60.0)
        finally:
            for ch in children:
                if ch.proc.poll() is None:
                    ch.proc.kill()
                    ch.proc.wait()
        recording = read_recording(mcap)
    recorded = [0] * len(seeds)
    for f in recording.frames:
        recorded[int(f.key.split("/")[1][3:]) - 1] += len(f.data)
    runs = []
    for r, c in zip(s["runs"], m["vehicles"], strict=True):
        checks = check_reported(scenario, r["deviations"], c["bounds"])
        runs.append({k: r[k] for k in ("in_terminal_set", "late", "dry_samples",
                                       "first_plan_sample")}
                    | {"plan_desyncs": _desyncs(r["plans"], c["committed"]),
                       "bound_checks": checks["bound_checks"],
                       "bound_exceedances": checks["bound_exceedances"],
                       "eq24_checks": c["lyapunov_checks"],
                       "eq24_violations": c["lyapunov_violations"]})
    out = {"runs": runs, **{k: v for k, v in s.items() if k != "runs"},
           "recorded_bytes": recorded, "unreserved": m["unreserved"], "snapped": m["snapped"]}
    if mac == "dtdma":
        out["refused"] += m["refused"]
    out["malformed_envelopes"] += m["malformed_envelopes"]
    return out


def _desyncs(plans: list[list[Any]], committed: dict[str, Any]) -> int:
    """Plans the vehicle took whose nominal differs from the states the controller certified
    them on (by more than 1e-9): ``stmpc.simulate.plan_desync``, across the two reports."""
    from stmpc.simulate import nominals_apart

    return sum(int(nominals_apart(nominal, committed[str(tid)]) > 1e-9)
               for tid, nominal in plans if str(tid) in committed)


def _await_recorded(mcap: Any, nbytes: int, timeout_s: float) -> None:
    """Wait until the recording being written holds ``nbytes`` of frames (the recorder puts
    what it holds on disk every 0.1 s), or ``timeout_s``."""
    from stmpc.logs.reader import RecordingError, read_recording

    deadline = time.monotonic() + timeout_s
    tick = threading.Event()  # (never set: its wait is the poll's bounded pause)
    while time.monotonic() < deadline:
        try:
            if read_recording(mcap).bytes() >= nbytes:
                return
        except (RecordingError, OSError):
            pass  # (a file still being written may not read yet)
        tick.wait(0.05)


def _line(child: Any, timeout_s: float) -> dict[str, Any]:
    """The child's next stdout line, as JSON (it keeps running)."""
    import select

    from stmpc.demo import DemoFailed

    readable, _, _ = select.select([child.proc.stdout], [], [], timeout_s)
    line = child.proc.stdout.readline() if readable else ""
    if not line:
        code = child.proc.poll()
        raise DemoFailed(child.name, -1 if code is None else code,
                         ("" if readable else f"(no report within {timeout_s} s)\n")
                         + child.stderr())
    return json.loads(line)


def add_channel_parsers(sub: Any) -> None:
    from stmpc.bus.args import positive_int
    from stmpc.bus.cli import fleet_key_file
    from stmpc.bus.transport import add_transport_flags
    from stmpc.controller.cli import policy_name

    for name, helptext, listens in (
            ("channel-master", "the shore of one emulated acoustic channel (bench channel "
                               "--processes)", False),
            ("channel-sim", "the vehicles and the medium of one emulated acoustic channel "
                            "(bench channel --processes)", True)):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--scenario", default="seed", help="a scenario name or file")
        p.add_argument("--preset", required=True, help="a TDMA preset (model.tdma)")
        p.add_argument("--key", required=True, metavar="FILE", type=fleet_key_file,
                       help="the fleet key")
        p.add_argument("--mac", default="tdma", choices=("tdma", "dtdma"),
                       help="tdma: fixed cycles; dtdma: demand-assigned (model.dtdma)")
        if name == "channel-master":
            p.add_argument("--policy", default="tube", type=policy_name,
                           help="the trigger rule")
            p.add_argument("--vehicles", type=positive_int, required=True,
                           help="the vehicles on the channel (channel-sim's --seeds)")
        else:
            p.add_argument("--seeds", required=True, metavar="S,S,...",
                           help="one vehicle per seed, in order")
            p.add_argument("--hold", action="store_true",
                           help="print the report, then stay (session open) until SIGINT or "
                                "SIGTERM: a recorder gets the last frames")
        add_transport_flags(p, listens=listens)
        p.set_defaults(func=_cmd)


def _cmd(a: Any) -> int:
    from stmpc.bus.args import CliError
    from stmpc.bus.cli import scenario_arg
    from stmpc.bus.transport import options_from_args, zenoh_config
    from stmpc.model.tdma import PRESETS
    from stmpc.protocol import load_key

    if a.preset not in PRESETS:
        raise CliError(f"--preset: unknown TDMA preset {a.preset!r} (known: "
                       f"{', '.join(PRESETS)})")
    scenario = scenario_arg(a.scenario)
    key = load_key(a.key)
    conf = zenoh_config(options_from_args(a))
    try:
        if a.command == "channel-master":
            out = master_main(scenario, a.policy, a.vehicles, PRESETS[a.preset], key, conf,
                              a.mac)
        else:
            try:
                seeds = [int(s) for s in a.seeds.split(",")]
            except ValueError:
                seeds = []
            if not seeds or min(seeds) < 0:
                raise CliError(f"--seeds: not a list of integers >= 0: {a.seeds!r}")
            hold = None
            if a.hold:
                from stmpc.bus.cli import stop_on_signals

                hold = stop_on_signals()
            out = sim_main(scenario, seeds, PRESETS[a.preset], key, conf, a.mac, hold=hold)
            if hold is not None:
                return 0  # (the report is out)
    except RuntimeError as exc:  # the other side never came, or stopped answering
        print(f"stmpc: {a.command}: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(out), flush=True)
    return 0

