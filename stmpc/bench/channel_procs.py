"""One TDMA channel run by real processes over Zenoh, in lockstep simulated time:
- the shore, `stmpc channel-master`: the Controllers and the schedule (``TdmaMaster``);
- the water, `stmpc channel-sim`: the vehicles and the slotted medium (``TdmaMedium``);
- the recorder, `stmpc record`.

The medium decides what the shore hears and when. It sends each frame heard at the shore to the
master on ``emulator/channel/up`` and waits for the master's answer on
``emulator/channel/down``: what the master hears it answers at once, as in process. Every
frame the medium carries, both ways, it also publishes on the vehicle's own key
(``stmpc/<id>/state``, ``.../status``, ``.../trajectory``) at its arrival, and the recorder
records it there. So the recording holds what went over the water.

The envelopes carry a sequence number, the slot clock, the reservation and the lead. They are
the schedule that travels with the downlink broadcast, out of band (``stmpc.bench.tdma_link``),
on keys outside ``stmpc/``, so the recording does not count them.

The same two halves run in one process in :func:`stmpc.bench.channel.run_shared_channel`, so
the two runs agree frame for frame (tests/test_channel_procs.py).
"""

from __future__ import annotations

import json
import queue
import signal
import struct
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # (the command line registers these commands without importing CasADi)
    from stmpc.model.scenario import Scenario
    from stmpc.model.tdma import TdmaProfile

__all__ = ["master_main", "run_shared_channel_procs", "sim_main"]

UP, DOWN, END = "emulator/channel/up", "emulator/channel/down", "emulator/channel/end"
MASTER_ALIVE = "emulator/channel/alive/master"
_UP = struct.Struct("<IHi")  # seq, owner, next slot; then the frame
_DOWN = struct.Struct("<IiHi")  # seq, reserved slot (-1: none), trajectory id, lead (-1); frame
ANSWER_TIMEOUT_S = 60.0  # the master's answer to one frame (a solve, on a loaded machine)


def master_main(scenario: Scenario, policy: str, vehicles: int, profile: TdmaProfile,
                fleet_key: bytes, conf: Any) -> dict[str, Any]:
    """Serve one channel's shore until the medium says the run is over; its report."""
    from stmpc.bench.tdma_link import TdmaMaster
    from stmpc.bus.transport import quiet_session

    master = TdmaMaster(scenario, policy, vehicles, profile, fleet_key)
    inbox: queue.Queue[bytes | None] = queue.Queue()
    with quiet_session(conf) as session:
        session.declare_subscriber(UP, lambda s: inbox.put(s.payload.to_bytes()))
        session.declare_subscriber(END, lambda s: inbox.put(None))
        down = session.declare_publisher(DOWN, express=True)
        token = session.liveliness().declare_token(MASTER_ALIVE)  # after the subscribers
        while True:
            got = inbox.get()
            if got is None:
                break
            seq, owner, next_slot = _UP.unpack_from(got)
            h = master.hear(owner, got[_UP.size:], next_slot)
            down.put(_DOWN.pack(seq, -1 if h.slot is None else h.slot, h.trajectory_id,
                                -1 if h.lead_ms is None else h.lead_ms) + (h.answer or b""))
        token.undeclare()
    return {"unreserved": master.unreserved,
            "snapped": sum(c.policy.snapped for c in master.controllers),
            "vehicles": [{"lyapunov_checks": c.lyapunov_checks,
                          "lyapunov_violations": c.lyapunov_violations,
                          "bounds": [c.bound_record(c_run)]}
                         for c, c_run in zip(master.controllers, master.run_ids, strict=True)]}


def sim_main(scenario: Scenario, seeds: list[int], profile: TdmaProfile, fleet_key: bytes,
             conf: Any, wait_s: float = 60.0) -> dict[str, Any]:
    """Run the vehicles over the slotted medium, the master heard over Zenoh; the report."""
    from stmpc.bench.tdma_link import Heard, TdmaMedium
    from stmpc.bus.transport import quiet_session
    from stmpc.vehicle_sim.runner import deviation_record

    medium = TdmaMedium(scenario, seeds, profile, fleet_key)
    answers: queue.Queue[bytes] = queue.Queue()
    seq = [0]
    with quiet_session(conf) as session:
        session.declare_subscriber(DOWN, lambda s: answers.put(s.payload.to_bytes()))
        up = session.declare_publisher(UP, express=True)
        pubs = {(i, k): session.declare_publisher(f"stmpc/auv{i + 1}/{k}", express=True)
                for i in range(len(seeds)) for k in ("state", "status", "trajectory")}
        deadline = time.monotonic() + wait_s
        while not any(r.ok is not None for r in session.liveliness().get(MASTER_ALIVE,
                                                                         timeout=1.0)):
            if time.monotonic() > deadline:
                raise RuntimeError(f"no channel master on the bus within {wait_s:g} s")

        def hear(owner: int, frame: bytes, next_slot: int) -> Heard:
            seq[0] += 1
            up.put(_UP.pack(seq[0], owner, next_slot) + frame)
            while True:  # (a stale answer cannot come: one frame in flight at a time)
                try:
                    got = answers.get(timeout=ANSWER_TIMEOUT_S)
                except queue.Empty:
                    raise RuntimeError(f"the channel master did not answer frame {seq[0]} "
                                       f"within {ANSWER_TIMEOUT_S:g} s") from None
                s, slot, tid, lead = _DOWN.unpack_from(got)
                if s == seq[0]:
                    break
            return Heard(got[_DOWN.size:] or None, None if slot < 0 else slot, tid,
                         None if lead < 0 else lead)

        medium.run(hear, carried=lambda i, kind, frame: pubs[(i, kind)].put(frame))
        session.put(END, b"")
    from stmpc.protocol import Mode

    runs = []
    for v in medium.vehicles:
        first = next((t[0] for t in v.transitions if t[2] == Mode.MPC), None)
        runs.append({"in_terminal_set": bool(scenario.in_terminal_set(v.history.states[v.k])),
                     "late": v.late, "dry_samples": v.dry_samples, "first_plan_sample": first,
                     "deviations": deviation_record(v)})
    return {"runs": runs, **medium.figures()}


