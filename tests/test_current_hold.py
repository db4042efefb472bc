"""The plan's current estimate held in a steady current (Vehicle._fields_to_send, theory §7):
the eq. 24 promise keeps its J and is checked, not voided; a drifting current still sends the
latest estimate."""

from __future__ import annotations

import pytest

from stmpc.model.scenario import load_scenario
from stmpc.simulate import run_inprocess


@pytest.mark.parametrize("scenario", ["bluerov2", "bluerov2-nav"])
def test_in_a_steady_current_every_promise_is_checked(scenario: str) -> None:
    s = load_scenario(scenario)
    assert s.disturbance.current_rate_bound == 0.0 and any(s.disturbance.current_mps)
    for seed in (0, 1):
        r = run_inprocess(s, "tube", seed)
        # before the hold: 1-3 of these promises a run were voided by a moving estimate
        assert r.promises_voided == 0 and r.lyapunov_checks > 0, (seed, r.lyapunov_checks)
        assert r.lyapunov_violations == 0 and r.bound_exceedances == 0
        assert r.plan_desyncs == 0 and r.in_terminal_set


def _sent_fields(msg) -> dict[str, int]:
    keys = ("current_x_cmps", "current_y_cmps", "current_heading_cradps",
            "current_error_bound_c")
    return {} if not msg.current_error_bound_c else {k: getattr(msg, k) for k in keys}


def test_a_state_under_a_plan_carries_the_plans_estimate_until_it_moves() -> None:
    from stmpc.controller.controller import Controller
    from stmpc.controller.policies import make_policy
    from stmpc.protocol import Mode, VehicleState
    from stmpc.vehicle_sim.vehicle import Vehicle
    s = load_scenario("bluerov2")
    v, c = Vehicle(s, 0), Controller(s, make_policy("tube", s))
    held_over_newer = 0
    outbox = v.begin()
    while not v.done:
        for msg in outbox:
            if not isinstance(msg, VehicleState):
                continue
            if msg.mode == Mode.MPC and v._plan_fields is not None:
                now = v._current_fields()
                # the plan's own estimate, unless the latest moved c_p by ESTIMATE_REPLAN
                assert _sent_fields(msg) == (now if v._estimate_moved(now)
                                             else v._plan_fields)
                held_over_newer += int(_sent_fields(msg) != now)
            reply = c.on_state(msg)
            if reply is not None:
                v.receive(reply)
        outbox = v.substep()
    assert held_over_newer > 0  # it did hold an older estimate over a newer one


def test_a_drifting_current_sends_the_latest_estimate() -> None:
    s = load_scenario("rotating")
    assert s.disturbance.current_rate_bound > 0.0
    r = run_inprocess(s, "structured", 0)
    assert r.promises_voided > 0  # as before: the estimate moves, the promise is void


def test_a_promise_replaced_before_its_instant_is_counted_as_superseded() -> None:
    # gusty: tube promises at every decision, but the vehicle re-plans earlier each time (the
    # estimate moves): 0 checks, 0 voided, and now the count of what was never checked
    r = run_inprocess(load_scenario("gusty"), "tube", 0)
    assert r.lyapunov_checks == 0 and r.promises_voided == 0
    assert r.promises_superseded > 0
    s = run_inprocess(load_scenario("seed"), "tube", 0)  # the seed: every promise checked
    assert s.promises_superseded == 0 and s.lyapunov_checks > 0
