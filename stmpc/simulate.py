"""The in-process simulation: one Vehicle and one Controller joined by a perfect link that
still encodes and decodes every frame, so packing, quantization and signing are all in the
loop. The two-process system runs the same two objects; only the link differs.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stmpc.bus.transport import CONTROLLER_SYSID, VEHICLE_SYSID
from stmpc.controller.controller import Controller, TriggerRecord
from stmpc.controller.policies import TriggerPolicy, make_policy
from stmpc.model.kinematics import state_error
from stmpc.model.packed import unpack
from stmpc.model.scenario import Scenario
from stmpc.protocol import Codec, ContentLimits, InputTrajectory, VehicleState
from stmpc.vehicle_sim.plant import saturated_microsteps
from stmpc.vehicle_sim.vehicle import Vehicle, VehicleHistory

__all__ = ["CodecPair", "RunResult", "check_bounds", "check_desyncs", "check_fleet_reports",
           "check_reported",
           "check_sub_bounds", "closed_loop_cost", "run_inprocess"]


def closed_loop_cost(scenario: Scenario, states: np.ndarray, inputs: np.ndarray) -> float:
    """sum_k dt (e_k^T Q e_k + u_k^T R u_k) + e_K^T P e_K over the run, e = x - x_d with the
    heading error wrapped (model.kinematics.state_error: one pose, one cost)."""
    e = state_error(states, np.array(scenario.run.target_state))
    q = np.array(scenario.ocp.state_weights)
    r = np.array(scenario.ocp.input_weights)
    running = scenario.dt * (np.sum(q * e[:-1] ** 2) + np.sum(r * inputs**2))
    return float(running + e[-1] @ scenario.P @ e[-1])


@dataclass
class RunResult:
    scenario: str
    policy: str
    seed: int
    history: VehicleHistory
    records: list[TriggerRecord]
    solves: int
    cost: float
    in_terminal_set: bool
    trigger_times_s: list[float]
    lyapunov_violations: int
    lyapunov_checks: int
    wakeups: int
    bytes_to_vehicle: int = 0
    bytes_to_controller: int = 0
    frames_to_vehicle: int = 0
    frames_to_controller: int = 0
    bounds: dict[int, tuple[float, ...]] = field(default_factory=dict)  # plan start ms -> beta
    bounds_sub: dict[int, tuple[float, ...]] = field(default_factory=dict)  # per substep
    dry_samples: int = 0
    wall_s: float = 0.0
    bound_checks: int = 0  # samples (and substeps, tube) where the deviation bound was checked
    bound_exceedances: int = 0  # of them, where the measured deviation exceeded it
    # accepted plans whose nominal states the vehicle rolled out differently from the
    # controller (both must hold the same x_hat for the bounds to mean anything)
    plan_desyncs: int = 0
    promises_voided: int = 0  # the prediction's current changed: no eq. 24 check
    promises_superseded: int = 0  # re-planned at another instant than the promised one
    # against the truth (docs/theory.md 4.8): the deviation of the true state from the plan,
    # checked against the bound plus the navigation's stated error; the navigation's claim
    # itself at every substep. With perfect navigation these are the checks above.
    truth_bound_checks: int = 0
    truth_bound_exceedances: int = 0
    nav_checks: int = 0
    nav_exceedances: int = 0
    saturated_microsteps: int = 0  # bluerov2-heavy: thrusters saturated (the lag not exact)

    @property
    def final_state(self) -> list[float]:
        return [float(v) for v in self.history.states[-1]]


class CodecPair:
    """The vehicle's and the controller's codecs, sharing one signing key."""

    def __init__(self, scenario: Scenario, key: bytes | None = None) -> None:
        key = os.urandom(32) if key is None else key
        limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
        self.vehicle = Codec(system_id=VEHICLE_SYSID, key=key, clock=time.time, limits=limits)
        self.controller = Codec(system_id=CONTROLLER_SYSID, key=key, clock=time.time,
                                limits=limits)


def run_inprocess(
    scenario: Scenario,
    policy: str | TriggerPolicy,
    seed: int,
    *,
    solver: str | None = None,
    fixed_interval: int | None = None,
    lead_ms: int = 0,
    adversary: Any = None,
) -> RunResult:
    """Run one scenario, one policy, one disturbance seed, lockstep, in this process.

    ``lead_ms`` > 0 runs the real-time protocol (ask lead_ms before t_{n+1}, plan from the
    predicted state) on a link that answers at once. ``adversary(vehicle)``, if given,
    returns the plant's per-substep alpha function (``Plant.adversary``: tests)."""
    pol = make_policy(policy, scenario, fixed_interval) if isinstance(policy, str) else policy
    t0 = time.perf_counter()
    vehicle = Vehicle(scenario, seed, lead_ms=lead_ms)
    if adversary is not None:
        vehicle.plant.adversary = adversary(vehicle)
    controller = Controller(scenario, pol, solver, lead_ms=lead_ms)
    codecs = CodecPair(scenario)
    res = RunResult(scenario.name, pol.name, seed, vehicle.history, controller.records, 0, 0.0,
                    False, [], 0, 0, 0)
    outbox: list = vehicle.begin()
    while True:
        for msg in outbox:
            frame = codecs.vehicle.encode(msg)
            res.bytes_to_controller += len(frame)
            res.frames_to_controller += 1
            decoded = codecs.controller.decode(frame)
            if not isinstance(decoded, VehicleState):
                continue
            reply = controller.on_state(decoded)
            if reply is None:
                continue
            frame = codecs.controller.encode(reply)
            res.bytes_to_vehicle += len(frame)
            res.frames_to_vehicle += 1
            traj = codecs.vehicle.decode(frame)
            assert isinstance(traj, InputTrajectory)
            if vehicle.receive(traj):
                res.plan_desyncs += int(plan_desync(vehicle, controller, traj) > 1e-9)
        if vehicle.done:
            break
        outbox = vehicle.substep()
    return finish(res, scenario, vehicle, controller, time.perf_counter() - t0)