def run_shared_channel_procs(scenario: Scenario, policy: str, seeds: list[int],
                             profile: TdmaProfile) -> dict[str, Any]:
    """:func:`stmpc.bench.channel.run_shared_channel` with the shore, the water and a
    recorder as three processes over Zenoh on loopback; the same figures, and the recording's
    bytes per vehicle (``recorded_bytes``) beside the medium's."""
    from stmpc.demo import (Child, DemoFailed, _await_ready, free_port, private_work_dir,
                            spawn_node)
    from stmpc.logs.reader import read_recording
    from stmpc.protocol import generate_key
    from stmpc.simulate import check_reported

    children: list[Child] = []
    with private_work_dir("stmpc-channel-") as work:
        key = work / "fleet.key"
        generate_key(key)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        common = ["--scenario", scenario.name, "--preset", profile.name, "--key", str(key)]
        mcap = work / "channel.mcap"
        try:
            sim = spawn_node("channel-sim", ["channel-sim", *common, "--seeds",
                                             ",".join(map(str, seeds)), "--listen", endpoint],
                             work, registry=children)
            rec = spawn_node("recorder", ["record", "--connect", endpoint, "--out", str(mcap),
                                          "--scenario", scenario.name, "--print-ready"],
                             work, registry=children)
            _await_ready(rec, 60.0, watch=(sim,))
            master = spawn_node("channel-master", ["channel-master", *common, "--policy",
                                                   policy, "--vehicles", str(len(seeds)),
                                                   "--connect", endpoint],
                                work, registry=children)
            s = _report(sim, 600.0)
            m = _report(master, 60.0)
            rec.proc.send_signal(signal.SIGINT)
            _report(rec, 60.0)
        except DemoFailed:
            raise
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
                    | {"bound_checks": checks["bound_checks"],
                       "bound_exceedances": checks["bound_exceedances"],
                       "eq24_checks": c["lyapunov_checks"],
                       "eq24_violations": c["lyapunov_violations"]})
    return {"runs": runs, **{k: v for k, v in s.items() if k != "runs"},
            "recorded_bytes": recorded, "unreserved": m["unreserved"], "snapped": m["snapped"]}


def _report(child: Any, timeout_s: float) -> dict[str, Any]:
    from stmpc.demo import _finish

    return _finish(child, timeout_s)


def add_channel_parsers(sub: Any) -> None:
    from stmpc.bus.args import positive_int
    from stmpc.bus.cli import fleet_key_file
    from stmpc.bus.transport import add_transport_flags

    for name, helptext, listens in (
            ("channel-master", "the shore of one emulated TDMA channel (bench channel "
                               "--processes)", False),
            ("channel-sim", "the vehicles and the medium of one emulated TDMA channel "
                            "(bench channel --processes)", True)):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--scenario", default="seed", help="a scenario name or file")
        p.add_argument("--preset", required=True, help="a TDMA preset (model.tdma)")
        p.add_argument("--key", required=True, metavar="FILE", type=fleet_key_file,
                       help="the fleet key")
        if name == "channel-master":
            p.add_argument("--policy", default="tube", help="the trigger rule")
            p.add_argument("--vehicles", type=positive_int, required=True,
                           help="the vehicles on the channel (channel-sim's --seeds)")
        else:
            p.add_argument("--seeds", required=True, metavar="S,S,...",
                           help="one vehicle per seed, in order")
        add_transport_flags(p, listens=listens)
        p.set_defaults(func=_cmd)


def _cmd(a: Any) -> int:
    from stmpc.bus.args import CliError
    from stmpc.bus.cli import scenario_arg
    from stmpc.bus.transport import options_from_args, zenoh_config
    from stmpc.controller.cli import policy_name
    from stmpc.model.tdma import PRESETS
    from stmpc.protocol import load_key

    if a.preset not in PRESETS:
        raise CliError(f"--preset: unknown TDMA preset {a.preset!r} (known: "
                       f"{', '.join(PRESETS)})")
    scenario = scenario_arg(a.scenario)
    key = load_key(a.key)
    conf = zenoh_config(options_from_args(a))
    if a.command == "channel-master":
        out = master_main(scenario, policy_name(a.policy), a.vehicles, PRESETS[a.preset], key,
                          conf)
    else:
        try:
            seeds = [int(s) for s in a.seeds.split(",")]
        except ValueError:
            raise CliError(f"--seeds: not a list of integers: {a.seeds!r}") from None
        out = sim_main(scenario, seeds, PRESETS[a.preset], key, conf)
    print(json.dumps(out), flush=True)
    return 0

