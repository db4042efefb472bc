"""The optimal control problem of eqs. 8-9, transcribed by multiple shooting in CasADi.

    min   sum_{k<N} dt (e_k^T Q e_k + u_k^T R u_k) + e_N^T P e_N,      e_k = x_k - x_d
    s.t.  x_0 = x(t_n),  x_{k+1} = F(x_k, u_k)                          (exact ZOH step)
          |u_k,i| <= box_i,  u_k^T u_k <= u_bar^2                       (U, eqs. 4-5)
          |x_k|, |y_k| <= b - margin_k  for k >= 1, if a state box b is set (eq. 13)
          e_N^T P e_N <= rho_f                                          (xi_f)

F is the exact solution of eq. 1 over one sample with the input held (see
:func:`model.kinematics.step_exact`): heading += omega dt, position += R2(heading) [[S, -C],
[C, S]] [mu, nu] with S = dt sinc(z), C = dt (z/2) sinc(z/2)^2, z = omega dt. sinc is a Taylor
polynomial, exact to < 1e-13 on |z| <= yaw_rate_max dt, so the NLP is smooth everywhere (no
branch or division at omega = 0) and the prediction equals the simulator's rollout.

Solvers (chosen by ``stmpc.bench.solver``, numbers in docs/solver.md):
- ``"ipopt"``: plain CasADi nlpsol IPOPT, default options, primal warm start. The reference.
- ``"fast"``: CasADi sqpmethod, exact Hessian made positive definite per block (eigen-clip),
  QP by qrqp (sparse active set), warm-started in primal AND dual variables from the shifted
  previous solution. If it fails, plain IPOPT retries from the same guess before the solve is
  reported as failed.

Rule: ``success`` is True only if the solver says so AND the returned trajectory passes an
independent check (finite, inputs in U, terminal state in xi_f, state box, model gaps) to 1e-6.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Self

import casadi as ca
import numpy as np

from model.kinematics import local_law, step_exact
from model.scenario import Scenario

__all__ = ["CHECK_TOL", "Ocp", "OcpSolution", "WarmStart", "sinc_coefficients"]

CHECK_TOL = 1e-6  # absolute slack of the independent check of a returned solution
_SINC_TOL = 1e-13  # truncation error bound of the sinc polynomial on its design interval

_IPOPT_PLAIN: dict[str, Any] = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}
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
}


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


def _step_sx(x: ca.SX, u: ca.SX, dt: float, coeffs: tuple[float, ...]) -> ca.SX:
    """The exact ZOH step of eq. 1, symbolic; mirrors model.kinematics.step_exact (alpha = 0)."""
    z = u[2] * dt
    big_s = dt * _sinc(z, coeffs)
    half = _sinc(z / 2, coeffs)
    big_c = dt * (z / 2) * half * half
    bx = big_s * u[0] - big_c * u[1]
    by = big_c * u[0] + big_s * u[1]
    c, s = ca.cos(x[2]), ca.sin(x[2])
    return ca.vertcat(x[0] + c * bx - s * by, x[1] + s * bx + c * by, x[2] + z)


@dataclass(frozen=True)
class OcpSolution:
    """One solve. Arrays are absolute (not relative to the target); inputs in the body frame.

    states : ndarray, shape (N+1, 3)   x_hat(t_n + k dt), k = 0..N
    inputs : ndarray, shape (N, 3)     u held over [t_n + k dt, t_n + (k+1) dt)
    cost : J* of eq. 8 (the discrete sum, see :meth:`Ocp.cost_of`)
    solve_ms : wall time of the solver call(s), time.perf_counter
    multipliers : (lam_x, lam_g) of the NLP, for the dual warm start; None if not from a solve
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

    Decision vector w = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N] (6N + 3); x_0 is
    fixed by equal bounds to the measured state. Constraints g, per stage k: the model gap
    F(x_k, u_k) - x_{k+1} (3), then u_k^T u_k (1); last, the terminal level e_N^T P e_N (1).
    """

    def __init__(self, scenario: Scenario, solver: str | None = None) -> None:
        name = scenario.ocp.solver if solver is None else solver
        if name not in ("fast", "ipopt"):
            raise ValueError(f"solver must be 'fast' or 'ipopt', got {name!r}")
        self.scenario = scenario
        self.solver = name
        self.N = n = scenario.ocp.horizon_samples
        self.dt = dt = scenario.dt
        self.target = np.array(scenario.run.target_state, dtype=float)
        self._box = scenario.limits.box
        self._norm2 = scenario.limits.input_norm_max**2
        self._P = scenario.P
        self._rho_f = scenario.rho_f
        self._h_max = scenario.terminal_heading_max_rad
        self._coeffs = sinc_coefficients(scenario.limits.yaw_rate_max_radps * dt)

        x = ca.SX.sym("x", 3)
        u = ca.SX.sym("u", 3)
        step = ca.Function("step", [x, u], [_step_sx(x, u, dt, self._coeffs)])
        xs = [ca.SX.sym(f"x{k}", 3) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", 3) for k in range(n)]
        Q, R, P = ca.DM(scenario.Q), ca.DM(scenario.R), ca.DM(self._P)
        xd = ca.DM(self.target)
        w: list[ca.SX] = []
        g: list[ca.SX] = []
        cost = ca.SX(0)
        for k in range(n):
            w += [xs[k], us[k]]
            e = xs[k] - xd
            cost += dt * (ca.bilin(Q, e, e) + ca.bilin(R, us[k], us[k]))
            g += [step(xs[k], us[k]) - xs[k + 1], ca.sumsqr(us[k])]
        w.append(xs[n])
        e_n = xs[n] - xd
        terminal = ca.bilin(P, e_n, e_n)
        cost += terminal
        g.append(terminal)
        self._nlp = {"x": ca.vertcat(*w), "f": cost, "g": ca.vertcat(*g)}

        inf = np.inf
        self._lbx = np.tile(np.r_[-inf, -inf, -inf, -self._box], n)
        self._lbx = np.r_[self._lbx, -inf, -inf, -inf]
        self._ubx = -self._lbx
        # xi_f also bounds the heading error (scenario.in_terminal_set)
        h_max = scenario.terminal_heading_max_rad
        self._lbx[-1] = scenario.run.target_state[2] - h_max
        self._ubx[-1] = scenario.run.target_state[2] + h_max
        self._lbg = np.r_[np.tile([0.0, 0.0, 0.0, -inf], n), -inf]
        self._ubg = np.r_[np.tile([0.0, 0.0, 0.0, self._norm2], n), self._rho_f]

        self._solvers: dict[str, ca.Function] = {}
        t0 = time.perf_counter()
        self._get("sqpmethod" if name == "fast" else "ipopt")
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self._last_multipliers: tuple[np.ndarray, np.ndarray] | None = None

    # -- building blocks ----------------------------------------------------------------------
    def _get(self, plugin: str) -> ca.Function:
        if plugin not in self._solvers:
            opts = _SQP if plugin == "sqpmethod" else _IPOPT_PLAIN
            self._solvers[plugin] = ca.nlpsol(f"ocp_{plugin}", plugin, self._nlp, opts)
        return self._solvers[plugin]

    def _pack(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        n = self.N
        return np.r_[np.hstack([states[:n], inputs]).ravel(), states[n]]

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.N
        blocks = w[: 6 * n].reshape(n, 6)
        states = np.vstack([blocks[:, :3], w[6 * n :]])
        return states, blocks[:, 3:].copy()

    def cost_of(self, states: np.ndarray, inputs: np.ndarray) -> float:
        """J of eq. 8 as optimized: sum_{k<N} dt (e_k^T Q e_k + u_k^T R u_k) + e_N^T P e_N."""
        e = np.asarray(states, dtype=float) - self.target
        u = np.asarray(inputs, dtype=float)
        q = np.array(self.scenario.ocp.state_weights)
        r = np.array(self.scenario.ocp.input_weights)
        n = len(u)
        running = self.dt * (np.sum(e[:n] ** 2 * q) + np.sum(u**2 * r))
        return float(running + e[n] @ self._P @ e[n])

    def initial_guess(self, x0: np.ndarray) -> WarmStart:
        """A cold guess: the local law, scaled into U, rolled out from x0."""
        states = np.empty((self.N + 1, 3))
        inputs = np.empty((self.N, 3))
        states[0] = x0
        for k in range(self.N):
            u = local_law(states[k], self.scenario.K, self.target)
            u = u / max(1.0, float(np.max(np.abs(u) / self._box)))
            u = u / max(1.0, math.sqrt(float(u @ u) / self._norm2))
            inputs[k] = u
            states[k + 1] = step_exact(states[k], u, self.dt)
        return WarmStart(states, inputs)

    def warm_start(self, previous: OcpSolution, shift: int) -> WarmStart:
        """Eq. 14: the previous plan from sample ``shift`` on, padded with the local law.

        Returns states (N+1, 3) and inputs (N, 3): states[k] = previous.states[k + shift] and
        inputs[k] = previous.inputs[k + shift] while those exist; past the previous horizon
        u = local_law(x) and x+ = step_exact(x, u). Multipliers (previous.multipliers, else
        those of this object's latest successful solve) are shifted the same way, the tail
        repeating the last stage's; they are only a guess, never trusted.
        """
        n = self.N
        if not 0 <= shift <= n:
            raise ValueError(f"shift must lie in [0, {n}], got {shift}")
        states = np.empty((n + 1, 3))
        inputs = np.empty((n, 3))
        keep = n - shift
        states[: keep + 1] = previous.states[shift:]
        inputs[:keep] = previous.inputs[shift:]
        for k in range(keep, n):
            inputs[k] = local_law(states[k], self.scenario.K, self.target)
            states[k + 1] = step_exact(states[k], inputs[k], self.dt)
        mult = previous.multipliers if previous.multipliers is not None else self._last_multipliers
        shifted = None
        if mult is not None and shift > 0:
            lam_x, lam_g = mult
            shifted = (self._shift_stages(lam_x, 6, shift), self._shift_stages(lam_g, 4, shift))
        elif mult is not None:
            shifted = (mult[0].copy(), mult[1].copy())
        return WarmStart(states, inputs, shifted)

    def _shift_stages(self, v: np.ndarray, width: int, shift: int) -> np.ndarray:
        n = self.N
        blocks = v[: width * n].reshape(n, width)
        moved = np.vstack([blocks[shift:], np.repeat(blocks[-1:], shift, axis=0)])
        return np.r_[moved.ravel(), v[width * n :]]

    # -- the NLP, for solve and for benchmarks ------------------------------------------------
    @property
    def nlp(self) -> dict[str, ca.SX]:
        """The NLP {"x", "f", "g"} in the layout of the class docstring."""
        return dict(self._nlp)

    def nlp_arguments(
        self,
        x0: np.ndarray,
        warm: tuple[np.ndarray, np.ndarray] | None = None,
        margin_m: np.ndarray | None = None,
    ) -> dict[str, np.ndarray] | None:
        """nlpsol inputs (x0, lbx, ubx, lbg, ubg, and lam_x0/lam_g0 if ``warm`` carries
        multipliers) for the measured state x0; None if the tightened state box is empty."""
        guess = self.initial_guess(x0) if warm is None else warm
        states0 = np.array(guess[0], dtype=float)
        states0[0] = x0
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[:3] = ubx[:3] = x0
        bounds = self._position_bounds(margin_m)
        if bounds is not None:
            if np.any(bounds[:, 1:] < 0):
                return None
            idx = 6 * np.arange(1, self.N + 1)
            for off, b in ((0, bounds[0][1:]), (1, bounds[1][1:])):
                lbx[idx + off] = -b
                ubx[idx + off] = b
        args = {
            "x0": self._pack(states0, np.asarray(guess[1], dtype=float)),
            "lbx": lbx,
            "ubx": ubx,
            "lbg": self._lbg,
            "ubg": self._ubg,
        }
        mult = getattr(guess, "multipliers", None)
        if mult is not None:
            args["lam_x0"], args["lam_g0"] = mult
        return args

    # -- solve --------------------------------------------------------------------------------
    def solve(
        self,
        x0: np.ndarray,
        warm: tuple[np.ndarray, np.ndarray] | None = None,
        margin_m: np.ndarray | None = None,
    ) -> OcpSolution:
        """Solve from the measured state x0 (3,), warm-started from ``warm`` (states, inputs).

        margin_m : ndarray, shape (N+1,), optional   per-stage tightening of the state box in
            metres (eq. 13: the box minus a ball of radius margin_m[k] is the box shrunk by it).
            Entry 0 belongs to the measured state, which is not a decision, and is unused.
        """
        x0 = np.asarray(x0, dtype=float).reshape(3)
        if not np.all(np.isfinite(x0)):
            return self._failed("non-finite initial state", None, None)
        args = self.nlp_arguments(x0, warm, margin_m)
        if args is None:
            guess = self.initial_guess(x0) if warm is None else warm
            return self._failed("state box empty after tightening", guess[0], guess[1])
        primal = {k: v for k, v in args.items() if not k.startswith("lam_")}
        if self.solver == "fast":
            sol, elapsed = self._call("sqpmethod", args, x0, margin_m)
            if not sol.success:  # one retry by the reference before giving up
                retry, more = self._call("ipopt", primal, x0, margin_m)
                elapsed += more
                status = f"{retry.status} (ipopt after sqpmethod: {sol.status})"
                sol = _replace(retry, status=status, iterations=sol.iterations + retry.iterations)
        else:  # the reference, as plain as it comes: primal warm start only
            sol, elapsed = self._call("ipopt", primal, x0, margin_m)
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

    def _call(
        self, plugin: str, args: dict, x0: np.ndarray, margin_m: np.ndarray | None
    ) -> tuple[OcpSolution, float]:
        solver = self._get(plugin)
        t0 = time.perf_counter()
        try:
            res = solver(**args)
            error = None
        except RuntimeError as exc:  # CasADi raises on NaN in evaluations and similar
            res, error = None, str(exc).strip().splitlines()[-1]
        elapsed = (time.perf_counter() - t0) * 1e3
        stats = solver.stats()
        iterations = int(stats.get("iter_count", -1))
        if res is None:
            return self._failed(f"exception: {error}", None, None, iterations), elapsed
        w = np.asarray(res["x"]).ravel()
        states, inputs = self._unpack(w)
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False))
        if ok:
            problems = self._check(x0, states, inputs, margin_m)
            if problems:
                ok, status = False, f"{status} (rejected: {problems})"
        mult = (np.asarray(res["lam_x"]).ravel(), np.asarray(res["lam_g"]).ravel())
        return OcpSolution(
            ok, status, states, inputs, self.cost_of(states, inputs), elapsed, iterations, mult
        ), elapsed

    def _check(
        self, x0: np.ndarray, states: np.ndarray, inputs: np.ndarray, margin_m: np.ndarray | None
    ) -> str:
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(inputs))):
            return "non-finite values"
        bad = []
        for name, v in self.violation(x0, states, inputs, margin_m).items():
            if not v <= CHECK_TOL:
                bad.append(f"{name} {v:.2e}")
        return ", ".join(bad)

    def violation(
        self,
        x0: np.ndarray,
        states: np.ndarray,
        inputs: np.ndarray,
        margin_m: np.ndarray | None = None,
    ) -> dict[str, float]:
        """Largest violation per constraint group (<= 0, or ~1e-9, means satisfied)."""
        u = np.asarray(inputs, dtype=float)
        xs = np.asarray(states, dtype=float)
        e_n = xs[-1] - self.target
        pred = _steps(xs[:-1], u, self.dt)  # one exact step from each of the solver's states
        out = {
            "initial": float(np.max(np.abs(xs[0] - x0))),
            "model": float(np.max(np.abs(pred - xs[1:]))),
            "box": float(np.max(np.abs(u) - self._box)),
            "norm": float(np.max(np.sum(u**2, axis=1)) - self._norm2),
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


def _steps(states: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """step_exact (alpha = 0) from every row of states (M, 3) with inputs (M, 3), vectorized.

    The same closed form as model.kinematics (np.sinc, not the OCP's polynomial), so the check
    is independent of the transcription; a test holds the two to 1e-12.
    """
    mu, nu, om = inputs[:, 0], inputs[:, 1], inputs[:, 2]
    z = om * dt
    big_s = dt * np.sinc(z / np.pi)
    half = np.sinc(z / (2 * np.pi))
    big_c = dt * 0.5 * z * half * half
    bx = big_s * mu - big_c * nu
    by = big_c * mu + big_s * nu
    c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
    return np.column_stack(
        [states[:, 0] + c * bx - s * by, states[:, 1] + s * bx + c * by, states[:, 2] + z]
    )


def _replace(sol: OcpSolution, **changes: object) -> OcpSolution:
    return replace(sol, **changes)  # type: ignore[arg-type]
