"""The vehicle tracks its committed plan between triggers (TrajectoryFlags.TRACK).

At the start of sample j of the plan, with e = x - x_hat_j (heading wrapped):

- free part: the plan's (mu, nu) rotated by -e_heading, so the world-frame velocity is the
  plan's whatever the heading error (R(h + e) Rot(-e) = R(h)); it keeps ||u|| and the input
  cost, and the box whenever the rotated pair fits (else the plan's input is used as is);
- paid part: feedback on the remaining error, u_fb = R(heading)^T (-K_t e), scaled by the
  largest s in [0, 1] that keeps the sum inside the box and the norm: it spends only the
  margin the plan leaves, never more.

The trigger rule bounds the deviation this closed loop can reach (controller.policies.
TubeRule; derivation in docs/theory.md section 4.5). Returns the input and s.
"""

from __future__ import annotations

import math

import numpy as np

from model.kinematics import rotation, state_error
from model.scenario import Limits

__all__ = ["largest_scale", "track_input"]


def largest_scale(u_plan: np.ndarray, fb: np.ndarray, limits: Limits) -> float:
    """The largest s in [0, 1] that the box and the norm allow for ANY rotation of the plan's
    (mu, nu): ||u|| + s ||fb|| <= u_bar, ||(mu, nu)|| + s ||fb_xy|| <= min(mu_bar, nu_bar) and
    |omega| + s |fb_3| <= omega_bar (triangle inequalities, so the rotation angle is free;
    the rule's guaranteed scale uses the same tests with the bound in place of ||fb||)."""
    s = 1.0
    v = float(np.hypot(u_plan[0], u_plan[1]))
    planar_max = min(limits.surge_max_mps, limits.sway_max_mps)
    n_fb = float(np.linalg.norm(fb))
    n_xy = float(np.hypot(fb[0], fb[1]))
    if n_fb > 0:
        s = min(s, (limits.input_norm_max - float(np.linalg.norm(u_plan))) / n_fb)
    if n_xy > 0:
        s = min(s, (planar_max - v) / n_xy)
    if abs(fb[2]) > 0:
        s = min(s, (limits.yaw_rate_max_radps - abs(float(u_plan[2]))) / abs(float(fb[2])))
    return max(0.0, s)


def track_input(x: np.ndarray, x_hat: np.ndarray, u_plan: np.ndarray, limits: Limits,
                gain: np.ndarray, dt: float) -> tuple[np.ndarray, float, bool]:
    """(u, s, rotated): the tracking input held over the sample from x (plan state x_hat).

    The plan's (mu, nu) are rotated by -(e_heading + s fb_3 dt / 2): the heading feedback
    s fb_3 turns the body during the sample, and rotating by its midpoint cancels its
    first-order effect on the sample's displacement (docs/theory.md 4.5)."""
    e = state_error(x, x_hat)
    u = np.asarray(u_plan, dtype=float)
    fb = rotation(float(x[2])).T @ (-np.asarray(gain, dtype=float) * e)
    planar_max = min(limits.surge_max_mps, limits.sway_max_mps)
    rotated = float(np.hypot(u[0], u[1])) <= planar_max + 1e-12
    s = largest_scale(u, fb, limits) if np.any(fb) else 1.0
    if not rotated:  # a rotated pair might leave the box: the plan's input as it is
        s = 0.0 if float(np.linalg.norm(u)) > limits.input_norm_max else s
        return u + s * fb if s > 0 else u.copy(), s, False
    a = -(e[2] + s * fb[2] * dt / 2)
    c, si = math.cos(a), math.sin(a)
    base = np.array([c * u[0] - si * u[1], si * u[0] + c * u[1], u[2]])
    return base + s * fb, s, True
