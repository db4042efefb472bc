"""Benchmark of the OCP solver setup against plain CasADi + IPOPT, on the same problems.

The problems: the states of one closed-loop periodic run of the scenario (every sample solved,
no dual mode), the plant perturbed by alpha uniform in the ball ||alpha|| <= bound, redrawn
``substeps`` times a sample from numpy default_rng(0). Both solvers then solve every one of
those states, interleaved state by state, each warm-started from its own shifted previous
solution (eq. 14), ``repeats`` times. The first state of each pass has no previous solution;
it is solved cold and left out of the timing.

    python -m controller.bench_solver --json      (stmpc bench solver --json calls run_bench)
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from controller.ocp import Ocp, OcpSolution
from stmpc.kinematics import step_exact
from stmpc.scenario import Scenario, load_scenario

__all__ = ["run_bench", "closed_loop_states", "main"]


def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point uniform in the 3-ball of the given radius."""
    d = rng.normal(size=3)
    return d / np.linalg.norm(d) * radius * rng.uniform() ** (1.0 / 3.0)


def closed_loop_states(scenario: Scenario, ocp: Ocp, seed: int = 0) -> list[np.ndarray]:
    """States x(t_n) of a periodic closed loop driven by ``ocp``, shape (3,) each.

    A failed solve keeps applying the shifted previous plan, as the controller would.
    """
    rng = np.random.default_rng(seed)
    x = np.array(scenario.run.initial_state, dtype=float)
    h = scenario.dt / scenario.disturbance.substeps
    bound = scenario.disturbance.bound if scenario.disturbance.model != "none" else 0.0
    out: list[np.ndarray] = []
    prev: OcpSolution | None = None
    for _ in range(scenario.run.samples):
        out.append(x.copy())
        warm = None if prev is None else ocp.warm_start(prev, 1)
        sol = ocp.solve(x, warm)
        if sol.success:
            prev = sol
        elif prev is not None:
            st, inp = ocp.warm_start(prev, 1)
            prev = OcpSolution(True, "shifted", st, inp, ocp.cost_of(st, inp), 0.0, 0)
        else:
            raise RuntimeError(f"first solve failed: {sol.status}")
        u = prev.inputs[0]
        for _ in range(scenario.disturbance.substeps):
            x = step_exact(x, u, h, _ball(rng, bound))
    return out


def run_bench(scenario: Scenario, repeats: int = 3) -> dict:
    """Median and p90 solve time of the chosen ("fast") setup and plain IPOPT, in ms.

    Returns {"median_ms", "p90_ms", "ipopt_median_ms", "ratio"} and, for the record: "solver",
    "solves" (timed solves per solver), "fast_failures", "ipopt_failures",
    "max_cost_rel_diff" (fast vs IPOPT), "fast_iterations_median", "ipopt_iterations_median",
    "build_ms" / "ipopt_build_ms" (first-call cost: building the NLP and its derivatives).
    """
    fast = Ocp(scenario, "fast")
    ref = Ocp(scenario, "ipopt")
    states = closed_loop_states(scenario, fast)
    times: dict[str, list[float]] = {"fast": [], "ipopt": []}
    iters: dict[str, list[int]] = {"fast": [], "ipopt": []}
    failures = {"fast": 0, "ipopt": 0}
    worst = 0.0
    for _ in range(repeats):
        prev: dict[str, OcpSolution | None] = {"fast": None, "ipopt": None}
        for i, x in enumerate(states):
            costs = {}
            for name, ocp in (("fast", fast), ("ipopt", ref)):
                p = prev[name]
                warm = None if p is None else ocp.warm_start(p, 1)
                sol = ocp.solve(x, warm)
                if i > 0:
                    times[name].append(sol.solve_ms)
                    iters[name].append(sol.iterations)
                    failures[name] += not sol.success
                prev[name] = sol if sol.success else None
                costs[name] = sol.cost if sol.success else np.nan
            if np.isfinite(costs["fast"]) and np.isfinite(costs["ipopt"]):
                worst = max(worst, abs(costs["fast"] - costs["ipopt"]) / max(1.0, costs["ipopt"]))
    med = float(np.median(times["fast"]))
    ref_med = float(np.median(times["ipopt"]))
    return {
        "median_ms": round(med, 4),
        "p90_ms": round(float(np.percentile(times["fast"], 90)), 4),
        "ipopt_median_ms": round(ref_med, 4),
        "ratio": round(med / ref_med, 4),
        "solver": "sqpmethod+qrqp (exact Hessian, eigen-clip, primal-dual warm start)",
        "solves": len(times["fast"]),
        "fast_failures": failures["fast"],
        "ipopt_failures": failures["ipopt"],
        "max_cost_rel_diff": float(f"{worst:.3g}"),
        "fast_iterations_median": float(np.median(iters["fast"])),
        "ipopt_iterations_median": float(np.median(iters["ipopt"])),
        "build_ms": round(fast.build_ms, 1),
        "ipopt_build_ms": round(ref.build_ms, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="seed")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    result = run_bench(load_scenario(args.scenario), args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:24s} {value}")
        print(f"{'wall_s':24s} {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
