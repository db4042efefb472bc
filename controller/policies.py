"""Trigger policies: given the plan made at t_n, when must the controller wake again?

One small interface: ``decide(ctx) -> TriggerDecision``. Every policy sees the same context
(the committed plan: states predicted from the measured x(t_n) under the quantized inputs the
vehicle will apply) and answers with the interval m (next trigger at t_n + m dt), how many
inputs to send, and what it promises about the cost decrease (eq. 24) so that the controller
can check the promise at the next trigger. Derivations: docs/theory.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from stmpc.model.feedback import scales, scales_vw
from stmpc.model.kinematics import path_error
from stmpc.model.scenario import Scenario
from stmpc.protocol import TrajectoryFlags

__all__ = [
    "POLICY_NAMES",
    "EventTriggered",
    "Fixed",
    "Periodic",
    "SeedRule",
    "StructuredRule",
    "TriggerContext",
    "TriggerDecision",
    "TriggerPolicy",
    "TubeRule",
    "make_policy",
    "unclaimed_decision",
    "seed_constants",
    "stage_costs",
]


@dataclass(frozen=True)
class TriggerContext:
    """The plan committed at t_n.

    states : ndarray, shape (N + 1, 3)  x_hat(t_n + k dt; t_n), world frame, absolute
    inputs : ndarray, shape (N, 3)      u(t_n + k dt), body frame, as the vehicle will apply them
    cost : float                        J of this plan (eq. 8, discretised)
    """

    scenario: Scenario
    states: np.ndarray
    inputs: np.ndarray
    cost: float
    lead_durations_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lead_inputs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    # the current c_p the plan was predicted with (model.current), world frame
    current: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # r(lead + k dt) >= ||alpha - c_p|| at plan sample k (k = 0..N); None: alpha_bar throughout
    residual: np.ndarray | None = None
    soft_terminal: bool = False  # the plan's x_N is outside xi_f: no decrease can be claimed
    # A tracked lead (docs/theory.md 4.6): over the lead the vehicle tracks the closed loop
    # predicted from the measurement (model.tracking.rollout_tracked, inputs lead_inputs)
    # and the plan starts at its end; lead_residual bounds ||alpha - c_p|| over the lead.
    lead_tracked: bool = False
    lead_residual: float = 0.0
    # A lagged vehicle (theory 4.7): its body-frame velocity at the measurement, as sent, and
    # the bound on that figure's error (wire quantization; navigation). None: kinematic.
    velocity0: np.ndarray | None = None
    velocity0_error: float = 0.0
    # ||x_true - x_sent|| at the measurement: the state's float32 rounding on the wire
    # (position, heading) plus any navigation error the vehicle states. The bounds start
    # there, not at 0.
    measurement_error: tuple[float, float] = (0.0, 0.0)

    def residual_at(self, k: int) -> float:
        """The residual bound over [measurement, plan sample k] (r grows with time)."""
        if self.residual is None:
            return self.scenario.alpha_bar
        return float(self.residual[min(k, len(self.residual) - 1)])

    @property
    def lead_s(self) -> float:
        """Delay compensation: time from the measurement to the plan's start, applied open
        loop in pieces ``lead_durations_s`` x ``lead_inputs`` (0 in lockstep)."""
        return float(np.sum(self.lead_durations_s))


@dataclass(frozen=True)
class TriggerDecision:
    """interval_samples: m >= 1; send_samples >= m inputs go on the wire.

    promise: the decrease claimed, J(t_n+m) - J(t_n) <= -promise, or None where the policy
    claims nothing (then nothing is checked).
    bound_m: the deviation bound beta(j dt) the rule relied on, j = 0..m (for the tests).
    """

    interval_samples: int
    send_samples: int
    promise: float | None
    flags: TrajectoryFlags
    event_threshold_m: float = 0.0
    bound_m: tuple[float, ...] = ()
    # the bound at every substep since the plan's start (tube rule, lockstep), for the checks
    bound_sub: tuple[float, ...] = ()
    # the promise's candidate: the plan rotated up to this plan sample, then the local law
    switch_sample: int | None = None
    # a tracked lead: the bound on ||x - reference|| at every substep since the measurement
    lead_bound_sub: tuple[float, ...] = ()
    # every shorter interval the rule certified too: (m', promise, switch sample), so a
    # wrapper that shortens the interval (a TDMA slot, a frame limit) keeps a valid promise
    certified: tuple[tuple[int, float, int], ...] = ()


class TriggerPolicy(Protocol):
    name: str
    dual_mode: bool

    def decide(self, ctx: TriggerContext) -> TriggerDecision: ...


def stage_costs(ctx: TriggerContext) -> np.ndarray:
    """dt * F(x_hat_k, u_k) for k = 0..N-1, shape (N,)."""
    s = ctx.scenario
    e = path_error(ctx.states, np.array(s.run.target_state))[:-1]
    q = np.array(s.ocp.state_weights)
    r = np.array(s.ocp.input_weights)
    return s.dt * (np.sum(q * e * e, axis=1) + np.sum(r * ctx.inputs * ctx.inputs, axis=1))


@dataclass(frozen=True)
class LagState:
    """A lagged vehicle's velocity error entering a sample (theory 4.7), just before the
    command's step at the sample's start.

    ep, ew : bounds on the planar and the yaw-rate part of ||nu - c|| (c the command of
        the sample before), decayed to the boundary
    u_prev : the plan input of the sample before (or the measured velocity at a start)
    v_prev : its planar speed (inf at a start: the step's rotation term then uses v_i)
    fb_prev, dw_prev : bounds on the planar and the yaw feedback applied there
    turn_prev : a bound on how far the heading error moved over the sample before (at a
        start: the heading error itself, the command before being unrotated)
    bh_prev : the heading-error bound at the sample before's start (0 at a start)
    """

    ep: float
    ew: float
    u_prev: np.ndarray
    v_prev: float = math.inf
    fb_prev: float = 0.0
    dw_prev: float = 0.0
    turn_prev: float = 0.0
    bh_prev: float = 0.0

    @classmethod
    def start(cls, velocity: np.ndarray, error: float, heading_error: float) -> LagState:
        """At a measurement: the command before is the velocity itself, known to ``error``."""
        return cls(error, error, np.asarray(velocity, dtype=float), turn_prev=heading_error)


def lag_errors(inputs: np.ndarray, e0: tuple[float, float], h_s: float, tau: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(E_p, E_w): bounds on the planar and yaw parts of ||nu - u|| at the start of piece i
    (just after its step) for a lagged vehicle applying ``inputs`` as they are, from ``e0``
    at piece 0 (theory 4.7): E_{i+1} = E_i exp(-h / tau) + |step of u|. Shape (n,) each."""
    n = len(inputs)
    ep, ew = np.empty(n), np.empty(n)
    if not n:
        return ep, ew
    steps = np.diff(inputs, axis=0)
    sp = np.hypot(steps[:, 0], steps[:, 1])
    sw = np.abs(steps[:, 2])
    decay = math.exp(-h_s / tau)
    a, b = e0
    ep[0], ew[0] = a, b
    for i in range(1, n):
        a = a * decay + float(sp[i - 1])
        b = b * decay + float(sw[i - 1])
        ep[i], ew[i] = a, b
    return ep, ew


def lq(ctx: TriggerContext, m: int) -> float:
    """L_Q(t_n + m dt) of eq. 19: min weight times the integral of ||x_hat||^2 (rectangle rule)."""
    s = ctx.scenario
    e = path_error(ctx.states, np.array(s.run.target_state))[:m]
    w = min(s.ocp.state_weights + s.ocp.input_weights)
    return float(w * s.dt * np.sum(e * e))


def _flags(dual: bool, event: bool = False) -> TrajectoryFlags:
    return _FLAGS[dual, event]


_FLAGS = {(d, e): TrajectoryFlags.NONE | (TrajectoryFlags.DUAL_MODE if d else TrajectoryFlags.NONE)
          | (TrajectoryFlags.EVENT_CHECK if e else TrajectoryFlags.NONE)
          for d in (False, True) for e in (False, True)}  # enum arithmetic is slow


def _eq24(ctx: TriggerContext, m: int) -> float:
    return (1.0 - ctx.scenario.trigger.psi) * lq(ctx, m)


class Periodic:
    """Solve at every sample: the seed's time-triggered baseline (with or without dual mode)."""

    def __init__(self, scenario: Scenario, dual_mode: bool = False) -> None:
        self.scenario = scenario
        self.dual_mode = dual_mode
        self.name = "periodic-dual" if dual_mode else "periodic"

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        r = self.scenario.trigger.reserve_samples
        return TriggerDecision(1, min(1 + r, len(ctx.inputs)), None, _flags(self.dual_mode))


class Fixed:
    """Solve every m samples (m from the scenario or the CLI), with dual mode."""

    def __init__(self, scenario: Scenario, interval: int | None = None) -> None:
        self.scenario = scenario
        self.dual_mode = True
        self.m = interval or scenario.trigger.fixed_interval_samples
        self.name = "fixed"

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        n = len(ctx.inputs)
        m = min(self.m, n)
        send = min(m + self.scenario.trigger.reserve_samples, n)
        return TriggerDecision(m, send, None, _flags(True))


@dataclass(frozen=True)
class SeedConstants:
    """The constants of eqs. 13, 17-25 as we read them (docs/theory.md, 'The seed rule')."""

    beta_rate: float  # d beta / dt of eq. 13: 2 sqrt(2 (mu_bar^2 + nu_bar^2)) + alpha_bar
    L_F: float
    L_E: float
    L_max_m: float


def seed_constants(s: Scenario) -> SeedConstants:
    mu, nu = s.limits.surge_max_mps, s.limits.sway_max_mps
    # Eq. 13 as printed reads (2 sqrt(2 (mu^2 + nu)^2) + omega_bar) t; we read the square as
    # mu^2 + nu^2 (Lemma 1's constant) and omega_bar as the garbled disturbance bound alpha_bar.
    beta_rate = 2.0 * math.sqrt(2.0 * (mu**2 + nu**2)) + s.disturbance.bound
    x0 = np.array(s.run.initial_state) - np.array(s.run.target_state)
    l_max = float(np.linalg.norm(x0[:2]))
    l_f = 2.0 * math.sqrt(l_max**2 + (math.pi / 2) ** 2) * float(np.max(s.ocp.state_weights))
    l_e = 2.0 * float(np.max(np.diag(s.P))) * s.ocp.local_set_radius
    return SeedConstants(beta_rate, l_f, l_e, l_max)


class SeedRule:
    """Eq. 25 as the paper gives it: eq. 23,
    beta_rate [L_F (t_n + T - t) + L_E] (t - t_n) <= Psi L_Q(t), checked on the sample grid
    from t_n on; the trigger comes at the first sample where it fails ("when time t does not
    meet (24), the system should be triggered again"), at least one sample on. (It can hold
    again at t = t_n + T, where the L_F term vanishes; the first failure decides.)"""

    name = "seed"
    dual_mode = True

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.c = seed_constants(scenario)

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        if ctx.soft_terminal:  # eq. 24 rests on a plan ending in xi_f: from one that does
            return _soft_decision(ctx)  # not, no decrease can be claimed (nor a long wait)
        s = self.scenario
        n = len(ctx.inputs)
        horizon_s = n * s.dt
        m_ok = 0
        for j in range(1, n + 1):
            t = j * s.dt
            lhs = self.c.beta_rate * (self.c.L_F * (horizon_s - t) + self.c.L_E) * t
            if lhs > s.trigger.psi * lq(ctx, j):
                break
            m_ok = j
        m = max(m_ok, 1)
        send = min(m + s.trigger.reserve_samples, n)
        bound = tuple(self.c.beta_rate * j * s.dt for j in range(m + 1))
        # Where eq. 23 fails even one sample on, the rule triggers at once and claims nothing.
        promise = _eq24(ctx, m) if m_ok else None
        return TriggerDecision(m, send, promise, _flags(True), bound_m=bound)


class StructuredRule:
    """Our sharper self-triggered rule: the same Lyapunov argument (eqs. 15-24), a deviation
    bound from the model's structure, and constants taken along the predicted trajectory.

    Deviation over [t_n, t_n + t] under ||alpha|| <= alpha_bar, same inputs (docs/theory.md):
      |e_heading(t)| <= alpha_bar t                                      (eq. 6, third row)
      ||e_pos(t)||   <= alpha_bar int_0^t sqrt(1 + D(r, t)^2) dr,  D(r, t) = int_r^t ||v||
    (the heading error rotates the planned velocity; Cauchy-Schwarz splits alpha_bar jointly).
    Candidate at t_n+m (replaces eq. 14): the plan's inputs rotated by -e_heading up to a
    switch sample k_f, which keeps the world-frame velocity, so the candidate's error stays
    exactly e; from k_f on the local law. Its extra cost over the committed plan is at most
    2 e^T g + e^T W e + (E(x_hat_kf) - tail_kf) with g = sum_{m<=k<kf} dt Q x_hat_k + P x_hat_kf,
    W = (kf - m) dt Q + P, minimised over k_f. The rule picks the largest m such that, for
    every m' <= m, some k_f makes the candidate feasible (rotated inputs in the box,
    x_hat_kf + e in the local-law region, the local samples reach xi_f) and its extra cost is
    at most Psi times the plan's cost over [t_n, t_n + m'].
    """

    name = "structured"
    dual_mode = True
    _QUAD = 16  # trapezoid nodes per sample; the integrand is convex per sample, so this bounds

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        s = scenario
        self._target = np.array(s.run.target_state)
        # (Q, diag P, R) diagonals, built once (Scenario.P is computed at each access)
        self._weights = (np.array(s.ocp.state_weights), np.diag(s.P),
                         np.array(s.ocp.input_weights))
        # Local law contraction per sample: heading exactly |1 - k3 dt|; position
        # ||I - k M(omega)|| with |omega dt| <= omega_bar dt, maximised on a grid.
        k, k3 = s.ocp.local_gain[0], s.ocp.local_gain[2]
        z_max = s.limits.yaw_rate_max_radps * s.dt
        z = np.linspace(-z_max, z_max, 201)
        sinc = np.sinc(z / np.pi)
        half = np.sinc(z / (2 * np.pi))
        c = 0.5 * z * half**2
        sigma_p = np.sqrt((1 - k * s.dt * sinc) ** 2 + (k * s.dt * c) ** 2)
        self.contraction = float(max(np.max(sigma_p), abs(1 - k3 * s.dt)))
        self.heading_contraction = abs(1 - k3 * s.dt)
        # a ball of this radius lies inside xi_f (E <= lambda_max(P) ||e||^2; heading bound)
        self.terminal_radius = min(math.sqrt(s.rho_f / float(np.max(np.diag(s.P)))),
                                   s.terminal_heading_max_rad)
        # a lagged vehicle: the slowest axis's time constant bounds its velocity error's
        # decay (model.lag); 0 for the kinematic vehicle (no lag terms at all)
        self.lag_tau = float(np.max(s.vehicle.tau)) if s.vehicle.lagged else 0.0
        # its velocity loop holds the world-frame planar velocity (theory 4.9)
        self.world = s.vehicle.world
        self.last_lag_end = (0.0, 0.0)
        self.last_lag: LagState | None = None
        # the local law's region (Assumption 1), shrunk where the plans leave a norm margin
        self.local_radius = s.ocp.local_set_radius

    def deviation_bounds(self, inputs: np.ndarray, m: int, h_s: float | None = None,
                         a: float | None = None, lag_e0: tuple[float, float] | None = None,
                         b0: tuple[float, float] = (0.0, 0.0), at: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """(b_pos, b_heading) at j = 0..m pieces of h_s seconds (default one sample) after
        the measurement, inputs piecewise constant per piece; shape (m + 1,) each, or at the
        pieces ``at`` alone (each is a sum over the pieces before it, computed for the
        wanted j only; the same bits as the whole array indexed).
        ``a``: the bound on ||alpha - c_p|| (default alpha_bar). ``lag_e0``: a lagged
        vehicle's (planar, yaw) ||nu - inputs[0]|| at the start (theory 4.7; None:
        kinematic): its velocity error then adds to the residual, E_i exp(-t / tau) in piece
        i, with E_{i+1} = E_i exp(-h / tau) + |inputs[i+1] - inputs[i]|; the error left
        after the last piece is ``self.last_lag_end``. ``b0``: the error at the start (position,
        heading), carried as it is (open loop: nothing contracts it; the heading error's
        turn of the rest of the path is in ``b0``'s own share, see theory 4.7)."""
        s = self.scenario
        a = s.alpha_bar if a is None else a
        dt = s.dt if h_s is None else h_s
        at = np.arange(m + 1) if at is None else np.asarray(at, dtype=int)
        speed = np.linalg.norm(inputs[:m, :2], axis=1)
        b_heading = a * dt * at
        u = np.linspace(0.0, 1.0, self._QUAD + 1)
        run_to = np.concatenate([[0.0], np.cumsum(speed * dt)])
        # d[j, i, :]: distance still to run, from a point inside piece i to the end of
        # piece j-1 (j in at, j >= 1; i < j); the integrand sqrt(1 + d^2) per piece, trapezoid.
        rows = at[at > 0]
        j = rows[:, None, None]
        i = np.arange(m)[None, :, None]
        d = (run_to[j] - run_to[i + 1]) + speed[i] * dt * (1.0 - u[None, None, :])
        y = np.sqrt(1.0 + d * d)
        per_piece = np.trapezoid(y, dx=dt / self._QUAD, axis=2)
        below = np.arange(m)[None, :] < rows[:, None]
        per_piece = np.where(below, per_piece, 0.0)
        b_pos = np.zeros(len(at))
        b_pos[at > 0] = a * per_piece.sum(axis=1)
        if lag_e0 is not None:
            tau = self.lag_tau
            ep, ew = lag_errors(inputs[:m], lag_e0, dt, tau)
            # E exp(-t / tau) times |1| (planar) or the distance still to run (yaw: the
            # heading error turns the rest of the path): positive, decreasing and convex in
            # t, so the trapezoid bounds each product
            wgt = np.exp(-u * dt / tau)[None, None, :]
            lag_piece = (ep[None, :] * np.trapezoid(np.broadcast_to(wgt, d.shape),
                                                    dx=dt / self._QUAD, axis=2)
                         + ew[None, :] * np.trapezoid(wgt * d, dx=dt / self._QUAD, axis=2))
            b_pos[at > 0] += np.where(below, lag_piece, 0.0).sum(axis=1)
            turned = np.cumsum(ew * tau * (1.0 - math.exp(-dt / tau)))
            b_heading[at > 0] += turned[rows - 1]
            decay = math.exp(-dt / tau)
            self.last_lag_end = ((float(ep[-1]) * decay, float(ew[-1]) * decay) if m
                                 else lag_e0)
        if b0[0] or b0[1]:
            # a heading error at the start turns every planned displacement after it
            b_pos = b_pos + b0[0] + b0[1] * run_to[at]
            b_heading = b_heading + b0[1]
        return b_pos, b_heading

    def _bounds_since_measurement(self, ctx: TriggerContext) -> tuple[np.ndarray, np.ndarray]:
        """b_pos, b_heading m samples after the measurement (m = 0..N), over the lead's
        inputs and then the plan's, on a substep grid when there is a lead."""
        s = self.scenario
        n = len(ctx.inputs)
        a = ctx.residual_at(n)
        lagged = ctx.velocity0 is not None and self.lag_tau > 0

        def e0(first: np.ndarray) -> tuple[float, float] | None:
            if not lagged or not len(first):
                return None
            d = first[0] - np.asarray(ctx.velocity0, dtype=float)
            return (float(math.hypot(d[0], d[1])) + ctx.velocity0_error,
                    abs(float(d[2])) + ctx.velocity0_error)

        if ctx.lead_s == 0.0:
            return self.deviation_bounds(ctx.inputs, n, a=a, lag_e0=e0(ctx.inputs),
                                         b0=ctx.measurement_error)
        h = s.dt / s.disturbance.substeps
        per = s.disturbance.substeps
        lead_pieces = [np.repeat(u[None, :], round(d / h), axis=0)
                       for d, u in zip(ctx.lead_durations_s, ctx.lead_inputs, strict=True)]
        fine = np.vstack([*lead_pieces, np.repeat(ctx.inputs, per, axis=0)])
        # index m: m samples after this measurement, i.e. at the next measurement (which
        # comes lead_s before plan time m dt)
        return self.deviation_bounds(fine, n * per, h, a=a, lag_e0=e0(fine),
                                     b0=ctx.measurement_error, at=np.arange(n + 1) * per)

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        if ctx.soft_terminal:  # no decrease can be claimed from a plan outside xi_f
            return _soft_decision(ctx)
        if self.world:  # open loop on a world-frame velocity loop: no bound (theory 4.9)
            return unclaimed_decision(ctx, _flags(True))
        # Open loop since the measurement: the lead's inputs, then the plan's.
        b_pos, b_head = self._bounds_since_measurement(ctx)
        d = self._choose(ctx, b_pos, b_head, None, _flags(True))
        plan, lead = self._sub_bounds(ctx, d.interval_samples)
        return replace(d, bound_sub=plan, lead_bound_sub=lead)

    def _sub_bounds(self, ctx: TriggerContext, m: int
                    ) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The open-loop bound at every substep of the plan, from its start to the next
        measurement and its lead (what the vehicle's deviation is checked against): the same
        bound on the substep grid (the trapezoid on the finer grid is at most the one on the
        samples, and still bounds the convex integrand). Over the lead before the plan's
        start the vehicle is checked against the lead's own bound (theory 4.6)."""
        s = self.scenario
        per = s.disturbance.substeps
        h = s.dt / per
        n = len(ctx.inputs)
        a = ctx.residual_at(n)
        lead_sub = round(ctx.lead_s / h)
        pieces = [np.repeat(u[None, :], round(dd / h), axis=0)
                  for dd, u in zip(ctx.lead_durations_s, ctx.lead_inputs, strict=True)]
        fine = np.vstack([*pieces, np.repeat(ctx.inputs, per, axis=0)])
        last = min(n * per, (m + math.ceil(ctx.lead_s / s.dt - 1e-9)) * per)
        e0 = None
        if ctx.velocity0 is not None and self.lag_tau > 0 and len(fine):
            dv = fine[0] - np.asarray(ctx.velocity0, dtype=float)
            e0 = (math.hypot(dv[0], dv[1]) + ctx.velocity0_error,
                  abs(float(dv[2])) + ctx.velocity0_error)
        bp, bh = self.deviation_bounds(fine, lead_sub + last, h, a=a, lag_e0=e0,
                                       b0=ctx.measurement_error)
        # from the plan's start on: the bound at plan substep j is at lead_sub + j; the lead's
        # own from the measurement (empty without a lead)
        joint = np.hypot(bp, bh)
        return (tuple(joint[lead_sub:].tolist()),
                tuple(joint[:lead_sub + 1].tolist()) if lead_sub else ())

    def _choose(self, ctx: TriggerContext, b_pos: np.ndarray, b_head: np.ndarray,
                beta: np.ndarray | None, flags: TrajectoryFlags,
                cand: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                ) -> TriggerDecision:
        """The largest m whose rotated candidate (section 4.4 (b)) is feasible and costs at
        most Psi S(m') more than the plan, for every m' <= m, under deviation bounds b_pos,
        b_head (and the joint bound beta on ||(e_pos, e_heading)||, if given) at the samples
        since the measurement.

        Every interval m (rows) and switch sample k_f (columns, k_f >= m) at once: the
        arithmetic of each cell is that of one m at a time (tests/test_decide_fast.py keeps
        that loop and compares bits); m stops at the first row that fails."""
        s = self.scenario
        n = len(ctx.inputs)
        lead_s = ctx.lead_s
        min_m = max(1, math.ceil(lead_s / s.dt - 1e-9))
        q, p, r_w = self._weights
        e_hat = path_error(ctx.states, self._target)
        costs = stage_costs(ctx)
        energy = np.sum(p * e_hat * e_hat, axis=1)  # E(x_hat_k)
        tail = np.concatenate([np.cumsum(costs[::-1])[::-1], [0.0]]) + energy[n]  # T_k
        speed = np.linalg.norm(ctx.inputs[:, :2], axis=1)
        run = np.concatenate([[0.0], np.cumsum(speed * s.dt)])
        plan_t = np.arange(n + 1) * s.dt
        planar_max = min(s.limits.surge_max_mps, s.limits.sway_max_mps)
        weighted = s.dt * q * e_hat[:-1]
        prefix = np.vstack([np.zeros((1, 3)), np.cumsum(weighted, axis=0)])  # sum_{k<j}
        c = np.asarray(ctx.current, dtype=float)
        ff_cc = float(c @ (r_w * c))  # c^T R c (R rotation-invariant: r1 = r2)
        ff_rc = float(np.max(s.ocp.local_gain)) * float(np.linalg.norm(r_w * c))
        ms = np.arange(min_m, n + 1)
        mc = ms[:, None]  # rows: the interval m; columns: the switch sample k_f = 0..n
        kf = np.arange(n + 1)[None, :]
        # The next measurement comes m samples after this one, lead_s before plan time
        # m dt; from it the next plan is predicted over the lead with these same
        # (unrotated) inputs, so a heading error turns into position error meanwhile.
        if cand is not None:  # the candidate's start: bounds given (a tracked next lead)
            bp, bh, bj = cand[0][ms], cand[1][ms], cand[2][ms]
        else:
            bh = b_head[ms]
            lead_run = run[ms] - np.interp(ms * s.dt - lead_s, plan_t, run)
            bp = b_pos[ms] + bh * lead_run
            bj = np.full(len(ms), math.inf) if beta is None else beta[ms] + bh * lead_run
        bh = np.minimum(bh, bj)
        bp = np.minimum(bp, bj)
        bpc, bhc, bjc = bp[:, None], bh[:, None], bj[:, None]
        # the local region: worst ||x_hat_k + e - x_d|| over admissible e, NaN outside
        e_xy = np.linalg.norm(e_hat[:, :2], axis=1)
        e_h = np.abs(e_hat[:, 2])
        worst = np.hypot(e_xy + bpc, e_h + bhc)
        inside = (worst <= self.local_radius) & (
            s.ocp.local_gain[2] * (e_h + bhc) <= s.limits.yaw_rate_max_radps)
        worst = np.where(inside, worst, np.nan)
        worst = np.minimum(worst, np.linalg.norm(e_hat, axis=1) + bjc)  # NaN stays
        steps = n + mc - kf
        reach = worst * self.contraction**steps <= self.terminal_radius
        # no planned speed over the rotation's limit in [m, k): k up to the first one
        first_over = np.empty(n + 1, dtype=int)
        first_over[n] = k_over = n
        for k, fast in zip(range(n - 1, -1, -1), (speed > planar_max + 1e-12)[::-1].tolist()):
            k_over = k if fast else k_over
            first_over[k] = k_over
        valid = reach & (kf <= first_over[ms][:, None]) & (kf >= mc)  # NaN compares False
        g = prefix[None, :, :] - prefix[ms][:, None, :] + p * e_hat[None, :, :]
        w_xy = (kf - mc) * s.dt * max(q[0], q[1]) + max(p[0], p[1])
        w_h = (kf - mc) * s.dt * q[2] + p[2]
        extra = 2 * (bpc * np.linalg.norm(g[..., :2], axis=2) + bhc * np.abs(g[..., 2]))
        extra += w_xy * bpc * bpc + w_h * bhc * bhc
        if beta is not None:  # the joint bound: max over ||e|| <= bj
            joint = 2 * bjc * np.linalg.norm(g, axis=2) + np.maximum(w_xy, w_h) * bjc * bjc
            extra = np.minimum(extra, joint)
        extra += energy - tail
        # with a current fed forward the local law pays for it every sample: u = R^T
        # (-K e - c) adds dt (2 e^T K R c + c^T R c) to each stage beyond Assumption 2's
        # decrease (theory 4.5); ||e|| <= worst contraction^j along the tail
        if ff_cc > 0:
            js = np.arange(n)[None, :]
            counts = np.arange(2 * n + 1)[:, None]  # every value steps takes, k_f >= m
            live = js < counts
            geo = np.where(live, self.contraction ** js, 0.0).sum(axis=1)[steps.clip(0)]
            extra += s.dt * (2 * ff_rc * np.nan_to_num(worst, nan=0.0) * geo
                             + ff_cc * live.sum(axis=1)[steps.clip(0)])
        masked = np.where(valid, extra, np.inf)
        best = np.min(masked, axis=1)
        best_kf = np.argmin(masked, axis=1)
        gained = np.array([np.add.reduce(costs[:m]) for m in ms.tolist()])  # as np.sum
        ok = (np.any(valid, axis=1) & ~(best > s.trigger.psi * gained)
              # the heading error may re-wrap by t_{n+1}: J* may jump (theory 6)
              & ~(np.abs(e_hat[ms, 2]) + bh >= math.pi))
        rows = len(ms) if ok.all() else int(np.argmin(ok))  # up to the first failure
        certified = [(int(ms[i]), float(gained[i] - best[i]), int(best_kf[i]))
                     for i in range(rows)]
        m_ok, promise, switch = certified[-1] if certified else (0, None, None)
        m = max(m_ok, min_m)
        send = min(m + s.trigger.reserve_samples, n)
        # beta(j dt) for j samples since the measurement (what the vehicle can observe)
        # (with a lead, one lead past t_{n+1} too: a 'xi_f by t_{n+1}' answer keeps the plan)
        last = min(n, m + (min_m if lead_s > 0 else 0)) + 1
        hyp = np.hypot(b_pos[:last], b_head[:last])
        if beta is not None:
            hyp = np.minimum(hyp, beta[:last])
        bound = tuple(hyp.tolist())
        return TriggerDecision(m, send, promise, flags, bound_m=bound, certified=tuple(certified),
                               switch_sample=switch if promise is not None else None)


class TubeRule(StructuredRule):
    """The sound rule for a vehicle that TRACKS its plan (vehicle_sim.tracking): the same
    candidate and decrease condition as ``structured``, with the deviation bound of the
    closed loop instead of the open loop (docs/theory.md section 4.5).

    Per plan sample k (v = ||(mu_k, nu_k)||, r = residual bound, K_t = diag(k, k, k3)):
      s_k  = min(1, (u_bar - ||u_k||) / g, (min(mu_bar, nu_bar) - v) / g,
                 (omega_bar - |omega_k|) / (k3 b_h)),  g = ||(k b_p, k3 b_h)||
             (the feedback scale the vehicle is sure to afford: it spends only the margin)
      b_h' = |1 - s k3 dt| b_h + r dt
      b_p' = sigma_p(s) b_p + r int_0^dt sqrt(1 + (v (dt - t))^2) dt + v k3 b_h dt^2 / 2
             (+ v b_h dt where the rotated pair might leave the box: no rotation there)
      beta' = max(sigma_p(s), |1 - s k3 dt|) beta + r int_0^dt sqrt(lambda(v (dt - t))) dt
              + v k3 b_h dt^2 / 2,   lambda(D) = largest eigenvalue of [[1, D], [D, 1 + D^2]]
    sigma_p(s) = max over the sample's turn z of ||I - s k dt [[sinc z, -c(z)], [c(z), sinc z]]||.
    The heading error no longer feeds the position error (the rotation keeps the plan's
    world-frame velocity); the residual adds linearly; feedback contracts where there is
    margin. ``bound_sub`` holds the bound at every substep (for the tests)."""

    name = "tube"
    tracks = True  # plans inside xi_f too; the vehicle goes local at the plan's end
    _TURN_GRID = 101

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario)
        s = scenario
        self.gain = np.array(s.trigger.track_gain, dtype=float)
        self.substeps = s.disturbance.substeps
        z_max = (s.limits.yaw_rate_max_radps + s.alpha_bar) * s.dt
        self._z = np.linspace(-z_max, z_max, self._TURN_GRID)
        # per substep fraction f of a sample (rows): tau = f dt, the quadrature's 1 - t/tau,
        # and the turn grid's sinc z f and c(z f) of sigma_p (they do not depend on the plan)
        fr = np.arange(1, self.substeps + 1) / self.substeps
        zf = self._z[None, :] * fr[:, None]
        self._grid = (fr, fr * s.dt, 1.0 - np.linspace(0.0, 1.0, 33), np.sinc(zf / np.pi),
                      0.5 * zf * np.sinc(zf / (2 * np.pi)) ** 2)
        self.last_bound_sub: np.ndarray = np.zeros(0)
        self.last_lead_sub: np.ndarray = np.zeros(0)
        self.current_heading_radps = 0.0  # c_p's heading rate, the plan's (set by decide)
        self.norm_margin, self.local_radius = world_norm_margin(s)

    def closed_loop_bounds(self, ctx: TriggerContext, b0: tuple[float, float, float],
                           lag0: LagState | None = None) -> np.ndarray:
        """(b_pos, b_head, beta) at every substep of the plan, from b0 at its start, under
        tracking: shape (N * substeps + 1, 3)."""
        return self.tube(ctx.inputs, [ctx.residual_at(i + 1) for i in range(len(ctx.inputs))],
                         b0, lag0)

    def tube(self, inputs: np.ndarray, residuals: list[float],
             b0: tuple[float, float, float], lag0: LagState | None = None) -> np.ndarray:
        """The recursion of the class docstring over ``inputs`` (one per sample, tracked),
        residual bound ``residuals[i]`` in sample i, from b0: shape (len * substeps + 1, 3).

        ``lag0`` (a lagged vehicle, theory 4.7): the velocity error carried into the first
        sample; the command the vehicle applies in sample i is the plan's u_i within eta_i
        (the rotation by the heading error and the feedback), so its step at the sample's
        start is at most ||u_i - u_{i-1}|| + eta_i + eta_{i-1}, and the error E_i after it
        adds E_i exp(-t / tau) to the residual over the sample. The state after the last
        sample is ``self.last_lag``."""
        if self.world and lag0 is not None:
            return world_tube(self, inputs, residuals, b0, lag0, self.current_heading_radps)
        s = self.scenario
        lim = s.limits
        dt = s.dt
        k3 = float(self.gain[2])
        k = float(self.gain[0])
        n = len(inputs)
        per = self.substeps
        planar_max = min(lim.surge_max_mps, lim.sway_max_mps)
        fr, tau, one_minus_q, zsinc, zc = self._grid
        dx = tau / (len(one_minus_q) - 1)
        # the residual's integrals depend on the planned speed alone: every sample and
        # substep at once, (n, substeps); rows are the same arithmetic as one at a time
        speeds = np.hypot(inputs[:, 0], inputs[:, 1]) if n else np.zeros(0)
        d = (speeds[:, None] * tau[None, :])[:, :, None] * one_minus_q  # distance to run
        lam = (2 + d * d + np.sqrt(np.maximum((2 + d * d) ** 2 - 4, 0.0))) / 2
        y_p = np.sqrt(1 + d * d)
        y_j = np.sqrt(lam)
        int_p = np.add.reduce(dx[None, :, None] * (y_p[..., 1:] + y_p[..., :-1]) / 2.0, axis=2)
        int_j = np.add.reduce(dx[None, :, None] * (y_j[..., 1:] + y_j[..., :-1]) / 2.0, axis=2)
        lagged = lag0 is not None and self.lag_tau > 0
        if lagged:
            tl = self.lag_tau
            wl = np.exp(-(1.0 - one_minus_q)[None, :] * tau[:, None] / tl)  # (substeps, q)
            # planar error: int exp(-t / tl); yaw-rate error: int exp(-t / tl) D(t), D the
            # distance still to run in the sample (trapezoid: convex, decreasing products)
            lag_pp = np.add.reduce(dx[:, None] * (wl[:, 1:] + wl[:, :-1]) / 2.0, axis=1)
            wd = wl[None, :, :] * d
            lag_pw = np.add.reduce(dx[None, :, None] * (wd[..., 1:] + wd[..., :-1]) / 2.0,
                                   axis=2)
            lag_h = tl * (1.0 - np.exp(-tau / tl))
            decay = math.exp(-dt / tl)
            lag_h_dt = tl * (1.0 - decay)
            st = lag0
        # The recursion runs on the sample's last substep alone (Python floats: the same
        # IEEE arithmetic as the array rows); the substeps inside each sample, which nothing
        # downstream of that sample depends on, are filled in at once after it.
        int_p_end, int_j_end = int_p[:, -1].tolist(), int_j[:, -1].tolist()
        tau_end = float(tau[-1])
        if lagged:
            lag_pp_end, lag_pw_end, lag_h_end = (float(lag_pp[-1]), lag_pw[:, -1].tolist(),
                                                 float(lag_h[-1]))
        ub, w_max = lim.input_norm_max, lim.yaw_rate_max_radps
        sp_end = {0.0: 1.0}  # sigma_p at the sample's end, by feedback share s_p
        share_of: dict[float, int] = {}  # each distinct s_p: its row of sigma_p below
        which = []
        cols = []  # per sample: what its substeps' rows are made of
        bp, bh, bj = b0
        for i, u2 in enumerate(inputs[:, 2].tolist()):
            v = float(speeds[i])
            w = abs(u2)
            r = float(residuals[i])
            rotated = v <= planar_max + 1e-12 and math.sqrt(float(inputs[i].dot(inputs[i]))) <= (
                ub + 1e-12)
            if rotated:
                s_p, s_h = scales_vw(v, w, k * bp, k3 * bh, ub, planar_max, w_max)
            else:
                s_p = s_h = 0.0
            a_h = s_h * k3 * bh  # yaw feedback the vehicle is sure to apply (at |e| = b_h)
            # the most yaw feedback it may apply (its own share at a smaller error)
            cap = max(0.0, min(w_max, math.sqrt(max(ub**2 - v * v, 0.0))) - w)
            dw = min(k3 * bh, cap) if rotated else 0.0
            res_p = r * int_p_end[i]
            res_j = r * int_j_end[i]
            ep = ew = 0.0
            if lagged:
                # the command's step at this sample's start (theory 4.7): the plan's own
                # step, the change of the pair's rotation (the heading error moves
                # continuously; half the yaw feedback's turn on each side), and the
                # feedback on either side, each at most what the limits leave for it
                u = inputs[i]
                fb = min(k * bp, max(0.0, min(math.sqrt(max(
                    ub**2 - w * w, 0.0)), planar_max) - v)) if rotated else 0.0
                turn = min(st.turn_prev, bh + st.bh_prev) + (st.dw_prev + dw) * dt / 2
                du = u - st.u_prev
                ep = (st.ep + math.hypot(du[0], du[1]) + min(v, st.v_prev) * turn
                      + fb + st.fb_prev)
                ew = st.ew + abs(float(du[2])) + dw + st.dw_prev
                lag_pos = ep * lag_pp_end + ew * lag_pw_end[i]
                res_p = res_p + lag_pos
                res_j = res_j + lag_pos + ew * lag_h_end
                # how far the heading error can move over this sample: the residual, the
                # yaw-rate error, the yaw feedback
                st = LagState(ep * decay, ew * decay, u, v if rotated else math.inf, fb, dw,
                              r * dt + ew * lag_h_dt + dw * dt, bh)
            sp = sp_end.get(s_p)
            if sp is None:
                a = s_p * self.gain[0] * dt * float(fr[-1])  # as the rows below
                sp = sp_end[s_p] = float(np.max(np.sqrt((1 - a * zsinc[-1]) ** 2
                                                        + (a * zc[-1]) ** 2)))
            # the yaw feedback turns the body within the sample; the midpoint rotation
            # cancels its first order at the sample's end (theory 4.5)
            couple = (v * dw * tau_end * (dt - tau_end) / 2 + v * dw * dw * dt * dt * tau_end / 8
                      if rotated else v * bh * tau_end)
            nh = bh - a_h * tau_end + r * tau_end
            if lagged:
                nh = nh + ew * lag_h_end
            sh = (bh - a_h * tau_end) / bh if bh > 0 else 1.0
            which.append(share_of.setdefault(s_p, len(share_of)))
            cols.append((bp, bh, bj, a_h, r, v, dw, rotated, ep, ew))
            bp, bh, bj = sp * bp + res_p + couple, nh, max(sp, sh) * bj + res_j + couple
        if lagged:
            self.last_lag = st
        # every substep of every sample: rows (samples) x columns (substeps)
        bp, bh, bj, a_h, r, v, dw, rot, ep, ew = (
            c[:, None] for c in np.array(cols, dtype=float).reshape(n, 10).T)
        rotated = rot > 0
        # sigma_p once per distinct feedback share (most samples share 0 or 1)
        shares = np.array(list(share_of), dtype=float)
        a = (shares[:, None] * self.gain[0] * dt * fr)[:, :, None]
        sp = np.max(np.sqrt((1 - a * zsinc) ** 2 + (a * zc) ** 2), axis=2)[
            np.array(which, dtype=int)]
        res_p = r * int_p
        res_j = r * int_j
        if lagged:
            lag_pos = ep * lag_pp + ew * lag_pw
            res_p = res_p + lag_pos
            res_j = res_j + lag_pos + ew * lag_h
        couple = np.where(rotated, v * dw * tau * (dt - tau) / 2 + v * dw * dw * dt * dt * tau / 8,
                          v * bh * tau)
        nh = bh - a_h * tau + r * tau
        if lagged:
            nh = nh + ew * lag_h
        sh = np.where(bh > 0, (bh - a_h * tau) / np.where(bh > 0, bh, 1.0), 1.0)
        out = np.empty((n * per + 1, 3))
        out[0] = b0
        out[1:, 0] = (sp * bp + res_p + couple).ravel()
        out[1:, 1] = nh.ravel()
        out[1:, 2] = (np.maximum(sp, sh) * bj + res_j + couple).ravel()
        return out

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        flags = _flags(True) | TrajectoryFlags.TRACK
        if ctx.soft_terminal:
            return _soft_decision(ctx, flags)
        s = self.scenario
        per = self.substeps
        h = s.dt / per
        n = len(ctx.inputs)
        lead_sub = round(ctx.lead_s / h)
        self.last_lead_sub = np.zeros(0)
        self.current_heading_radps = float(ctx.current[2])
        if self.world and lead_sub and not ctx.lead_tracked:
            return unclaimed_decision(ctx, flags)  # open loop on a world-frame loop
        # at the measurement: the state's own error (wire rounding, navigation) and, for a
        # lagged vehicle, its velocity as sent (theory 4.7)
        mp, mh = ctx.measurement_error
        m0 = (mp, mh, math.hypot(mp, mh))
        lag0: LagState | None = None
        if ctx.velocity0 is not None and self.lag_tau > 0:
            lag0 = LagState.start(ctx.velocity0, ctx.velocity0_error, mh)
        if ctx.lead_tracked:
            # tracked lead (theory 4.6): the vehicle tracks the predicted closed loop from
            # the measurement on, so the tube of that reference from the measurement's own
            # error bounds the start
            lt = self.tube(ctx.lead_inputs, [ctx.lead_residual] * len(ctx.lead_inputs),
                           m0, lag0)
            if lag0 is not None:
                lag0 = self.last_lag
            self.last_lead_sub = np.minimum(np.hypot(lt[:, 0], lt[:, 1]), lt[:, 2])
            b0 = (float(lt[-1, 0]), float(lt[-1, 1]), float(lt[-1, 2]))
        # over an untracked lead (real time) the vehicle runs its current plan open loop
        # while it waits: the open-loop bound at the plan's start, on the substep grid
        elif lead_sub:
            pieces = [np.repeat(u[None, :], round(d / h), axis=0)
                      for d, u in zip(ctx.lead_durations_s, ctx.lead_inputs, strict=True)]
            fine = np.vstack(pieces)
            e0 = None
            if lag0 is not None:
                dv = fine[0] - lag0.u_prev
                e0 = (math.hypot(dv[0], dv[1]) + lag0.ep, abs(float(dv[2])) + lag0.ew)
            bp_l, bh_l = self.deviation_bounds(fine, len(fine), h, a=ctx.residual_at(0),
                                               lag_e0=e0, b0=(mp, mh))
            # checked at every substep of the lead against the vehicle's open-loop prediction
            self.last_lead_sub = np.hypot(bp_l, bh_l)
            if lag0 is not None:  # the lead's inputs were applied as they are
                lag0 = LagState(*self.last_lag_end, fine[-1], turn_prev=float(bh_l[-1]))
            b0 = (float(bp_l[-1]), float(bh_l[-1]), float(math.hypot(bp_l[-1], bh_l[-1])))
        else:
            b0 = m0
        sub = self.closed_loop_bounds(ctx, b0, lag0)
        self.last_bound_sub = np.minimum(np.hypot(sub[:, 0], sub[:, 1]), sub[:, 2])
        # index m: m samples after the measurement, i.e. plan time m dt - lead
        idx = np.clip(np.arange(n + 1) * per - lead_sub, 0, len(sub) - 1)
        b = sub[idx]
        if lead_sub:
            b[0] = (0.0, 0.0, 0.0)
        cand = None
        if lead_sub and lead_sub % per == 0:
            # the next lead is tracked too: the next plan starts at the zero-residual closed
            # loop from the next measurement, within this tube at plan time m dt (the
            # recursion is nondecreasing in its bounds and r); no heading-to-position term
            c = sub[np.clip(np.arange(n + 1) * per, 0, len(sub) - 1)]
            cand = (c[:, 0], c[:, 1], c[:, 2])
        d = self._choose(ctx, b[:, 0], b[:, 1], b[:, 2], flags, cand=cand)
        last = min(len(sub), (d.interval_samples + math.ceil(ctx.lead_s / s.dt - 1e-9)) * per
                   + 1)
        return replace(d, bound_sub=tuple(self.last_bound_sub[:last].tolist()),
                       lead_bound_sub=tuple(self.last_lead_sub.tolist()))


def world_norm_margin(s: Scenario) -> tuple[float, float]:
    """(margin, local radius): the norm margin the tube rule's plans leave on a world-frame
    velocity loop (``trigger.world_norm_margin``; 0 on any other vehicle) and the local law's
    region that goes with it (theory 4.9).

    The NLP is posed with ||u|| <= u_bar - margin, so at full planned speed the vehicle
    still has sqrt(u_bar^2 - (u_bar - margin)^2) of yaw feedback (0.35 rad/s for 0.03 of 2
    m/s), and the heading bound, the only bound the heading enters on this loop, grows by
    the residual minus that instead of by the whole residual. Every plan and candidate must
    be feasible for that NLP, so the local law, whose input is at most ||K e||, may take
    over only where ||K e|| <= u_bar - margin: the region ||e|| <= delta_0 shrinks by
    (u_bar - margin) / u_bar."""
    m = s.trigger.world_norm_margin if s.vehicle.world else 0.0
    ub = s.limits.input_norm_max
    return m, s.ocp.local_set_radius * ((ub - m) / ub if m else 1.0)


def world_tube(rule: TubeRule, inputs: np.ndarray, residuals: list[float],
               b0: tuple[float, float, float], lag0: LagState, current_heading_radps: float
               ) -> np.ndarray:
    """The tube of a vehicle whose velocity loop holds the WORLD-frame planar velocity
    (theory 4.9): (b_pos, b_head, beta) at every substep, shape (len * substeps + 1, 3).

    The vehicle commands, at substep j of plan sample i, the plan's own mean world velocity
    c_j over that substep plus world-frame feedback f = -s_p k e_i held over the sample
    (model.tracking.WorldTrack). With y = v - c_j (the velocity's lead over the plan's), the
    position error at the substep boundaries is e(t) = e_i + int y + int (alpha - c_p) (the
    command's mean equals the plan's; no heading term), and y' = (f - y) / tau, kicked by
    -(c_{j+1} - c_j) at each boundary. So y = f (1 - exp(-t / tau)) + z, z decaying at
    1 / tau between kicks, and

        e(t) = e_i (1 - s_p k phi(t)) + int z + int (alpha - c_p),  phi = t - g, g = tau (1 -
        exp(-t / tau)):   b_p(t) = (1 - s_p k phi) b_p + r t + int Z,

    Z the bound on |z|: Z <- Z exp(-h / tau) + |the plan's own step| (known exactly: the
    rotation of its world velocity from one substep to the next, the change of input at a
    sample boundary), carried into the next sample as Z exp(-h / tau) + fb (1 - exp(-dt /
    tau)), fb the most feedback the limits leave. The yaw loop is the same with the body
    yaw rate: b_h(t) = b_h - a_h phi + r t + Y g, Y <- Y exp(-dt / tau) + dw (1 - exp(-dt /
    tau)) + |omega_i - omega_{i-1}|. Beside each, the bound on the lag-free error q = e +
    tau y (q' = f + rho, resp. d + rho: the feedback acts on it at once) plus tau |y|, the
    smaller taken at every substep. beta takes the larger contraction. The state after the
    last sample is ``rule.last_lag``."""
    s = rule.scenario
    lim = s.limits
    dt = s.dt
    k, k3 = float(rule.gain[0]), float(rule.gain[2])
    per = rule.substeps
    h = dt / per
    tp, t3 = float(s.vehicle.tau[0]), float(s.vehicle.tau[2])  # planar, yaw (both > 0)
    decay_h = math.exp(-h / tp)
    g_h = tp * (1.0 - decay_h)  # int over a substep of exp(-t / tau_p)
    decay_p = math.exp(-dt / tp)
    decay_3 = math.exp(-dt / t3)
    t_j = np.arange(1, per + 1) * h
    e_p = np.exp(-t_j / tp)
    e_3 = np.exp(-t_j / t3)
    g_3 = t3 * (1.0 - e_3)  # int_0^t exp(-s / tau_3), per substep
    # how much of a held feedback has acted by t, through the planar and the yaw lag
    phi_p = t_j - tp * (1.0 - e_p)
    phi_3 = t_j - g_3
    planar_max = min(lim.surge_max_mps, lim.sway_max_mps)
    st = lag0
    if math.isinf(st.v_prev):  # a start: the velocity as sent, in the plan's heading frame
        prev = np.asarray(st.u_prev[:2], dtype=float)
        carry = st.ep + st.turn_prev * (float(np.hypot(*prev)) + st.ep)
    else:
        prev = _world_end(st.u_prev, current_heading_radps, h)
        carry = st.ep
    ew_carry = st.ew
    u3_prev = float(st.u_prev[2])
    bp, bh, bj = b0
    q: float | None = None  # the bound on |e_heading + tau y| (from the first sample on)
    qp: float | None = None  # the bound on ||e_xy + tau y_xy||
    out = [np.array([[bp, bh, bj]])]
    for i in range(len(inputs)):
        u = np.asarray(inputs[i], dtype=float)
        v = float(math.hypot(u[0], u[1]))
        w = abs(float(u[2]))
        r = residuals[i]
        if v > planar_max + 1e-12 or float(np.linalg.norm(u)) > lim.input_norm_max + 1e-12:
            # no heading-free command fits the box: nothing is claimed from here on
            rest = np.full(((len(inputs) - i) * per, 3), math.inf)
            out.append(rest)
            rule.last_lag = LagState(math.inf, math.inf, u, v, math.inf, math.inf)
            return np.vstack(out)
        s_p, s_h = scales(u, k * bp, k3 * bh, lim)
        a_h = s_h * k3 * bh
        cap = max(0.0, min(lim.yaw_rate_max_radps,
                           math.sqrt(max(lim.input_norm_max**2 - v * v, 0.0))) - w)
        dw = min(k3 * bh, cap)
        fb = min(k * bp, max(0.0, min(math.sqrt(max(lim.input_norm_max**2 - w * w, 0.0)),
                                      planar_max) - v))
        # the plan's mean world velocity per substep, in the frame of its heading at the
        # sample's start: sinc(z) Rot(w (j + 1/2) h) p, z = w h / 2
        rate = float(u[2]) + current_heading_radps
        z = rate * h / 2
        sc = float(np.sinc(z / math.pi))
        first = sc * _rot2(z) @ u[:2]
        inner = 2 * sc * v * abs(math.sin(z))  # |step| between consecutive substeps
        z_sub = np.empty(per)
        z_sub[0] = carry + float(np.hypot(*(first - prev)))
        for j in range(1, per):
            z_sub[j] = z_sub[j - 1] * decay_h + inner
        lag_pos = np.cumsum(z_sub * g_h)
        ew = ew_carry + abs(float(u[2]) - u3_prev)
        contr = 1.0 - s_p * k * phi_p
        pos = contr * bp + r * t_j + lag_pos
        if k * dt <= 1.0:
            # the same for the position (theory 4.9): q_p = e + tau y obeys q_p' = f + rho,
            # f = -s k (q_p - tau y) held, kicked by tau |step| at every substep
            kick = float(np.hypot(*(first - prev)))
            qp = bp + tp * z_sub[0] if qp is None else qp + tp * kick
            share = s_p if tp * z_sub[0] <= qp else 1.0  # the worst share in [s_p, 1]
            qp_t = (qp - share * k * t_j * (qp - tp * z_sub[0]) + r * t_j
                    + tp * inner * np.arange(per))
            y_t = fb * (1.0 - e_p) + z_sub * decay_h
            pos = np.minimum(pos, qp_t + tp * y_t)
            qp = float(qp_t[-1])
        nh = bh - a_h * phi_3 + r * t_j + ew * g_3
        if k3 * dt <= 1.0:
            # the lag-free heading q = e + tau y obeys q' = d + rho (theory 4.9): the
            # saturated feedback acts on it at once, and |e| <= |q| + tau |y|
            q = bh + t3 * ew if q is None else q + t3 * abs(float(u[2]) - u3_prev)
            x_q = k3 * (q - t3 * ew)
            push = math.copysign(min(abs(x_q), cap), x_q)
            q_t = q - push * t_j + r * t_j
            y_t = dw * (1.0 - e_3) + ew * e_3
            nh = np.minimum(nh, q_t + t3 * y_t)
            q = float(q_t[-1])
        sh = (bh - a_h * phi_3) / bh if bh > 0 else np.ones(per)
        rows = np.column_stack([pos, nh,
                                np.maximum(contr, sh) * bj + r * t_j + lag_pos + ew * g_3])
        out.append(rows)
        bp, bh, bj = (float(x) for x in rows[-1])
        carry = float(z_sub[-1]) * decay_h + fb * (1.0 - decay_p)
        ew_carry = ew * decay_3 + dw * (1.0 - decay_3)
        prev = _world_end(u, current_heading_radps, h)
        u3_prev = float(u[2])
    # the feedback's share of the velocity error is in the carry already (fb, dw: 0)
    rule.last_lag = (LagState(carry, ew_carry, np.asarray(inputs[-1], dtype=float), 0.0)
                     if len(inputs) else st)
    return np.vstack(out)


def _rot2(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _world_end(u: np.ndarray, current_heading_radps: float, h: float) -> np.ndarray:
    """The plan's mean world velocity over the last substep of a sample under input u, in the
    frame of the plan's heading at the sample's END: sinc(z) Rot(-z) p, z = w h / 2."""
    z = (float(u[2]) + current_heading_radps) * h / 2
    return float(np.sinc(z / math.pi)) * _rot2(-z) @ np.asarray(u[:2], dtype=float)


def unclaimed_decision(ctx: TriggerContext, flags: TrajectoryFlags) -> TriggerDecision:
    """A plan the rule has no deviation bound for (open loop on a world-frame velocity loop,
    theory 4.9; a lead over a plan this controller did not send, controller.Controller): it
    claims nothing, no bound and no decrease, and re-plans every fixed_interval_samples."""
    s = ctx.scenario
    n = len(ctx.inputs)
    m = min(s.trigger.fixed_interval_samples, n)
    return TriggerDecision(m, min(m + s.trigger.reserve_samples, n), None, flags)


def _soft_decision(ctx: TriggerContext, flags: TrajectoryFlags | None = None
                   ) -> TriggerDecision:
    """A plan that does not reach xi_f within the horizon: no decrease is claimed; the
    controller re-plans every fixed_interval_samples (the far start is still far)."""
    s = ctx.scenario
    n = len(ctx.inputs)
    m = min(s.trigger.fixed_interval_samples, n)
    f = (_flags(True) if flags is None else flags) | TrajectoryFlags.SOFT_TERMINAL
    return TriggerDecision(m, min(m + s.trigger.reserve_samples, n), None, f)


class EventTriggered:
    """Vehicle-side event trigger: the whole horizon is sent, and the vehicle asks again when
    ||x - x_hat|| exceeds the threshold (or the buffer ends). Not self-triggered: the vehicle
    must carry the nominal model and the whole plan."""

    name = "event"
    dual_mode = True

    def __init__(self, scenario: Scenario, threshold_m: float | None = None) -> None:
        self.scenario = scenario
        self.threshold_m = threshold_m or scenario.trigger.event_threshold_m

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        n = len(ctx.inputs)
        return TriggerDecision(
            n, n, None, _flags(True, event=True), event_threshold_m=self.threshold_m
        )


POLICY_NAMES = ("periodic", "periodic-dual", "seed", "structured", "tube", "fixed", "event")


def make_policy(name: str, scenario: Scenario, fixed_interval: int | None = None) -> TriggerPolicy:
    if name == "periodic":
        return Periodic(scenario)
    if name == "periodic-dual":
        return Periodic(scenario, dual_mode=True)
    if name == "seed":
        return SeedRule(scenario)
    if name == "structured":
        return StructuredRule(scenario)
    if name == "tube":
        return TubeRule(scenario)
    if name == "fixed":
        return Fixed(scenario, fixed_interval)
    if name == "event":
        return EventTriggered(scenario)
    raise ValueError(f"unknown policy {name!r} (known: {', '.join(POLICY_NAMES)})")
