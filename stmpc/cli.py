"""`stmpc` command line. Every measuring command prints one JSON object with --json."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from stmpc.bus.args import (
    CliError,
    controller_id,
    nonneg_int,
    Parser,
    output_dir,
    positive_int,
    run_main,
    validate_vehicle_id,
    vehicle_id as vehicle_id_arg,
)
from stmpc.bus.cli import node_seed, scenario_arg, scenario_name
from stmpc.controller.cli import add_controller_parser, policies_arg, policy_list, policy_name
from stmpc.logs.cli import add_logs_parsers
from stmpc.autopilot_cli import add_autopilot_sim_parser
from stmpc.bench.cli import add_bench_parser
from stmpc.bridges.cli import add_bridge_parsers
from stmpc.demo import add_demo_parser
from stmpc.fleet_cli import add_fleet_parsers
from stmpc.progress import bar, stepper
from stmpc.vehicle_sim.cli import add_vehicle_parser

__all__ = ["main"]


def _emit(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def cmd_simulate(a: argparse.Namespace) -> int:
    from stmpc.compare import compare_policies

    scenario = scenario_arg(a.scenario)
    if a.plant is not None:
        from stmpc.model.scenario import ScenarioError, plant_override

        try:
            scenario = plant_override(scenario, a.plant)
        except ScenarioError as exc:
            raise CliError(f"--plant: {str(exc).removeprefix('plant: ')}") from None
    policies = policies_arg(a.policy)
    if a.grid is not None:  # stmpc.grid: every policy over starts x disturbances
        from stmpc.grid import GRIDS, run_grid

        with bar(len(GRIDS[a.grid](scenario)) * len(policies), f"grid {a.grid}",
                 unit="cell") as b:
            step = stepper(b, a.verbose)
            grid = run_grid(a.grid, scenario, policies, seeds=a.seeds or 3,
                            progress=lambda m: step(m, advance=0 if ": crash:" in m else 1))
        _emit(grid) if a.json else print(json.dumps(grid, indent=1))
        return 0
    seeds = list(range(a.seeds or 20)) if a.seed is None else [a.seed]
    runs = len(dict.fromkeys(["periodic", *policies])) * len(seeds)  # periodic: the reference
    with bar(runs, "simulate") as b:
        step = stepper(b, a.verbose)
        out = compare_policies(scenario, policies, seeds, solver=a.solver,
                               fixed_interval=a.fixed_interval,
                               progress=lambda name, seed: step(f"{name} seed {seed}"))
    if a.json:
        _emit(out)
        return 0
    print(f"scenario {out['scenario']}, {out['samples']} samples, seeds {seeds[0]}..{seeds[-1]}")
    print(f"{'policy':<15}{'solves':>8}{'cost':>12}{'in xi_f':>9}{'max dev m':>11}"
          f"{'lyap viol':>11}")
    for name, p in out["policies"].items():
        viol = sum(r["lyapunov_violations"] for r in p["runs"])
        checks = sum(r["lyapunov_checks"] for r in p["runs"])
        med = p["median"]
        print(f"{name:<15}{med['solves']:>8}{med['cost']:>12.1f}"
              f"{p['in_terminal_set']:>5}/{len(p['runs']):<3}"
              f"{med['max_deviation_from_periodic_m']:>11.3f}{viol:>6}/{checks:<4}")
    return 0


def cmd_figures(a: argparse.Namespace) -> int:
    from stmpc.figures import figures_from_simulation

    paths = figures_from_simulation(scenario_arg(a.scenario), a.policy, a.seed, a.out)
    for p in paths:
        print(p)
    return 0


def cmd_fuzz(a: argparse.Namespace) -> int:
    from stmpc.protocol.fuzz import run_fuzz

    with bar(a.count, "fuzz", unit="input") as b:
        out = run_fuzz(a.count, seed=a.seed, progress=b.update)
    if a.json:
        _emit(out)
    else:
        print(json.dumps(out, indent=2))
    return 0 if out["crashes"] == 0 and out["hangs"] == 0 else 1


def cmd_keygen(a: argparse.Namespace) -> int:
    """``keygen PATH``: a new random key; ``keygen --derive VEHICLE KEYFILE OUT``: VEHICLE's
    own key file, all `stmpc vehicle` needs (protocol.keys.write_vehicle_key); with
    ``--direction``: the one key VEHICLE's frames of that direction are signed with
    (protocol.derive_key), for stock MAVLink tools; ``keygen --verify-key KEYFILE PATH``: the
    controllers' public verify key."""
    from stmpc.protocol import derive_key, generate_key, load_key
    from stmpc.protocol.errors import LocalProtocolError

    if a.verify_key is not None:  # the public half: what a recorder or a bridge verifies with
        from stmpc.protocol.attest import write_verify_key

        if a.path is None:
            raise CliError("PATH: missing; name the file to write the verify key in")
        try:
            write_verify_key(a.path, load_key(a.verify_key), a.controller_id or ("",))
        except LocalProtocolError as exc:
            raise CliError(str(exc)) from None
        print(a.path)
        return 0
    if a.member is not None:  # one fleet member's own key file (protocol.keyring)
        if a.direction is not None:
            raise CliError("--direction goes with --derive, not with --member")
        return _keygen_member(a)
    if a.vehicle or a.fleet_sim_vehicles:
        raise CliError("--vehicle and --fleet-sim-vehicles go with --member ID FLEET_KEY OUT")
    if a.controller_id and a.derive is None and a.verify_key is None:
        raise CliError("--controller-id goes with --verify-key, --derive or --member")
    if a.direction is not None and a.derive is None:
        raise CliError("--direction goes with --derive VEHICLE KEYFILE OUT")
    derived: bytes | None = None
    if a.derive is not None:
        if a.path is not None:
            raise CliError(f"{a.path}: --derive VEHICLE KEYFILE OUT names its output file; "
                           "give no PATH beside it")
        vehicle, fleet_key, path = a.derive
        if os.path.realpath(fleet_key) == os.path.realpath(path):
            raise CliError(f"--derive: {path}: is KEYFILE itself; the fleet key stays as it is")
        try:
            vehicle = validate_vehicle_id(vehicle)
            fleet = load_key(fleet_key)
            cids = a.controller_id or [""]
            if a.direction is not None and (len(cids) > 1 or (cids[0] and
                                                              a.direction != "downlink")):
                raise CliError("--derive --direction: one --controller-id, with --direction "
                               "downlink")
            if a.direction is not None:  # one raw key, for a stock MAVLink tool
                derived = derive_key(fleet, vehicle, a.direction, cids[0])
        except (ValueError, LocalProtocolError) as exc:
            raise CliError(f"--derive: {exc}") from None
    elif a.path is None:
        raise CliError("PATH: missing; name the file to write the key in "
                       "(or --derive VEHICLE KEYFILE OUT)")
    else:
        path = a.path
    if not path:
        raise CliError("PATH: empty; name the file to write the key in")
    if os.path.isdir(path):
        raise CliError(f"{path}: is a directory, not a key file to write")
    if not a.force and os.path.isfile(path) and not os.path.islink(path):
        raise CliError(f"{path}: file exists; refusing to overwrite a key (--force replaces "
                       "a regular file)")
    try:
        if a.derive is not None and a.direction is None:  # the vehicle's own key file
            from stmpc.protocol.keyring import write_group_vehicle_key

            write_group_vehicle_key(path, fleet, vehicle, a.controller_id or (),
                                    overwrite=a.force)
        else:
            generate_key(path, overwrite=a.force, key=derived)
    except LocalProtocolError as exc:
        raise CliError(str(exc)) from None
    print(path)
    return 0


