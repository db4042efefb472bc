"""The current both sides predict with, and the residual the trigger rules must cover.

The disturbance model (model.scenario.DisturbanceConfig): alpha = c(t) + w(t), ||alpha|| <=
alpha_bar, ||w|| <= w_bar, ||c_dot|| <= c_rate. The vehicle estimates c (c_hat with
||c - c_hat|| <= e at the measurement, sent in the state message). Both sides then know two
balls holding alpha at a time tau after the measurement:

    alpha in B(0, alpha_bar)  and  alpha in B(c_hat, e + c_rate tau + w_bar).

The prediction uses the centre c_p of the smallest ball holding their intersection (a lens;
closed form below) at tau = 0, and the rules bound the residual alpha - c_p by
r(tau) = ||c_p - centre(tau)|| + radius(tau). When the estimate says nothing the prior wins
(seed case: w_bar = 0.5 = alpha_bar, so B(c_hat, >= 0.5 + e) holds B(0, 0.5) whatever c_hat
is: c_p = 0, r = 0.5, exactly the seed rule's alpha_bar). The vehicle and the controller call
the same function on the same quantized fields, so they predict with the same c_p.
"""

from __future__ import annotations

import math

import numpy as np

from model.kinematics import rollout
from model.scenario import Scenario

__all__ = ["enclosing_ball", "prediction_current", "residual_bound", "rollout_current",
           "rollout_pieces_current"]


def enclosing_ball(a: float, c: np.ndarray, b: float) -> tuple[np.ndarray, float]:
    """Smallest ball holding B(0, a) n B(c, b) (3-D): (centre, radius).

    Disjoint balls (an inconsistent estimate) give the prior B(0, a).
    """
    c = np.asarray(c, dtype=float)
    d = float(np.linalg.norm(c))
    if d + a <= b:
        return np.zeros(3), a
    if d + b <= a:
        return c.copy(), b
    if d >= a + b or d == 0.0:
        return np.zeros(3), a
    x0 = (d * d + a * a - b * b) / (2.0 * d)  # the planes' circle, along c from 0
    if x0 <= 0.0:  # more than half of B(0, a) is in the lens: nothing smaller holds it
        return np.zeros(3), a
    if d - x0 <= 0.0:  # the same for B(c, b)
        return c.copy(), b
    return c * (x0 / d), math.sqrt(max(a * a - x0 * x0, 0.0))


def prediction_current(scenario: Scenario, c_hat: np.ndarray | None, error_bound: float
                       ) -> np.ndarray:
    """c_p: the current the plan is predicted with (world frame, shape (3,)).

    ``error_bound`` <= 0 means no estimate (the prior B(0, alpha_bar) alone)."""
    d = scenario.disturbance
    if c_hat is None or error_bound <= 0:
        return np.zeros(3)
    centre, _ = enclosing_ball(d.bound, np.asarray(c_hat, float),
                               error_bound + d.residual_bound)
    return centre


def residual_bound(scenario: Scenario, c_hat: np.ndarray | None, error_bound: float,
                   tau_s: np.ndarray) -> np.ndarray:
    """r(tau) >= ||alpha(t + tau) - c_p|| for tau s after the measurement, shape like tau_s."""
    d = scenario.disturbance
    tau = np.asarray(tau_s, dtype=float)
    if c_hat is None or error_bound <= 0:
        return np.full(tau.shape, d.bound)
    c_p = prediction_current(scenario, c_hat, error_bound)
    out = np.empty(tau.size)
    for i, t in enumerate(tau.ravel()):
        centre, radius = enclosing_ball(d.bound, np.asarray(c_hat, float),
                                        error_bound + d.current_rate_bound * t
                                        + d.residual_bound)
        out[i] = min(float(np.linalg.norm(centre - c_p)) + radius,
                     d.bound + float(np.linalg.norm(c_p)))
    return out.reshape(tau.shape)


def rollout_current(x0: np.ndarray, inputs: np.ndarray, dt_s: float,
                    current: np.ndarray | None = None) -> np.ndarray:
    """States at the sample instants under x' = R(heading) u + c, c constant (world frame),
    shape (len(inputs) + 1, 3): :func:`model.kinematics.rollout` with alpha = c (c = 0 when
    None)."""
    return rollout(x0, inputs, dt_s, np.zeros(3) if current is None else current)


def rollout_pieces_current(x0: np.ndarray, durations_s: np.ndarray, inputs: np.ndarray,
                           current: np.ndarray | None = None) -> np.ndarray:
    """States after each piece of a piecewise-constant input under the constant current,
    shape (P + 1, 3) (model.kinematics.rollout_pieces with alpha = c)."""
    from model.kinematics import step_exact

    out = np.empty((len(inputs) + 1, 3))
    out[0] = x0
    c = np.zeros(3) if current is None else np.asarray(current, dtype=float)
    for i, (h, u) in enumerate(zip(durations_s, inputs, strict=True)):
        out[i + 1] = step_exact(out[i], u, float(h), c)
    return out
