"""The optimal control problem of eqs. 8-9, transcribed by multiple shooting in CasADi.

    min   sum_{k<N} dt (e_k^T Q e_k + u_k^T R u_k) + e_N^T P e_N + rho s,  e_k = x_k - x_d
    s.t.  x_0 = x(t_n),  x_{k+1} = F_c(x_k, u_k)                        (exact ZOH step)
          |u_k,i| <= box_i - m_k,i,  u_k^T u_k <= (u_bar - m_k,4)^2     (U, eqs. 4-5, margin m)
          |x_k|, |y_k| <= b - margin_k  for k >= 1, if a state box b is set (eq. 13)
          e_N^T P e_N <= rho_f + s,  s >= 0,  |e_N,heading| <= omega_bar / k3   (xi_f)

F_c is the exact solution of x' = R(heading) u + c over one sample with the input and the
current estimate c (world frame, (c_x, c_y, c_heading), a parameter of the NLP) held (see
:func:`model.kinematics.step_exact` with alpha = c): heading += (omega + c_3) dt, position +=
R2(heading) [[S, -C], [C, S]] [mu, nu] + c_xy dt with S = dt sinc(z), C = dt (z/2) sinc(z/2)^2,
z = (omega + c_3) dt. sinc is a Taylor polynomial, exact to < 1e-13 on |z| <= (yaw_rate_max +
CURRENT_HEADING_MAX) dt, so the NLP is smooth everywhere (no branch or division at omega = 0)
and the prediction equals the simulator's rollout under the same constant current.

Heading: the errors are those of :func:`model.kinematics.path_error`: the measured heading
error is wrapped to [-pi, pi) (the NLP is posed from x0 shifted by a whole number of turns,
and the solution shifted back), later errors follow it continuously, so the cost stays a
smooth quadratic and two representations of one pose give the same solution and cost.

Terminal constraint: soft by default (``terminal="soft"``): an exact (L1) penalty rho on the
slack s of the level set, rho = ``terminal_penalty`` far above the terminal multiplier of
every reachable problem measured (which is 0 where P already pulls x_N inside: docs/solver.md),
so where xi_f is reachable the solution is the hard one, and where it is not the plan still
heads for it. ``OcpSolution.soft_terminal`` says whether the returned x_N lies outside xi_f
(then no decrease can be claimed from it). ``terminal="hard"`` fixes s = 0.

Solvers (chosen by ``stmpc.bench.solver``, numbers in docs/solver.md):
- ``"ipopt"``: plain CasADi nlpsol IPOPT, default options, primal warm start. The reference.
- ``"fast"``: CasADi sqpmethod, exact Hessian made positive definite per block (eigen-clip),
  QP by qrqp (sparse active set), warm-started in primal AND dual variables from the shifted
  previous solution. If it fails, plain IPOPT retries from the same guess before the solve is
  reported as failed.

Rule: ``success`` is True only if the solver says so AND the returned trajectory passes an
independent check (finite, inputs in U, terminal state in xi_f unless soft, state box, model
gaps) to 1e-6. Every exception the solver raises is a failed solve, never an exception.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from dataclasses import dataclass, field, replace
from collections import OrderedDict
from typing import Any, Self

import casadi as ca
import numpy as np

from stmpc.model.kinematics import local_law, path_error, sinc, step_exact, wrap_angle
from stmpc.model.scenario import Scenario, ScenarioError
from stmpc.protocol import MAX_SAMPLES_PER_FRAME

__all__ = [
    "CHECK_TOL",
    "CURRENT_HEADING_MAX",
    "TERMINAL_PENALTY",
    "Ocp",
    "OcpSolution",
    "WarmStart",
    "shared_ocp",
    "sinc_coefficients",
]

CHECK_TOL = 1e-6  # absolute slack of the independent check of a returned solution
# |c_heading| the model is exact for (rad/s): what the state message can carry (int8 hundredths)
CURRENT_HEADING_MAX = 1.28
TERMINAL_PENALTY = 100.0  # rho: cost per unit of e_N^T P e_N - rho_f (exact penalty, see above)
_SINC_TOL = 1e-13  # truncation error bound of the sinc polynomial on its design interval

_IPOPT_PLAIN: dict[str, Any] = {
    "ipopt.print_level": 0,
    "print_time": False,
    "ipopt.sb": "yes",
    "show_eval_warnings": False,
}
_SQP: dict[str, Any] = {
    "qpsol": "qrqp",
    "qpsol_options": {
        "print_iter": False,
        "print_header": False,
        "print_info": False,
        "error_on_fail": False,
    },
    # The Lagrangian Hessian is indefinite (dynamics curvature); qrqp needs a convex QP.
    # eigen-clip acts per diagonal block (one per stage), so it stays cheap and exact where
    # the Hessian is already convex.
    "convexify_strategy": "eigen-clip",
    "tol_pr": 1e-9,
    "tol_du": 1e-9,
    "max_iter": 50,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "print_time": False,
    "show_eval_warnings": False,  # a NaN in a trial point is a failed solve, reported as such
}
# Warm-started in primal and dual variables, the SQP takes full steps (no line search): near a
# solution the line search is what fails. The primal step there is ~1e-7, the merit function
# cannot resolve its Armijo decrease in floating point, so each trial cuts the step, primal
# AND dual, and the dual error that is left (~1e-5, from the shifted tail) shrinks by a
# constant factor per iteration until sqpmethod gives up (Search_Direction_Becomes_Too_Small).
# From a cold guess the line search stays (fewer IPOPT fallbacks measured: docs/solver.md).
_SQP_WARM: dict[str, Any] = dict(_SQP, max_iter_ls=0)


def sinc_coefficients(z_max: float, tol: float = _SINC_TOL) -> tuple[float, ...]:
    """Coefficients c_j of sin(z)/z = sum_j c_j z^(2j), truncated for |z| <= z_max.

    The series alternates with decreasing terms on the interval (for z_max < ~2j), so the error
    is below the first omitted term z_max^(2J) / (2J + 1)!, which is made < tol.
    """
    coeffs = []
    j = 0
    while True:
        coeffs.append((-1.0) ** j / math.factorial(2 * j + 1))
        j += 1
        if z_max ** (2 * j) / math.factorial(2 * j + 1) < tol and j >= 2:
            return tuple(coeffs)


def _sinc(z: ca.SX, coeffs: tuple[float, ...]) -> ca.SX:
    z2 = z * z
    out = ca.SX(coeffs[-1])
    for c in reversed(coeffs[:-1]):  # Horner in z^2
        out = out * z2 + c
    return out


def _step_sx(
    x: ca.SX, u: ca.SX, dt: float, coeffs: tuple[float, ...], c: ca.SX | None = None
) -> ca.SX:
    """The exact ZOH step of x' = R u + c, symbolic; mirrors model.kinematics.step_exact
    with alpha = c (c = 0 if None)."""
    c = ca.SX.zeros(3) if c is None else c
    z = (u[2] + c[2]) * dt
    big_s = dt * _sinc(z, coeffs)
    half = _sinc(z / 2, coeffs)
    big_c = dt * (z / 2) * half * half
    bx = big_s * u[0] - big_c * u[1]
    by = big_c * u[0] + big_s * u[1]
    co, si = ca.cos(x[2]), ca.sin(x[2])
    return ca.vertcat(
        x[0] + co * bx - si * by + c[0] * dt, x[1] + si * bx + co * by + c[1] * dt, x[2] + z
    )


@dataclass(frozen=True)
class OcpSolution:
    """One solve. Arrays are absolute (not relative to the target); inputs in the body frame.

    states : ndarray, shape (N+1, 3)   x_hat(t_n + k dt), k = 0..N
    inputs : ndarray, shape (N, 3)     u held over [t_n + k dt, t_n + (k+1) dt)
    cost : J* of eq. 8 (the discrete sum, see :meth:`Ocp.cost_of`)
    solve_ms : wall time of the solver call(s), time.perf_counter
    multipliers : (lam_x, lam_g) of the NLP, for the dual warm start; None if not from a solve
    soft_terminal : the plan's x_N lies outside xi_f (the soft terminal constraint was used):
        a safe, useful plan towards xi_f, but no decrease may be claimed from it
    terminal_excess : e_N^T P e_N - rho_f of the plan (<= 0 inside xi_f), for the record
    current : the current estimate c the prediction used (world frame, (3,))
    """

    success: bool
    status: str
    states: np.ndarray
    inputs: np.ndarray
    cost: float
    solve_ms: float
    iterations: int
    multipliers: tuple[np.ndarray, np.ndarray] | None = field(
        default=None, repr=False, compare=False
    )
    soft_terminal: bool = False
    terminal_excess: float = 0.0
    current: tuple[float, float, float] = (0.0, 0.0, 0.0)


class WarmStart(tuple):  # type: ignore[type-arg]
    """(states, inputs) as a plain 2-tuple, carrying shifted multipliers as ``.multipliers``.

    The SQP uses them when present; a bare ``(states, inputs)`` tuple works too (primal only).
    """

    multipliers: tuple[np.ndarray, np.ndarray] | None

    def __new__(
        cls,
        states: np.ndarray,
        inputs: np.ndarray,
        multipliers: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Self:
        obj = super().__new__(cls, (states, inputs))
        obj.multipliers = multipliers
        return obj


class Ocp:
    """The OCP of one scenario, built once; :meth:`solve` per trigger.

    Decision vector w = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N, s] (6N + 4); x_0 is
    fixed by equal bounds to the measured state, s is the terminal slack (fixed to 0 if
    ``terminal="hard"``). Parameter p = c (3), the current estimate. Constraints g, per stage
    k: the model gap F_c(x_k, u_k) - x_{k+1} (3), then u_k^T u_k (1); last, the terminal level
    e_N^T P e_N - s (1).

    Raises :class:`model.scenario.ScenarioError` (a ValueError naming
    ``ocp.horizon_samples``) if the plan could not travel in one trajectory frame.
    """

    def __init__(
        self,
        scenario: Scenario,
        solver: str | None = None,
        terminal: str = "soft",
        terminal_penalty: float = TERMINAL_PENALTY,
    ) -> None:
        name = scenario.ocp.solver if solver is None else solver
        if name not in ("fast", "ipopt"):
            raise ValueError(f"solver must be 'fast' or 'ipopt', got {name!r}")
        if terminal not in ("soft", "hard"):
            raise ValueError(f"terminal must be 'soft' or 'hard', got {terminal!r}")
        if not (math.isfinite(terminal_penalty) and terminal_penalty > 0):
            raise ValueError(f"terminal_penalty must be a positive number, got {terminal_penalty}")
        n = scenario.ocp.horizon_samples
        if not 1 <= n <= MAX_SAMPLES_PER_FRAME:
            raise ScenarioError(
                "ocp.horizon_samples",
                f"{n} samples do not fit one trajectory frame (1..{MAX_SAMPLES_PER_FRAME})",
            )
        self.scenario = scenario
        self.solver = name
        self.terminal = terminal
        self.terminal_penalty = float(terminal_penalty)
        self.N = n
        self.dt = dt = scenario.dt
        self.target = np.array(scenario.run.target_state, dtype=float)
        self._box = scenario.limits.box
        self._K = scenario.K  # the local gain, built once (Scenario.K makes a new array)
        self._u_bar = scenario.limits.input_norm_max
        self._norm2 = self._u_bar**2
        self._P = scenario.P
        self._q = np.array(scenario.ocp.state_weights)  # cost_of's weights, built once
        self._r = np.array(scenario.ocp.input_weights)
        self._rho_f = scenario.rho_f
        self._h_max = scenario.terminal_heading_max_rad
        z_max = (scenario.limits.yaw_rate_max_radps + CURRENT_HEADING_MAX) * dt
        self._coeffs = sinc_coefficients(z_max)
        self._current = np.zeros(3)  # of the latest solve: warm_start's default

        x = ca.SX.sym("x", 3)
        u = ca.SX.sym("u", 3)
        c = ca.SX.sym("c", 3)
        step = ca.Function("step", [x, u, c], [_step_sx(x, u, dt, self._coeffs, c)])
        xs = [ca.SX.sym(f"x{k}", 3) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", 3) for k in range(n)]
        slack = ca.SX.sym("s")
        Q, R, P = ca.DM(scenario.Q), ca.DM(scenario.R), ca.DM(self._P)
        xd = ca.DM(self.target)
        w: list[ca.SX] = []
        g: list[ca.SX] = []
        cost = ca.SX(0)
        for k in range(n):
            w += [xs[k], us[k]]
            e = xs[k] - xd
            cost += dt * (ca.bilin(Q, e, e) + ca.bilin(R, us[k], us[k]))
            g += [step(xs[k], us[k], c) - xs[k + 1], ca.sumsqr(us[k])]
        w += [xs[n], slack]
        e_n = xs[n] - xd
        terminal_cost = ca.bilin(P, e_n, e_n)
        cost += terminal_cost + self.terminal_penalty * slack
        g.append(terminal_cost - slack)
        self._nlp = {"x": ca.vertcat(*w), "p": c, "f": cost, "g": ca.vertcat(*g)}
        inf = np.inf
        self._lbx = np.tile(np.r_[-inf, -inf, -inf, -self._box], n)
        self._lbx = np.r_[self._lbx, -inf, -inf, -inf, 0.0]
        self._ubx = -self._lbx
        self._ubx[-1] = inf if terminal == "soft" else 0.0
        # xi_f also bounds the heading error (scenario.in_terminal_set); in the NLP's frame
        # (heading error of x0 wrapped) the lifted error is at least the wrapped one: sound
        self._lbx[-2] = self.target[2] - self._h_max
        self._ubx[-2] = self.target[2] + self._h_max
        self._lbg = np.r_[np.tile([0.0, 0.0, 0.0, -inf], n), -inf]
        self._ubg = np.r_[np.tile([0.0, 0.0, 0.0, self._norm2], n), self._rho_f]

        self._solvers: dict[str, ca.Function] = {}
        t0 = time.perf_counter()
        for solver_name in ("sqpmethod", "sqpwarm") if name == "fast" else ("ipopt",):
            self._get(solver_name)
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self._last_multipliers: tuple[np.ndarray, np.ndarray] | None = None
        # the two warm-start repairs of docs/solver.md, switchable for its ablation bench only
        self._translate_warm = True
        self._fix_x0_multiplier = True

    # -- building blocks ----------------------------------------------------------------------
    def _get(self, name: str) -> ca.Function:
        """"sqpmethod" (cold: line search), "sqpwarm" (dual warm start: full steps), "ipopt"."""
        if name not in self._solvers:
            plugin, opts = {
                "sqpmethod": ("sqpmethod", _SQP),
                "sqpwarm": ("sqpmethod", _SQP_WARM),
                "ipopt": ("ipopt", _IPOPT_PLAIN),
            }[name]
            self._solvers[name] = ca.nlpsol(f"ocp_{name}", plugin, self._nlp, opts)
        return self._solvers[name]

    def _pack(self, states: np.ndarray, inputs: np.ndarray, slack: float = 0.0) -> np.ndarray:
        n = self.N
        return np.r_[np.hstack([states[:n], inputs]).ravel(), states[n], slack]

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.N
        blocks = w[: 6 * n].reshape(n, 6)
        states = np.vstack([blocks[:, :3], w[6 * n : 6 * n + 3]])
        return states, blocks[:, 3:].copy()

    def _heading_shift(self, x0: np.ndarray) -> float:
        """2 pi j that brings x0's heading error into [-pi, pi) (the NLP's frame)."""
        err = float(x0[2] - self.target[2])
        return float(wrap_angle(err) - err)

    def cost_of(self, states: np.ndarray, inputs: np.ndarray) -> float:
        """J of eq. 8 as optimized: sum_{k<N} dt (e_k^T Q e_k + u_k^T R u_k) + e_N^T P e_N,
        e = :func:`model.kinematics.path_error` (first heading error wrapped, then followed
        continuously). The terminal slack's penalty is not part of it."""
        e = path_error(states, self.target)
        u = np.asarray(inputs, dtype=float)
        n = len(u)
        running = self.dt * (np.sum(e[:n] ** 2 * self._q) + np.sum(u**2 * self._r))
        return float(running + e[n] @ self._P @ e[n])

    def initial_guess(self, x0: np.ndarray, current: np.ndarray | None = None) -> WarmStart:
        """A cold guess: the local law (with the current fed forward), scaled into U, rolled
        out from x0 under the current."""
        c = self._current if current is None else np.asarray(current, dtype=float)
        states = np.empty((self.N + 1, 3))
        inputs = np.empty((self.N, 3))
        states[0] = x0
        for k in range(self.N):
            u = local_law(states[k], self._K, self.target, c)
            u = u / max(1.0, float(np.max(np.abs(u) / self._box)))
            u = u / max(1.0, math.sqrt(float(u @ u) / self._norm2))
            inputs[k] = u
            states[k + 1] = step_exact(states[k], u, self.dt, c)
        return WarmStart(states, inputs)

    def warm_start(
        self, previous: OcpSolution, shift: int, current: np.ndarray | None = None
    ) -> WarmStart:
        """Eq. 14: the previous plan from sample ``shift`` on, padded with the local law.

        Returns states (N+1, 3) and inputs (N, 3): states[k] = previous.states[k + shift] and
        inputs[k] = previous.inputs[k + shift] while those exist; past the previous horizon
        u = local_law(x, current) and x+ = step_exact(x, u, current), ``current`` defaulting to
        the latest solve's. Multipliers (previous.multipliers, else those of this object's
        latest successful solve) are shifted the same way, the tail repeating the last
        stage's; they are only a guess, never trusted.
        """
        n = self.N
        if not 0 <= shift <= n:
            raise ValueError(f"shift must lie in [0, {n}], got {shift}")
        c = self._current if current is None else np.asarray(current, dtype=float)
        states = np.empty((n + 1, 3))
        inputs = np.empty((n, 3))
        keep = n - shift
        states[: keep + 1] = previous.states[shift:]
        inputs[:keep] = previous.inputs[shift:]
        for k in range(keep, n):
            inputs[k] = local_law(states[k], self._K, self.target, c)
            states[k + 1] = step_exact(states[k], inputs[k], self.dt, c)
        mult = previous.multipliers if previous.multipliers is not None else self._last_multipliers
        shifted = None
        if mult is not None and shift > 0:
            lam_x, lam_g = mult
            shifted = (self._shift_stages(lam_x, 6, shift), self._shift_stages(lam_g, 4, shift))
        elif mult is not None:
            shifted = (mult[0].copy(), mult[1].copy())
        return WarmStart(states, inputs, shifted)

    def _shift_stages(self, v: np.ndarray, width: int, shift: int) -> np.ndarray:
        """Stages [shift, N) moved to the front, the last stage repeated behind them, the tail
        past the N stages kept: copies only (the result vstack/np.r_ gave, cheaper)."""
        n = self.N
        keep = width * (n - shift)
        out = np.empty(len(v))
        out[:keep] = v[width * shift : width * n]
        out[keep : width * n] = np.tile(v[width * (n - 1) : width * n], shift)
        out[width * n :] = v[width * n :]
        return out

    # -- the NLP, for solve and for benchmarks ------------------------------------------------
    @property
    def nlp(self) -> dict[str, ca.SX]:
        """The NLP {"x", "p", "f", "g"} in the layout of the class docstring."""
        return dict(self._nlp)

    def input_margins(self, input_margin: object = None) -> np.ndarray:
        """The input tightening as (N, 4): [surge, sway, yaw, norm] per stage, >= 0.

        ``input_margin``: None (0), a number (every bound, every stage), shape (N,) (every
        bound of a stage) or (N, 4). Raises ValueError on another shape, a negative or a
        non-finite entry.
        """
        n = self.N
        if input_margin is None:
            return np.zeros((n, 4))
        m = np.asarray(input_margin, dtype=float)
        if m.ndim == 0:
            m = np.full((n, 4), float(m))
        elif m.shape == (n,):
            m = np.repeat(m[:, None], 4, axis=1)
        elif m.shape != (n, 4):
            raise ValueError(f"input_margin must be a number, shape ({n},) or ({n}, 4), "
                             f"got shape {m.shape}")
        if not (np.all(np.isfinite(m)) and np.all(m >= 0)):
            raise ValueError("input_margin must be finite and >= 0")
        return m

    def x0_gradient(
        self, x0: np.ndarray, u0: np.ndarray, current: np.ndarray, lam_gap0: np.ndarray
    ) -> np.ndarray:
        """d/dx_0 of the Lagrangian f + lam_g^T g at (x_0, u_0), shape (3,), in the NLP's frame.

        At a KKT point the multiplier of the fixed x_0 (its equal bounds) is minus this. A
        shifted warm start carries the multiplier of the old x_1 (a free variable, ~0) there
        instead, which is all of its dual error (docs/solver.md). Only stage 0 involves x_0:
        2 dt Q e_0 + J^T lam, J = dF_c/dx_0 = [[1, 0, a], [0, 1, b], [0, 0, 1]] with (a, b) the
        derivative of the rotated displacement by the heading; lam = the stage's gap multipliers.
        """
        e0 = np.asarray(x0, dtype=float) - self.target
        c = np.asarray(current, dtype=float)
        u = np.asarray(u0, dtype=float)
        z = (u[2] + c[2]) * self.dt
        big_s = self.dt * sinc(z / np.pi)
        half = sinc(z / (2 * np.pi))
        big_c = self.dt * 0.5 * z * half * half
        bx = big_s * u[0] - big_c * u[1]
        by = big_c * u[0] + big_s * u[1]
        co, si = math.cos(float(x0[2])), math.sin(float(x0[2]))
        lam = np.asarray(lam_gap0, dtype=float)
        grad = 2.0 * self.dt * np.asarray(self.scenario.ocp.state_weights) * e0
        grad[0] += lam[0]
        grad[1] += lam[1]
        grad[2] += (-si * bx - co * by) * lam[0] + (co * bx - si * by) * lam[1] + lam[2]
        return grad

    def _current_of(self, current: object) -> np.ndarray:
        c = np.zeros(3) if current is None else np.asarray(current, dtype=float).reshape(-1)
        if c.shape != (3,):
            raise ValueError(f"current must be (c_x, c_y, c_heading), got shape {c.shape}")
        return c

    def nlp_arguments(
        self,
        x0: np.ndarray,
        warm: tuple[np.ndarray, np.ndarray] | None = None,
        margin_m: np.ndarray | None = None,
        current: np.ndarray | None = None,
        input_margin: object = None,
    ) -> dict[str, np.ndarray] | None:
        """nlpsol inputs (x0, p, lbx, ubx, lbg, ubg, and lam_x0/lam_g0 if ``warm`` carries
        multipliers) for the measured state x0, posed in the NLP's frame (x0's heading error
        wrapped; see :meth:`solve`); None if the tightened state box or input set is empty."""
        c = self._current_of(current)
        shift = self._heading_shift(x0)
        x0n = np.array(x0, dtype=float)
        x0n[2] += shift
        if warm is not None and not (np.all(np.isfinite(np.asarray(warm[0], dtype=float)))
                                     and np.all(np.isfinite(np.asarray(warm[1], dtype=float)))):
            warm = None  # a guess with NaN in it (a failed solve's arrays): start cold instead
        guess = self.initial_guess(x0n, c) if warm is None else warm
        states0 = np.array(guess[0], dtype=float)
        inputs0 = np.array(guess[1], dtype=float)
        # bring the guess into the NLP's frame too, whatever turn it was expressed in
        states0[:, 2] += 2 * math.pi * round((x0n[2] - states0[0, 2]) / (2 * math.pi))
        if warm is not None and self._translate_warm and np.all(np.isfinite(states0[0])):
            # the candidate of docs/theory.md 4.4(b): translate the guess by the deviation e
            # and rotate its planar inputs by -e_heading. It stays an exact trajectory of the
            # model (R(h + e) Rot(-e) = R(h)), so the SQP starts primal feasible in the gaps.
            e = x0n - states0[0]
            states0 = states0 + e
            co, si = math.cos(e[2]), math.sin(e[2])
            mu, nu = inputs0[:, 0].copy(), inputs0[:, 1].copy()
            inputs0[:, 0], inputs0[:, 1] = co * mu + si * nu, -si * mu + co * nu
        states0[0] = x0n
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbg, ubg = self._lbg, self._ubg
        lbx[:3] = ubx[:3] = x0n
        bounds = self._position_bounds(margin_m)
        if bounds is not None:
            if np.any(bounds[:, 1:] < 0):
                return None
            idx = 6 * np.arange(1, self.N + 1)
            for off, b in ((0, bounds[0][1:]), (1, bounds[1][1:])):
                lbx[idx + off] = -b
                ubx[idx + off] = b
        m = self.input_margins(input_margin)
        if np.any(m.any(axis=1)):
            box = self._box - m[:, :3]
            norm = self._u_bar - m[:, 3]
            if np.any(box < 0) or np.any(norm < 0):
                return None
            for j in range(3):
                idx = 6 * np.arange(self.N) + 3 + j
                lbx[idx], ubx[idx] = -box[:, j], box[:, j]
            ubg = ubg.copy()
            ubg[3 : 4 * self.N : 4] = norm**2
        args = {
            "x0": self._pack(states0, inputs0),
            "p": c,
            "lbx": lbx,
            "ubx": ubx,
            "lbg": lbg,
            "ubg": ubg,
        }
        mult = getattr(guess, "multipliers", None)
        if mult is not None and len(mult[0]) == len(lbx) and len(mult[1]) == len(lbg):
            lam_x = np.array(mult[0], dtype=float)
            if self._fix_x0_multiplier:
                lam_x[:3] = -self.x0_gradient(states0[0], inputs0[0], c, mult[1][:3])
            args["lam_x0"], args["lam_g0"] = lam_x, mult[1]
        return args

    # -- solve --------------------------------------------------------------------------------
    def solve(
        self,
        x0: np.ndarray,
        warm: tuple[np.ndarray, np.ndarray] | None = None,
        margin_m: np.ndarray | None = None,
        *,
        current: np.ndarray | None = None,
        input_margin: object = None,
    ) -> OcpSolution:
        """Solve from the measured state x0 (3,), warm-started from ``warm`` (states, inputs).

        margin_m : ndarray, shape (N+1,), optional   per-stage tightening of the state box in
            metres (eq. 13: the box minus a ball of radius margin_m[k] is the box shrunk by it).
            Entry 0 belongs to the measured state, which is not a decision, and is unused.
        current : (c_x, c_y, c_heading), optional   the current estimate in the world frame
            (m/s, m/s, rad/s), held over the horizon: x' = R(heading) u + c. A parameter: no
            rebuild per value. |c_heading| <= CURRENT_HEADING_MAX.
        input_margin : optional   tightening of U (see :meth:`input_margins`): the box bounds
            and u_bar each minus the margin, per stage, so feedback on top of the plan has
            that much input left.

        The returned states are in x0's frame (states[0] == x0, headings continuous from it).
        Never raises on what the solver does: a failure is ``success=False`` with a status.
        Raises ValueError only for arguments of the wrong shape.
        """
        x0 = np.asarray(x0, dtype=float).reshape(3)
        c = self._current_of(current)
        m = self.input_margins(input_margin)
        if not np.all(np.isfinite(x0)):
            return self._failed("non-finite initial state", None, None)
        if not (np.all(np.isfinite(c)) and abs(c[2]) <= CURRENT_HEADING_MAX):
            return self._failed(f"current outside the model (|c_heading| <= "
                                f"{CURRENT_HEADING_MAX}): {c.tolist()}", None, None)
        self._current = c
        try:
            args = self.nlp_arguments(x0, warm, margin_m, c, m)
        except (ValueError, IndexError) as exc:
            if margin_m is not None and "margin_m" in str(exc):
                raise
            return self._failed(f"bad warm start: {exc}", None, None)
        if args is None:
            guess = self.initial_guess(x0, c) if warm is None else warm
            return self._failed("state box or input set empty after tightening",
                                guess[0], guess[1])
        shift = float(args["lbx"][2] - x0[2])
        primal = {k: v for k, v in args.items() if not k.startswith("lam_")}
        check = (x0, margin_m, c, m, shift)
        if self.solver == "fast":
            sqp = "sqpwarm" if "lam_x0" in args else "sqpmethod"
            sol, elapsed = self._call(sqp, args, check)
            if not sol.success:  # one retry by the reference before giving up
                retry, more = self._call("ipopt", primal, check)
                elapsed += more
                status = f"{retry.status} (ipopt after sqpmethod: {sol.status})"
                sol = _replace(retry, status=status, iterations=sol.iterations + retry.iterations)
        else:  # the reference, as plain as it comes: primal warm start only
            sol, elapsed = self._call("ipopt", primal, check)
        sol = _replace(sol, solve_ms=elapsed)
        if sol.success:
            self._last_multipliers = sol.multipliers
        return sol

    def _position_bounds(self, margin_m: np.ndarray | None) -> np.ndarray | None:
        """(2, N+1): bounds on |x| and |y| per stage, or None without a state box."""
        box = self.scenario.ocp.state_box_m
        if box is None:
            return None
        margin = np.zeros(self.N + 1) if margin_m is None else np.asarray(margin_m, float)
        if margin.shape != (self.N + 1,):
            raise ValueError(f"margin_m must have shape ({self.N + 1},), got {margin.shape}")
        return np.array([box[0] - margin, box[1] - margin])

    def _call(self, plugin: str, args: dict, check: tuple) -> tuple[OcpSolution, float]:
        """One nlpsol call; every exception (the call, its stats, a bad result) is a failure."""
        x0, margin_m, c, m, shift = check
        t0 = time.perf_counter()
        try:
            solver = self._get(plugin)
            res = solver(**args)
            error = None
        except Exception as exc:  # noqa: BLE001 - CasADi raises RuntimeError, NaN, ...
            res, error = None, (str(exc).strip().splitlines() or [type(exc).__name__])[-1]
        elapsed = (time.perf_counter() - t0) * 1e3
        try:
            stats = self._solvers[plugin].stats()
        except Exception as exc:  # noqa: BLE001 - e.g. "basic_string: construction from null"
            stats = {"return_status": f"stats unavailable: {exc}", "success": False}
            if error is None:
                error = f"stats unavailable: {exc}"
        try:
            iterations = int(stats.get("iter_count", -1))
        except (TypeError, ValueError):
            iterations = -1
        if res is None:
            return self._failed(f"exception: {error}", None, None, iterations), elapsed
        try:
            w = np.asarray(res["x"], dtype=float).ravel()
            states, inputs = self._unpack(w)
            states = states.copy()
            states[:, 2] -= shift  # back to x0's frame
            states[0] = x0
            status = str(stats.get("return_status", "unknown"))
            ok = bool(stats.get("success", False)) and error is None
            excess = self._excess(x0, states)
            soft = bool(excess > CHECK_TOL)
            if ok:
                problems = self._check(x0, states, inputs, margin_m, c, m)
                if problems:
                    ok, status = False, f"{status} (rejected: {problems})"
            mult = (np.asarray(res["lam_x"]).ravel(), np.asarray(res["lam_g"]).ravel())
            cost = self.cost_of(states, inputs)
        except Exception as exc:  # noqa: BLE001 - a malformed result is a failed solve
            return self._failed(f"exception reading the result: {exc}", None, None,
                                iterations), elapsed
        return OcpSolution(
            ok, status, states, inputs, cost, elapsed, iterations, mult, soft, excess,
            (float(c[0]), float(c[1]), float(c[2])),
        ), elapsed

    def _excess(self, x0: np.ndarray, states: np.ndarray) -> float:
        """How far x_N lies outside xi_f: max(e_N^T P e_N - rho_f, scaled heading excess)."""
        e_n = path_error(np.vstack([x0, states[-1]]), self.target)[-1]
        level = float(e_n @ self._P @ e_n - self._rho_f)
        return level if abs(e_n[2]) <= self._h_max + CHECK_TOL else max(level, math.inf)

    def _check(
        self,
        x0: np.ndarray,
        states: np.ndarray,
        inputs: np.ndarray,
        margin_m: np.ndarray | None,
        current: np.ndarray | None = None,
        input_margin: object = None,
    ) -> str:
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(inputs))):
            return "non-finite values"
        bad = []
        v = self.violation(x0, states, inputs, margin_m, current, input_margin)
        if self.terminal == "soft":
            v.pop("terminal")  # reported by soft_terminal instead
        for name, val in v.items():
            if not val <= CHECK_TOL:
                bad.append(f"{name} {val:.2e}")
        return ", ".join(bad)

    def violation(
        self,
        x0: np.ndarray,
        states: np.ndarray,
        inputs: np.ndarray,
        margin_m: np.ndarray | None = None,
        current: np.ndarray | None = None,
        input_margin: object = None,
    ) -> dict[str, float]:
        """Largest violation per constraint group (<= 0, or ~1e-9, means satisfied)."""
        u = np.asarray(inputs, dtype=float)
        xs = np.asarray(states, dtype=float)
        c = self._current_of(current)
        m = self.input_margins(input_margin)
        e_n = path_error(np.vstack([x0, xs[-1]]), self.target)[-1]
        pred = _steps(xs[:-1], u, self.dt, c)  # one exact step from each of the solver's states
        out = {
            "initial": float(np.max(np.abs(xs[0] - x0))),
            "model": float(np.max(np.abs(pred - xs[1:]))),
            "box": float(np.max(np.abs(u) - (self._box - m[:, :3]))),
            "norm": float(np.max(np.sum(u**2, axis=1) - (self._u_bar - m[:, 3]) ** 2)),
            "terminal": float(e_n @ self._P @ e_n - self._rho_f),
            "terminal_heading": float(abs(e_n[2]) - self._h_max),
        }
        bounds = self._position_bounds(margin_m)
        if bounds is not None:
            out["state_box"] = float(np.max(np.abs(xs[1:, :2]) - bounds[:, 1:].T))
        return out

    def _failed(
        self,
        status: str,
        states: np.ndarray | None,
        inputs: np.ndarray | None,
        iterations: int = 0,
    ) -> OcpSolution:
        n = self.N
        states = np.full((n + 1, 3), np.nan) if states is None else np.asarray(states, float)
        inputs = np.full((n, 3), np.nan) if inputs is None else np.asarray(inputs, float)
        return OcpSolution(False, status, states, inputs, math.inf, 0.0, iterations)


