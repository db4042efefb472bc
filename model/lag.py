"""A vehicle whose body-frame velocity answers its command as a first-order lag.

    nu' = (u - nu) / tau      (per axis: surge, sway, yaw rate; body frame, relative to the water)
    x'  = R(heading) nu + alpha

With u and alpha held over a step of h seconds the velocity and the heading have closed forms,

    nu(t)      = u + (nu0 - u) exp(-t / tau)
    heading(t) = heading0 + (u3 + alpha3) t + (nu0_3 - u3) tau3 (1 - exp(-t / tau3)),

and the position is the integral of R(heading(t)) nu_xy(t), smooth in t, which a 16-point
Gauss-Legendre rule on [0, h] integrates to rounding error for the step lengths used here
(tests/test_lag.py compares it with an adaptive reference). An axis with tau = 0 follows its
command at once. This is the kinematic vehicle of model.kinematics when every tau is 0
(the plant then uses model.kinematics.step_exact itself, bit for bit).

A vehicle whose autopilot holds the *world-frame* planar velocity (``[vehicle] velocity_frame
= "world"``, as ArduSub's velocity and position controllers hold a NED velocity) obeys instead

    v' = (c - v) / tau_p      (v = R(heading) nu_xy, world frame, relative to the water)
    r' = (c3 - r) / tau_3,    heading' = r + alpha3,   p' = v + alpha_xy

with the world command c held over a step: then the position has a closed form too
(:func:`world_lag_step`), and the heading does not enter the planar motion at all.

The same arithmetic serves the plant, the vehicle's current estimator (which inverts a step
for alpha, :func:`lag_alpha`) and the tests, so they cannot disagree.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["lag_alpha", "lag_step", "lag_velocity_error_decay", "world_lag_alpha",
           "world_lag_step"]

_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(16)
_Q = (_NODES + 1.0) / 2.0  # nodes on [0, 1]
_W = _WEIGHTS / 2.0


def _decay(t: np.ndarray, tau: float) -> np.ndarray:
    return np.zeros_like(t) if tau <= 0 else np.exp(-t / tau)


def _heading(psi0: float, nu0: float, u3: float, a3: float, tau3: float,
             t: np.ndarray) -> np.ndarray:
    lagged = 0.0 if tau3 <= 0 else (nu0 - u3) * tau3 * (1.0 - np.exp(-t / tau3))
    return psi0 + (u3 + a3) * t + lagged


def _planar(x: np.ndarray, nu0: np.ndarray, u: np.ndarray, h_s: float, a3: float,
            tau: np.ndarray) -> np.ndarray:
    """int_0^h R2(heading(t)) nu_xy(t) dt, world frame, shape (2,)."""
    t = _Q * h_s
    psi = _heading(float(x[2]), float(nu0[2]), float(u[2]), a3, float(tau[2]), t)
    vx = u[0] + (nu0[0] - u[0]) * _decay(t, float(tau[0]))
    vy = u[1] + (nu0[1] - u[1]) * _decay(t, float(tau[1]))
    c, s = np.cos(psi), np.sin(psi)
    w = _W * h_s
    return np.array([float(w @ (c * vx - s * vy)), float(w @ (s * vx + c * vy))])


def lag_step(x: np.ndarray, nu: np.ndarray, u: np.ndarray, h_s: float, alpha: np.ndarray,
             tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, nu) after h_s seconds with the command u and alpha held.

    x : ndarray, shape (3,)     world-frame [x_m, y_m, heading_rad]
    nu : ndarray, shape (3,)    body-frame velocity relative to the water [m/s, m/s, rad/s]
    u : ndarray, shape (3,)     body-frame command, as the thrusters produce it
    alpha : ndarray, shape (3,) world-frame disturbance rate (eq. 6)
    tau : ndarray, shape (3,)   time constants (s), >= 0
    """
    x = np.asarray(x, dtype=float)
    nu = np.asarray(nu, dtype=float)
    u = np.asarray(u, dtype=float)
    a = np.asarray(alpha, dtype=float)
    tau = np.asarray(tau, dtype=float)
    p = _planar(x, nu, u, h_s, float(a[2]), tau)
    psi = float(_heading(float(x[2]), float(nu[2]), float(u[2]), float(a[2]), float(tau[2]),
                         np.array([h_s]))[0])
    x1 = np.array([x[0] + p[0] + a[0] * h_s, x[1] + p[1] + a[1] * h_s, psi])
    d = np.array([float(_decay(np.array([h_s]), float(tc))[0]) for tc in tau])
    nu1 = u + (nu - u) * d
    return x1, nu1


