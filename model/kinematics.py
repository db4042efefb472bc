"""The holonomic kinematic model of eqs. 1-3, integrated exactly, and the local law.

State x = [x_m, y_m, heading_rad] in the world frame; input u = [surge_mps, sway_mps,
yaw_rate_radps] in the body frame. With u and the disturbance alpha held constant over a step,
eq. 6 has a closed form (the heading is affine in time, the position an integral of a rotating
vector), so the simulator adds no integration error: the plant and the prediction model differ
only by alpha. Both processes import this module; it knows nothing of the network.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "f",
    "local_law",
    "path_error",
    "planar_turn_integrals",
    "rollout",
    "rollout_pieces",
    "rotation",
    "sinc",
    "state_error",
    "step_exact",
    "wrap_angle",
]


def rotation(heading_rad: float) -> np.ndarray:
    """R(heading) of eq. 3, shape (3, 3): body-frame velocities to world-frame rates."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Nominal vector field of eq. 1, shape (3,)."""
    return rotation(float(x[2])) @ np.asarray(u, dtype=float)


_EPS = float(np.finfo(np.float64).eps)


def sinc(x: np.ndarray | float) -> np.ndarray | np.float64:
    """np.sinc(x) = sin(pi x) / (pi x), by numpy's own arithmetic (y = pi x, a zero y
    replaced by float64 eps, then sin(y) / y; numpy < 2.1 put 1e-20 before the product,
    which also gives exactly 1 at x = 0), without np.sinc's per-call overhead. Same values
    as np.sinc bit for bit (tests/test_kinematics.py holds them to it)."""
    y = np.pi * x
    if isinstance(y, float):  # a Python float or np.float64 scalar
        return np.sin(y if y else _EPS) / (y if y else _EPS)
    y = np.where(y, y, _EPS)
    return np.sin(y) / y


def planar_turn_integrals(rate_radps: float, h_s: float) -> tuple[float, float]:
    """(S, C) = (int_0^h cos(w s) ds, int_0^h sin(w s) ds), smooth through w = 0."""
    z = rate_radps * h_s
    sinc_z = sinc(z / np.pi)  # sin(z)/z
    half = sinc(z / (2 * np.pi))  # sin(z/2)/(z/2)
    return float(h_s * sinc_z), float(h_s * 0.5 * z * half * half)


def step_exact(
    x: np.ndarray, u: np.ndarray, h_s: float, alpha: np.ndarray | None = None
) -> np.ndarray:
    """Exact solution of eq. 6 after h_s seconds with u and alpha constant.

    Parameters
    ----------
    x : ndarray, shape (3,)   world-frame state [x_m, y_m, heading_rad]
    u : ndarray, shape (3,)   body-frame input [surge_mps, sway_mps, yaw_rate_radps]
    alpha : ndarray, shape (3,), optional   world-frame disturbance rate (eq. 6)
    """
    a = np.zeros(3) if alpha is None else np.asarray(alpha, dtype=float)
    mu, nu, om = float(u[0]), float(u[1]), float(u[2])
    w = om + a[2]
    big_s, big_c = planar_turn_integrals(w, h_s)
    c, s = np.cos(x[2]), np.sin(x[2])
    # int_0^h R2(g0 + w t) v dt = R2(g0) [[S, -C], [C, S]] v
    bx = big_s * mu - big_c * nu
    by = big_c * mu + big_s * nu
    return np.array(
        [
            x[0] + c * bx - s * by + a[0] * h_s,
            x[1] + s * bx + c * by + a[1] * h_s,
            x[2] + w * h_s,
        ]
    )


