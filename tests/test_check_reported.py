"""The bound checks of a run made by separate processes (stmpc.simulate.check_reported): the
vehicle's deviations against the controller's bounds, from their two JSON reports."""

from __future__ import annotations

import json

import numpy as np

from stmpc.model.packed import pack
from stmpc.model.scenario import load_scenario
from stmpc.simulate import check_reported

SEED = load_scenario("seed")


def _f(values):
    return pack(np.array([np.nan if x is None else x for x in values], dtype=float))


def _i(values):
    return pack(np.array(values), "<i4")


def _deviations(**over):
    d = {"run_id": 7, "navigated": False, "late_starts": [], "plan_ids": {"0": 3},
         "deviation_sub_m": [None, 0.1, 0.3, None], "elapsed_sub": [-1, 1, 2, -1],
         "lead_deviation_sub_m": [None] * 4, "lead_elapsed_sub": [-1] * 4,
         "truth_deviation_sub_m": [None] * 4, "nav_bound_sub_m": [None] * 4}
    d.update(over)
    for k in ("deviation_sub_m", "lead_deviation_sub_m", "truth_deviation_sub_m",
              "nav_bound_sub_m"):
        d[k] = _f(d[k])
    for k in ("elapsed_sub", "lead_elapsed_sub"):
        d[k] = _i(d[k])
    return json.loads(json.dumps(d))  # as it comes off the wire


def _bounds(run_id, plans, plan_ids, leads):
    return {"run_id": run_id, "bounds_sub": {k: _f(v) for k, v in plans.items()},
            "plan_ids": plan_ids, "lead_bounds_sub": {k: _f(v) for k, v in leads.items()}}


BOUNDS = [_bounds(7, {"0": [0.0, 0.2, 0.2]}, {"0": 3}, {})]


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
    bounds = [_bounds(7, {}, {}, {"0": [0.0, 0.1, 0.1]})]
    out = check_reported(SEED, dev, bounds)
    assert (out["bound_checks"], out["bound_exceedances"]) == (2, 1)


def test_the_bound_is_the_one_of_the_plan_the_vehicle_ran() -> None:
    # two members sent a plan from the same start; the vehicle ran the second one's (id 9)
    loose = _bounds(7, {"0": [0.0, 1.0, 1.0]}, {"0": 3}, {})
    tight = _bounds(7, {"0": [0.0, 0.2, 0.2]}, {"0": 9}, {})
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
    a = _bounds(7, {}, {}, {"0": [0, 1, 1]})
    b = _bounds(7, {}, {}, {"0": [0, 0.1, 1]})
    out = check_reported(SEED, dev, [a, b])
    assert (out["bound_checks"], out["bound_exceedances"]) == (2, 1)


def test_packed_arrays_round_trip_exactly() -> None:
    from stmpc.model.packed import unpack

    a = np.array([np.nan, 0.1, 1 / 3, -2.5e-300, np.inf])
    b = unpack(json.loads(json.dumps(pack(a))))
    assert np.array_equal(a, b, equal_nan=True) and a.tobytes() == b.tobytes()
    assert unpack(pack(np.array([-1, 0, 7]), "<i4"), "<i4").tolist() == [-1, 0, 7]


def test_a_plan_whose_nominals_differ_across_the_processes_is_a_desync() -> None:
    from stmpc.simulate import check_desyncs
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.1], [2.0, 1.0, 0.2]])
    held = dict(BOUNDS[0], states={"0": pack(np.vstack([x, [[3.0, 1.5, 0.3]]]))})
    same = _deviations(nominals={"0": pack(x)})  # shorter: compared on what both hold
    assert check_desyncs(same, [held]) == {"plan_desync_checks": 1, "plan_desyncs": 0}
    moved = x.copy()
    moved[2, 1] += 1e-6
    off = _deviations(nominals={"0": pack(moved)})
    assert check_desyncs(off, [held]) == {"plan_desync_checks": 1, "plan_desyncs": 1}
    # another plan at that start, another run, no states held, no nominals: not compared
    assert check_desyncs(_deviations(nominals={"0": pack(x)}, plan_ids={"0": 4}),
                         [held])["plan_desync_checks"] == 0
    assert check_desyncs(_deviations(run_id=8, nominals={"0": pack(x)}),
                         [held])["plan_desync_checks"] == 0
    assert check_desyncs(same, BOUNDS)["plan_desync_checks"] == 0
    assert check_desyncs(_deviations(), [held])["plan_desync_checks"] == 0
