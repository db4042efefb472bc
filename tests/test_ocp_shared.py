"""Controllers of one scenario share one built Ocp per thread (controller.ocp.shared_ocp):
the CasADi functions are built once, each Controller keeps its own warm-start state, and a
copy solves exactly as a freshly built Ocp does."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np

from stmpc.controller.controller import Controller
from stmpc.controller.ocp import Ocp, shared_ocp
from stmpc.controller.policies import make_policy
from stmpc.model.scenario import load_scenario


def test_one_build_per_problem_and_thread() -> None:
    s = load_scenario("seed")
    a, b = (Controller(s, make_policy("tube", s)) for _ in range(2))
    assert a.ocp is not b.ocp and a.ocp._solvers is b.ocp._solvers
    # another problem (a solver, a horizon) is another build
    assert shared_ocp(s, "ipopt")._solvers is not a.ocp._solvers
    shorter = s.with_overrides(ocp=dataclasses.replace(s.ocp, horizon_samples=20))
    assert shared_ocp(shorter)._solvers is not a.ocp._solvers
    assert shared_ocp(shorter).N == 20
    # CasADi functions are not called from two threads: another thread builds its own
    got: list[object] = []
    t = threading.Thread(target=lambda: got.append(shared_ocp(s)._solvers))
    t.start()
    t.join(timeout=120)
    assert got and got[0] is not a.ocp._solvers


def test_a_shared_copy_solves_as_a_fresh_build() -> None:
    s = load_scenario("seed")
    x0 = np.array(s.run.initial_state)
    shared, fresh = shared_ocp(s), Ocp(s)
    first, again = shared.solve(x0), fresh.solve(x0)
    assert first.success and np.array_equal(first.inputs, again.inputs)
    # the copy's warm start is its own: a second copy starts cold, as a fresh Ocp does
    warm = shared.warm_start(first, 1)
    x1 = first.states[1]
    assert np.array_equal(shared.solve(x1, warm).inputs, fresh.solve(x1, warm).inputs)
    assert np.array_equal(shared_ocp(s).solve(x1).inputs, Ocp(s).solve(x1).inputs)
