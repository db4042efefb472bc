"""`stmpc controller` (also `python -m controller`): the controller's flags and entry."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bus.cli import add_node_flags, link_from_args, scenario_arg, stop_on_signals
from bus.transport import Keys, add_transport_flags, options_from_args

__all__ = ["add_controller_parser", "controller_main", "policies_arg"]


def add_controller_parser(sub: Any) -> argparse.ArgumentParser:
    c = sub.add_parser("controller", help="the remote controller process")
    add_node_flags(c)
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
    return c


def controller_main(a: argparse.Namespace) -> int:
    from controller.node import ControllerOptions, run_controller

    stop = stop_on_signals()
    scenario = scenario_arg(a.scenario)
    opts = ControllerOptions(policy=a.policy, solver=a.solver, fixed_interval=a.fixed_interval,
                             lead_ms=a.lead_ms, key_path=a.key, unsigned=a.unsigned,
                             exit_on_end=not a.stay, link=link_from_args(a, scenario),
                             link_seed=a.link_seed, time_scale=a.time_scale)
    report = run_controller(scenario, options_from_args(a), Keys(a.vehicle_id), opts, stop)
    sys.stdout.write(report.to_json() + "\n")
    return 0


def policies_arg(arg: str) -> list[str]:
    from controller.policies import POLICY_NAMES

    if arg == "all":
        return list(POLICY_NAMES)
    names = [p.strip() for p in arg.split(",") if p.strip()]
    for n in names:
        if n not in POLICY_NAMES:
            raise SystemExit(f"stmpc: unknown policy {n!r} (known: {', '.join(POLICY_NAMES)})")
    return names
