"""A velocity loop that holds the world-frame velocity (``[vehicle] velocity_frame =
"world"``): its plant (model.lag), its tracking law (model.tracking.WorldTrack) and the
tube for it (controller.policies.world_tube, docs/theory.md 4.9)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stmpc.model.kinematics import step_exact
from stmpc.model.lag import world_lag_alpha, world_lag_step
from stmpc.model.scenario import ScenarioError, load_scenario, parse_scenario, plant_override
from stmpc.model.tracking import track_world
from stmpc.simulate import run_inprocess
from stmpc.vehicle_sim.disturbance import PlanAdversary


def _rk4_reference(x, v, c, h, alpha, tau, steps=4000):
    """v' = (c - v) / tau (planar world, and the yaw rate), p' = v + alpha, heading' = r +
    alpha_3, by classical RK4 on a fine grid (an independent integrator)."""
    tau = np.asarray(tau, float)

    def f(z):
        vv = z[3:]
        return np.concatenate([[vv[0] + alpha[0], vv[1] + alpha[1], vv[2] + alpha[2]],
                               (c - vv) / tau])

    z = np.concatenate([x, v]).astype(float)
    dt = h / steps
    for _ in range(steps):
        k1 = f(z)
        k2 = f(z + dt / 2 * k1)
        k3 = f(z + dt / 2 * k2)
        k4 = f(z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return z[:3], z[3:]


@pytest.mark.parametrize("seed", range(4))
def test_world_lag_step_matches_an_independent_integrator(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, v, c = rng.uniform(-5, 5, 3), rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
    alpha = rng.uniform(-0.5, 0.5, 3)
    t = rng.uniform(0.05, 1.0, 2)
    tau = np.array([t[0], t[0], t[1]])
    x1, v1 = world_lag_step(x, v, c, 0.2, alpha, tau)
    xr, vr = _rk4_reference(x, v, c, 0.2, alpha, tau)
    assert np.max(np.abs(x1 - xr)) < 1e-10
    assert np.max(np.abs(v1 - vr)) < 1e-12


def test_world_lag_alpha_inverts_the_step() -> None:
    rng = np.random.default_rng(11)
    for _ in range(200):
        x, v, c = rng.uniform(-3, 3, 3), rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
        alpha = rng.uniform(-0.5, 0.5, 3)
        t = rng.uniform(0.01, 1.0, 2)
        tau = np.array([t[0], t[0], t[1]])
        x1, _ = world_lag_step(x, v, c, 0.2, alpha, tau)
        assert np.max(np.abs(world_lag_alpha(x, v, c, x1, 0.2, tau) - alpha)) < 1e-12


def test_the_velocity_frame_option_is_strict() -> None:
    s = load_scenario("seed")
    assert s.vehicle.velocity_frame == "body"  # the default: today's vehicle
    assert plant_override(s, "lag:0.5").vehicle.velocity_frame == "body"
    assert plant_override(s, "lag:0.5:world").vehicle.world
    for bad in ("lag:0.5:ned", "kinematic::world", "bluerov2-heavy:0.5:world", "lag::world"):
        with pytest.raises(ScenarioError):
            plant_override(s, bad)
    import tomllib
    from importlib import resources

    raw = tomllib.loads(resources.files("stmpc.model.scenarios").joinpath(
        "seed.toml").read_text())
    for vehicle, key in (({"model": "lag", "lag_s": [0.5, 0.5, 0.5], "velocity_frame": "up"},
                          "vehicle.velocity_frame"),
                         ({"model": "lag", "lag_s": [0.5, 0.4, 0.5], "velocity_frame": "world"},
                          "vehicle.lag_s"),
                         ({"model": "kinematic", "velocity_frame": "world"},
                          "vehicle.velocity_frame"),
                         ({"model": "lag", "lag_s": [0.5, 0.5, 0.0], "velocity_frame": "world"},
                          "vehicle.lag_s"),
                         ({"model": "lag", "lag_s": [0.5, 0.5, 0.5], "velocity_frame": 1},
                          "vehicle.velocity_frame")):
        with pytest.raises(ScenarioError) as err:
            parse_scenario({**raw, "vehicle": vehicle})
        assert err.value.args[0].startswith(key) or key in str(err.value)
    ok = parse_scenario({**raw, "vehicle": {"model": "lag", "lag_s": [0.5, 0.5, 0.3],
                                            "velocity_frame": "world"}})
    assert ok.vehicle.world
    with pytest.raises(ScenarioError) as err:  # derived for perfect navigation only
        plant_override(load_scenario("bluerov2-nav"), "lag:0.5:world")
    assert "navigation" in str(err.value)


def test_the_world_law_meets_the_plan_at_every_substep_without_lag_or_residual() -> None:
    """The free part of the world-frame command is the plan's mean world velocity over each
    substep: a vehicle that follows it at once, in the prediction's own current, lands on
    the plan's states at every substep boundary (turning plans, a heading current)."""
    s = load_scenario("seed")
    rng = np.random.default_rng(5)
    h = s.dt / s.disturbance.substeps
    for _ in range(20):
        x_hat = np.array([*rng.uniform(-20, 20, 2), rng.uniform(-3, 3)])
        u = np.array([*(rng.uniform(-1.0, 1.0, 2)), rng.uniform(-1, 1)])
        c = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.3, 0.3)])
        law = track_world(x_hat, x_hat, u, s.limits, np.array(s.trigger.track_gain), h,
                          float(c[2]))
        x, x_ref = x_hat.copy(), x_hat.copy()
        for j in range(s.disturbance.substeps):
            x, _ = world_lag_step(x, np.zeros(3), law.command(j), h, c, np.zeros(3))
            x_ref = step_exact(x_ref, u, h, c)
            assert np.max(np.abs(x - x_ref)) < 1e-12


