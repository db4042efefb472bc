"""`stmpc demo --vehicles N` (N > 1): a router, one fleet controller, one fleet simulator with
N vehicles (seeds SEED..SEED+N-1) and the recorder, as real processes on loopback (every node
in client mode), then the recording's report per vehicle and in total.

Rule (as for one vehicle): a child that fails makes the demo fail with its status and stderr;
Ctrl-C stops all of them, and no process is left behind. Every flag of `stmpc demo` is applied
(the JSON's ``flags`` shows each as in force) or refused before anything starts, in one line
with status 2: ``--secure`` (the TLS ACLs name one vehicle) and a link other than ``ideal``
(``--link``, ``--loss``: the fleet processes have no link emulator). The recorder verifies
every frame with the fleet key; the bridges (``--foxglove``, ``--gcs``) follow the whole bus.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from stmpc.bus.args import CliError, positive_int
from stmpc.demo import (
    Child,
    DemoConfig,
    _await_ready,
    _bridge_summary,
    _finish,
    _stop,
    bridges_from_args,
    check_demo_flags,
    flags_in_force,
    free_port,
    in_private_work_dir,
    link_in_force,
    recording_failure,
    run_guarded,
    spawn_node,
    start_bridges,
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


def refused_fleet_flags(a: argparse.Namespace) -> list[str]:
    """The flags of `stmpc demo` a fleet cannot honour, each ``--X: why`` (empty: none)."""
    refused = []
    if a.secure:
        refused.append("--secure: the TLS deployment's ACLs (bus.tls) name one vehicle's keys; "
                       "a fleet on one router has none yet (run --secure with one vehicle)")
    profile = link_in_force(a.scenario, a.link, a.loss)
    if profile.name != "ideal" or profile.loss:
        given = [f for f, v in (("--link", a.link), ("--loss", a.loss)) if v] or ["--scenario"]
        refused.append(f"{', '.join(given)}: the fleet simulator and the fleet controller have "
                       f"no link emulator, so link {profile.name} with loss {profile.loss:g} "
                       "would not be applied (one vehicle has one)")
    return refused


@in_private_work_dir("stmpc-fleet-demo-")
def run_fleet_demo(work: Path, a: argparse.Namespace) -> dict[str, Any]:
    """The summary. ``work`` (the fleet key the demo made, the children's stderr) is removed
    on every way out (stmpc.demo.private_work_dir); a ``--key`` the user named stays."""
    from stmpc.protocol import generate_key

    from stmpc.protocol import load_key
    from stmpc.protocol.attest import write_verify_key

    key = Path(a.key) if a.key else work / "fleet.key"
    if not key.exists():
        generate_key(str(key))
    # the recorder's and the bridges': public, it verifies attestations and signs nothing
    verify_key = write_verify_key(work / "verify.key", load_key(key))
    endpoint = f"tcp/127.0.0.1:{a.port or free_port()}"
    client = ["--mode", "client", "--connect", endpoint]
    out_dir = Path(a.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    mcap = None if a.no_record else out_dir / f"fleet{a.vehicles}-{a.policy}-seed{a.seed}.mcap"
    cfg = DemoConfig(scenario=a.scenario, bridges=bridges_from_args(a),
                     foxglove_wait_s=a.foxglove_wait)
    children: list[Child] = []
    try:
        router = spawn_node("router", ["router", "--listen", endpoint], work, children)
        _await_ready(router, 30.0)
        rec: Child | None = None
        if mcap is not None:
            rec = spawn_node("recorder", [
                "record", *client, "--out", str(mcap), "--force", "--scenario", a.scenario,
                "--policy", a.policy, "--print-ready",
                "--key", str(verify_key)],  # public: verifies attestations, signs nothing
                work, children)
            _await_ready(rec, 30.0)
        # the bridges follow the whole bus and are stopped once the fleet is done
        bridges = start_bridges(cfg, endpoint, work, children, key=verify_key,
                                follow_vehicle=False)
        rt = ["--realtime", "--time-scale", str(a.time_scale)] if a.realtime else []
        ctrl = spawn_node("controller", [
            "controller", "--fleet", "--scenario", a.scenario, "--policy", a.policy,
            "--key", str(key), *client, "--runs", str(a.vehicles), "--prebuild",
            str(a.vehicles), "--print-ready",
            *(["--time-scale", str(a.time_scale)] if a.realtime else [])], work, children)
        _await_ready(ctrl, 60.0)  # listening: no vehicle's first status goes unseen
        sim = spawn_node("fleet-sim", [
            "fleet-sim", "--scenario", a.scenario, "--key", str(key), *client, "--vehicles",
            str(a.vehicles), "--first-seed", str(a.seed), *rt], work, children)
        s = _finish(sim, 600.0)
        c = _finish(ctrl, 60.0)
        for _, lines in bridges:
            lines.proc.send_signal(signal.SIGINT)
        bridged = {name: _bridge_summary(name, lines) for name, lines in bridges}
        recorded: dict[str, Any] = {}
        report: dict[str, Any] = {}
        if rec is not None and mcap is not None:
            rec.proc.send_signal(signal.SIGINT)
            recorded = _finish(rec, 30.0)
            from stmpc.logs.report import report_recording

            report = report_recording(mcap, figures=False)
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
                         "recorded_solves": report.get("vehicles", {}).get(vid, {})
                         .get("solves"),
                         "failsafe_entries": v.get("failsafe_entries", 0)}
    from stmpc.bus.cli import scenario_arg
    from stmpc.simulate import check_fleet_reports

    # the certificate's bound at every substep, from fleet-sim's and the controller's reports
    checks = check_fleet_reports(scenario_arg(a.scenario), s, [c])
    return {"vehicles": vehicles, "totals": s["totals"], "controller": c["totals"],
            "certificate": checks,
            "recorded_solves": report.get("solves"), "recorded": recorded,
            "bridges": bridged, "mcap": str(mcap) if mcap else None,
            "wall_s": round(s["wall_s"], 3), "realtime": bool(a.realtime)}


def cmd_fleet_demo(a: argparse.Namespace) -> int:
    """Exit status as `stmpc demo`'s (stmpc.demo.cmd_demo); a flag the fleet cannot honour is
    refused before anything starts: one line, status 2."""
    a.policy = a.policy or "tube"  # the fleet controller's default rule
    check_demo_flags(a)
    refused = refused_fleet_flags(a)
    if refused:
        raise CliError(f"--vehicles {a.vehicles}: cannot honour " + "; ".join(refused))
    flags = flags_in_force(a, a.vehicles)
    summary = run_guarded(lambda: run_fleet_demo(a))
    if isinstance(summary, int):
        return summary
    summary["flags"] = flags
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
        k, ct = summary["certificate"], summary["controller"]
        print(f"  bound checks {k['bound_exceedances']} exceeded of {k['bound_checks']} (every "
              f"substep); eq. 24 {ct['lyapunov_violations']} violated of "
              f"{ct['lyapunov_checks']}")
    failures = []
    t = summary["totals"]
    if t["in_terminal_set"] < t["vehicles"]:
        failures.append(f"{t['vehicles'] - t['in_terminal_set']} vehicles did not reach xi_f")
    if (why := recording_failure(summary["recorded"])) is not None:
        failures.append(why)
    if failures:
        print(f"stmpc: demo: {'; '.join(failures)}", file=sys.stderr)
        return 1
    return 0
