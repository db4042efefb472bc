"""The vehicle tracks its committed plan between triggers (TrajectoryFlags.TRACK).

At the start of sample j of the plan, with e = x - x_hat_j (heading wrapped):

- free part: the plan's (mu, nu) rotated by -e_heading, so the world-frame velocity is the
  plan's whatever the heading error (R(h + e) Rot(-e) = R(h)); it keeps ||u|| and the input
  cost, and the box whenever the rotated pair fits (else the plan's input is used as is);
- paid part: feedback on the remaining error, u_fb = R(heading)^T (-K_t e), its yaw part
  and its planar part each scaled by the largest share in [0, 1] that keeps the sum inside
  the box and the norm (yaw first: it is what keeps the heading error, and so the wrap,
  bounded): it spends only the margin the plan leaves, never more.

The trigger rule bounds the deviation this closed loop can reach (controller.policies.
TubeRule; derivation in docs/theory.md section 4.5). Returns the input and s.

Layer 1 (model): the vehicle applies this law and the controller evaluates the same law to
predict the vehicle over a tracked lead (``rollout_tracked``, docs/theory.md section 4.6).
"""

from __future__ import annotations

import math

import numpy as np

from stmpc.model.feedback import scales
from stmpc.model.kinematics import rotation, state_error, step_exact
from stmpc.model.scenario import Limits

__all__ = ["WorldTrack", "rollout_tracked", "scales", "track_input", "track_world"]
# scales: model.feedback


def track_input(x: np.ndarray, x_hat: np.ndarray, u_plan: np.ndarray, limits: Limits,
                gain: np.ndarray, dt: float) -> tuple[np.ndarray, float, bool]:
    """(u, s_p, rotated): the tracking input held over the sample from x (plan state x_hat).

    The plan's (mu, nu) are rotated by -(e_heading + a_h dt / 2), a_h the yaw feedback: it
    turns the body during the sample, and rotating by its midpoint cancels its first-order
    effect on the sample's displacement (docs/theory.md 4.5)."""
    e = state_error(x, x_hat)
    u = np.asarray(u_plan, dtype=float)
    fb = rotation(float(x[2])).T @ (-np.asarray(gain, dtype=float) * e)
    planar_max = min(limits.surge_max_mps, limits.sway_max_mps)
    rotated = float(np.hypot(u[0], u[1])) <= planar_max + 1e-12
    if not rotated or float(np.linalg.norm(u)) > limits.input_norm_max + 1e-12:
        return u.copy(), 0.0, False  # a rotated pair might leave the box: the plan as it is
    s_p, s_h = scales(u, float(np.hypot(fb[0], fb[1])), abs(float(fb[2])), limits)
    d_w = s_h * fb[2]
    a = -(e[2] + d_w * dt / 2)
    c, si = math.cos(a), math.sin(a)
    out = np.array([c * u[0] - si * u[1], si * u[0] + c * u[1], u[2] + d_w])
    out[:2] += s_p * fb[:2]
    return out, s_p, True


class WorldTrack:
    """A world-frame velocity loop tracking plan sample i (``[vehicle] velocity_frame =
    "world"``, docs/theory.md 4.9). At the sample's start, with e = x - x_hat_i:

    - free part: at substep j the plan's own mean world velocity over that substep,
      ``sinc(w h / 2) R(heading_hat_i + w (j + 1/2) h) (mu, nu)``, w = omega + c_3 the plan's
      heading rate: with no lag and no residual the vehicle then meets the plan's states at
      every substep, and the heading error does not enter the planar motion at all;
    - paid part: world-frame feedback ``-s_p k e_xy`` and yaw feedback ``-s_h k3 e_heading``,
      held over the sample, with the shares of model.feedback.scales (the same margin the body
      law spends: the world command's norm is at most ``v + s_p k ||e_xy||``).

    ``ok`` is False where the plan's planar speed exceeds min(mu_bar, nu_bar) or its input the
    norm: then no heading-free command fits the box for every heading, and the free part is
    sent without feedback (the rules claim nothing there)."""

    def __init__(self, x: np.ndarray, x_hat: np.ndarray, u_plan: np.ndarray, limits: Limits,
                 gain: np.ndarray, h_s: float, current_heading_radps: float = 0.0) -> None:
        e = state_error(x, x_hat)
        u = np.asarray(u_plan, dtype=float)
        g = np.asarray(gain, dtype=float)
        planar_max = min(limits.surge_max_mps, limits.sway_max_mps)
        self.ok = (float(np.hypot(u[0], u[1])) <= planar_max + 1e-12
                   and float(np.linalg.norm(u)) <= limits.input_norm_max + 1e-12)
        fb = -g * e
        if self.ok:
            self.s_p, s_h = scales(u, float(np.hypot(fb[0], fb[1])), abs(float(fb[2])), limits)
        else:
            self.s_p = s_h = 0.0
        self.feedback = np.array([self.s_p * fb[0], self.s_p * fb[1], s_h * fb[2]])
        self.u = u
        self.heading0 = float(x_hat[2])
        self.w = float(u[2]) + current_heading_radps
        self.h_s = h_s
        self.sinc = float(np.sinc(self.w * h_s / 2 / math.pi))

    def command(self, j: int) -> np.ndarray:
        """The world-frame command (c_x, c_y, yaw rate) over substep j of the sample."""
        a = self.heading0 + self.w * (j + 0.5) * self.h_s
        c, s = math.cos(a), math.sin(a)
        p = self.sinc * np.array([c * self.u[0] - s * self.u[1], s * self.u[0] + c * self.u[1]])
        return np.array([*(p + self.feedback[:2]), self.u[2] + self.feedback[2]])

    def body_input(self, heading_rad: float) -> np.ndarray:
        """Substep 0's command as a body-frame input at ``heading_rad`` (for the record)."""
        c = self.command(0)
        r = rotation(heading_rad)
        return np.array([*(r[:2, :2].T @ c[:2]), c[2]])


def track_world(x: np.ndarray, x_hat: np.ndarray, u_plan: np.ndarray, limits: Limits,
                gain: np.ndarray, h_s: float, current_heading_radps: float = 0.0
                ) -> WorldTrack:
    """The world-frame tracking law of :class:`WorldTrack` for one plan sample."""
    return WorldTrack(x, x_hat, u_plan, limits, gain, h_s, current_heading_radps)


def rollout_tracked(x0: np.ndarray, plan_states: np.ndarray, plan_inputs: np.ndarray,
                    limits: Limits, gain: np.ndarray, dt: float,
                    current: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(states, inputs) of a vehicle tracking a plan from x0 with no residual disturbance:
    sample j applies ``track_input(x_j, plan_states[j], plan_inputs[j])``, held over the
    sample, integrated exactly under the constant current; states (len(plan_inputs) + 1, 3)
    at the sample instants, inputs (len(plan_inputs), 3). What the vehicle is predicted to
    do over a tracked lead; that prediction is then the reference it tracks (theory 4.6)."""
    c = np.zeros(3) if current is None else np.asarray(current, dtype=float)
    states = np.empty((len(plan_inputs) + 1, 3))
    inputs = np.empty((len(plan_inputs), 3))
    states[0] = x0
    for j, u_plan in enumerate(plan_inputs):
        inputs[j], _, _ = track_input(states[j], plan_states[j], u_plan, limits, gain, dt)
        states[j + 1] = step_exact(states[j], inputs[j], dt, c)
    return states, inputs
