"""`stmpc vehicle` (also `python -m vehicle_sim`): the vehicle simulator's flags and entry."""

from __future__ import annotations

import argparse
from typing import Any

from bus.cli import add_node_flags, link_from_args, scenario_arg, stop_on_signals
from bus.transport import Keys, add_transport_flags, options_from_args

__all__ = ["add_vehicle_parser", "vehicle_main"]


def add_vehicle_parser(sub: Any) -> argparse.ArgumentParser:
    v = sub.add_parser("vehicle", help="the vehicle simulator process")
    add_node_flags(v)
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
    return v


def vehicle_main(a: argparse.Namespace) -> int:
    from vehicle_sim.node import VehicleOptions, main_vehicle

    stop = stop_on_signals()
    scenario = scenario_arg(a.scenario)
    substep_ms = scenario.run.period_ms // scenario.disturbance.substeps
    lead = a.lead_ms if a.lead_ms is not None else (substep_ms if a.realtime else 0)
    opts = VehicleOptions(seed=a.seed, realtime=a.realtime, lead_ms=lead, key_path=a.key,
                          unsigned=a.unsigned, wait_controller_s=a.wait_controller_s,
                          answer_timeout_s=a.answer_timeout_s,
                          link=link_from_args(a, scenario), time_scale=a.time_scale)
    return main_vehicle(scenario, options_from_args(a), Keys(a.vehicle_id), opts, stop)