def lag_alpha(x0: np.ndarray, nu0: np.ndarray, u: np.ndarray, x1: np.ndarray, h_s: float,
              tau: np.ndarray) -> np.ndarray:
    """alpha held over one step of h_s seconds from (x0, nu0) to x1 under the command u: the
    exact inverse of :func:`lag_step` (alpha enters the heading and the position additively)."""
    u = np.asarray(u, dtype=float)
    nu0 = np.asarray(nu0, dtype=float)
    tau = np.asarray(tau, dtype=float)
    zero = float(_heading(0.0, float(nu0[2]), float(u[2]), 0.0, float(tau[2]),
                          np.array([h_s]))[0])
    a3 = (float(x1[2]) - float(x0[2]) - zero) / h_s
    p = _planar(np.asarray(x0, dtype=float), nu0, u, h_s, a3, tau)
    axy = (np.asarray(x1[:2], dtype=float) - np.asarray(x0[:2], dtype=float) - p) / h_s
    return np.array([axy[0], axy[1], a3])


def lag_velocity_error_decay(tau: np.ndarray) -> float:
    """The slowest time constant (s): ||nu(t) - u|| <= ||nu(0) - u|| exp(-t / tau_max) with u
    held, whatever the per-axis constants (each axis decays at least that fast)."""
    return float(np.max(np.asarray(tau, dtype=float)))


def world_lag_step(x: np.ndarray, v: np.ndarray, c: np.ndarray, h_s: float, alpha: np.ndarray,
                   tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, v) after h_s seconds of a world-frame velocity loop with the command held.

    x : ndarray, shape (3,)     world-frame [x_m, y_m, heading_rad]
    v : ndarray, shape (3,)     [world-frame planar velocity relative to the water (m/s, m/s),
                                yaw rate (rad/s)]
    c : ndarray, shape (3,)     [world-frame planar velocity command (m/s, m/s), yaw rate
                                command (rad/s)]
    alpha : ndarray, shape (3,) world-frame disturbance rate (eq. 6)
    tau : ndarray, shape (3,)   time constants (s); the planar loop uses tau[0] (== tau[1])

        v(t) = c + (v0 - c) exp(-t / tau),  p(h) = p0 + c h + (v0 - c) tau (1 - exp(-h / tau))
    """
    x = np.asarray(x, dtype=float)
    v = np.asarray(v, dtype=float)
    c = np.asarray(c, dtype=float)
    a = np.asarray(alpha, dtype=float)
    tp, t3 = float(tau[0]), float(tau[2])
    gp = h_s if tp <= 0 else tp * (1.0 - math.exp(-h_s / tp))  # int_0^h exp(-t / tau)
    dp = 0.0 if tp <= 0 else math.exp(-h_s / tp)
    d3 = 0.0 if t3 <= 0 else math.exp(-h_s / t3)
    pos = x[:2] + c[:2] * h_s + (v[:2] - c[:2]) * (gp if tp > 0 else 0.0) + a[:2] * h_s
    psi = float(_heading(float(x[2]), float(v[2]), float(c[2]), float(a[2]), t3,
                         np.array([h_s]))[0])
    x1 = np.array([pos[0], pos[1], psi])
    v1 = np.array([c[0] + (v[0] - c[0]) * dp, c[1] + (v[1] - c[1]) * dp,
                   c[2] + (v[2] - c[2]) * d3])
    return x1, v1


def world_lag_alpha(x0: np.ndarray, v0: np.ndarray, c: np.ndarray, x1: np.ndarray, h_s: float,
                    tau: np.ndarray) -> np.ndarray:
    """alpha held over one step of :func:`world_lag_step`, from (x0, v0) to x1 under c: its
    exact inverse (alpha enters the position and the heading additively)."""
    zero, _ = world_lag_step(np.asarray(x0, dtype=float), v0, c, h_s, np.zeros(3), tau)
    return (np.asarray(x1, dtype=float) - zero) / h_s
