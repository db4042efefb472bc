"""The bound checks of a run made by separate processes (stmpc.simulate.check_reported): the
vehicle's deviations against the controller's bounds, from their two JSON reports."""

from __future__ import annotations

import json

from stmpc.model.scenario import load_scenario
from stmpc.simulate import check_reported

SEED = load_scenario("seed")


def _deviations(**over):
    d = {"run_id": 7, "navigated": False, "late_starts": [], "plan_ids": {"0": 3},
         "deviation_sub_m": [None, 0.1, 0.3, None], "elapsed_sub": [-1, 1, 2, -1],
         "lead_deviation_sub_m": [None] * 4, "lead_elapsed_sub": [-1] * 4,
         "truth_deviation_sub_m": [None] * 4, "nav_bound_sub_m": [None] * 4}
    d.update(over)
    return json.loads(json.dumps(d))  # as it comes off the wire


BOUNDS = [{"run_id": 7, "bounds_sub": {"0": [0.0, 0.2, 0.2]}, "plan_ids": {"0": 3},
           "lead_bounds_sub": {}}]


def test_a_deviation_over_its_bound_is_counted() -> None:
    out = check_reported(SEED, _deviations(), BOUNDS)
    assert out == {"bound_checks": 2, "bound_exceedances": 1, "truth_bound_checks": 2,
                   "truth_bound_exceedances": 1}


def test_no_bounds_of_that_run_is_zero_checks_not_zero_exceedances() -> None:
    other = [{**BOUNDS[0], "run_id": 8}]
    assert check_reported(SEED, _deviations(), other)["bound_checks"] == 0
    assert check_reported(SEED, None, BOUNDS)["bound_checks"] == 0


def test_a_late_plan_is_not_checked() -> None:
    assert check_reported(SEED, _deviations(late_starts=[0]), BOUNDS)["bound_checks"] == 0


def test_the_truth_is_checked_against_the_bound_plus_the_navigation_bound() -> None:
    dev = _deviations(navigated=True, deviation_sub_m=[None, 0.1, 0.1, None],
                      truth_deviation_sub_m=[None, 0.25, 0.35, None],
                      nav_bound_sub_m=[None, 0.1, 0.1, None])
    out = check_reported(SEED, dev, BOUNDS)
    assert (out["bound_checks"], out["bound_exceedances"]) == (2, 0)
    assert (out["truth_bound_checks"], out["truth_bound_exceedances"]) == (2, 1)


def test_a_tracked_lead_is_checked_against_its_own_bound() -> None:
    dev = _deviations(deviation_sub_m=[None] * 4, elapsed_sub=[-1] * 4,
                      lead_deviation_sub_m=[None, 0.05, 0.5, None],
                      lead_elapsed_sub=[-1, 1, 2, -1])
    bounds = [{"run_id": 7, "bounds_sub": {}, "plan_ids": {},
               "lead_bounds_sub": {"0": [0.0, 0.1, 0.1]}}]
    out = check_reported(SEED, dev, bounds)
    assert (out["bound_checks"], out["bound_exceedances"]) == (2, 1)


def test_the_bound_is_the_one_of_the_plan_the_vehicle_ran() -> None:
    # two members sent a plan from the same start; the vehicle ran the second one's (id 9)
    loose = {"run_id": 7, "bounds_sub": {"0": [0.0, 1.0, 1.0]}, "plan_ids": {"0": 3},
             "lead_bounds_sub": {}}
    tight = {"run_id": 7, "bounds_sub": {"0": [0.0, 0.2, 0.2]}, "plan_ids": {"0": 9},
             "lead_bounds_sub": {}}
    out = check_reported(SEED, _deviations(plan_ids={"0": 9}), [loose, tight])
    assert (out["bound_checks"], out["bound_exceedances"]) == (2, 1)
    out = check_reported(SEED, _deviations(plan_ids={"0": 3}), [loose, tight])
    assert (out["bound_checks"], out["bound_exceedances"]) == (2, 0)
    # a plan no record names (a killed member's): not checked, and not counted as checked
    assert check_reported(SEED, _deviations(plan_ids={"0": 5}), [loose, tight])[
        "bound_checks"] == 0


def test_every_bound_claimed_for_a_lead_must_hold() -> None:
    dev = _deviations(deviation_sub_m=[None] * 4, elapsed_sub=[-1] * 4,
                      lead_deviation_sub_m=[None, 0.15, 0.15, None],
                      lead_elapsed_sub=[-1, 1, 2, -1])
    a = {"run_id": 7, "bounds_sub": {}, "plan_ids": {}, "lead_bounds_sub": {"0": [0, 1, 1]}}
    b = {"run_id": 7, "bounds_sub": {}, "plan_ids": {}, "lead_bounds_sub": {"0": [0, 0.1, 1]}}
    out = check_reported(SEED, dev, [a, b])
    assert (out["bound_checks"], out["bound_exceedances"]) == (2, 1)