def finish(res: RunResult, scenario: Scenario, vehicle: Vehicle, controller: Controller,
           wall_s: float) -> RunResult:
    h = vehicle.history
    res.solves = controller.solves
    res.cost = closed_loop_cost(scenario, h.states, h.inputs)
    res.in_terminal_set = scenario.in_terminal_set(h.states[-1])
    res.trigger_times_s = [r.time_ms / 1000.0 for r in controller.records if r.solved]
    res.lyapunov_violations = controller.lyapunov_violations
    res.lyapunov_checks = controller.lyapunov_checks
    res.wakeups = controller.wakeups
    res.bounds = dict(controller.bounds)
    res.bounds_sub = dict(controller.bounds_sub)
    res.dry_samples = vehicle.dry_samples
    res.wall_s = wall_s
    res.promises_voided = controller.promises_voided
    res.promises_superseded = controller.promises_superseded
    res.bound_checks, res.bound_exceedances = check_bounds(
        scenario, h, controller.bounds, controller.bounds_sub, vehicle.lead_ms,
        lead_bounds_sub=controller.lead_bounds_sub, late_starts=vehicle.late_starts)
    if vehicle.navigated:
        res.truth_bound_checks, res.truth_bound_exceedances = check_sub_bounds(
            scenario, h, controller.bounds_sub, controller.lead_bounds_sub,
            late_starts=vehicle.late_starts, truth=True)
    else:
        res.truth_bound_checks, res.truth_bound_exceedances = (res.bound_checks,
                                                               res.bound_exceedances)
    res.nav_checks, res.nav_exceedances = vehicle.nav_checks, vehicle.nav_exceedances
    res.saturated_microsteps = saturated_microsteps(vehicle.plant)
    return res


def plan_desync(vehicle: Vehicle, controller: Controller, traj: InputTrajectory) -> float:
    """max |x_hat vehicle - x_hat controller| over the plan the vehicle just accepted (0 for an
    empty answer or a plan the controller no longer holds): the vehicle rolls out its own
    nominal from the state it sent and the lead it predicted; the controller's bounds are
    about the controller's nominal, so the two must agree (docs/theory.md 4.6)."""
    plan = vehicle.nominal
    mine = controller.committed_states(traj.trajectory_id)
    if plan is None or mine is None or not traj.count:
        return 0.0
    return nominals_apart(plan, mine)


