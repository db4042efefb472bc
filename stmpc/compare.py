"""Policies compared on the same scenario and disturbance seeds (`stmpc simulate`)."""

from __future__ import annotations

import statistics
from typing import Any

import numpy as np

from stmpc.controller.policies import POLICY_NAMES
from stmpc.model.scenario import Scenario
from stmpc.simulate import RunResult, run_inprocess

__all__ = ["compare_policies", "max_deviation_m"]


def max_deviation_m(run: RunResult, reference: RunResult) -> float:
    """Largest position distance between two runs at the same sample instants (m)."""
    d = run.history.states[:, :2] - reference.history.states[:, :2]
    return float(np.max(np.linalg.norm(d, axis=1)))


def _run_json(run: RunResult, dev: float) -> dict[str, Any]:
    return {
        "seed": run.seed,
        "solves": run.solves,
        "cost": run.cost,
        "in_terminal_set": run.in_terminal_set,
        "final_state": run.final_state,
        "trigger_times_s": run.trigger_times_s,
        "max_deviation_from_periodic_m": dev,
        "lyapunov_violations": run.lyapunov_violations,
        "lyapunov_checks": run.lyapunov_checks,
        "promises_voided": run.promises_voided,
        "promises_superseded": run.promises_superseded,
        "bound_checks": run.bound_checks,
        "bound_exceedances": run.bound_exceedances,
        "plan_desyncs": run.plan_desyncs,
        "truth": {"bound_checks": run.truth_bound_checks,
                  "bound_exceedances": run.truth_bound_exceedances,
                  "nav_checks": run.nav_checks, "nav_exceedances": run.nav_exceedances},
        "saturated_microsteps": run.saturated_microsteps,
        "soft_terminal_plans": sum(1 for r in run.records if r.soft_terminal),
        "candidates_sent": sum(1 for r in run.records if r.candidate_sent),
    }


def compare_policies(
    scenario: Scenario,
    policies: list[str],
    seeds: list[int],
    *,
    solver: str | None = None,
    fixed_interval: int | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """The JSON object of `stmpc simulate --json`."""
    for name in policies:
        if name not in POLICY_NAMES:
            raise ValueError(f"unknown policy {name!r} (known: {', '.join(POLICY_NAMES)})")
    runs: dict[tuple[str, int], RunResult] = {}
    needed = list(dict.fromkeys(["periodic", *policies]))
    for name in needed:
        for seed in seeds:
            runs[(name, seed)] = run_inprocess(scenario, name, seed, solver=solver,
                                               fixed_interval=fixed_interval)
            if progress is not None:
                progress(name, seed)
    out: dict[str, Any] = {"scenario": scenario.name, "samples": scenario.run.samples,
                           "policies": {}}
    plant = scenario.vehicle.label
    for name in policies:
        rows = []
        for seed in seeds:
            run = runs[(name, seed)]
            rows.append(_run_json(run, max_deviation_m(run, runs[("periodic", seed)])))
            # judged on the truth, against periodic on the same plant and seed
            rows[-1]["cost_vs_periodic"] = run.cost / runs[("periodic", seed)].cost - 1.0
        out["policies"][name] = {
            "plant": plant,
            "median": {
                "solves": statistics.median(r["solves"] for r in rows),
                "cost": statistics.median(r["cost"] for r in rows),
                "cost_vs_periodic": statistics.median(r["cost_vs_periodic"] for r in rows),
                "max_deviation_from_periodic_m": statistics.median(
                    r["max_deviation_from_periodic_m"] for r in rows
                ),
            },
            "in_terminal_set": sum(1 for r in rows if r["in_terminal_set"]),
            "lyapunov_violations": sum(r["lyapunov_violations"] for r in rows),
            "lyapunov_checks": sum(r["lyapunov_checks"] for r in rows),
            "lyapunov_voided": sum(r["promises_voided"] for r in rows),
            "lyapunov_superseded": sum(r["promises_superseded"] for r in rows),
            "bound_exceedances": sum(r["bound_exceedances"] for r in rows),
            "plan_desyncs": sum(r["plan_desyncs"] for r in rows),
            "bound_checks": sum(r["bound_checks"] for r in rows),
            # the two above are judged on the vehicle's estimate (what it and the controller
            # know); these on the truth (the plant), with the navigation's own claim
            "truth": {k: sum(r["truth"][k] for r in rows)
                      for k in ("bound_checks", "bound_exceedances", "nav_checks",
                                "nav_exceedances")},
            "saturated_microsteps": sum(r["saturated_microsteps"] for r in rows),
            "navigation": scenario.navigation.model,
            "runs": rows,
        }
    return out
