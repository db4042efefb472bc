"""`stmpc bench channel`: how many vehicles ONE emulated acoustic channel (a TDMA preset of
``model.tdma``) carries to xi_f, per trigger policy.

In process and in simulated time (the channel, not the CPU, is the limit here): N vehicles
(each a real :class:`Vehicle` with its own signing key and codec) and their N
:class:`Controller` objects topside share one half-duplex medium; every frame is encoded,
queued for its owner's slot, carried or held by the slot's byte and frame limits, and decoded
on arrival. Vehicle i's clock starts at its own slot and it asks with lead L_i (the time from
its slot to the downlink slot's end), so requests leave in its slot; every policy's interval
is snapped to the slot (:class:`controller.slots.SlotPolicy`), ``periodic`` included (it then
asks every cycle).

A size N is carried when every vehicle reaches xi_f in every trial; the trials at N give
``seeds`` vehicle-runs at least (seeds 0, 1, ... handed out N at a time), so each size is
judged on >= 20 disturbance draws by default. ``vehicles_carried`` is the largest N carried,
found by trying N = 1, 2, ... up to the first that is not (the count is not monotone in
principle; the first failure is where it stops, and the JSON says which N failed).
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

from stmpc.bench.dtdma_link import DemandMaster, DemandMedium, max_frame
from stmpc.bench.tdma_link import TdmaMaster, TdmaMedium
from stmpc.controller.controller import Controller
from stmpc.model.dtdma import max_part_samples, min_lead_s
from stmpc.model.scenario import Scenario
from stmpc.model.tdma import PRESETS, TdmaProfile
from stmpc.protocol import InputTrajectory, Mode, VehicleState
from stmpc.simulate import check_sub_bounds, plan_desync
from stmpc.vehicle_sim.vehicle import Vehicle

__all__ = ["DEFAULT_PRESET", "MACS", "POLICIES", "brief", "run_channel_bench",
           "run_demand_channel", "run_shared_channel"]

DEFAULT_PRESET = "whoi-psk-1s"
POLICIES = ("tube", "structured", "periodic", "fixed")
MACS = ("tdma", "dtdma")


def run_shared_channel(scenario: Scenario, policy: str, seeds: list[int],
                       profile: TdmaProfile) -> dict[str, Any]:
    """N = len(seeds) vehicles on one channel; per vehicle: in xi_f, late plans, dry samples.
    The shore (:class:`TdmaMaster`) and the vehicles with the medium (:class:`TdmaMedium`) in
    this process; ``stmpc.bench.channel_procs`` runs the same two in two processes."""
    fleet_key = os.urandom(32)
    master = TdmaMaster(scenario, policy, len(seeds), profile, fleet_key)
    medium = TdmaMedium(scenario, seeds, profile, fleet_key)
    desyncs = [0] * len(seeds)

    def accepted(i: int, traj: InputTrajectory) -> None:
        desyncs[i] += int(plan_desync(medium.vehicles[i], master.controllers[i], traj) > 1e-9)

    medium.run(master.hear, accepted)
    runs = _runs(scenario, medium.vehicles, master.controllers, desyncs)
    return {"runs": runs, **medium.figures(), "unreserved": master.unreserved,
            "snapped": sum(c.policy.snapped for c in master.controllers)}


def run_demand_channel(scenario: Scenario, policy: str, seeds: list[int],
                       profile: TdmaProfile, mac_seed: int = 0) -> dict[str, Any]:
    """N = len(seeds) vehicles on one demand-assigned channel (``model.dtdma``): the shore
    (:class:`DemandMaster`) and the vehicles with the medium (:class:`DemandMedium`) in this
    process; ``stmpc.bench.channel_procs`` runs the same two in two processes. Every policy's
    interval is at least the shortest lead a grant gives
    (:class:`controller.slots.GrantPolicy`), ``periodic`` included."""
    fleet_key = os.urandom(32)
    epoch = time.time()
    master = DemandMaster(scenario, policy, len(seeds), profile, fleet_key, epoch)
    medium = DemandMedium(scenario, seeds, profile, fleet_key, epoch, mac_seed)
    desyncs = [0] * len(seeds)

    def accepted(i: int, traj: InputTrajectory) -> None:
        desyncs[i] += int(plan_desync(medium.vehicles[i], master.controllers[i], traj) > 1e-9)

    medium.run(lambda o, f, t: master.hear(o, f, t, medium.channel), master.sign, accepted)
    runs = _runs(scenario, medium.vehicles, master.controllers, desyncs)
    return {"runs": runs, **medium.figures(master.refused), "unreserved": master.unreserved[0],
            "snapped": sum(c.policy.snapped for c in master.controllers)}


def _runs(scenario: Scenario, vehicles: list[Vehicle], controllers: list[Controller],
          desyncs: list[int]) -> list[dict[str, Any]]:
    runs = []
    for v, c, d in zip(vehicles, controllers, desyncs, strict=True):
        checked, exceeded = check_sub_bounds(scenario, v.history, c.bounds_sub,
                                             c.lead_bounds_sub, late_starts=v.late_starts)
        first = next((t[0] for t in v.transitions if t[2] == Mode.MPC), None)
        runs.append({"in_terminal_set": bool(scenario.in_terminal_set(v.history.states[v.k])),
                     "late": v.late, "dry_samples": v.dry_samples, "plan_desyncs": d,
                     "first_plan_sample": first,
                     "bound_checks": checked, "bound_exceedances": exceeded,
                     "eq24_checks": c.lyapunov_checks, "eq24_violations": c.lyapunov_violations})
    return runs


def _carried(scenario: Scenario, policy: str, profile: TdmaProfile, draws: int,
             max_vehicles: int, mac: str = "tdma", processes: bool = False) -> dict[str, Any]:
    """The largest N carried (every vehicle in xi_f and 0 dry samples in every trial at N),
    trying N = 1, 2, ... up to the first N not carried. Bits per vehicle-mission (both ways,
    every transmission) over the trials at the largest N carried (N = 1 if none); dry samples
    and vehicles in xi_f of the trial that failed (of the last trial where none failed)."""
    if processes:
        import functools

        from stmpc.bench.channel_procs import run_channel_procs

        run = functools.partial(run_channel_procs, mac=mac)
    else:
        run = run_shared_channel if mac == "tdma" else run_demand_channel
    best = 0
    failed_at = None
    checks = {"bound_checks": 0, "bound_exceedances": 0, "eq24_checks": 0,
              "eq24_violations": 0, "late_plans": 0,
              "plan_desyncs": 0}  # over every run made for this policy
    bits: list[int] = []
    last: list[dict[str, Any]] = []
    dropped = 0
    for n in range(1, max_vehicles + 1):
        trials = math.ceil(draws / n)
        ok = True
        at_n: list[int] = []
        for r in range(trials):
            res = run(scenario, policy, list(range(r * n, (r + 1) * n)), profile)
            for one in res["runs"]:
                for key in checks:
                    checks[key] += one["late" if key == "late_plans" else key]
            at_n += [8 * b for b in res["sent_bytes"]]
            last, dropped = res["runs"], res["dropped"]
            # carried: in xi_f at the end, and never out of plan on the way (a vehicle that
            # sat in failsafe for want of a slot was not carried, even if it got there)
            if not all(one["in_terminal_set"] and one["dry_samples"] == 0
                       for one in res["runs"]):
                ok = False
                break
        if ok or n == 1:
            bits = at_n
        if not ok:
            failed_at = n
            break
        best = n
    out = {"vehicles_carried": best,
           "bits_per_vehicle_mission": round(sum(bits) / len(bits)) if bits else 0,
           "dry_samples": sum(one["dry_samples"] for one in last),
           "in_terminal_set": sum(one["in_terminal_set"] for one in last),
           "first_failure_at": failed_at, **checks}
    if best == 0:
        one = last[0]
        first = one["first_plan_sample"]
        ran = "no plan ran" if first is None else f"the first plan ran from sample {first}"
        out["reason"] = (f"N = 1 is not carried: {ran} (of {scenario.run.samples} samples); "
                         f"{'in' if one['in_terminal_set'] else 'not in'} xi_f at the end, "
                         f"{one['dry_samples']} dry samples, {one['late']} late plans, "
                         f"frames dropped as larger than the channel carries: {dropped}")
    return out


def _infeasible(profile: TdmaProfile, mac: str, horizon: int,
                period_s: float) -> str | None:
    """Why no vehicle can be carried on this preset at all, or None."""
    state = max_frame(VehicleState)
    if state > profile.frame_bytes:
        return (f"the largest signed state ({state} B) does not fit one "
                f"{profile.frame_bytes} B frame")
    if mac == "tdma":
        return None
    cap = min(max_part_samples(profile), horizon)
    lead = max(1, math.ceil(min_lead_s(profile, state) / period_s - 1e-9))
    if cap < 2 * lead:
        return (f"a request and its answer take {min_lead_s(profile, state):.1f} s on the air "
                f"({lead} samples of lead), a plan covers its interval and the lead past it "
                f"(>= {2 * lead} samples), one {profile.frame_bytes} B broadcast carries {cap}")
    return None


JSON_KEYS = ("vehicles_carried", "bits_per_vehicle_mission", "dry_samples", "in_terminal_set")


def run_channel_bench(scenario: Scenario, preset: str | None = None, seeds: int = 20,
                      max_vehicles: int = 32,
                      policies: tuple[str, ...] = POLICIES,
                      progress: Any = None, mac: str = "tdma",
                      processes: bool = False) -> dict[str, Any]:
    name = preset or DEFAULT_PRESET
    if name not in PRESETS:
        raise ValueError(f"unknown TDMA preset {name!r} (known: {', '.join(PRESETS)})")
    if mac not in MACS:
        raise ValueError(f"unknown MAC {mac!r} (known: {', '.join(MACS)})")
    profile = PRESETS[name]
    out: dict[str, Any] = {}
    why = _infeasible(profile, mac, scenario.ocp.horizon_samples, scenario.dt)
    for p in policies:
        if why is not None:
            r: dict[str, Any] = {"vehicles_carried": 0, "bits_per_vehicle_mission": 0,
                                 "dry_samples": 0, "in_terminal_set": 0, "reason": why}
        else:
            r = _carried(scenario, p, profile, seeds, max_vehicles, mac, processes)
        if progress is not None:
            progress(f"channel {name} {mac} {scenario.name}: {p}: {r['vehicles_carried']} "
                     f"vehicles carried (first failure at N = {r.get('first_failure_at')})")
        out[p] = r
    return {"preset": name, "scenario": scenario.name, "mac": mac, "policies": out,
            **({"processes": True} if processes else {})}


def brief(result: dict[str, Any]) -> dict[str, Any]:
    """The --json form: per policy the four figures (and the reason when none is carried)."""
    return {**result, "policies": {
        p: {k: r[k] for k in (*JSON_KEYS, "reason") if k in r}
        for p, r in result["policies"].items()}}