def nominals_apart(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over the stretch both nominals cover (a plan desync above 1e-9)."""
    k = min(len(a), len(b))
    return float(np.max(np.abs(np.asarray(a)[:k] - np.asarray(b)[:k])))


def check_bounds(scenario: Scenario, h: VehicleHistory, bounds: dict[int, tuple[float, ...]],
                 bounds_sub: dict[int, tuple[float, ...]], lead_ms: int = 0,
                 tol: float = 1e-9,
                 lead_bounds_sub: dict[int, tuple[float, ...]] | None = None,
                 late_starts: set[int] | None = None) -> tuple[int, int]:
    """(checked, exceeded): the measured deviation (heading wrapped) against the bound the
    rule relied on, at every sample of every plan with a bound, and at every substep where
    the rule gave one (tube). With a lead the bound's index j counts from the measurement,
    a lead before the plan's start: the sample check takes the entry a lead later. Leads of
    whole samples are tracked (theory 4.6): the plan's substeps are checked too, and every
    substep of a tracked lead against its own bound (``lead_bounds_sub``, by measurement)."""
    period = scenario.run.period_ms
    shift = -(-lead_ms // period)
    checked = exceeded = 0
    for k in range(len(h.deviation_m)):
        j = int(h.elapsed[k])
        b = bounds.get((k - j) * period) if j > 0 else None
        if not b or j + shift >= len(b):
            continue
        checked += 1
        exceeded += int(h.deviation_m[k] > b[j + shift] + tol)
    c, e = check_sub_bounds(scenario, h, bounds_sub, lead_bounds_sub or {}, tol, late_starts)
    return checked + c, exceeded + e


def check_reported(scenario: Scenario, deviations: dict[str, Any] | None,
                   bounds: list[dict[str, Any]]) -> dict[str, int]:
    """The bound checks of a run made by separate processes: the vehicle's deviations
    (``vehicle_sim.runner.deviation_record``) against the bounds of the controllers' runs of
    the same id (``controller.node.bound_record``; several, from the members of a fleet), at
    every substep, as :func:`check_sub_bounds` makes them in process; on the estimate and on
    the truth. A plan's bound is the one of the plan the vehicle ran from that start (by its
    id: two members may have sent one each); a tracked lead's, every bound claimed for it
    (the smallest). No record, or no run of that id: 0 checks."""
    out = {"bound_checks": 0, "bound_exceedances": 0, "truth_bound_checks": 0,
           "truth_bound_exceedances": 0}
    if not deviations:
        return out
    runs = [b for b in bounds if b.get("run_id") == deviations["run_id"]]
    plan: dict[int, tuple[float, ...]] = {}
    for start, tid in deviations["plan_ids"].items():
        for r in runs:
            if r["plan_ids"].get(start) == tid and start in r["bounds_sub"]:
                plan[int(start)] = tuple(unpack(r["bounds_sub"][start]).tolist())
                break
    lead: dict[int, tuple[float, ...]] = {}
    for r in runs:
        for k, packed in r["lead_bounds_sub"].items():
            v = unpack(packed).tolist()
            have = lead.get(int(k))
            lead[int(k)] = tuple(v) if have is None else tuple(
                min(x, y) for x, y in zip(have, v))
    if not plan and not lead:
        return out

    def arr(key: str, dtype: str = "<f8") -> np.ndarray:
        return unpack(deviations[key], dtype)

    h = VehicleHistory.empty(0)
    h.deviation_sub_m, h.elapsed_sub = arr("deviation_sub_m"), arr("elapsed_sub", "<i4")
    h.lead_deviation_sub_m = arr("lead_deviation_sub_m")
    h.lead_elapsed_sub = arr("lead_elapsed_sub", "<i4")
    h.truth_deviation_sub_m = arr("truth_deviation_sub_m")
    h.nav_bound_sub_m = arr("nav_bound_sub_m")
    late = set(deviations["late_starts"])
    out["bound_checks"], out["bound_exceedances"] = check_sub_bounds(
        scenario, h, plan, lead, late_starts=late)
    if deviations["navigated"]:
        out["truth_bound_checks"], out["truth_bound_exceedances"] = check_sub_bounds(
            scenario, h, plan, lead, late_starts=late, truth=True)
    else:  # perfect navigation: the estimate is the truth
        out["truth_bound_checks"] = out["bound_checks"]
        out["truth_bound_exceedances"] = out["bound_exceedances"]
    return out


def check_fleet_reports(scenario: Scenario, sim: dict[str, Any],
                        members: list[dict[str, Any]]) -> dict[str, int]:
    """:func:`check_reported` and :func:`check_desyncs` for every vehicle of a fleet-sim
    report, against the bounds in every member's report (a fleet controller's), summed."""
    out = {"bound_checks": 0, "bound_exceedances": 0, "truth_bound_checks": 0,
           "truth_bound_exceedances": 0, "plan_desync_checks": 0, "plan_desyncs": 0}
    for vid, v in sim["vehicles"].items():
        bounds = [b for r in members for b in r["vehicles"].get(vid, {}).get("bounds", [])]
        for k, n in (check_reported(scenario, v.get("deviations"), bounds)
                     | check_desyncs(v.get("deviations"), bounds)).items():
            out[k] += n
    return out


def check_desyncs(deviations: dict[str, Any] | None,
                  bounds: list[dict[str, Any]]) -> dict[str, int]:
    """:func:`plan_desync` across processes: for every plan the vehicle ran (by its start
    and id), its own nominal against the states the controller certified it on (a bound
    record's ``states``), more than 1e-9 apart anywhere on their common stretch: a desync.
    A plan whose states no record holds is not compared, and not counted as compared."""
    out = {"plan_desync_checks": 0, "plan_desyncs": 0}
    if not deviations or "nominals" not in deviations:
        return out
    runs = [b for b in bounds if b.get("run_id") == deviations["run_id"]]
    for start, packed in deviations["nominals"].items():
        tid = deviations["plan_ids"].get(start)
        held = next((r["states"][start] for r in runs if r["plan_ids"].get(start) == tid
                     and start in r.get("states", {})), None)
        if held is None:
            continue
        out["plan_desync_checks"] += 1
        out["plan_desyncs"] += int(nominals_apart(unpack(packed).reshape(-1, 3),
                                                  unpack(held).reshape(-1, 3)) > 1e-9)
    return out


def check_sub_bounds(scenario: Scenario, h: VehicleHistory,
                     bounds_sub: dict[int, tuple[float, ...]],
                     lead_bounds_sub: dict[int, tuple[float, ...]],
                     tol: float = 1e-9, late_starts: set[int] | None = None,
                     truth: bool = False) -> tuple[int, int]:
    """(checked, exceeded) at every substep: each plan's deviation against its tube
    (``bounds_sub``, by plan start) and each tracked lead's against its own (by measurement).
    Independent of the lead, so it holds where leads vary (a TDMA channel). A plan the
    vehicle accepted after its start (``late_starts``) is not checked: the tube assumes the
    plan is tracked from its start, which did not happen (the caller counts those)."""
    if late_starts:
        bounds_sub = {k: v for k, v in bounds_sub.items() if k not in late_starts}
    sub_ms = scenario.run.period_ms // scenario.disturbance.substeps
    checked = exceeded = 0
    for dev, elapsed, table in ((h.deviation_sub_m, h.elapsed_sub, bounds_sub),
                                (h.lead_deviation_sub_m, h.lead_elapsed_sub, lead_bounds_sub)):
        if dev is None or elapsed is None or not table:
            continue
        for i in range(len(dev)):
            j = int(elapsed[i])
            b = table.get((i - j) * sub_ms) if j > 0 else None
            if not b or j >= len(b):
                continue
            if truth:  # the truth: within the bound plus the navigation's stated error
                assert h.truth_deviation_sub_m is not None and h.nav_bound_sub_m is not None
                checked += 1
                exceeded += int(not h.truth_deviation_sub_m[i]
                                <= b[j] + h.nav_bound_sub_m[i] + tol)
                continue
            checked += 1
            exceeded += int(dev[i] > b[j] + tol)
    return checked, exceeded