def _worst_ratio(r) -> float:
    """The largest measured deviation / bound over the substep checks of a run."""
    h = r.history
    sub_ms = r_scen.run.period_ms // r_scen.disturbance.substeps
    worst = 0.0
    for i in range(len(h.deviation_sub_m)):
        j = int(h.elapsed_sub[i])
        b = r.bounds_sub.get((i - j) * sub_ms) if j > 0 else None
        if b and j < len(b) and b[j] > 0 and np.isfinite(h.deviation_sub_m[i]):
            worst = max(worst, float(h.deviation_sub_m[i]) / b[j])
    return worst


r_scen = load_scenario("seed")


@pytest.mark.parametrize("tau", [0.2, 0.5, 1.0])
def test_tube_holds_its_bound_on_a_world_frame_loop(tau: float) -> None:
    """Every substep bound of tube holds and eq. 24 holds at every trigger it promised, on
    a world-frame loop; structured claims nothing there (no open-loop bound is derived)."""
    s = plant_override(load_scenario("seed"), f"lag:{tau}:world")
    r = run_inprocess(s, "tube", 1)
    assert r.in_terminal_set
    assert r.bound_checks > 100
    assert r.bound_exceedances == 0, (r.bound_exceedances, r.bound_checks)
    assert r.lyapunov_checks > 0 and r.lyapunov_violations == 0
    assert r.plan_desyncs == 0
    st = run_inprocess(s, "structured", 1)
    assert st.in_terminal_set and st.bound_checks == 0 and st.lyapunov_checks == 0


@pytest.mark.parametrize("lag_s", [(0.5, 0.5, 0.2), (0.3, 0.3, 1.0)])
def test_tube_holds_its_bound_with_a_yaw_loop_of_its_own_time_constant(lag_s) -> None:
    """The planar and the yaw loop each with its own time constant (the bound uses each)."""
    from dataclasses import replace

    s = plant_override(load_scenario("seed"), "lag:0.5:world")
    s = replace(s, vehicle=replace(s.vehicle, lag_s=lag_s))
    r = run_inprocess(s, "tube", 2)
    assert r.in_terminal_set and r.bound_checks > 100
    assert r.bound_exceedances == 0 and r.lyapunov_violations == 0


