"""`stmpc demo --vehicles N` (N > 1): a router, one fleet controller, one fleet simulator with
N vehicles (seeds SEED..SEED+N-1) and the recorder, as real processes on loopback (every node
in client mode), then the recording's report per vehicle and in total.

Rule (as for one vehicle): a child that fails makes the demo fail with its status and stderr;
Ctrl-C stops all of them, and no process is left behind.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from bus.args import positive_int
from stmpc.demo import (
    Child,
    _await_ready,
    _finish,
    _stop,
    free_port,
    in_private_work_dir,
    run_guarded,
    spawn_node,
)

__all__ = ["MAX_FLEET_VEHICLES", "cmd_fleet_demo", "fleet_size", "run_fleet_demo"]

MAX_FLEET_VEHICLES = 65535  # what `stmpc fleet-sim --vehicles` accepts (stmpc/fleet_cli.py)


def fleet_size(text: str) -> int:
    """``type=`` for demo --vehicles: 1..MAX_FLEET_VEHICLES, refused when parsed (before, the
    demo started the router, the recorder and the controller, and then fleet-sim refused)."""
    value = positive_int(text)
    if value > MAX_FLEET_VEHICLES:
        raise argparse.ArgumentTypeError(
            f"must be 1..{MAX_FLEET_VEHICLES} (what one fleet simulator runs), got {value}")
    return value


@in_private_work_dir("stmpc-fleet-demo-")
def run_fleet_demo(work: Path, a: argparse.Namespace) -> dict[str, Any]:
    """The summary. ``work`` (the fleet key the demo made, the children's stderr) is removed
    on every way out (stmpc.demo.private_work_dir); a ``--key`` the user named stays."""
    from protocol import generate_key

    key = Path(a.key) if a.key else work / "fleet.key"
    if not key.exists():
        generate_key(str(key))
    endpoint = f"tcp/127.0.0.1:{a.port or free_port()}"
    client = ["--mode", "client", "--connect", endpoint]
    out_dir = Path(a.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    mcap = None if a.no_record else out_dir / f"fleet{a.vehicles}-{a.policy}-seed{a.seed}.mcap"
    children: list[Child] = []
    try:
        router = spawn_node("router", ["router", "--listen", endpoint], work, children)
        _await_ready(router, 30.0)
        if mcap is not None:
            rec = spawn_node("recorder", ["record", *client, "--out", str(mcap), "--force", "--scenario",
                                          a.scenario, "--policy", a.policy, "--print-ready"],
                             work, children)
            _await_ready(rec, 30.0)
        rt = ["--realtime", "--time-scale", str(a.time_scale)] if a.realtime else []
        ctrl = spawn_node("controller", [
            "controller", "--fleet", "--scenario", a.scenario, "--policy", a.policy,
            "--key", str(key), *client, "--runs", str(a.vehicles), "--prebuild",
            str(a.vehicles), *(["--time-scale", str(a.time_scale)] if a.realtime else [])],
            work, children)
        sim = spawn_node("fleet-sim", [
            "fleet-sim", "--scenario", a.scenario, "--key", str(key), *client, "--vehicles",
            str(a.vehicles), "--first-seed", str(a.seed), *rt], work, children)
        s = _finish(sim, 600.0)
        c = _finish(ctrl, 60.0)
        recorded: dict[str, Any] = {}
        if mcap is not None:
            children[1].proc.send_signal(signal.SIGINT)
            _finish(children[1], 30.0)
            from logs.report import report_recording

            recorded = report_recording(mcap, figures=False)
        router.proc.send_signal(signal.SIGINT)
        _finish(router, 30.0)
    except BaseException:
        _stop(children)
        raise
    vehicles = {}
    for vid, v in s["vehicles"].items():
        cv = c["vehicles"].get(vid, {})
        vehicles[vid] = {"in_terminal_set": v["in_terminal_set"], "seed": v.get("seed"),
                         "sysid": v.get("sysid"), "solves": cv.get("solves", 0),
                         "recorded_solves": recorded.get("vehicles", {}).get(vid, {})
                         .get("solves"),
                         "failsafe_entries": v.get("failsafe_entries", 0)}
    return {"vehicles": vehicles, "totals": s["totals"], "controller": c["totals"],
            "recorded_solves": recorded.get("solves"), "mcap": str(mcap) if mcap else None,
            "wall_s": round(s["wall_s"], 3), "realtime": bool(a.realtime)}


def cmd_fleet_demo(a: argparse.Namespace) -> int:
    a.policy = a.policy or "tube"  # the fleet controller's default rule
    summary = run_guarded(lambda: run_fleet_demo(a))
    if isinstance(summary, int):
        return summary
    if a.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        t = summary["totals"]
        print(f"stmpc demo: {a.vehicles} vehicles, one fleet controller, one router, policy "
              f"{a.policy}, {'real time' if summary['realtime'] else 'lockstep'}")
        print(f"  {'vehicle':<10}{'seed':>5}{'sysid':>6}{'solves':>7}{'recorded':>9}"
              f"{'in xi_f':>8}")
        for vid, v in summary["vehicles"].items():
            print(f"  {vid:<10}{v['seed']:>5}{v['sysid']:>6}{v['solves']:>7}"
                  f"{v['recorded_solves'] if v['recorded_solves'] is not None else '-':>9}"
                  f"{'yes' if v['in_terminal_set'] else 'NO':>8}")
        print(f"  in xi_f {t['in_terminal_set']}/{t['vehicles']}, late plans {t['late_plans']}, "
              f"retries {t['retries']}, failsafe entries {t['failsafe_entries']}; "
              f"recording {summary['mcap']}")
    failed = summary["totals"]["in_terminal_set"] < summary["totals"]["vehicles"]
    if failed:
        print(f"stmpc: demo: {summary['totals']['vehicles'] - summary['totals']['in_terminal_set']}"
              " vehicles did not reach xi_f", file=sys.stderr)
    return 1 if failed else 0
