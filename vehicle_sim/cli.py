"""`stmpc vehicle` (also `python -m stmpc.vehicle_sim`): the vehicle simulator's flags and entry."""

from __future__ import annotations

import argparse
from typing import Any

from stmpc.bus.args import CliError, positive_float, uint16_ms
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

__all__ = ["add_vehicle_parser", "vehicle_main"]


def add_vehicle_parser(sub: Any) -> argparse.ArgumentParser:
    v = sub.add_parser("vehicle", help="the vehicle simulator process")
    add_node_flags(v, vehicle=True)
    v.add_argument("--seed", type=node_seed, default=0, help="disturbance seed")
    v.add_argument("--realtime", action="store_true", help="wall clock instead of lockstep")
    v.add_argument("--lead-ms", type=uint16_ms, default=None,
                   help="ask this long before t_{n+1}, whole substeps (default: 0 in lockstep, "
                        "one substep in real time)")
    v.add_argument("--time-scale", type=positive_float, default=1.0,
                   help="real time: wall seconds per simulated second")
    v.add_argument("--wait-controller-s", type=positive_float, default=30.0,
                   help="seconds to wait for a controller before giving up (exit 1)")
    v.add_argument("--answer-timeout-s", type=positive_float, default=2.0,
                   help="wall seconds to wait for an asked-for trajectory before asking again "
                        "(at least 1.5 round trips of the link)")
    v.add_argument("--lease-timeout", type=positive_float, default=None, metavar="S",
                   help="under fleet leases (its key file names members, or the fleet key): a "
                        "member is dead S s after its last announcement (default: 1 s + half "
                        "--link-rtt-ms); give every node of the fleet the same")
    from stmpc.vehicle_sim.autopilot_link import DEFAULT_URL, autopilot_url

    ap = v.add_argument_group("autopilot (the vehicle as a companion computer: docs/autopilot.md)")
    ap.add_argument("--autopilot", default=None, nargs="?", const=DEFAULT_URL,
                    type=autopilot_url, metavar="URL",
                    help="command an ArduSub autopilot there instead of the simulated plant "
                         f"(pymavlink URL; alone: {DEFAULT_URL}; udpout:HOST:PORT, "
                         "tcp:HOST:PORT)")
    ap.add_argument("--arm", action="store_true",
                    help="switch the autopilot to GUIDED and arm it (else wait for the user to)")
    ap.add_argument("--no-keepalive", action="store_true",
                    help="send no neutral MANUAL_CONTROL (then FS_PILOT_INPUT must be 0)")
    ap.add_argument("--mavlink-sysid", type=_sysid, default=255,
                    help="the companion's MAVLink system id (ArduSub's SYSID_MYGCS, 255)")
    ap.add_argument("--autopilot-sysid", type=_sysid, default=1,
                    help="the autopilot's MAVLink system id (SYSID_THISMAV, 1)")
    ap.add_argument("--wait-autopilot-s", type=positive_float, default=30.0,
                    help="give up if the autopilot is not heard, armed in GUIDED, this long")
    add_transport_flags(v, listens=True)
    v.set_defaults(func=vehicle_main)
    return v


def _sysid(text: str) -> int:
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= value <= 255:
        raise argparse.ArgumentTypeError(f"a MAVLink system id is 1..255, got {value}")
    return value


def vehicle_main(a: argparse.Namespace) -> int:
    scenario = scenario_arg(a.scenario)
    if a.key is None and not a.unsigned:
        raise CliError("a signing key is required (--key FILE, or --unsigned)")
    if a.key is not None:  # a vehicle's own key file names its vehicle: this one?
        from stmpc.protocol.errors import LocalProtocolError
        from stmpc.protocol.keys import load_vehicle_keys

        try:
            load_vehicle_keys(a.key, a.vehicle_id)
        except LocalProtocolError as exc:
            raise CliError(f"--key: {exc}") from None
    substep_ms = scenario.run.period_ms // scenario.disturbance.substeps
    link = link_from_args(a, scenario)
    # without --lead-ms the lead starts from the link profile and adapts to
    # the measured round trip (vehicle_sim.runner); --lead-ms fixes it
    lead = a.lead_ms if a.lead_ms is not None else (
        link.lead_ms(substep_ms, scenario.run.period_ms) if a.realtime else 0)
    check_lead(lead, scenario, None if a.lead_ms is not None else
               f"--link {link.name}: its round trip ({link.round_trip_s():.1f} s) needs a "
               f"lead of {lead} ms")
    check_zenoh_config(a.zenoh_config)
    if (a.arm or a.no_keepalive) and a.autopilot is None:
        raise CliError("--arm and --no-keepalive need --autopilot URL")
    if a.autopilot is not None and a.realtime:
        raise CliError("--autopilot: the autopilot's navigation clock paces the vehicle; "
                       "drop --realtime")
    from stmpc.vehicle_sim.node import VehicleOptions, main_vehicle

    autopilot = None
    if a.autopilot is not None:
        from stmpc.vehicle_sim.autopilot import AutopilotOptions

        autopilot = AutopilotOptions(url=a.autopilot, arm=a.arm, keepalive=not a.no_keepalive,
                                     sysid=a.mavlink_sysid, target_system=a.autopilot_sysid,
                                     wait_s=a.wait_autopilot_s)

    stop = stop_on_signals()
    opts = VehicleOptions(seed=a.seed, realtime=a.realtime, lead_ms=lead, key_path=a.key,
                          unsigned=a.unsigned, wait_controller_s=a.wait_controller_s,
                          answer_timeout_s=a.answer_timeout_s,
                          link=link, time_scale=a.time_scale,
                          adapt_lead=a.lead_ms is None, autopilot=autopilot,
                          link_rtt_s=(a.link_rtt_ms or 0.0) / 1000,
                          lease_s=a.lease_timeout)
    return main_vehicle(scenario, options_from_args(a), Keys(a.vehicle_id), opts, stop)