@pytest.mark.parametrize("lead_ms", [0, 1000])
def test_tube_holds_its_bound_in_a_heading_current_on_a_world_frame_loop(lead_ms: int) -> None:
    """A constant current with a heading rate: the world command turns at the plan's rate
    omega + c_3, over a plan and over a tracked lead (whose reference has its own c_p)."""
    from dataclasses import replace

    from stmpc.model.scenario import DisturbanceConfig

    s = plant_override(load_scenario("seed"), "lag:0.5:world")
    s = replace(s, disturbance=DisturbanceConfig("constant", 0.5, 5, (0.3, 0.0, 0.2), "steady"))
    r = run_inprocess(s, "tube", 0, lead_ms=lead_ms)
    assert r.in_terminal_set and r.plan_desyncs == 0 and r.bound_checks > 100
    assert r.bound_exceedances == 0 and r.lyapunov_violations == 0


@pytest.mark.parametrize("lead_ms", [1000, 200])
def test_a_lead_on_a_world_frame_loop(lead_ms: int) -> None:
    """A tracked lead (whole samples) is bounded by the world tube at every substep; an
    untracked one (inside a sample, open loop) claims nothing: no bound, no promise."""
    s = plant_override(load_scenario("seed"), "lag:0.5:world")
    r = run_inprocess(s, "tube", 1, lead_ms=lead_ms)
    assert r.in_terminal_set and r.plan_desyncs == 0
    assert r.bound_exceedances == 0 and r.lyapunov_violations == 0
    if lead_ms == 1000:
        assert r.bound_checks > 100 and r.lyapunov_checks > 0
    else:
        assert r.bound_checks == 0 and r.lyapunov_checks == 0


@pytest.mark.parametrize("heading_share,tau", [(0.7, 0.5), (0.0, 0.5), (0.7, 1.0)])
def test_tube_holds_against_the_adaptive_adversary_on_a_world_frame_loop(
        heading_share: float, tau: float) -> None:
    """PlanAdversary pushes the whole residual budget against the plan (perpendicular to its
    velocity, with the error, and into the heading) on a world-frame loop with tau = 0.5 s
    and 1 s (plans with the seed's norm margin): the bound holds, and is not vacuous (the
    deviation reaches a good part of it)."""
    s = plant_override(load_scenario("seed"), f"lag:{tau}:world")

    def adversary(vehicle):
        def plan_velocity():
            if vehicle.nominal is None or vehicle._plan_inputs is None:
                return None
            j = vehicle.k - vehicle._plan_start_k
            if not 0 <= j < len(vehicle._plan_inputs):
                return None
            u, hd = vehicle._plan_inputs[j], vehicle.nominal[j][2]
            c, si = math.cos(hd), math.sin(hd)
            return np.array([c * u[0] - si * u[1], si * u[0] + c * u[1]])

        def error():
            if vehicle.nominal is None:
                return None
            j = vehicle.k - vehicle._plan_start_k
            if not 0 <= j < len(vehicle.nominal):
                return None
            return vehicle.plant.x - vehicle.nominal[j]

        return PlanAdversary(s, plan_velocity, error, heading_share=heading_share)

    r = run_inprocess(s, "tube", 0, adversary=adversary)
    assert r.bound_checks > 40
    assert r.bound_exceedances == 0
    assert r.lyapunov_violations == 0
    assert _worst_ratio(r) > 0.3


def test_the_plant_is_named_with_its_velocity_frame() -> None:
    from stmpc.model.scenario import load_scenario, plant_override

    base = load_scenario("seed")
    names = [plant_override(base, spec).vehicle.label
             for spec in ("kinematic", "lag:0.5", "lag:0.5:world", "lag:1:body")]
    assert names == ["kinematic", "lag:0.5", "lag:0.5:world", "lag:1"]


