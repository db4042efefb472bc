"""CLI entry points of the processes: `stmpc vehicle`, `stmpc controller`, `stmpc demo`,
and the logs commands (`record`, `replay`, `report`)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any

from stmpc.link import parse_link
from stmpc.transport import Keys, add_transport_flags, options_from_args

__all__ = ["register", "vehicle_main", "controller_main", "stop_on_signals"]


def stop_on_signals() -> threading.Event:
    """SIGINT and SIGTERM set the returned event; the node's loop then ends cleanly
    (sessions closed, files finished, its report printed)."""
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="seed")
    p.add_argument("--key", default=None, metavar="FILE", help="32-byte signing key file")
    p.add_argument("--unsigned", action="store_true", help="no signing (tests of refusal only)")
    p.add_argument("--link", default=None, help="link preset for frames this node sends")
    p.add_argument("--loss", type=float, default=0.0, help="loss rate for frames it sends")


def _link(a: argparse.Namespace):  # noqa: ANN202 - LinkProfile
    """--link/--loss, else the scenario file's [link] table."""
    from stmpc.cli import _scenario

    s = _scenario(a.scenario)
    return parse_link(a.link or s.link.preset, a.loss or s.link.loss)


def _add_vehicle(sub: Any) -> None:
    v = sub.add_parser("vehicle", help="the vehicle simulator process")
    _common(v)
    v.add_argument("--seed", type=int, default=0, help="disturbance seed")
    v.add_argument("--realtime", action="store_true", help="wall clock instead of lockstep")
    v.add_argument("--lead-ms", type=int, default=None,
                   help="ask this long before t_{n+1}, whole substeps (default: 0 in lockstep, "
                        "one substep in real time)")
    v.add_argument("--time-scale", type=float, default=1.0,
                   help="real time: wall seconds per simulated second")
    v.add_argument("--wait-controller-s", type=float, default=30.0)
    v.add_argument("--answer-timeout-s", type=float, default=2.0)
    add_transport_flags(v, listens=True)
    v.set_defaults(func=vehicle_main)


def _add_controller(sub: Any) -> None:
    c = sub.add_parser("controller", help="the remote controller process")
    _common(c)
    c.add_argument("--policy", default="structured")
    c.add_argument("--solver", choices=["fast", "ipopt"], default=None)
    c.add_argument("--fixed-interval", type=int, default=None)
    c.add_argument("--lead-ms", type=int, default=0,
                   help="plan from the state predicted this far ahead (= the vehicle's lead)")
    c.add_argument("--stay", action="store_true", help="keep serving after the vehicle leaves")
    c.add_argument("--link-seed", type=int, default=1, help="seed of the link emulator's loss")
    c.add_argument("--time-scale", type=float, default=1.0,
                   help="wall seconds per link second (match a time-scaled vehicle)")
    add_transport_flags(c, listens=False)
    c.set_defaults(func=controller_main)


def vehicle_main(a: argparse.Namespace) -> int:
    from stmpc.cli import _scenario
    from vehicle_sim.node import VehicleOptions, main_vehicle

    stop = stop_on_signals()
    scenario = _scenario(a.scenario)
    substep_ms = scenario.run.period_ms // scenario.disturbance.substeps
    lead = a.lead_ms if a.lead_ms is not None else (substep_ms if a.realtime else 0)
    opts = VehicleOptions(seed=a.seed, realtime=a.realtime, lead_ms=lead, key_path=a.key,
                          unsigned=a.unsigned, wait_controller_s=a.wait_controller_s,
                          answer_timeout_s=a.answer_timeout_s,
                          link=_link(a), time_scale=a.time_scale)
    return main_vehicle(scenario, options_from_args(a), Keys(a.vehicle_id), opts, stop)


def controller_main(a: argparse.Namespace) -> int:
    from controller.node import ControllerOptions, run_controller
    from stmpc.cli import _scenario

    stop = stop_on_signals()
    opts = ControllerOptions(policy=a.policy, solver=a.solver, fixed_interval=a.fixed_interval,
                             lead_ms=a.lead_ms, key_path=a.key, unsigned=a.unsigned,
                             exit_on_end=not a.stay, link=_link(a), link_seed=a.link_seed,
                             time_scale=a.time_scale)
    report = run_controller(_scenario(a.scenario), options_from_args(a), Keys(a.vehicle_id),
                            opts, stop)
    sys.stdout.write(report.to_json() + "\n")
    return 0


def register(sub: Any) -> None:
    _add_vehicle(sub)
    _add_controller(sub)
    from stmpc.demo import add_demo_parser

    add_demo_parser(sub)
    try:
        from logs.cli import add_logs_parsers
    except ImportError:
        return
    add_logs_parsers(sub)


def _module_main(command: str) -> int:
    from stmpc.cli import main

    return main([command, *sys.argv[1:]])


def vehicle_module_main() -> int:
    return _module_main("vehicle")


def controller_module_main() -> int:
    return _module_main("controller")