def rollout(x0: np.ndarray, inputs: np.ndarray, dt_s: float,
            current: np.ndarray | None = None) -> np.ndarray:
    """Nominal states at the sample instants, shape (len(inputs) + 1, 3).

    Vectorised :func:`step_exact` with alpha = 0, or with alpha = ``current`` (a constant
    world-frame current, the exact step under x' = R(heading) u + c): the headings are a
    running sum, and each sample's position increment depends only on its own start heading,
    so the sums are taken in the same order as stepping one sample at a time.
    """
    inputs = np.asarray(inputs, dtype=float).reshape(-1, 3)
    c = None if current is None else np.asarray(current, dtype=float)
    n = len(inputs)
    out = np.empty((n + 1, 3))
    out[0] = x0
    if n == 0:
        return out
    # running sums from x0, as cumsum(concatenate([[x0_i], increments])) adds them
    sums = np.empty((3, n + 1))
    sums[:, 0] = out[0]
    z = (inputs[:, 2] if c is None else inputs[:, 2] + c[2]) * dt_s
    sums[2, 1:] = z
    np.cumsum(sums[2], out=sums[2])
    sinc_z = sinc(z / np.pi)
    half = sinc(z / (2 * np.pi))
    big_s = dt_s * sinc_z
    big_c = dt_s * 0.5 * z * half * half
    bx = big_s * inputs[:, 0] - big_c * inputs[:, 1]
    by = big_c * inputs[:, 0] + big_s * inputs[:, 1]
    heading = sums[2, :-1]
    co, si = np.cos(heading), np.sin(heading)
    dx, dy = co * bx - si * by, si * bx + co * by
    if c is not None:
        dx, dy = dx + c[0] * dt_s, dy + c[1] * dt_s
    sums[0, 1:] = dx
    sums[1, 1:] = dy
    np.cumsum(sums[:2], axis=1, out=sums[:2])
    out[1:] = sums[:, 1:].T
    return out


def rollout_pieces(x0: np.ndarray, durations_s: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Nominal states after each piece of a piecewise-constant input, shape (P + 1, 3)."""
    out = np.empty((len(inputs) + 1, 3))
    out[0] = x0
    for i, (h, u) in enumerate(zip(durations_s, inputs, strict=True)):
        out[i + 1] = step_exact(out[i], u, float(h))
    return out


def wrap_angle(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """The angle in [-pi, pi): a + 2 pi j for the integer j that lands there (elementwise)."""
    a = np.asarray(angle_rad, dtype=float)
    out = (a + np.pi) % (2.0 * np.pi) - np.pi
    return float(out) if out.ndim == 0 else out


def state_error(x: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """x - x_d with the heading error wrapped to [-pi, pi): the same pose, the same error.

    Works on one state (3,) or a stack (M, 3), each row wrapped on its own.
    """
    e = np.array(x, dtype=float)
    if target is not None:
        e = e - np.asarray(target, dtype=float)
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def path_error(states: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """Errors along a continuous path (M, 3): the first heading error wrapped to [-pi, pi),
    the later ones following it continuously (e_k = e_0 + (heading_k - heading_0)).

    This is the error the OCP penalises: smooth in the decision variables (no cut at +-pi
    inside a horizon), and the same for every 2 pi shift of the whole path, so two
    representations of one pose give one cost. Equal to :func:`state_error` row by row
    while the path's heading error stays in [-pi, pi).
    """
    xs = np.asarray(states, dtype=float).reshape(-1, 3)
    e = xs - (np.zeros(3) if target is None else np.asarray(target, dtype=float))
    if len(e):
        e[:, 2] -= e[0, 2] - wrap_angle(e[0, 2])
    return e


def local_law(
    x: np.ndarray,
    gain: np.ndarray,
    target: np.ndarray | None = None,
    current: np.ndarray | None = None,
) -> np.ndarray:
    """The local law of the dual mode, body frame: u = R(heading)^T (-K e - c).

    e = :func:`state_error` (heading wrapped, so the law never unwinds whole turns) and c the
    world-frame current (c_x, c_y, c_heading) fed forward. With K = diag(k, k, k3) the closed
    loop under x' = R u + c is exactly x_dot = -K e in the world frame: the rotation and the
    current cancel, which is what makes the terminal ingredients exact and leaves a constant
    current no steady offset. The law does not clip: ||K e + c|| <= ||K e|| + ||c|| must be
    within the limits where it is used (the vehicle clips whatever it receives).
    """
    e = state_error(x, target)
    v = -np.asarray(gain, dtype=float).reshape(3, 3) @ e
    if current is not None:
        v = v - np.asarray(current, dtype=float).reshape(3)
    return rotation(float(x[2])).T @ v
