"""The feedback shares a tracking vehicle may spend on top of its plan.

Shared by the vehicle (vehicle_sim.tracking applies them) and the controller's tube rule
(controller.policies.TubeRule bounds the closed loop with them), which must agree.
"""

from __future__ import annotations

import math

import numpy as np

from stmpc.model.scenario import Limits

__all__ = ["scales", "scales_vw"]


def scales(u_plan: np.ndarray, g_xy: float, g_h: float, limits: Limits) -> tuple[float, float]:
    """(s_p, s_h): the feedback shares the limits allow for feedback of sizes g_xy (planar)
    and g_h (yaw rate) on top of the plan's input, for ANY rotation of the plan's (mu, nu).

    Heading first: the yaw feedback a_h = s_h g_h <= cap = min(omega_bar, sqrt(u_bar^2 - v^2))
    - |omega| (v = ||(mu, nu)||: the planar part may rotate freely, its norm stays v); then
    the planar share with (v + s_p g_xy)^2 + (|omega| + a_h)^2 <= u_bar^2 and v + s_p g_xy <=
    min(mu_bar, nu_bar). Both are monotone in (g_xy, g_h): feedback on a smaller error gets
    at least the shares computed from a bound on it (the rule uses this)."""
    return scales_vw(float(np.hypot(u_plan[0], u_plan[1])), abs(float(u_plan[2])), g_xy, g_h,
                     limits.input_norm_max, min(limits.surge_max_mps, limits.sway_max_mps),
                     limits.yaw_rate_max_radps)


def scales_vw(v: float, w: float, g_xy: float, g_h: float, ub: float, planar_max: float,
              yaw_rate_max: float) -> tuple[float, float]:
    """:func:`scales` from the plan's planar speed v and |yaw rate| w and the limits as
    floats (the same arithmetic; the tube rule calls it once per plan sample)."""
    cap = max(0.0, min(yaw_rate_max, math.sqrt(max(ub * ub - v * v, 0.0))) - w)
    s_h = 1.0 if g_h <= 0 else min(1.0, cap / g_h)
    a_h = s_h * g_h
    room = min(math.sqrt(max(ub * ub - (w + a_h) ** 2, 0.0)), planar_max) - v
    s_p = 1.0 if g_xy <= 0 else min(1.0, max(0.0, room) / g_xy)
    return max(0.0, s_p), max(0.0, s_h)
