"""`stmpc bench NAME`: one subcommand per benchmark, each with only its own flags."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from stmpc.bus.args import (
    CliError,
    nonneg_int,
    output_dir,
    positive_float,
    positive_int,
    probability,
)
from stmpc.bus.cli import link_preset, scenario_arg, scenario_name
from stmpc.controller.cli import policy_list, policy_name
from stmpc.model.tdma import PRESETS as TDMA_PRESETS
from stmpc.progress import bar, stepper

__all__ = ["add_bench_parser"]


def _emit(out: dict[str, Any], as_json: bool) -> int:
    sys.stdout.write((json.dumps(out) if as_json else json.dumps(out, indent=2)) + "\n")
    sys.stdout.flush()
    return 0


def _solver(a: argparse.Namespace) -> int:
    from stmpc.bench.solver import run_bench

    return _emit(run_bench(scenario_arg(a.scenario), repeats=a.repeats), a.json)


def _latency(a: argparse.Namespace) -> int:
    from stmpc.bench.latency import run_latency_bench

    return _emit(run_latency_bench(scenario_arg(a.scenario), count=a.count, policy=a.policy),
                 a.json)


def _bandwidth(a: argparse.Namespace) -> int:
    from stmpc.controller.cli import policies_arg
    from stmpc.bench.bandwidth import DEFAULT_POLICIES, run_bandwidth_bench

    policies = policies_arg(a.policy) if a.policy else list(DEFAULT_POLICIES)
    with bar(len(policies) * a.seeds, "bench bandwidth") as b:
        out = run_bandwidth_bench(scenario_arg(a.scenario), seeds=a.seeds, link=a.link,
                                  loss=a.loss, policies=policies, out_dir=a.out,
                                  progress=stepper(b))
    return _emit(out, a.json)


def _loss(a: argparse.Namespace) -> int:
    from stmpc.bench.loss import CHANNELS, LOSSES, run_loss_bench

    with bar(len(CHANNELS) * len(LOSSES) * a.seeds, "bench loss") as b:
        out = run_loss_bench(a.scenario, seeds=a.seeds, policy=a.policy,
                             time_scale=a.time_scale, progress=stepper(b))
    return _emit(out, a.json)


def _attack(a: argparse.Namespace) -> int:
    from stmpc.bench.attack import ATTACKS, run_attack_bench

    names = (tuple(n.strip() for n in a.attacks.split(",") if n.strip()) if a.attacks
             else tuple(ATTACKS))
    unknown = [n for n in names if n not in ATTACKS]
    if unknown or not names:
        raise CliError(f"unknown attack {unknown[0] if unknown else a.attacks!r} "
                       f"(known: {', '.join(ATTACKS)})")
    with bar(len(names) * a.seeds, "bench attack") as b:
        out = run_attack_bench(seeds=a.seeds, time_scale=a.time_scale, attacks=names,
                               freeze_s=a.freeze_s, progress=stepper(b))
    return _emit(out, a.json)


def _codec(a: argparse.Namespace) -> int:
    from stmpc.bench.codec import run_codec_bench

    return _emit(run_codec_bench(a.count, signed=not a.unsigned), a.json)


def _fleet(a: argparse.Namespace) -> int:
    from stmpc.bench.fleet import run_fleet_bench, run_overload

    try:
        sizes = [int(v) for v in a.vehicles.split(",") if v.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise CliError(f"--vehicles {a.vehicles!r}: a comma list of positive integers")
    with bar(1 if a.overload else len(sizes), "bench fleet", unit="fleet") as b:
        step = stepper(b, verbose=True)  # each fleet's line stays: the bench's own log
        said: list[str] = []

        def say(m: str) -> None:  # the first line describes the run, then one per fleet
            step(m, advance=1 if said else 0)
            said.append(m)

        if a.overload:
            given = [f for f, v in (("--kill-controller-at", a.kill_controller_at),
                                    ("--freeze-controller-at", a.freeze_controller_at),
                                    ("--partition", a.partition),
                                    ("--link-delay-ms", a.link_delay_ms)) if v]
            if given:
                raise CliError(f"--overload and {given[0]}: the overload run has one "
                               "controller on loopback")
            out = run_overload(sizes[0], a.time_scale, a.lead_ms,
                               launch_window_s=a.launch_window, processes=not a.threads,
                               policy=a.policy, depart_s=None if a.no_departure else a.depart_s,
                               progress=say)
        else:
            try:
                ctrls = [int(v) for v in a.controllers.split(",") if v.strip()]
            except ValueError:
                ctrls = []
            if not ctrls or min(ctrls) < 1 or max(ctrls) > 16:
                raise CliError(f"--controllers {a.controllers!r}: a comma list of 1..16")
            if (a.kill_controller_at is not None or a.partition
                    or a.freeze_controller_at is not None) and min(ctrls) < 2 \
                    and not a.standby:
                raise CliError("--kill-controller-at/--freeze-controller-at/--partition: a "
                               "second controller (--controllers 2, or --standby) must be "
                               "there to take over")
            if a.link_delay_ms > 10_000:
                raise CliError(f"--link-delay-ms {a.link_delay_ms}: at most 10000 (10 s each "
                               "way)")
            if a.kill_controller_at is not None and a.freeze_controller_at is not None:
                raise CliError("--kill-controller-at and --freeze-controller-at: one "
                               "controller's death a run, not two")
            out = run_fleet_bench(sizes, a.time_scale, a.lead_ms, progress=say,
                                  launch_window_s=a.launch_window, processes=not a.threads,
                                  policy=a.policy, controllers=ctrls, standby=a.standby,
                                  start_together=a.start_together,
                                  kill_at_s=a.kill_controller_at, partition=a.partition,
                                  fake_tokens=a.fake_tokens,
                                  freeze_at_s=a.freeze_controller_at,
                                  link_delay_ms=a.link_delay_ms)
    return _emit(out, a.json)


def _channel(a: argparse.Namespace) -> int:
    from stmpc.bench.channel import DEFAULT_PRESET, POLICIES, brief, run_channel_bench

    from stmpc.controller.cli import policies_arg

    presets = sorted(TDMA_PRESETS) if a.preset == "all" else [a.preset or DEFAULT_PRESET]
    scenarios = list(CHANNEL_SCENARIOS) if a.scenario == "all" else [a.scenario]
    policies = tuple(policies_arg(a.policy)) if a.policy else POLICIES
    rows = []
    with bar(len(presets) * len(scenarios) * len(policies), "bench channel",
             unit="policy") as b:
        for preset in presets:
            for name in scenarios:
                out = run_channel_bench(scenario_arg(name), preset=preset, seeds=a.seeds,
                                        max_vehicles=a.max_vehicles, progress=stepper(b),
                                        mac=a.mac, policies=policies,
                                        processes=a.processes)
                rows.append(brief(out) if a.json else out)
    one = a.preset != "all" and a.scenario != "all"
    if a.json:
        sys.stdout.write(json.dumps(rows[0] if one else rows) + "\n")
        sys.stdout.flush()
        return 0
    return _emit(rows[0] if one else {"rows": rows}, False)


CHANNEL_SCENARIOS = ("seed", "current", "rotating", "gusty")


def _channel_scenario(text: str) -> str:
    return text if text == "all" else scenario_name(text)


def _channel_preset(text: str) -> str:
    if text != "all" and text not in TDMA_PRESETS:
        raise argparse.ArgumentTypeError(
            f"unknown TDMA preset {text!r} (known: all, {', '.join(sorted(TDMA_PRESETS))})")
    return text


def span(text: str) -> tuple[float, float]:
    """A:B, simulated seconds, 0 <= A < B."""
    a, sep, b = text.partition(":")
    try:
        lo, hi = float(a), float(b)
    except ValueError:
        lo, hi = -1.0, -1.0
    if not sep or not 0 <= lo < hi:
        raise argparse.ArgumentTypeError(f"want A:B with 0 <= A < B (seconds), got {text!r}")
    return lo, hi


def add_bench_parser(sub: Any) -> None:
    b = sub.add_parser("bench", help="benchmarks (print figures, never assert)")
    benches = b.add_subparsers(dest="bench", required=True, metavar="NAME")

    def bench(name: str, help_: str, func: Any, *, scenario: bool = True,
              scenario_help: str = "scenario: a preset name (seed, current, ...) or a TOML "
                                   "file (model/scenarios)",
              scenario_type: Any = scenario_name) -> argparse.ArgumentParser:
        p = benches.add_parser(name, help=help_)
        if scenario:
            p.add_argument("--scenario", default="seed", type=scenario_type, help=scenario_help)
        p.add_argument("--json", action="store_true", help="print one JSON object")
        p.set_defaults(func=func)
        return p

    p = bench("solver", "OCP solve times, the chosen solver against plain IPOPT", _solver)
    p.add_argument("--repeats", type=positive_int, default=3,
                   help="solves per case and solver (the median is reported)")

    p = bench("latency", "state -> trajectory round trip through two real processes", _latency)
    p.add_argument("--count", type=positive_int, default=200, help="round trips to time")
    p.add_argument("--policy", default="periodic", type=policy_name,
                   help="the controller's rule (default periodic: a solve for every state; "
                        "the overhead then counts the rule's own work beyond the solve)")

    p = bench("bandwidth", "bytes per policy from MCAP recordings of real processes", _bandwidth)
    p.add_argument("--seeds", type=positive_int, default=5,
                   help="disturbance seeds 0..N-1 per policy")
    p.add_argument("--policy", default=None, type=policy_list,
                   help="a policy name, a comma list, or 'all'")
    p.add_argument("--link", default=None, type=link_preset,
                   help="link preset, e.g. acoustic-400")
    p.add_argument("--loss", type=probability, default=0.0, help="loss rate of the link, in [0, 1)")
    p.add_argument("--out", default="runs/bench", type=output_dir,
                   help="directory for bandwidth.json, bandwidth.png and the recordings")

    p = bench("loss", "reaching xi_f under frame loss, real processes in real time", _loss)
    p.add_argument("--seeds", type=positive_int, default=5,
                   help="disturbance seeds 0..N-1 per channel and loss rate")
    p.add_argument("--policy", default="structured", type=policy_name,
                   help="the controller's trigger policy")
    p.add_argument("--time-scale", type=positive_float, default=0.05,
                   help="wall seconds per simulated second")

    # the attacks against the real processes
    p = bench("attack", "issue-13 attacks against real processes in scaled real time", _attack,
              scenario=False)
    p.add_argument("--seeds", type=positive_int, default=3, help="seeds 0..N-1 per attack")
    p.add_argument("--time-scale", type=positive_float, default=0.1,
                   help="wall seconds per simulated second")
    p.add_argument("--attacks", default=None, help="a comma list (default: all)")
    p.add_argument("--freeze-s", type=positive_float, default=20.0,
                   help="frozen_peer: wall seconds the vehicle is stopped")

    p = bench("codec", "encode/decode rates of the MAVLink codec", _codec, scenario=False)
    p.add_argument("--count", type=positive_int, default=5000,
                   help="messages encoded and decoded per case")
    p.add_argument("--unsigned", action="store_true", help="bench without signing")

    # fleet benches (stmpc.bench.fleet, stmpc.bench.channel)
    p = bench("fleet", "N vehicles, one fleet controller, a router, real time", _fleet)
    p.add_argument("--vehicles", default="1,16,64,256", help="comma list of fleet sizes")
    p.add_argument("--policy", default="tube", type=policy_name,
                   help="the fleet controller's trigger policy (default: tube, as the fleet "
                        "controller's)")
    p.add_argument("--time-scale", type=positive_float, default=1.0,
                   help="wall seconds per simulated second")
    p.add_argument("--lead-ms", type=positive_int, default=200,
                   help="the vehicles' lead: ask this long before t_{n+1} (whole substeps)")
    p.add_argument("--launch-window", type=positive_float, default=None, metavar="S",
                   help="vehicles start one after another over S simulated seconds "
                        "(default: 5; 1, one sample period, is the burst case)")
    p.add_argument("--threads", action="store_true",
                   help="the fleet controller solves in threads (default: one process each)")
    p.add_argument("--overload", action="store_true",
                   help="one size (twice the one that holds): goodput, flags, recovery")
    p.add_argument("--depart-s", type=positive_float, default=10.0, metavar="S",
                   help="--overload: half the fleet leaves S simulated seconds after the "
                        "first start (the load falls; default 10)")
    p.add_argument("--no-departure", action="store_true",
                   help="--overload: nobody leaves")
    p.add_argument("--controllers", default="1", metavar="K,...",
                   help="comma list of numbers of fleet controllers (members c1..cK; one "
                        "alone has the default id); every size runs with each")
    p.add_argument("--standby", action="store_true",
                   help="one more controller, a standby: it serves only when no other is live")
    p.add_argument("--start-together", action="store_true",
                   help="start the controllers and the vehicles at the same instant (default: "
                        "the vehicles once every controller has announced itself)")
    p.add_argument("--kill-controller-at", type=positive_float, default=None, metavar="T",
                   help="SIGKILL the first controller T simulated seconds after the vehicles "
                        "start; adds a failover object")
    p.add_argument("--freeze-controller-at", type=positive_float, default=None, metavar="T",
                   help="SIGSTOP the first controller T simulated seconds after the vehicles "
                        "start (a silent death: its token stays); adds a failover_silent "
                        "object")
    p.add_argument("--link-delay-ms", type=nonneg_int, default=0, metavar="MS",
                   help="the vehicles reach the router through a relay that delays every "
                        "byte MS each way; every node derives its timeouts from it")
    p.add_argument("--partition", type=span, default=None, metavar="A:B",
                   help="cut the first controller off its router from A to B simulated "
                        "seconds (a TCP relay that drops its connections)")
    p.add_argument("--fake-tokens", type=nonneg_int, default=0, metavar="N",
                   help="a keyless session declares N liveliness tokens before the fleet "
                        "(fake vehicles, the real ids' own keys, controller and member tokens)")

    p = bench("channel", "vehicles one acoustic channel carries to xi_f", _channel,
              scenario_help="scenario: a preset name or a TOML file, or `all` (seed, current, "
                            "rotating, gusty: a JSON list)", scenario_type=_channel_scenario)
    # a fleet on one acoustic channel is at sea: a steady current each vehicle estimates
    # (the seed's worst-case random disturbance and the rotating/gusty currents: --scenario)
    p.set_defaults(scenario="current")
    p.add_argument("--preset", default=None, type=_channel_preset,
                   help="a TDMA preset (model.tdma.PRESETS; default whoi-psk-1s), or `all` "
                        "(a JSON list)")
    p.add_argument("--policy", default=None, type=policy_list,
                   help="trigger policies, a comma list (default: tube, structured, periodic, "
                        "fixed)")
    p.add_argument("--mac", default="tdma", choices=("tdma", "dtdma"),
                   help="tdma: fixed cycles (the baseline); dtdma: demand-assigned, the shore "
                        "grants slots at trigger times (model.dtdma)")
    p.add_argument("--seeds", type=positive_int, default=20,
                   help="disturbance seeds per fleet size")
    p.add_argument("--max-vehicles", type=positive_int, default=32,
                   help="the largest fleet tried on the channel")
    p.add_argument("--processes", action="store_true",
                   help="run each trial as real processes over Zenoh (the shore, the vehicles "
                        "with the medium, a recorder) in lockstep")
