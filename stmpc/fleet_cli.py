"""The fleet's subcommands, registered by ``stmpc.cli``: ``fleet-sim`` and ``router``
(light to import: the work is imported when the command runs)."""

from __future__ import annotations

import json
import sys
from typing import Any

__all__ = ["DEFAULT_LEAD_MS", "add_fleet_parsers"]

DEFAULT_LEAD_MS = 200  # fleet-sim's initial lead in real time (then adaptive)


def add_fleet_parsers(sub: Any) -> None:
    from stmpc.router import add_router_parser

    add_fleet_sim_parser(sub)
    add_router_parser(sub)
    _add_demo_vehicles(sub)


def _add_demo_vehicles(sub: Any) -> None:
    """`stmpc demo --vehicles N`: N > 1 runs stmpc.fleet_demo (the one-vehicle demo is
    untouched; registered here so that stmpc.demo and stmpc.fleet_demo import no circle)."""
    from stmpc.fleet_demo import fleet_size

    demo = sub.choices.get("demo")
    if demo is None:
        return
    demo.add_argument("--vehicles", type=fleet_size, default=1,
                      help="N > 1: a router, one fleet controller, N vehicles in one fleet "
                           "simulator, and the recorder")
    one = demo.get_default("func")

    def func(a: Any) -> int:
        if a.vehicles > 1:
            if getattr(a, "autopilot_sim", False):
                from stmpc.bus.args import CliError

                raise CliError("--autopilot-sim: one vehicle only (drop --vehicles)")
            from stmpc.fleet_demo import cmd_fleet_demo

            return cmd_fleet_demo(a)
        return int(one(a) or 0)

    demo.set_defaults(func=func)


def departure(text: str) -> tuple[float, float]:
    """``type=`` for --depart F@S: 0 < F <= 1, S >= 0."""
    import argparse

    frac, sep, at = text.partition("@")
    try:
        f, s = float(frac), float(at)
    except ValueError:
        f = s = float("nan")
    if not sep or not 0 < f <= 1 or not s >= 0:
        raise argparse.ArgumentTypeError(f"want F@S with 0 < F <= 1 and S >= 0, got {text!r}")
    return f, s


def add_fleet_sim_parser(sub: Any) -> None:
    from stmpc.bus.args import positive_float, positive_int, uint16_ms
    from stmpc.bus.cli import add_node_flags, node_seed
    from stmpc.bus.transport import add_transport_flags

    p = sub.add_parser("fleet-sim", help="many simulated vehicles in one process (benchmarks)")
    add_node_flags(p)
    p.add_argument("--vehicles", type=positive_int, default=4, help="number of vehicles (1..65535)")
    p.add_argument("--prefix", default="auv", help="ids are PREFIX1..PREFIXN")
    p.add_argument("--first-seed", type=node_seed, default=0,
                   help="disturbance seed of the first vehicle (then +1 each)")
    p.add_argument("--realtime", action="store_true",
                   help="wall clock instead of lockstep simulated time")
    p.add_argument("--time-scale", type=positive_float, default=1.0,
                   help="real time: wall seconds per simulated second")
    p.add_argument("--lead-ms", type=uint16_ms, default=None,
                   help="real time: the initial lead (default 200; a whole number of the "
                        "scenario's substeps)")
    p.add_argument("--no-stagger", action="store_true",
                   help="start every vehicle at once (real time; the worst case)")
    p.add_argument("--launch-window", type=positive_float, default=None, metavar="S",
                   help="real time: start the vehicles one after another over S simulated "
                        "seconds (default: 5)")
    p.add_argument("--depart", type=departure, default=None, metavar="F@S",
                   help="real time: the fraction F of the fleet (evenly spread) stops and "
                        "leaves S simulated seconds after the first start (e.g. 0.5@15)")
    p.add_argument("--full", action="store_true", help="states and inputs per vehicle")
    p.add_argument("--lease-timeout", type=positive_float, default=None, metavar="S",
                   help="a controller is dead S s after its last announcement (default: "
                        "1 s + half --link-rtt-ms)")
    add_transport_flags(p, listens=True)
    p.set_defaults(func=fleet_sim_main)


def fleet_sim_main(a: Any) -> int:
    from stmpc.bus.cli import check_lead, refuse_link, scenario_arg, stop_on_signals
    from stmpc.bus.transport import options_from_args

    if not 1 <= a.vehicles <= 65535:
        print(f"stmpc: fleet-sim: --vehicles: must be 1..65535, got {a.vehicles}",
              file=sys.stderr)
        return 2
    from stmpc.fleet_sim import FleetSimOptions, IdentityError, fleet_ids, run_fleet_sim

    try:
        fleet_ids(a.prefix, a.vehicles)
    except ValueError as exc:
        print(f"stmpc: fleet-sim: --prefix: {exc}", file=sys.stderr)
        return 2
    scenario = scenario_arg(a.scenario)
    refuse_link(a, scenario, "fleet-sim")
    if a.lead_ms is not None or a.realtime:  # checked as the vehicle's (bus.cli.check_lead)
        check_lead(DEFAULT_LEAD_MS if a.lead_ms is None else a.lead_ms, scenario,
                   None if a.lead_ms is not None else
                   f"the default lead ({DEFAULT_LEAD_MS} ms)")
    stop = stop_on_signals()
    opts = FleetSimOptions(vehicles=a.vehicles, prefix=a.prefix, first_seed=a.first_seed,
                           realtime=a.realtime, time_scale=a.time_scale,
                           lead_ms=DEFAULT_LEAD_MS if a.lead_ms is None else a.lead_ms,
                           key_path=a.key, unsigned=a.unsigned, stagger=not a.no_stagger,
                           launch_window_s=a.launch_window, depart=a.depart,
                           full=a.full, link_rtt_s=a.link_rtt_ms / 1000,
                           lease_s=a.lease_timeout)
    try:
        out = run_fleet_sim(scenario, options_from_args(a), opts, stop)
    except IdentityError as exc:
        print(f"stmpc: fleet-sim: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(json.dumps(out) + "\n")
    return 130 if stop.is_set() else 0
