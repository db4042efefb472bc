"""Scenario files: the one place where a run's numbers come from.

A scenario is TOML with four required tables (``run``, ``limits``, ``disturbance``, ``ocp``)
and one optional (``trigger``). Rule: an unknown key, a missing key or a value of the wrong type
is a :class:`ScenarioError` that names the key (``"ocp.horizon_samples"``); nothing is guessed.

Derived quantities (P, rho_f, the local gain as a matrix) are computed here once, so the
vehicle and the controller, which load the same file, cannot disagree about them.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import MISSING, dataclass, field, fields, replace
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from stmpc.model.navigation import NavigationParams, parse_navigation

__all__ = [
    "DisturbanceConfig",
    "Limits",
    "LinkConfig",
    "OcpConfig",
    "RunConfig",
    "Scenario",
    "ScenarioError",
    "TriggerConfig",
    "VehicleConfig",
    "load_scenario",
    "parse_scenario",
    "plant_override",
]


class ScenarioError(ValueError):
    """A scenario file is malformed; ``key`` names the offending key (dotted)."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


def _vector(key: str, value: Any, length: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != length:
        raise ScenarioError(key, f"expected a list of {length} numbers, got {value!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScenarioError(f"{key}[{i}]", f"expected a finite number, got {v!r}")
        out.append(float(v))
    return tuple(out)


@dataclass(frozen=True)
class RunConfig:
    """Run length and clock. Times in seconds; states are [x_m, y_m, heading_rad] (world frame)."""

    samples: int
    sample_period_s: float
    initial_state: tuple[float, float, float]
    target_state: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def period_ms(self) -> int:
        return round(self.sample_period_s * 1000)


@dataclass(frozen=True)
class Limits:
    """Input limits, body frame: |mu| <= surge, |nu| <= sway, |omega| <= yaw rate, ||u|| <= norm."""

    surge_max_mps: float
    sway_max_mps: float
    yaw_rate_max_radps: float
    input_norm_max: float

    @property
    def box(self) -> np.ndarray:
        """ndarray, shape (3,): the per-component bounds [mu_bar, nu_bar, omega_bar]."""
        return np.array([self.surge_max_mps, self.sway_max_mps, self.yaw_rate_max_radps])


@dataclass(frozen=True)
class DisturbanceConfig:
    """Disturbance alpha of eq. 6, world frame: alpha(t) = c(t) + w(t).

    c(t), the current (x m/s, y m/s, heading rad/s), by ``current`` profile:
      ``still``    c = 0;
      ``steady``   c = current_mps;
      ``rotating`` c = current_mps with its planar part turned by current_turn_radps * t;
      ``gusty``    c = current_mps + gust_mps * sin(2 pi t / gust_period_s + phase) * d,
                   d a unit direction and phase drawn from the seed.
    ||c_dot|| <= :attr:`current_rate_bound` (derived from the profile, in m/s^2 and rad/s^2).
    w(t), the residual, by ``model``: ``bounded_random`` uniform in ||w|| <= residual_mps
    (default: bound minus the current's largest norm), ``constant`` and ``none`` w = 0
    (``none`` also requires still water). ``bound`` = alpha_bar >= max ||c|| + residual:
    ||alpha|| <= alpha_bar always (eq. 6).
    """

    model: str
    bound: float = 0.0
    substeps: int = 5
    current_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    current: str = "steady"
    current_turn_radps: float = 0.0
    gust_mps: float = 0.0
    gust_period_s: float = 60.0
    residual_mps: float = -1.0  # -1: the default above

    @property
    def current_max_mps(self) -> float:
        """max_t ||c(t)||."""
        c = np.asarray(self.current_mps, dtype=float)
        if self.current == "still":
            return 0.0
        if self.current == "gusty":
            return float(np.linalg.norm(c)) + self.gust_mps
        return float(np.linalg.norm(c))

    @property
    def current_rate_bound(self) -> float:
        """A bound on ||c_dot(t)|| for the profile (exact for rotating and gusty)."""
        if self.current == "rotating":
            return abs(self.current_turn_radps) * float(np.hypot(*self.current_mps[:2]))
        if self.current == "gusty":
            return self.gust_mps * 2.0 * math.pi / self.gust_period_s
        return 0.0

    @property
    def residual_bound(self) -> float:
        """w_bar: ||w(t)|| <= w_bar."""
        if self.model != "bounded_random":
            return 0.0
        if self.residual_mps >= 0:
            return self.residual_mps
        return max(0.0, self.bound - self.current_max_mps)


@dataclass(frozen=True)
class OcpConfig:
    """The OCP of eqs. 8-9 and its terminal ingredients."""

    horizon_samples: int
    state_weights: tuple[float, float, float]
    input_weights: tuple[float, float, float]
    local_gain: tuple[float, float, float]
    terminal_margin: float
    terminal_set_radius: float
    local_set_radius: float
    solver: str = "fast"
    state_box_m: tuple[float, float] | None = None


@dataclass(frozen=True)
class LinkConfig:
    """The link between the processes (model.link presets); CLI flags override it."""

    preset: str = "ideal"
    loss: float = 0.0


@dataclass(frozen=True)
class TriggerConfig:
    psi: float = 0.9
    fixed_interval_samples: int = 4
    event_threshold_m: float = 1.0
    reserve_samples: int = 0
    # K_t of the vehicle's tracking feedback (1/s; k1 = k2), the `tube` rule's gain
    track_gain: tuple[float, float, float] = (0.5, 0.5, 0.5)
    # the norm margin (u_bar - ||u||) the `tube` rule's plans leave on a world-frame velocity
    # loop, so the yaw feedback has room at full speed (docs/theory.md 4.9); 0: none
    world_norm_margin: float = 0.0


@dataclass(frozen=True)
class VehicleConfig:
    """How the vehicle's velocity answers its command (vehicle_sim.plant).

    ``kinematic``: at once (eq. 6 as the seed states it). ``lag``: a first-order lag per
    body axis, nu' = (u - nu) / tau, with ``lag_s`` = (tau_surge, tau_sway, tau_yaw) in
    seconds (model.lag). ``bluerov2-heavy``: Fossen's 3-DOF model of that vehicle with its
    thrusters and an inner velocity loop whose designed closed-loop response is the lag
    ``lag_s`` (docs/vehicle.md). ``source`` says where the numbers come from.

    ``velocity_frame``: the frame the velocity loop holds. ``body`` (default): the lag acts
    on the body-frame velocity, the command is body-frame. ``world``: the autopilot holds the
    world-frame planar velocity (as ArduSub's NED velocity controller does) and the vehicle
    commands it at every substep (model.lag.world_lag_step, model.tracking.world_command);
    ``lag`` only, with tau_surge == tau_sway (one planar loop).
    """

    model: str = "kinematic"
    lag_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str = ""
    velocity_frame: str = "body"

    @property
    def lagged(self) -> bool:
        """The velocity is a state of the vehicle (it does not follow the command at once)."""
        return self.model != "kinematic"

    @property
    def tau(self) -> np.ndarray:
        return np.array(self.lag_s, dtype=float)

    @property
    def world(self) -> bool:
        """The velocity loop holds the world-frame planar velocity."""
        return self.velocity_frame == "world"

    @property
    def label(self) -> str:
        """The plant as `--plant` names it: `kinematic`, `lag:0.5`, `lag:0.5:world`, ..."""
        if self.model != "lag":
            return self.model
        return f"lag:{self.lag_s[0]:g}" + (":world" if self.world else "")


_VEHICLE_MODELS = ("kinematic", "lag", "bluerov2-heavy")
_VELOCITY_FRAMES = ("body", "world")
MAX_LAG_S = 10.0  # a velocity loop slower than this is not one a sampled MPC can lean on


def plant_override(scenario: Scenario, spec: str) -> Scenario:
    """``--plant NAME[:PARAM]``: the scenario with its ``[vehicle]`` model replaced.

    ``kinematic``; ``lag:TAU[:FRAME]`` (seconds, every axis; FRAME ``body`` (default) or
    ``world``, the frame the velocity loop holds); ``bluerov2-heavy[:TAU]`` (the inner
    loop's time constant, every axis; default the scenario's own, else 1 s). Raises
    ScenarioError("plant", ...) for anything else."""
    name, _, param = spec.partition(":")
    param, _, frame = param.partition(":")
    if frame and (name != "lag" or frame not in _VELOCITY_FRAMES):
        raise ScenarioError("plant", f"{spec!r}: a velocity frame is one of "
                            f"{_VELOCITY_FRAMES}, and only lag takes one (lag:0.5:world)")
    if name not in _VEHICLE_MODELS:
        raise ScenarioError("plant", f"{spec!r}: the model must be one of {_VEHICLE_MODELS}")
    if name == "kinematic":
        if param:
            raise ScenarioError("plant", f"{spec!r}: kinematic takes no parameter")
        v = VehicleConfig("kinematic", (0.0, 0.0, 0.0), "--plant kinematic")
    else:
        if param:
            try:
                tau = float(param)
            except ValueError:
                raise ScenarioError("plant", f"{spec!r}: {param!r} is not a time constant "
                                    "in seconds") from None
            lag = (tau, tau, tau)
        elif name == "lag":
            raise ScenarioError("plant", f"{spec!r}: lag needs its time constant (lag:0.5)")
        else:
            own = scenario.vehicle
            lag = own.lag_s if own.model == "bluerov2-heavy" else (1.0, 1.0, 1.0)
        v = VehicleConfig(name, lag, f"--plant {spec}", frame or "body")
    out = replace(scenario, vehicle=v)
    _check_vehicle(out)
    return out


def _check_vehicle(s: Scenario) -> None:
    v = s.vehicle
    if v.model not in _VEHICLE_MODELS:
        raise ScenarioError("vehicle.model", f"must be one of {_VEHICLE_MODELS}")
    for i, tau in enumerate(v.lag_s):
        if not 0 <= tau <= MAX_LAG_S or not math.isfinite(tau):
            raise ScenarioError(f"vehicle.lag_s[{i}]", f"must lie in [0, {MAX_LAG_S}] s, "
                                f"got {tau}")
    if v.model == "kinematic" and any(v.lag_s):
        raise ScenarioError("vehicle.lag_s", "must be zero for the kinematic model")
    if v.model != "kinematic" and not any(v.lag_s):
        raise ScenarioError("vehicle.lag_s", f"the {v.model} model needs a time constant > 0")
    if v.velocity_frame not in _VELOCITY_FRAMES:
        raise ScenarioError("vehicle.velocity_frame", f"must be one of {_VELOCITY_FRAMES}")
    if v.world and v.model != "lag":
        raise ScenarioError("vehicle.velocity_frame", f"'world' is built for the lag model "
                            f"only, not {v.model}")
    if v.world and not s.navigation.perfect:
        raise ScenarioError("vehicle.velocity_frame", "a world-frame velocity loop is derived "
                            "for perfect navigation only (an AHRS error would turn the "
                            "vehicle's own velocity in the estimate's frame)")
    if v.world and min(v.lag_s) <= 0:
        raise ScenarioError("vehicle.lag_s", "a world-frame velocity loop needs every time "
                            f"constant > 0, got {v.lag_s}")
    if v.world and v.lag_s[0] != v.lag_s[1]:
        raise ScenarioError("vehicle.lag_s", "a world-frame velocity loop is one planar loop: "
                            f"tau_surge must equal tau_sway, got {v.lag_s[:2]}")
    if v.model == "bluerov2-heavy":
        from stmpc.model.bluerov2 import BlueROV2Params, box_never_saturates

        params = BlueROV2Params(lag_time_constant_s=v.lag_s)
        if not box_never_saturates(params, tuple(s.limits.box)):
            raise ScenarioError("limits", "a BlueROV2 Heavy's inner loop would saturate a "
                                f"thruster for commands in the box {tuple(s.limits.box)} with "
                                f"lag_s {v.lag_s}: its response is then not the lag the rules "
                                "assume (docs/vehicle.md); lower the limits or raise lag_s")
    if v.lagged:
        from stmpc.protocol.messages import VELOCITY_STEP

        top = 127 * VELOCITY_STEP  # the state's velocity fields (int8 codes)
        for key, lim in (("limits.surge_max_mps", s.limits.surge_max_mps),
                         ("limits.sway_max_mps", s.limits.sway_max_mps),
                         ("limits.yaw_rate_max_radps", s.limits.yaw_rate_max_radps)):
            if lim > top:
                raise ScenarioError(key, f"a lagged vehicle sends its velocity in the state, "
                                    f"at most {top:g} per axis; got {lim:g}")


_MODELS = ("bounded_random", "constant", "none")
_CURRENTS = ("still", "steady", "rotating", "gusty")
_SOLVERS = ("fast", "ipopt")


@dataclass(frozen=True)
class Scenario:
    name: str
    run: RunConfig
    limits: Limits
    disturbance: DisturbanceConfig
    ocp: OcpConfig
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    navigation: NavigationParams = field(default_factory=NavigationParams)

    # -- derived, in one place -------------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.run.sample_period_s

    @cached_property
    def apparent_rate(self) -> float:
        """How far the disturbance the vehicle's estimate moves under can exceed the true one
        (m/s and rad/s together, the planar and heading parts added): 0 with perfect
        navigation (docs/theory.md 4.8, model.navigation.apparent_disturbance_rate at the
        largest ground speed, the planar input limit plus alpha_bar)."""
        if self.navigation.perfect:
            return 0.0
        from stmpc.model.navigation import estimate_disturbance_rate

        lim = self.limits
        speed = min(lim.input_norm_max, math.hypot(lim.surge_max_mps, lim.sway_max_mps))
        planar, heading = estimate_disturbance_rate(
            self.navigation, speed, self.disturbance.bound, self.dt / self.disturbance.substeps)
        return planar + heading

    @cached_property  # frozen: computed once (the rules read it per decision)
    def alpha_bar(self) -> float:
        """The bound the rules and the estimator take on the disturbance as the vehicle's
        state (its estimate) sees it: ``disturbance.bound`` plus :attr:`apparent_rate`."""
        a = self.apparent_rate
        return self.disturbance.bound + a if a else self.disturbance.bound

    @cached_property  # frozen: computed once (the rules read it per decision)
    def residual_bar(self) -> float:
        """w_bar as the estimate sees it: ``disturbance.residual_bound`` plus the apparent
        rate (the current itself is the water's, seen through the same estimate)."""
        a = self.apparent_rate
        return self.disturbance.residual_bound + a if a else self.disturbance.residual_bound

    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.ocp.state_weights)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.ocp.input_weights)

    @property
    def K(self) -> np.ndarray:
        """Local gain; the local law is u = -R(heading)^T K x (body frame), see kinematics."""
        return np.diag(self.ocp.local_gain)

    @property
    def P(self) -> np.ndarray:
        """Terminal weight: per axis the exact discrete cost-to-go of the local law, times margin.

        With u = -R^T K x held over one sample, each axis contracts by (1 - k dt) (exactly for
        heading, and for position up to the coupling through omega, checked by a test), so
        p = dt (q + r k^2) / (1 - (1 - k dt)^2) satisfies E(x+) - E(x) = -dt F(x, u).
        """
        q = np.array(self.ocp.state_weights)
        r = np.array(self.ocp.input_weights)
        k = np.array(self.ocp.local_gain)
        a = 1.0 - k * self.dt
        p = self.dt * (q + r * k**2) / (1.0 - a**2)
        return np.diag(p * self.ocp.terminal_margin)

    @property
    def rho_f(self) -> float:
        """Terminal set xi_f = {x : x^T P x <= rho_f}, holding the ball of terminal_set_radius."""
        return float(np.min(np.diag(self.P)) * self.ocp.terminal_set_radius**2)

    @property
    def rho_local(self) -> float:
        """rho_xi of Assumption 3: the level set where the local law respects the input limits."""
        return float(np.min(np.diag(self.P)) * self.ocp.local_set_radius**2)

    @property
    def terminal_heading_max_rad(self) -> float:
        """|heading error| in xi_f, so that the local law's yaw rate k3 |e| stays <= omega_bar."""
        return self.limits.yaw_rate_max_radps / self.ocp.local_gain[2]

    def in_terminal_set(self, x: np.ndarray) -> bool:
        """xi_f = {e^T P e <= rho_f} with |e_heading| <= omega_bar / k3 (the local law
        respects its yaw-rate limit there: Assumption 3's xi_f inside xi)."""
        target, p, rho_f, heading_max = self._terminal_test
        e = np.asarray(x, dtype=float) - target
        e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi  # the same pose, the same error
        return bool(e @ p @ e <= rho_f and abs(e[2]) <= heading_max)

    @cached_property
    def _terminal_test(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(target, P, rho_f, heading bound) of :meth:`in_terminal_set`, built once per
        scenario (it is frozen) instead of per call: the test runs on the controller's hot
        path and at every vehicle sample. Private copies, never handed out."""
        return (np.array(self.run.target_state), self.P, self.rho_f,
                self.terminal_heading_max_rad)

    def with_overrides(self, **changes: Any) -> Scenario:
        return replace(self, **changes)


_TABLES: dict[str, type] = {
    "run": RunConfig,
    "limits": Limits,
    "disturbance": DisturbanceConfig,
    "ocp": OcpConfig,
    "trigger": TriggerConfig,
    "link": LinkConfig,
    "vehicle": VehicleConfig,
}
_VECTORS = {
    "run.initial_state": 3,
    "run.target_state": 3,
    "disturbance.current_mps": 3,
    "ocp.state_weights": 3,
    "ocp.input_weights": 3,
    "ocp.local_gain": 3,
    "ocp.state_box_m": 2,
    "trigger.track_gain": 3,
    "vehicle.lag_s": 3,
}


def _build(table: str, cls: type, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise ScenarioError(table, "expected a table")
    known = {f.name: f for f in fields(cls)}
    for key in raw:
        if key not in known:
            raise ScenarioError(f"{table}.{key}", f"unknown key (known: {', '.join(known)})")
    kwargs: dict[str, Any] = {}
    for name, f in known.items():
        key = f"{table}.{name}"
        if name not in raw:
            if f.default is MISSING and f.default_factory is MISSING:
                raise ScenarioError(key, "missing")
            continue
        value = raw[name]
        if key in _VECTORS:
            kwargs[name] = _vector(key, value, _VECTORS[key])
            continue
        want = f.type
        if want in ("int", int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ScenarioError(key, f"expected an integer, got {value!r}")
        elif want in ("float", float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ScenarioError(key, f"expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ScenarioError(key, f"expected a finite number, got {value!r}")
            value = float(value)
        elif want in ("str", str) and not isinstance(value, str):
            raise ScenarioError(key, f"expected a string, got {value!r}")
        kwargs[name] = value
    return cls(**kwargs)


def _check(s: Scenario) -> None:
    def positive(key: str, v: float) -> None:
        if not v > 0:
            raise ScenarioError(key, f"must be > 0, got {v}")

    positive("run.samples", s.run.samples)
    positive("run.sample_period_s", s.run.sample_period_s)
    if abs(s.run.period_ms - s.run.sample_period_s * 1000) > 1e-9:
        raise ScenarioError("run.sample_period_s", "must be a whole number of milliseconds")
    for name in ("surge_max_mps", "sway_max_mps", "yaw_rate_max_radps", "input_norm_max"):
        positive(f"limits.{name}", getattr(s.limits, name))
    if s.disturbance.model not in _MODELS:
        raise ScenarioError("disturbance.model", f"must be one of {_MODELS}")
    if s.disturbance.bound < 0:
        raise ScenarioError("disturbance.bound", "must be >= 0")
    d = s.disturbance
    if d.current not in _CURRENTS:
        raise ScenarioError("disturbance.current", f"must be one of {_CURRENTS}")
    if d.current == "still" and any(d.current_mps):
        raise ScenarioError("disturbance.current_mps", "must be zero with current = 'still'")
    if d.model == "none" and (d.current != "steady" and d.current != "still"
                              or any(d.current_mps)):
        raise ScenarioError("disturbance.model", "'none' is still water: set no current")
    if d.current != "rotating" and d.current_turn_radps != 0:
        raise ScenarioError("disturbance.current_turn_radps", "only with current = 'rotating'")
    if d.current != "gusty" and d.gust_mps != 0:
        raise ScenarioError("disturbance.gust_mps", "only with current = 'gusty'")
    if d.gust_mps < 0:
        raise ScenarioError("disturbance.gust_mps", "must be >= 0")
    positive("disturbance.gust_period_s", d.gust_period_s)
    if d.residual_mps < 0 and d.residual_mps != -1.0:
        raise ScenarioError("disturbance.residual_mps", "must be >= 0")
    if d.residual_mps > 0 and d.model != "bounded_random":
        raise ScenarioError("disturbance.residual_mps", "only with model = 'bounded_random'")
    if d.current_max_mps + d.residual_bound > d.bound + 1e-12:
        # the trigger rules and the tightening take alpha_bar = bound: it must hold
        what = "current_mps" if d.model == "constant" else "residual_mps"
        raise ScenarioError(f"disturbance.{what}",
                            "the current's largest norm plus the residual bound must not "
                            f"exceed disturbance.bound ({d.current_max_mps:g} + "
                            f"{d.residual_bound:g} > {d.bound:g})")
    positive("disturbance.substeps", s.disturbance.substeps)
    if s.run.period_ms % s.disturbance.substeps:
        raise ScenarioError("disturbance.substeps", "must divide the sample period in ms")
    positive("ocp.horizon_samples", s.ocp.horizon_samples)
    from stmpc.protocol import MAX_SAMPLES_PER_FRAME

    if s.ocp.horizon_samples > MAX_SAMPLES_PER_FRAME:
        raise ScenarioError("ocp.horizon_samples",
                            f"at most {MAX_SAMPLES_PER_FRAME} (one trajectory frame, "
                            f"protocol.MAX_SAMPLES_PER_FRAME), got {s.ocp.horizon_samples}")
    for i, w in enumerate(s.ocp.state_weights + s.ocp.input_weights):
        positive("ocp.state_weights" if i < 3 else "ocp.input_weights", w)
    if s.ocp.input_weights[0] != s.ocp.input_weights[1]:
        raise ScenarioError("ocp.input_weights", "r1 must equal r2 (rotation-invariant input cost)")
    for k in s.ocp.local_gain:
        if not 0 < k * s.run.sample_period_s < 2:
            raise ScenarioError("ocp.local_gain", "each k must satisfy 0 < k * dt < 2")
    if s.ocp.local_gain[0] != s.ocp.local_gain[1]:
        raise ScenarioError("ocp.local_gain",
                            "k1 must equal k2 (the local law is rotation-invariant)")
    if s.ocp.terminal_margin < 1:
        raise ScenarioError("ocp.terminal_margin", "must be >= 1")
    positive("ocp.terminal_set_radius", s.ocp.terminal_set_radius)
    # Inputs travel as 8-bit codes (protocol.packing: a step of limit / 127). Coarser than the
    # local law's speed at the edge of xi_f (k r_f), a plan that brings the vehicle into xi_f
    # rounds to zero near it: the vehicle would stop short of the target.
    lim = s.limits
    for key, step, edge in (
            ("limits.surge_max_mps", max(lim.surge_max_mps, lim.sway_max_mps) / 127,
             s.ocp.local_gain[0] * s.ocp.terminal_set_radius),
            ("limits.yaw_rate_max_radps", lim.yaw_rate_max_radps / 127,
             s.ocp.local_gain[2] * min(s.ocp.terminal_set_radius, s.terminal_heading_max_rad))):
        if step > edge:
            raise ScenarioError(key, f"one step of the 8-bit wire code is {step:.3g}, coarser "
                                f"than the local law's rate at the edge of xi_f ({edge:.3g}: "
                                "k times ocp.terminal_set_radius): plans near the target "
                                "would round to zero")
    if not s.ocp.local_set_radius > s.ocp.terminal_set_radius:
        raise ScenarioError("ocp.local_set_radius", "must exceed ocp.terminal_set_radius")
    if s.ocp.solver not in _SOLVERS:
        raise ScenarioError("ocp.solver", f"must be one of {_SOLVERS}")
    if not 0 < s.trigger.psi < 1:
        raise ScenarioError("trigger.psi", "must lie in (0, 1)")
    positive("trigger.fixed_interval_samples", s.trigger.fixed_interval_samples)
    positive("trigger.event_threshold_m", s.trigger.event_threshold_m)
    if s.trigger.reserve_samples < 0:
        raise ScenarioError("trigger.reserve_samples", "must be >= 0")
    kt = s.trigger.track_gain
    if kt[0] != kt[1] or not all(0 <= k * s.run.sample_period_s <= 1 for k in kt):
        raise ScenarioError("trigger.track_gain",
                            "k1 must equal k2 and each 0 <= k * dt <= 1")
    # the margin shrinks the local law's region by (u_bar - margin) / u_bar; xi_f must stay
    # inside it (Assumption 3)
    wm = s.trigger.world_norm_margin
    top = s.limits.input_norm_max * (1 - s.ocp.terminal_set_radius / s.ocp.local_set_radius)
    if not 0 <= wm < top:
        raise ScenarioError("trigger.world_norm_margin",
                            f"must lie in [0, {top:.6g}) (xi_f inside the shrunk local region)")
    from stmpc.model.link import PRESETS

    if s.link.preset not in PRESETS:
        raise ScenarioError("link.preset", f"must be one of {tuple(PRESETS)}")
    if not 0 <= s.link.loss < 1:
        raise ScenarioError("link.loss", "must lie in [0, 1)")
    _check_vehicle(s)


def parse_scenario(data: dict[str, Any]) -> Scenario:
    """Build a validated :class:`Scenario` from a parsed TOML document."""
    allowed = {"name", "navigation", *_TABLES}
    for key in data:
        if key not in allowed:
            raise ScenarioError(key, f"unknown key (known: {', '.join(sorted(allowed))})")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise ScenarioError("name", "missing or not a string")
    parts: dict[str, Any] = {}
    for table, cls in _TABLES.items():
        if table not in data:
            if table in ("trigger", "link", "vehicle"):
                continue
            raise ScenarioError(table, "missing table")
        parts[table] = _build(table, cls, data[table])
    if "navigation" in data:
        try:
            parts["navigation"] = parse_navigation(data["navigation"])
        except ValueError as exc:
            key, _, why = str(exc).partition(": ")
            raise ScenarioError(key, why or str(exc)) from None
    scenario = Scenario(name=name, **parts)
    _check(scenario)
    return scenario


MAX_SCENARIO_BYTES = 1 << 20  # 1 MiB; the bundled scenarios are under 3 kB


def _read_scenario_file(path: Path) -> str:
    """The text of the scenario file ``path``: a regular file (the check every file flag
    goes through, protocol.keys.open_regular: a FIFO or a device is refused at once, never
    read or waited on) of at most MAX_SCENARIO_BYTES. Not UTF-8: UnicodeDecodeError."""
    from stmpc.protocol.errors import LocalProtocolError
    from stmpc.protocol.keys import open_regular

    try:
        fd = open_regular(path, "scenario file")
    except LocalProtocolError as exc:
        # the callers name the path already ("argument --scenario: PATH: scenario: ...")
        raise ScenarioError("scenario", str(exc).removeprefix(f"{path}: ")) from None
    data = b""
    try:
        size = os.fstat(fd).st_size
        if size <= MAX_SCENARIO_BYTES:
            with os.fdopen(os.dup(fd), "rb") as f:
                data = f.read(MAX_SCENARIO_BYTES + 1)  # the file may have grown since
            size = max(size, len(data))
    except OSError as exc:
        raise ScenarioError("scenario", f"cannot read {path}: {exc.strerror}") from None
    finally:
        os.close(fd)
    if size > MAX_SCENARIO_BYTES:
        raise ScenarioError("scenario", f"{size} bytes, more than a scenario file may hold "
                            f"({MAX_SCENARIO_BYTES} bytes)")
    # as Path.read_text did: universal newlines
    return data.decode("utf-8").replace("\r\n", "\n").replace("\r", "\n")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a scenario by bundled name (``"seed"``) or by path to a TOML file."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        text = _read_scenario_file(path)
    else:
        res = resources.files("stmpc.model.scenarios").joinpath(f"{name_or_path}.toml")
        if not res.is_file():
            raise ScenarioError("scenario", f"no bundled scenario named {name_or_path!r}")
        text = res.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("scenario", f"not valid TOML: {exc}") from exc
    return parse_scenario(data)
