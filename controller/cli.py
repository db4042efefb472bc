"""`stmpc controller` (also `python -m stmpc.controller`): the controller's flags and entry."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from stmpc.bus.args import CliError, controller_id, positive_float, positive_int, uint16_ms
from stmpc.bus.cli import (
    add_node_flags,
    check_lead,
    check_zenoh_config,
    link_from_args,
    node_seed,
    scenario_arg,
    stop_on_signals,
)
from stmpc.bus.transport import Keys, add_transport_flags, options_from_args

__all__ = ["add_controller_parser", "controller_main", "policies_arg", "policy_list",
           "policy_name"]


def add_controller_parser(sub: Any) -> argparse.ArgumentParser:
    c = sub.add_parser("controller", help="the remote controller process")
    add_node_flags(c, member=True)
    c.add_argument("--policy", default=None, type=policy_name,
                   help="the trigger rule (default: structured; with --fleet: tube)")
    c.add_argument("--solver", choices=["fast", "ipopt"], default=None,
                   help="OCP solver (default: the scenario's [ocp] solver; fast: CasADi's "
                        "SQP, warm-started; ipopt: IPOPT)")
    c.add_argument("--fixed-interval", type=positive_int, default=None,
                   help="m for the `fixed` policy: a solve every m samples")
    c.add_argument("--lead-ms", type=uint16_ms, default=0,
                   help="plan over this lead when a state carries none (a state names its "
                        "own lead_ms, which the vehicle sizes to the round trip)")
    c.add_argument("--stay", action="store_true", help="keep serving after the vehicle leaves")
    c.add_argument("--link-seed", type=node_seed, default=1,
                   help="seed of the link emulator's loss")
    c.add_argument("--time-scale", type=positive_float, default=1.0,
                   help="wall seconds per link second (match a time-scaled vehicle)")
    add_transport_flags(c, listens=False)
    # --fleet: one process serving every vehicle that announces itself (controller.fleet)
    f = c.add_argument_group("fleet (--fleet)")
    f.add_argument("--fleet", action="store_true",
                   help="serve every vehicle on the bus; --key is the fleet key")
    f.add_argument("--workers", type=positive_int, default=None, help="solver threads (cores)")
    f.add_argument("--runs", type=positive_int, default=None,
                   help="exit after this many vehicle runs have ended")
    f.add_argument("--until-idle", type=positive_float, default=None, metavar="S",
                   help="exit after S seconds with no vehicle (while the bus is connected)")
    f.add_argument("--forget-after", type=positive_float, default=30.0, metavar="S",
                   help="a vehicle gone this long is forgotten")
    f.add_argument("--prebuild", type=positive_int, default=None, metavar="N",
                   help="build N controllers ahead, before vehicles announce themselves")
    f.add_argument("--processes", action="store_true",
                   help="solve in one process per worker (the default: the Python around a "
                        "solve holds the GIL; threads share one core for it)")
    f.add_argument("--admit-rate", type=positive_float, default=None, metavar="R",
                   help="admit at most R vehicles a second (default: half the answers a "
                        "second the workers give, measured)")
    f.add_argument("--controller-id", type=controller_id, default="", metavar="ID",
                   help="this controller's member id (0..32 of [A-Za-z0-9_-]; default '': "
                        "a lone controller); every controller of one fleet needs its own")
    f.add_argument("--standby", action="store_true",
                   help="a member that serves vehicles only while no other member is live")
    f.add_argument("--lease-timeout", type=positive_float, default=None, metavar="S",
                   help="a member is dead S s after its last announcement (default: 1 s + "
                        "half --link-rtt-ms)")
    f.add_argument("--bounds-log", default=None, metavar="PATH",
                   help="write each answer's bounds to PATH (JSON lines, the file made afresh) "
                        "before it is sent, so that the plans of a member killed later are "
                        "checked too")
    f.add_argument("--print-ready", action="store_true",
                   help='print {"ready": true} on stdout once it listens (before its report)')
    f.add_argument("--threads", action="store_true",
                   help="solve in threads of this process instead of worker processes")
    c.set_defaults(func=controller_main)
    return c


def controller_main(a: argparse.Namespace) -> int:
    if a.fleet:
        from stmpc.controller.fleet import fleet_main

        return fleet_main(a)
    scenario = scenario_arg(a.scenario)
    if a.key is None and not a.unsigned:
        raise CliError("a signing key is required (--key FILE, or --unsigned)")
    check_lead(a.lead_ms, scenario)
    link = link_from_args(a, scenario)
    check_zenoh_config(a.zenoh_config)
    from stmpc.controller.node import ControllerOptions, run_controller

    stop = stop_on_signals()
    opts = ControllerOptions(policy=a.policy or "structured", solver=a.solver,
                             fixed_interval=a.fixed_interval,
                             lead_ms=a.lead_ms, key_path=a.key, unsigned=a.unsigned,
                             exit_on_end=not a.stay, link=link,
                             link_seed=a.link_seed, time_scale=a.time_scale)
    report = run_controller(scenario, options_from_args(a), Keys(a.vehicle_id), opts, stop)
    sys.stdout.write(report.to_json() + "\n")
    return 0


def _policy_names() -> tuple[str, ...]:
    from stmpc.controller.policies import POLICY_NAMES

    return tuple(POLICY_NAMES)


def policies_arg(arg: str) -> list[str]:
    """'all', one name or a comma list -> the names; CliError for an unknown one."""
    known = _policy_names()
    if arg == "all":
        return list(known)
    names = [p.strip() for p in arg.split(",") if p.strip()]
    if not names:
        raise CliError(f"no policy named in {arg!r} (known: {', '.join(known)}, or all)")
    for n in names:
        if n not in known:
            raise CliError(f"unknown policy {n!r} (known: {', '.join(known)})")
    return names


def policy_list(text: str) -> str:
    """``type=`` for --policy NAME|LIST|all; returns the text (policies_arg splits it)."""
    try:
        policies_arg(text)
    except CliError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def policy_name(text: str) -> str:
    """``type=`` for --policy NAME: exactly one known policy."""
    known = _policy_names()
    if text not in known:
        raise argparse.ArgumentTypeError(f"unknown policy {text!r} (known: {', '.join(known)})")
    return text
