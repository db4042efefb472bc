"""`stmpc simulate --grid currents`: every policy over a grid of starts and disturbances.

Starts: the seed's, one inside xi_f, two that cannot reach xi_f within the horizon (given
more samples, so that they can by the end), two others (one heading across +-pi, one with a
heading of 2 pi - 2.5, the pose of -2.5). Disturbances: still water, the seed's bounded
random residual, constant currents at the bound in four directions (one a pure heading rate),
a rotating current. A deterministic disturbance is run once (every seed would be the same
run); a random one on ``seeds`` seeds. A run that raises is a crash, counted, not fatal.

Prints one object: {"cells": [{"name", "start", "disturbance", "samples", "policies":
{NAME: {"runs", "in_terminal_set", "crashes", "lyapunov_violations", "bound_exceedances",
"plan_desyncs",
"median": {"solves", "cost"}}}}]}. The cost median is over the runs that did not crash.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from controller.policies import POLICY_NAMES
from model.scenario import DisturbanceConfig, Scenario
from stmpc.simulate import run_inprocess

__all__ = ["GRIDS", "Cell", "currents_grid", "run_grid"]


@dataclass(frozen=True)
class Cell:
    name: str
    start: tuple[float, float, float]
    disturbance: str
    samples: int
    scenario: Scenario
    random: bool


_STARTS: tuple[tuple[str, tuple[float, float, float], bool], ...] = (
    ("seed", (-45.0, 15.0, -math.pi / 6), False),
    ("inside", (2.0, -1.5, 0.4), False),
    ("far-east", (60.0, -40.0, math.pi / 2), True),  # 72 m: > 30 s at 2 m/s
    ("far-south", (-40.0, -75.0, 2.5), True),  # 85 m
    ("behind", (30.0, 25.0, 3.0), False),  # heading near pi: a wrap on the way
    ("wound", (-20.0, -30.0, 2 * math.pi - 2.5), False),  # the pose of heading -2.5
)

_DIAG = 0.5 / math.sqrt(2.0)


def _disturbances(base: DisturbanceConfig) -> list[tuple[str, DisturbanceConfig, bool]]:
    sub = base.substeps

    def const(c: tuple[float, float, float]) -> DisturbanceConfig:
        return DisturbanceConfig("constant", 0.5, sub, c, "steady")

    return [
        ("none", DisturbanceConfig("none", 0.0, sub), False),
        ("seed-random", DisturbanceConfig("bounded_random", 0.5, sub), True),
        ("current+x", const((0.5, 0.0, 0.0)), False),
        ("current-y", const((0.0, -0.5, 0.0)), False),
        ("current-diag", const((-_DIAG, _DIAG, 0.0)), False),
        ("current-heading", const((0.0, 0.0, 0.5)), False),
        ("rotating", DisturbanceConfig("constant", 0.5, sub, (0.5, 0.0, 0.0), "rotating",
                                       current_turn_radps=0.05), False),
    ]


def currents_grid(base: Scenario) -> list[Cell]:
    cells = []
    for name, start, far in _STARTS:
        samples = 90 if far else base.run.samples
        for dname, dist, random in _disturbances(base.disturbance):
            s = replace(base, name=f"{name}/{dname}",
                        run=replace(base.run, initial_state=start, samples=samples),
                        disturbance=dist)
            cells.append(Cell(f"{name}/{dname}", start, dname, samples, s, random))
    return cells


GRIDS: dict[str, Callable[[Scenario], list[Cell]]] = {"currents": currents_grid}


def _median(values: list[float]) -> float | None:
    if not values:
        return None
    m = statistics.median(values)
    return int(m) if float(m).is_integer() else round(float(m), 4)


def run_grid(name: str, base: Scenario, policies: list[str] | None = None, seeds: int = 3,
             progress: Callable[[str], None] | None = None,
             only: Callable[[Cell], bool] | None = None) -> dict[str, Any]:
    """The grid's JSON object (module docstring); ``only`` keeps a subset of the cells."""
    if name not in GRIDS:
        raise ValueError(f"unknown grid {name!r} (known: {', '.join(GRIDS)})")
    names = list(policies) if policies else list(POLICY_NAMES)
    out = []
    for cell in GRIDS[name](base):
        if only is not None and not only(cell):
            continue
        seed_list = list(range(seeds)) if cell.random else [0]
        pols: dict[str, Any] = {}
        for pol in names:
            runs, crashes, inside, viol, exceeded, desyncs = [], 0, 0, 0, 0, 0
            for seed in seed_list:
                try:
                    r = run_inprocess(cell.scenario, pol, seed)
                except Exception as exc:  # noqa: BLE001 - a crash is a result here
                    crashes += 1
                    if progress is not None:
                        progress(f"{cell.name} {pol} seed {seed}: crash: {exc!r}")
                    continue
                runs.append(r)
                inside += int(r.in_terminal_set)
                viol += r.lyapunov_violations
                exceeded += r.bound_exceedances
                desyncs += r.plan_desyncs
            pols[pol] = {
                "runs": len(seed_list),
                "in_terminal_set": inside,
                "crashes": crashes,
                "lyapunov_violations": viol,
                "bound_exceedances": exceeded,
                "plan_desyncs": desyncs,
                "median": {"solves": _median([r.solves for r in runs]),
                           "cost": _median([r.cost for r in runs])},
            }
            if progress is not None:
                progress(f"{cell.name} {pol}")
        out.append({"name": cell.name, "start": [float(v) for v in cell.start],
                    "disturbance": cell.disturbance, "samples": cell.samples,
                    "policies": pols})
    return {"cells": out}


def summary(result: dict[str, Any], best: str = "tube", base: str = "periodic"
            ) -> dict[str, Any]:
    """Worst cost ratio best/base over the cells, crashes, runs outside xi_f (for the docs)."""
    ratios = []
    for c in result["cells"]:
        p = c["policies"]
        if best in p and base in p and p[best]["median"]["cost"] and p[base]["median"]["cost"]:
            ratios.append((p[best]["median"]["cost"] / p[base]["median"]["cost"], c["name"]))
    crashes = sum(v["crashes"] for c in result["cells"] for v in c["policies"].values())
    outside = sum(v["runs"] - v["in_terminal_set"] for c in result["cells"]
                  for v in c["policies"].values())
    worst = max(ratios) if ratios else (float("nan"), "")
    return {"worst_ratio": worst[0], "worst_cell": worst[1], "crashes": crashes,
            "runs_outside_xi_f": outside, "cells": len(result["cells"]),
            "median_ratio": float(np.median([r for r, _ in ratios])) if ratios else None}