def _steps(
    states: np.ndarray, inputs: np.ndarray, dt: float, current: np.ndarray | None = None
) -> np.ndarray:
    """step_exact (alpha = current, 0 if None) from every row of states (M, 3) with inputs
    (M, 3), vectorized.

    The same closed form as model.kinematics (its sinc: np.sinc's values, not the OCP's
    polynomial), so the check is independent of the transcription; a test holds the two to
    1e-12.
    """
    c = np.zeros(3) if current is None else np.asarray(current, dtype=float)
    mu, nu, om = inputs[:, 0], inputs[:, 1], inputs[:, 2] + c[2]
    z = om * dt
    big_s = dt * sinc(z / np.pi)
    half = sinc(z / (2 * np.pi))
    big_c = dt * 0.5 * z * half * half
    bx = big_s * mu - big_c * nu
    by = big_c * mu + big_s * nu
    co, si = np.cos(states[:, 2]), np.sin(states[:, 2])
    return np.column_stack(
        [states[:, 0] + co * bx - si * by + c[0] * dt,
         states[:, 1] + si * bx + co * by + c[1] * dt,
         states[:, 2] + z]
    )


def _replace(sol: OcpSolution, **changes: object) -> OcpSolution:
    return replace(sol, **changes)  # type: ignore[arg-type]


_BUILT: OrderedDict[tuple[Any, ...], Ocp] = OrderedDict()
_BUILT_MAX = 8  # problems kept built (a test session loads many scenarios)


def shared_ocp(scenario: Scenario, solver: str | None = None) -> Ocp:
    """An Ocp for ``scenario`` whose CasADi functions are built once per thread and problem.

    Building the NLP and its solvers costs ~50-100 ms; every vehicle of a scenario poses the
    same problem, so each Controller takes a shallow copy of one built Ocp: the functions
    are shared, the warm-start state (rebound, never mutated in place) is the copy's own.
    The key is everything the NLP is built from: the scenario (a frozen, hashable value)
    and the solver; and the thread, since CasADi functions must not be called from two
    threads at once."""
    name = scenario.ocp.solver if solver is None else solver
    key = (threading.get_ident(), scenario, name)
    proto = _BUILT.get(key)
    if proto is None:
        proto = _BUILT[key] = Ocp(scenario, name)
        while len(_BUILT) > _BUILT_MAX:
            _BUILT.popitem(last=False)
    else:
        _BUILT.move_to_end(key)
    return copy.copy(proto)

