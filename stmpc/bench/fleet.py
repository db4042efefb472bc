"""`stmpc bench fleet`: N vehicles (one fleet simulator process), ONE fleet controller process
and a router, all on loopback in client mode, real time (x ``time_scale``), the seed scenario,
disturbance seeds 0..N-1.

Defaults, as a fleet would run: the fleet controller's default trigger rule (``tube``, the
project's best sound rule, docs/theory.md), solver processes, and the vehicles launched one
after another over ``DEFAULT_LAUNCH_WINDOW_S`` (5 s) of simulated time (``launch_window_s``;
a one-period window is the burst case). The set-up is printed on stderr.

Per N, from the processes' own reports: vehicles in xi_f at the end, late plans (accepted
after their start), retries (every request asked again, the START's included: 0 means no
request but the first of each trigger went out), failsafe entries, the controller's CPU per
vehicle-run (its process time / N), the peak RSS of the three processes together, and the
wall time of the run.

``--overload``: the same at the given N (twice the N that holds), plus what shows whether the
fleet collapses or degrades gracefully and recovers: goodput (on-time answers per second)
against capacity (the most answers the controller gave in any 5 s), vehicles converged or
flagged in failsafe, and recovery once the load falls: half the fleet (every second vehicle)
leaves ``depart_s`` simulated seconds after the first start; the late answers after that,
and whether every vehicle that stayed converged and left failsafe.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from stmpc.controller.fleet import DEFAULT_FLEET_POLICY
from stmpc.protocol import generate_key, load_key
from stmpc.protocol.keyring import write_member_key
from stmpc.demo import Child, free_port, in_private_work_dir, spawn_node
from stmpc.fleet_sim import DEFAULT_LAUNCH_WINDOW_S
from stmpc.model.scenario import load_scenario
from stmpc.controller.bounds_log import read_bounds_log
from stmpc.simulate import check_fleet_reports

__all__ = ["run_fleet_bench", "run_fleet_once"]


def _vmhwm_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _result(child: Child, timeout_s: float) -> dict[str, Any]:
    try:
        out, _ = child.proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        child.proc.kill()
        child.proc.communicate()
        raise RuntimeError(f"{child.name} did not finish in {timeout_s} s:\n"
                           f"{child.stderr()}") from None
    if child.proc.returncode != 0:
        raise RuntimeError(f"{child.name} exited {child.proc.returncode}:\n{child.stderr()}")
    return json.loads(out.strip().splitlines()[-1])


def describe(vehicles: list[int] | int, time_scale: float, policy: str,
             launch_window_s: float | None, processes: bool, lead_ms: int) -> str:
    window = DEFAULT_LAUNCH_WINDOW_S if launch_window_s is None else launch_window_s
    return (f"fleet: {vehicles} vehicles, x{time_scale}, policy {policy}, launch window "
            f"{window:g} s (simulated), initial lead {lead_ms} ms (then adaptive), solver "
            f"{'processes' if processes else 'threads'}")


def _cpu_s(pid: int) -> float:
    """CPU (user + system) of a live process and its children (its solver processes)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    pids = [pid]
    try:
        for t in Path(f"/proc/{pid}/task").iterdir():
            pids += [int(c) for c in (t / "children").read_text().split()]
    except OSError:
        pass
    for p in pids:
        try:
            f = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(f[11]) + int(f[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


def controller_ids(controllers: int, standby: bool) -> list[str]:
    """Member ids: "" for one lone controller (the default id), c1..cK otherwise; the
    standby (``--standby``: one more, serving only when no other is live) is last."""
    if controllers == 1 and not standby:
        return [""]
    return [f"c{i}" for i in range(1, controllers + 1 + (1 if standby else 0))]


def _declare_fakes(endpoint: str, n: int, real_ids: list[str]) -> tuple[Any, list[Any]]:
    """A keyless session declaring ``n`` liveliness tokens: stmpc/fake<i>/alive/vehicle and,
    among them, one on each real vehicle's own key (its id claimed first), a controller token
    for each real vehicle and a member token for every controller id c1..c8."""
    import zenoh

    from stmpc.bus.transport import TransportOptions, zenoh_config

    session = zenoh.open(zenoh_config(TransportOptions(mode="client", connect=(endpoint,))))
    keys = [f"stmpc/{v}/alive/vehicle" for v in real_ids[: n // 4]]
    keys += [f"stmpc/{v}/alive/controller" for v in real_ids[: n // 4]]
    keys += [f"stmpc-fleet/alive/c{i}" for i in range(1, 9)]
    keys += [f"stmpc/fake{i}/alive/vehicle" for i in range(max(0, n - len(keys)))]
    tokens = [session.liveliness().declare_token(k) for k in keys[:n]]
    return session, tokens


@in_private_work_dir("stmpc-fleet-")  # the key, the children's stderr: removed at exit
def run_fleet_once(work: Path, vehicles: int, time_scale: float = 1.0, lead_ms: int = 200,
                   scenario: str = "seed", policy: str = DEFAULT_FLEET_POLICY,
                   stagger: bool = True, launch_window_s: float | None = None,
                   processes: bool = True,
                   depart: tuple[float, float] | None = None, controllers: int = 1,
                   standby: bool = False, start_together: bool = False,
                   kill_at_s: float | None = None,
                   partition: tuple[float, float] | None = None,
                   fake_tokens: int = 0, freeze_at_s: float | None = None,
                   link_delay_ms: int = 0) -> dict[str, Any]:
    """One run; returns the processes' reports (``sim``, ``controllers``) and the figures.
    Times (``kill_at_s``, ``freeze_at_s``, ``partition``) are simulated seconds after
    fleet-sim started. ``freeze_at_s``: SIGSTOP the first controller then (a silent death:
    its session stays open, so the router keeps its token; it announces nothing).
    ``link_delay_ms``: fleet-sim reaches the router through a relay that delays every byte
    that long each way (the vehicles behind a slow link, the members on shore beside the
    router), and every node is told the round trip (``--link-rtt-ms``)."""
    from stmpc.bench.cut import CutRelay

    key = work / "fleet.key"
    generate_key(str(key))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    children: list[Child] = []
    relay: CutRelay | None = None
    fakes: Any = None
    ids = controller_ids(controllers, standby)
    killed: str | None = None
    kill_unix: float | None = None
    cut_unix: tuple[float, float] | None = None
    killed_cpu = killed_rss = 0.0
    frozen_unix: float | None = None
    slow: CutRelay | None = None
    rtt = ["--link-rtt-ms", str(2 * link_delay_ms)] if link_delay_ms else []
    try:
        router = spawn_node("router", ["router", "--listen", endpoint], work, children)
        assert router.proc.stdout is not None
        if not json.loads(router.proc.stdout.readline() or "{}").get("ready"):
            raise RuntimeError(f"router did not start:\n{router.stderr()}")
        if fake_tokens:
            fakes = _declare_fakes(endpoint, fake_tokens, [f"auv{i}" for i in
                                                           range(1, vehicles + 1)])
        window = DEFAULT_LAUNCH_WINDOW_S if launch_window_s is None else launch_window_s
        run_s = (45 + window) * time_scale  # seed: 45 samples of 1 s
        stay = vehicles - (0 if depart is None else
                           sum(1 for i in range(vehicles)
                               if int((i + 1) * depart[0]) > int(i * depart[0])))
        if partition is not None:
            relay = CutRelay(port)  # the first controller reaches the router through it
        if link_delay_ms:
            slow = CutRelay(port, delay_s=link_delay_ms / 1000)  # fleet-sim's way in
        ctrls: dict[str, Child] = {}
        # Rule: each member holds its own key file, not the fleet key (protocol.keyring):
        # the fleet-sim, which plays every vehicle, and this issuer hold the fleet key
        fleet = load_key(key)
        member_keys = {cid: write_member_key(
            work / f"member-{cid or '-'}.key", fleet, cid, ids,
            [f"auv{i}" for i in range(1, vehicles + 1)]) for cid in ids}
        for n, cid in enumerate(ids):
            ep = relay.endpoint if relay is not None and n == 0 else endpoint
            ctrls[cid] = spawn_node(f"controller{n + 1}", [
                "controller", "--fleet", "--scenario", scenario, "--policy", policy, "--key",
                str(member_keys[cid]), "--mode", "client", "--connect", ep,
                "--runs", str(max(1, stay)), "--time-scale", str(time_scale),
                "--until-idle", "5", "--prebuild", str(vehicles), "--controller-id", cid,
                "--bounds-log", str(work / f"bounds-{cid or '-'}.jsonl"),
                # the members share this machine's cores: solver workers split them
                "--workers", str(max(1, (os.cpu_count() or 1) // len(ids))),
                *(["--standby"] if standby and n == len(ids) - 1 else []),
                *([] if not os.environ.get("STMPC_ADMIT_RATE") else
                  ["--admit-rate", os.environ["STMPC_ADMIT_RATE"]]),
                *([] if processes else ["--threads"]), *rtt], work, children)
        if not start_together:  # every member announced before the vehicles come
            deadline = time.monotonic() + 60
            for c in ctrls.values():
                while "announced" not in c.stderr():
                    if time.monotonic() > deadline or c.proc.poll() is not None:
                        raise RuntimeError(f"{c.name} did not announce:\n{c.stderr()}")
                    time.sleep(0.05)
        sim_args = ["fleet-sim", "--scenario", scenario, "--key", str(key), "--mode",
                    "client", "--connect", endpoint if slow is None else slow.endpoint,
                    "--vehicles", str(vehicles), "--realtime", "--time-scale", str(time_scale),
                    "--lead-ms", str(lead_ms), *rtt]
        if not stagger:
            sim_args.append("--no-stagger")
        sim_args += ["--launch-window", str(window)]
        if depart is not None:
            sim_args += ["--depart", f"{depart[0]}@{depart[1]}"]
        sim = spawn_node("fleet-sim", sim_args, work, children)
        t_sim = time.monotonic()
        events = []
        if kill_at_s is not None:
            events.append((kill_at_s * time_scale, "kill"))
        if freeze_at_s is not None:
            events.append((freeze_at_s * time_scale, "freeze"))
        if partition is not None:
            events += [(partition[0] * time_scale, "cut"), (partition[1] * time_scale, "heal")]
        for at, what in sorted(events):
            while time.monotonic() - t_sim < at and sim.proc.poll() is None:
                time.sleep(0.02)
            if what in ("kill", "freeze"):
                killed = ids[0]  # (its report never comes; a frozen one is killed at the end)
                killed_cpu = _cpu_s(ctrls[killed].proc.pid)
                killed_rss = _vmhwm_mb(ctrls[killed].proc.pid)
                # SIGKILL: no goodbye, no undeclared token; SIGSTOP: its session stays
                ctrls[killed].proc.send_signal(signal.SIGKILL if what == "kill"
                                               else signal.SIGSTOP)
                if what == "kill":
                    kill_unix = time.time()
                else:
                    frozen_unix = time.time()
            elif what == "cut" and relay is not None:
                relay.cut()
                cut_unix = (time.time(), 0.0)
            elif relay is not None and cut_unix is not None:
                relay.heal()
                cut_unix = (cut_unix[0], time.time())
        s = _result(sim, run_s * 3 + 120)
        reports = {cid: _result(c, 60) for cid, c in ctrls.items() if cid != killed}
        router_rss = _vmhwm_mb(router.proc.pid)
        router.proc.send_signal(signal.SIGINT)
        router.proc.wait(timeout=20)
    finally:
        if fakes is not None:
            fakes[0].close()
        for r in (relay, slow):
            if r is not None:
                r.close()
        for ch in children:
            if ch.proc.poll() is None:
                ch.proc.kill()
                ch.proc.wait()
    t = s["totals"]
    # what each member streamed as it answered (controller.bounds_log): the killed or frozen
    # member's plans are checked too, and its eq. 24 figures counted
    logs = {cid: read_bounds_log(work / f"bounds-{cid or '-'}.jsonl") for cid in ids}
    lost = {} if killed is None else logs[killed]["eq24"]
    cpu = sum(c["cpu_s"] for c in reports.values()) + killed_cpu
    row = {
        "vehicles": vehicles,
        "controllers": len(ids),
        "time_scale": time_scale,
        "in_terminal_set": t["in_terminal_set"],
        "late_plans": t["late_plans"],
        "retries": t["retries"],
        "failsafe_entries": t["failsafe_entries"],
        "double_control": t["double_control"],
        "controller_cpu_s_per_vehicle_run": round(cpu / vehicles, 4),
        "controller_cpu_s": round(cpu / vehicles, 4),  # (the same; the older name)
        "rss_mb_total": round(sum(c["rss_mb"] for c in reports.values()) + s["rss_mb"]
                              + router_rss + killed_rss, 1),  # (the killed one's main process)
        "wall_s": round(s["wall_s"], 2),
        "lease_changes": t["lease_changes"],
        "member_changes": len(s.get("members") or []),  # the vehicles' view of the members
        "refused_not_holder": t["not_holder"], "refused_old_epoch": t["old_epoch"],
        "refused_handover": t["handover"], "dry_samples": t["dry_samples"],
        # eq. 24 at the members that finished, and at a killed or frozen one up to its last
        # answer (its bounds log): checks it made after its last answer are lost
        **{k: sum(c["totals"].get(src, 0) for c in reports.values())
           + sum(f[i] for f in lost.values()) for i, (k, src) in enumerate((
               ("lyapunov_violations", "lyapunov_violations"),
               ("lyapunov_checks", "lyapunov_checks"),
               ("lyapunov_voided", "promises_voided"), ("unknown_leads", "unknown_leads")))},
        # the certificate's bound at every substep, each vehicle's deviations against the
        # bounds of every member's plans it ran, a killed or frozen member's included
        **check_fleet_reports(load_scenario(scenario), s, [
            *reports.values(),
            *({"vehicles": {vid: {"bounds": b} for vid, b in lg["bounds"].items()}}
              for lg in logs.values())]),
        "bounds_log_cut_lines": sum(lg["cut"] for lg in logs.values()),
        "served_by": {cid or "-": sum(1 for v in s["vehicles"].values() if v.get("lease")
                                      and v["lease"]["holder"] == cid) for cid in ids},
    }
    if standby:
        row["standby"] = ids[-1]
    if fake_tokens:
        row["fake_tokens"] = fake_tokens
        row["proved_by_hello"] = sum(c["proved_by_hello"] for c in reports.values())
    if kill_unix is not None and killed is not None:
        row["failover"] = failover_figures(s, killed, kill_unix)
        row["failover"]["killed"] = killed
        if killed_cpu:
            row["failover"]["killed_cpu_s_read_before_kill"] = round(killed_cpu, 2)
    if frozen_unix is not None and killed is not None:
        row["failover_silent"] = {**failover_figures(s, killed, frozen_unix), "frozen": killed}
        if killed_cpu:
            row["failover_silent"]["frozen_cpu_s_read_before"] = round(killed_cpu, 2)
    for k in ("failover", "failover_silent"):
        if k in row:  # the new holders' answers to the last request heard, at take-over
            row[k]["taken_over_requests"] = sum(c.get("taken_over_requests", 0)
                                                for c in reports.values())
    if link_delay_ms:
        row["link_delay_ms_each_way"] = link_delay_ms
    if cut_unix is not None and partition is not None:
        row["partition"] = {**failover_figures(s, ids[0], cut_unix[0]),
                            "cut": ids[0], "from_s": partition[0], "to_s": partition[1]}
    c0 = next(iter(reports.values()))
    return {"row": row, "sim": s, "controller": c0, "controllers": reports,
            "rss_mb": {"controllers": {k or "-": v["rss_mb"] for k, v in reports.items()},
                       "fleet_sim": s["rss_mb"], "router": router_rss}}


def failover_figures(sim: dict[str, Any], lost: str, at_unix: float) -> dict[str, Any]:
    """From the vehicles' lease histories: the vehicles that ``lost`` held at ``at_unix``
    and that went to another member after it (``reassigned``); per vehicle the gap, from
    ``at_unix`` or from when it began asking for a plan (if later) to the first plan of its
    new holder, for the vehicles that asked before that plan came; their dry samples; the
    double control of the whole fleet."""
    reassigned, gaps, dry = 0, [], 0
    for v in sim["vehicles"].values():
        lease = v.get("lease")
        if not lease:
            continue
        hist = lease["history"]
        before = [h for h in hist if h[0] <= at_unix]
        if not before or before[-1][1] != lost:
            continue
        after = [h for h in hist if h[0] > at_unix and h[1] != lost]
        if not after:
            continue
        reassigned += 1
        dry += v.get("dry_samples", 0)
        first = after[0]
        if first[2] is not None and first[3] is not None:
            gaps.append(first[2] - max(at_unix, first[3]))
    return {"reassigned": reassigned, "max_gap_s": round(max(gaps), 3) if gaps else None,
            "gaps_measured": len(gaps), "dry_samples": dry,
            "double_control": sim["totals"]["double_control"]}


def check_bench_lead(lead_ms: int, scenario: str) -> None:
    """--lead-ms as fleet-sim checks it (CliError, one line, before any process starts)."""
    from stmpc.bus.cli import check_lead, scenario_arg

    check_lead(lead_ms, scenario_arg(scenario))


def run_fleet_bench(vehicles: list[int], time_scale: float = 1.0, lead_ms: int = 200,
                    scenario: str = "seed", progress: Any = None,
                    launch_window_s: float | None = None,
                    processes: bool = True, policy: str = DEFAULT_FLEET_POLICY,
                    stagger: bool = True, controllers: list[int] | None = None,
                    **lease: Any) -> dict[str, Any]:
    """Per fleet size and per number of controllers (``lease``: run_fleet_once's
    standby, start_together, kill_at_s, partition, fake_tokens)."""
    check_bench_lead(lead_ms, scenario)
    if progress is not None:
        progress(describe(vehicles, time_scale, policy,
                          launch_window_s if stagger else 0.0, processes, lead_ms))
    runs = []
    for n, k in [(n, k) for k in (controllers or [1]) for n in vehicles]:
        t0 = time.monotonic()
        r = run_fleet_once(n, time_scale, lead_ms, scenario, policy, stagger=stagger,
                           launch_window_s=launch_window_s, processes=processes,
                           controllers=k, **lease)
        runs.append(r["row"])
        if progress is not None:
            t = r["sim"]["totals"]
            progress(f"fleet: {n} vehicles, {k} controllers x{time_scale}: {r['row']} "
                     f"(start retries {t['start_retries']}, retries after the first plan "
                     f"{t['retries_after_start']}, first-plan timeouts "
                     f"{t['first_plan_timeouts']}, lyapunov violations "
                     f"{r['controller']['totals']['lyapunov_violations']}; admission: "
                     f"{t['start_delayed']} vehicles started later than launched, by up to "
                     f"{t['start_delay_max_s']} s; "
                     f"{time.monotonic() - t0:.0f} s; controller totals "
                     f"{r['controller']['totals']}; max queue {r['controller']['max_queue']}; "
                     f"rss MB {r['rss_mb']}; sim cpu {r['sim']['cpu_s']:.1f} s)")
    return {"runs": runs}


def run_overload(vehicles: int, time_scale: float, lead_ms: int = 200,
                 scenario: str = "seed", launch_window_s: float | None = None,
                 processes: bool = True, policy: str = DEFAULT_FLEET_POLICY,
                 stagger: bool = True, depart_s: float | None = 10.0,
                 progress: Any = None) -> dict[str, Any]:
    """Twice the N that holds: goodput against capacity, converged or flagged, recovery.

    capacity: the answers per second the controller gave in its busiest 5 s window (5 s of
    the vehicles' clock), its queue full; goodput_of_capacity: the on-time share of those;
    demand: states per second over the run; goodput: on-time answers per second over it.
    Recovery: half the fleet leaves ``depart_s`` simulated seconds after the first start
    (None: nobody leaves); the figures of the vehicles that stayed, and the late answers
    after the departure."""
    check_bench_lead(lead_ms, scenario)
    depart = None if depart_s is None else (0.5, depart_s)
    if progress is not None:
        progress(describe(vehicles, time_scale, policy,
                          launch_window_s if stagger else 0.0, processes, lead_ms)
                 + ("" if depart is None else f"; half the fleet leaves {depart_s:g} s "
                    "(simulated) after the first start"))
    r = run_fleet_once(vehicles, time_scale, lead_ms, scenario, policy, stagger=stagger,
                       launch_window_s=launch_window_s, processes=processes, depart=depart)
    c, s = r["controller"], r["sim"]
    tot = c["totals"]
    answers = tot["trajectories_sent"]
    on_time = answers - tot["late"]
    run_s = max(s["wall_s"], 1e-9)
    # capacity: the most answers the controller gave in any 5 s window (at its busiest,
    # with its queue full); goodput: the on-time share of the answers in that window
    ans, late = sorted(c["answered_at_s"]), sorted(c["late_at_s"])
    window = 5.0 * time_scale
    best, best_t = 0, 0.0
    j = 0
    for i, t in enumerate(ans):
        while ans[j] < t - window:
            j += 1
        if i - j + 1 > best:
            best, best_t = i - j + 1, t
    late_in = sum(1 for t in late if best_t - window <= t <= best_t)
    capacity = best / window
    goodput_busy = (best - late_in) / window
    demand = tot["states"] / run_s
    goodput = on_time / run_s
    stayed = {vid: v for vid, v in s["vehicles"].items() if not v.get("departed")}
    flagged = [v for v in stayed.values() if v.get("failsafe_entries")]
    neither = [vid for vid, v in stayed.items()
               if not v["in_terminal_set"] and not v.get("failsafe_entries")]
    late_at = c["late_at_s"]
    # recovery: the controller's times (s after its start) against the departure
    dep = s.get("departed_at_unix")
    dep_s = None if dep is None else round(dep - c["started_at_unix"], 3)
    late_after = None if dep_s is None else [t for t in late_at if t > dep_s]
    return {
        "overload": {
            **r["row"],
            "requests": tot["states"], "answers": answers, "coalesced": tot["coalesced"],
            "late_answers": tot["late"],
            "demand_per_s": round(demand, 2),
            "capacity_per_s": round(capacity, 2),
            "goodput_per_s": round(goodput, 2),
            "goodput_at_capacity_per_s": round(goodput_busy, 2),
            "goodput_of_capacity": round(goodput_busy / capacity, 3) if capacity else None,
            "busiest_window_ends_s": best_t,
            "goodput_of_demand": round(on_time / max(1, tot["states"]), 3),
            "departed": s["totals"]["departed"],
            "stayed": len(stayed),
            "converged": s["totals"]["in_terminal_set"],
            "flagged_failsafe": len(flagged),
            "first_plan_timeouts": s["totals"]["first_plan_timeouts"],
            "neither_converged_nor_flagged": len(neither),
            "neither_detail": [{k: s["vehicles"][vid].get(k) for k in
                                ("accepted", "samples", "dry_samples", "late_trajectories",
                                 "start_retries", "retries")} for vid in neither[:10]],
            "recovered_from_failsafe": sum(v.get("recovered", 0) for v in stayed.values()),
            "ended_in_failsafe": sum(1 for v in stayed.values() if v.get("ended_in_failsafe")),
            "stayed_not_converged": sum(1 for v in stayed.values()
                                        if not v["in_terminal_set"]),
            "departed_at_s": dep_s,
            "late_answers_after_departure": None if late_after is None else len(late_after),
            "last_late_answer_s": max(late_at) if late_at else None,
            "controller_wall_s": round(c["wall_s"], 2),
            "admission_waits": c["admission_waits"],
            "admission_wait_max_s": c["admission_wait_max_s"],
            "start_delayed": s["totals"]["start_delayed"],
            "start_delay_max_s": s["totals"]["start_delay_max_s"],
            "max_queue": c["max_queue"],
            "rss_mb": r["rss_mb"],
        }
    }
