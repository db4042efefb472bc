"""Disturbance models for eq. 6: alpha(t), world frame, piecewise constant over substeps.

A realisation is a function of (scenario, seed) only, drawn up front, so every trigger policy
run on the same seed meets exactly the same disturbance, whatever it does with the vehicle.
"""

from __future__ import annotations

import numpy as np

from model.scenario import Scenario

__all__ = ["disturbance_sequence"]


def _uniform_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    direction = rng.standard_normal((n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return direction * (radius * rng.random((n, 1)) ** (1.0 / 3.0))


def disturbance_sequence(scenario: Scenario, seed: int, samples: int | None = None) -> np.ndarray:
    """alpha for every substep, shape (samples * substeps, 3).

    ``bounded_random``: uniform in the ball ||alpha|| <= bound (eq. 6 with alpha_bar = bound),
    seeded with ``numpy.random.default_rng(seed)``; ``constant``: ``current_mps`` every substep;
    ``none``: zeros.
    """
    d = scenario.disturbance
    n = (scenario.run.samples if samples is None else samples) * d.substeps
    if d.model == "bounded_random":
        return _uniform_ball(np.random.default_rng(seed), n, d.bound)
    if d.model == "constant":
        return np.tile(np.array(d.current_mps, dtype=float), (n, 1))
    return np.zeros((n, 3))