def _with_margin(s, margin: float):
    from dataclasses import replace

    return replace(s, trigger=replace(s.trigger, world_norm_margin=margin))


def test_the_tube_plans_keep_the_norm_margin_on_a_world_frame_loop(monkeypatch) -> None:
    """Every plan tube sends on a world-frame loop (and every candidate) is quantized inside
    ||u|| <= u_bar - trigger.world_norm_margin, the NLP it is posed in; the rule's local
    region shrinks to match. Any other rule, and tube on any other loop, gets the limits."""
    import stmpc.controller.controller as cc
    from stmpc.controller.policies import TubeRule, make_policy

    seen: list[tuple[float, float]] = []
    real = cc.quantize_values

    def recording(inputs, box, norm_max):
        codes, values = real(inputs, box, norm_max)
        seen.append((norm_max, float(np.max(np.linalg.norm(values, axis=1)))))
        return codes, values

    monkeypatch.setattr(cc, "quantize_values", recording)
    s = plant_override(load_scenario("seed"), "lag:1.0:world")
    m = s.trigger.world_norm_margin
    assert m > 0
    rule = TubeRule(s)
    assert rule.norm_margin == m
    assert rule.local_radius == pytest.approx(s.ocp.local_set_radius * (2.0 - m) / 2.0)
    r = run_inprocess(s, "tube", 3)
    assert r.in_terminal_set and r.bound_exceedances == 0 and r.lyapunov_violations == 0
    assert seen and all(n == s.limits.input_norm_max - m for n, _ in seen)
    assert max(v for _, v in seen) <= s.limits.input_norm_max - m + 1e-12
    # the plans use the room they have: the margin is what binds on the approach
    assert max(v for _, v in seen) > s.limits.input_norm_max - m - 0.02
    seen.clear()
    run_inprocess(s, "periodic", 3)
    assert seen and all(n == s.limits.input_norm_max for n, _ in seen)
    for other in ("lag:1.0", "kinematic"):
        t = plant_override(load_scenario("seed"), other)
        assert TubeRule(t).norm_margin == 0.0
        assert TubeRule(t).local_radius == t.ocp.local_set_radius
        assert make_policy("structured", t).local_radius == t.ocp.local_set_radius


def test_the_margin_changes_nothing_off_a_world_frame_loop() -> None:
    """The kinematic seed and the body-frame loop run the same with or without the key."""
    for plant in ("kinematic", "lag:0.5"):
        s = plant_override(load_scenario("seed"), plant)
        a = run_inprocess(s, "tube", 0)
        b = run_inprocess(_with_margin(s, 0.0), "tube", 0)
        assert a.trigger_times_s == b.trigger_times_s and a.cost == b.cost


def test_the_margin_lengthens_the_intervals_and_its_bounds_hold() -> None:
    """The heading re-wrap test ended every interval but the first on this loop; with the
    yaw feedback's room the intervals are longer, and every bound and promise still holds."""
    s = plant_override(load_scenario("seed"), "lag:0.5:world")
    with_m = run_inprocess(s, "tube", 1)
    without = run_inprocess(_with_margin(s, 0.0), "tube", 1)
    assert with_m.solves < without.solves
    for r in (with_m, without):
        assert r.in_terminal_set and r.bound_checks > 100 and r.lyapunov_checks > 0
        assert r.bound_exceedances == 0 and r.lyapunov_violations == 0


@pytest.mark.parametrize("margin", [-0.01, 0.75, 1.0])
def test_the_norm_margin_is_checked(margin: float) -> None:
    import tomllib
    from importlib import resources

    raw = tomllib.loads(resources.files("stmpc.model.scenarios").joinpath(
        "seed.toml").read_text())
    raw["trigger"] = {**raw["trigger"], "world_norm_margin": margin}
    with pytest.raises(ScenarioError) as err:
        parse_scenario(raw)
    assert "trigger.world_norm_margin" in str(err.value)
