"""The trajectory buffer: inputs by absolute time, applied open loop (eq. 10). The vehicle
holds one; the controller holds its model of it (every plan it sent, loaded in turn) to
predict a lead as the vehicle will run it. Layer 1 (model)."""

from __future__ import annotations

import numpy as np

__all__ = ["TrajectoryBuffer"]


class TrajectoryBuffer:
    """Piecewise-constant inputs on the sample grid, keyed by absolute time in milliseconds.

    Rule: the buffer is never extended past the last received sample; asking for a time it
    does not cover returns ``None`` (the caller's failsafe acts), never the last input again.
    Rule: a newer trajectory replaces the buffer from its own start time on; samples before it
    are kept, so a trajectory that starts one sample ahead (delay compensation) leaves the
    current sample's input in force.
    """

    def __init__(self, period_ms: int) -> None:
        self.period_ms = period_ms
        self._start_ms = 0
        self._inputs = np.zeros((0, 3))

    @property
    def start_ms(self) -> int:
        """First time covered; meaningless when empty (then end_ms == start_ms)."""
        return self._start_ms if len(self._inputs) else self.end_ms

    @property
    def end_ms(self) -> int:
        """First time not covered (exclusive end)."""
        return self._start_ms + len(self._inputs) * self.period_ms

    def clear(self) -> None:
        self._start_ms = 0
        self._inputs = np.zeros((0, 3))

    def load(self, start_ms: int, inputs: np.ndarray) -> None:
        inputs = np.asarray(inputs, dtype=float).reshape(-1, 3)
        if len(self._inputs) and self._start_ms < start_ms <= self.end_ms:
            keep = (start_ms - self._start_ms) // self.period_ms
            self._inputs = np.vstack([self._inputs[:keep], inputs])
        else:
            self._start_ms = start_ms
            self._inputs = inputs.copy()

    def input_at(self, t_ms: int) -> np.ndarray | None:
        if t_ms < self._start_ms or t_ms >= self.end_ms:
            return None
        return self._inputs[(t_ms - self._start_ms) // self.period_ms].copy()
