"""The perturbed plant of eq. 6 and the vehicle's own input limits."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from stmpc.model.kinematics import step_exact
from stmpc.model.kinematics import rotation
from stmpc.model.lag import lag_step, world_lag_step
from stmpc.model.scenario import Limits, Scenario
from stmpc.vehicle_sim.disturbance import current_sequence, disturbance_sequence

__all__ = ["Plant", "enforce_limits", "saturated_microsteps"]


def enforce_limits(u: np.ndarray, limits: Limits) -> np.ndarray:
    """The input the thrusters actually produce: clipped to the box, then scaled into the ball.

    Rule: whatever a trajectory says, |mu| <= mu_bar, |nu| <= nu_bar, |omega| <= omega_bar and
    ||u|| <= u_bar hold for the applied input. Non-finite components become zero.
    """
    v = np.nan_to_num(np.asarray(u, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
    v = np.clip(v, -limits.box, limits.box)
    n = float(np.linalg.norm(v))
    if n > limits.input_norm_max:
        v = v * (limits.input_norm_max / n)
    return v


class Plant:
    """x_dot = R(heading) nu + alpha, integrated exactly substep by substep.

    ``kinematic`` (the scenario's ``[vehicle]``): nu = u, the seed's eq. 6. ``lag``: nu
    follows u as a first-order lag per body axis (model.lag); ``nu`` is then a state, the
    body-frame velocity relative to the water. ``bluerov2-heavy``: Fossen's 3-DOF model with
    four vectored thrusters and the inner velocity loop (vehicle_sim.dynamics), whose
    saturated micro-steps are counted (``saturated_microsteps``). A ``lag`` vehicle with
    ``velocity_frame = "world"`` holds its world-frame planar velocity instead
    (model.lag.world_lag_step): ``substep(c)`` then takes the world-frame command
    ``(c_x, c_y, yaw rate)``, limited as the body command it is at the substep's heading.

    The clock is (k, j): sample k, substep j of ``disturbance.substeps``; ``substep(u)``
    applies u over one substep, ``step(u)`` over the rest of the sample.
    """

    def __init__(self, scenario: Scenario, seed: int) -> None:
        self.scenario = scenario
        self.x = np.array(scenario.run.initial_state, dtype=float)
        self.k = 0
        self.j = 0
        self._alpha = disturbance_sequence(scenario, seed)
        self._current = current_sequence(scenario, seed)
        self.substeps = scenario.disturbance.substeps
        self.h_s = scenario.dt / self.substeps
        # optional: alpha chosen per substep from the current c (tests' PlanAdversary)
        self.adversary: Callable[[np.ndarray], np.ndarray] | None = None
        self.last_alpha = np.zeros(3)
        self.lagged = scenario.vehicle.lagged
        self._tau = scenario.vehicle.tau
        self.nu = np.zeros(3)  # body-frame velocity (the vehicle starts at rest)
        self.world = scenario.vehicle.world
        self.v_world = np.zeros(3)  # world-frame loop: (v_x, v_y, yaw rate), relative to water
        self.last_applied = np.zeros(3)  # its last command as the loop got it
        # bluerov2-heavy: Fossen's model with its thrusters and inner velocity loop
        # (vehicle_sim.dynamics); the plant's pose and velocity are the simulator's
        self._rov = None
        if scenario.vehicle.model == "bluerov2-heavy":
            from stmpc.model.bluerov2 import BlueROV2Params
            from stmpc.vehicle_sim.dynamics import BlueROV2Sim

            self._rov = BlueROV2Sim(self.x[None, :], params=BlueROV2Params(
                lag_time_constant_s=scenario.vehicle.lag_s))

    def substep(self, u: np.ndarray) -> np.ndarray:
        i = self.k * self.substeps + self.j
        if i >= len(self._alpha):
            samples = self.scenario.run.samples
            raise RuntimeError(f"plant stepped past the run's {samples} samples")
        alpha = self._alpha[i] if self.adversary is None else self.adversary(self._current[i])
        self.last_alpha = np.asarray(alpha, dtype=float)
        if self.world:
            return self._world_substep(u)
        applied = enforce_limits(u, self.scenario.limits)
        if self._rov is not None:
            self.x = self._rov.step(applied[None, :], self.h_s,
                                    alpha_world=self.last_alpha[None, :])[0].copy()
            self.nu = self._rov.nu_r[0].copy()
        elif self.lagged:
            self.x, self.nu = lag_step(self.x, self.nu, applied, self.h_s, self.last_alpha,
                                       self._tau)
        else:
            self.x = step_exact(self.x, applied, self.h_s, self.last_alpha)
            self.nu = applied
        self.j += 1
        if self.j == self.substeps:
            self.j = 0
            self.k += 1
        return self.x.copy()

    def world_applied(self, c: np.ndarray) -> np.ndarray:
        """The world-frame command as the loop gets it: within the limits as a body command
        at the present heading (its planar norm and yaw rate are the body command's)."""
        r = rotation(float(self.x[2]))
        c = np.asarray(c, dtype=float)
        body = enforce_limits(np.array([*(r[:2, :2].T @ c[:2]), c[2]]), self.scenario.limits)
        return np.array([*(r[:2, :2] @ body[:2]), body[2]])

    def _world_substep(self, c: np.ndarray) -> np.ndarray:
        applied = self.world_applied(c)
        self.last_applied = applied
        self.x, self.v_world = world_lag_step(self.x, self.v_world, applied, self.h_s,
                                              self.last_alpha, self._tau)
        r = rotation(float(self.x[2]))
        self.nu = np.array([*(r[:2, :2].T @ self.v_world[:2]), self.v_world[2]])
        self.j += 1
        if self.j == self.substeps:
            self.j = 0
            self.k += 1
        return self.x.copy()

    def step(self, u: np.ndarray) -> np.ndarray:
        self.substep(u)
        while self.j:
            self.substep(u)
        return self.x.copy()


def saturated_microsteps(plant: Plant) -> int:
    """Integration micro-steps in which a thruster of a bluerov2-heavy plant saturated (the
    inner loop is then not the lag the certificate assumes); 0 for the other models."""
    rov = plant._rov
    return 0 if rov is None else int(np.sum(rov.saturated_microsteps))