def _keygen_member(a: argparse.Namespace) -> int:
    """``keygen --member ID FLEET_KEY OUT --controller-id ... --vehicle ...``."""
    from stmpc.fleet_sim import fleet_ids
    from stmpc.protocol import load_key
    from stmpc.protocol.errors import LocalProtocolError
    from stmpc.protocol.keyring import write_member_key

    member, fleet_path, path = a.member
    if a.path is not None or a.derive is not None or a.verify_key is not None:
        raise CliError("--member ID FLEET_KEY OUT names its output file; give no PATH, "
                       "--derive or --verify-key beside it")
    if os.path.realpath(fleet_path) == os.path.realpath(path):
        raise CliError(f"--member: {path}: is FLEET_KEY itself; the fleet key stays as it is")
    vehicles = list(a.vehicle or ())
    if a.fleet_sim_vehicles:
        try:
            vehicles += fleet_ids(a.fleet_sim_prefix, a.fleet_sim_vehicles)
        except ValueError as exc:
            raise CliError(f"--fleet-sim-prefix: {exc}") from None
    if not vehicles:
        raise CliError("--member: no vehicle to serve; name them (--vehicle V, repeatable, or "
                       "--fleet-sim-vehicles N)")
    try:
        member = controller_id(member)
        write_member_key(path, load_key(fleet_path), member, a.controller_id or (),
                         vehicles, overwrite=a.force)
    except (argparse.ArgumentTypeError, LocalProtocolError) as exc:
        raise CliError(f"--member: {exc}") from None
    print(path)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="stmpc", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="in-process comparison of trigger policies")
    s.add_argument("--scenario", default="seed", type=scenario_name,
                   help="scenario: a preset name (seed, current, ...) or a TOML file "
                        "(model/scenarios)")
    s.add_argument("--policy", default="all", type=policy_list,
                   help="a policy name, a comma list, or 'all'")
    s.add_argument("--seeds", type=positive_int, default=None,
                   help="disturbance seeds 0..N-1 (default 20; 3 with --grid)")
    s.add_argument("--grid", choices=["currents"], default=None,
                   help="run the named grid of starts x disturbances (stmpc/grid.py)")
    s.add_argument("--seed", type=node_seed, default=None, help="one seed only")
    s.add_argument("--solver", choices=["fast", "ipopt"], default=None,
                   help="OCP solver (default: the scenario's [ocp] solver; fast: CasADi's "
                        "SQP, warm-started; ipopt: IPOPT)")
    s.add_argument("--plant", default=None, metavar="NAME[:PARAM]",
                   help="override the scenario's [vehicle] model: kinematic, "
                        "lag:TAU_S[:body|world] (world: the velocity loop holds the "
                        "world-frame velocity), bluerov2-heavy[:TAU_S]")
    s.add_argument("--fixed-interval", type=positive_int, default=None,
                   help="m for the `fixed` policy")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--verbose", action="store_true", help="a line on stderr per finished run")
    s.set_defaults(func=cmd_simulate)

    f = sub.add_parser("figures", help="PNG figures like the seed's Figures 1-4")
    f.add_argument("--scenario", default="seed", type=scenario_name,
                   help="scenario: a preset name (seed, current, ...) or a TOML file "
                        "(model/scenarios)")
    f.add_argument("--policy", default="structured", type=policy_name,
                   help="the trigger policy to draw (default structured)")
    f.add_argument("--seed", type=node_seed, default=0, help="disturbance seed")
    f.add_argument("--out", default="docs/figures", type=output_dir,
                   help="directory to write the PNG files in")
    f.set_defaults(func=cmd_figures)

    add_bench_parser(sub)

    z = sub.add_parser("fuzz", help="fuzz the MAVLink codec")
    z.add_argument("--count", type=positive_int, default=10000,
                   help="number of inputs (default 10000)")
    z.add_argument("--seed", type=node_seed, default=0, help="seed of the input generator")
    z.add_argument("--json", action="store_true", help="print one JSON object")
    z.set_defaults(func=cmd_fuzz)

    k = sub.add_parser("keygen", help="write a 32-byte MAVLink signing key (mode 0600)")
    k.add_argument("path", nargs="?", default=None,
                   help="the file to write a new random key in (the fleet key file)")
    k.add_argument("--derive", nargs=3, default=None, metavar=("VEHICLE", "KEYFILE", "OUT"),
                   help="write to OUT VEHICLE's own key file, derived from the fleet key in "
                        "KEYFILE (HMAC-SHA256, docs/protocol.md#keys): its uplink and downlink "
                        "keys, all `stmpc vehicle --key` needs (no fleet key on the vehicle)")
    k.add_argument("--direction", choices=["uplink", "downlink"], default=None,
                   help="with --derive: write instead the one 32-byte key of that direction, "
                        "the secret a stock MAVLink tool verifies that vehicle's frames with: "
                        "uplink (its states and statuses) or downlink (its trajectories)")
    k.add_argument("--force", action="store_true",
                   help="replace an existing regular file (never a symbolic link, a device, a "
                        "FIFO, a socket or a directory: those are refused, left as they are)")
    k.add_argument("--verify-key", default=None, metavar="FLEET_KEY",
                   help="instead, write to PATH the controllers' public verify key derived from "
                        "FLEET_KEY (for record, gcs and foxglove --key; it signs nothing, so it is "
                        "no secret)")
    k.add_argument("--controller-id", action="append", default=None, type=controller_id,
                   metavar="ID", help="with --verify-key: a fleet member's id (repeatable; "
                   "default the lone controller's, ''); with --derive --direction downlink: "
                   "the member whose downlink key to write; with --derive alone or --member: "
                   "a member of the group that may serve the vehicle (repeatable)")
    k.add_argument("--member", nargs=3, default=None, metavar=("ID", "FLEET_KEY", "OUT"),
                   help="write to OUT fleet member ID's own key file (docs/access_control.md): "
                        "its announcement and attestation seed, the public keys of its group "
                        "(--controller-id, repeatable), and the uplink key and its own "
                        "downlink key of each vehicle it may serve (--vehicle, "
                        "--fleet-sim-vehicles); `controller --fleet --controller-id ID --key "
                        "OUT` then holds no fleet key")
    k.add_argument("--vehicle", action="append", default=None, type=vehicle_id_arg,
                   metavar="V", help="with --member: a vehicle it may serve (repeatable)")
    k.add_argument("--fleet-sim-vehicles", type=nonneg_int, default=0, metavar="N",
                   help="with --member: the N vehicles `stmpc fleet-sim --vehicles N` hosts")
    k.add_argument("--fleet-sim-prefix", default="auv", metavar="P",
                   help="with --fleet-sim-vehicles: fleet-sim's --prefix (default auv)")
    k.set_defaults(func=cmd_keygen)

    add_vehicle_parser(sub)
    add_controller_parser(sub)
    add_demo_parser(sub)
    add_logs_parsers(sub)
    add_fleet_parsers(sub)  # fleet-sim, router
    add_bridge_parsers(sub)  # foxglove, gcs
    add_autopilot_sim_parser(sub)  # the stand-in ArduSub (docs/autopilot.md)
    from stmpc.bench.channel_procs import add_channel_parsers

    add_channel_parsers(sub)  # channel-master, channel-sim (bench channel --processes)
    return p


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 done, 1 a run that failed or an internal error, 2 bad input (one line
    `stmpc: <command>: <what>: <why>` on stderr, see bus.args), 130 interrupted, 141 stdout
    closed by its reader (`stmpc report RUN.mcap | head -3`: quiet, as a process SIGPIPE ends)."""
    return run_main(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
