"""Content checks on decoded messages that need the receiver's configuration.

Range, type and time-order checks live in the message dataclasses themselves (they hold for
every message, sent or received). What depends on the scenario is here: the input box and norm
bound that the inputs must respect, and the longest trajectory the receiver accepts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from operator import getitem, gt
from typing import Any

import numpy as np

from .errors import InvalidContent, LocalProtocolError
from .messages import MAX_SAMPLES_PER_FRAME, InputTrajectory, Message
from .packing import _check_box, _values, sample_norms

__all__ = ["NORM_TOLERANCE", "ContentLimits", "check_content"]

# Relative slack on the norm check of received inputs. quantize() guarantees the norm with the
# very same arithmetic, so our own frames pass with zero slack; the slack only forgives a peer
# whose float rounding differs from ours in the last bits.
NORM_TOLERANCE = 1e-9
_BOUNDS: dict[tuple[Any, float], list[list[int]]] = {}  # ContentLimits._bound by (box, norm_max)


@dataclass(frozen=True)
class ContentLimits:
    """What a received trajectory must respect.

    box : (3,) floats, [mu_bar_mps, nu_bar_mps, omega_bar_radps], the quantization scale.
    norm_max : float, bound on each sample's 2-norm (m/s and rad/s together, as the paper).
    max_count : int, the longest trajectory accepted, 1..MAX_SAMPLES_PER_FRAME.
    """

    box: tuple[float, float, float]
    norm_max: float
    max_count: int = MAX_SAMPLES_PER_FRAME
    # the box as checked floats, built once, not per received frame (no part of eq or repr)
    _box_array: np.ndarray = field(init=False, repr=False, compare=False)
    # bound[c0][c1]: the largest |c2| whose sample passes the norm check, built on first use
    _bound: list[list[int]] | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        box = tuple(float(b) for b in np.asarray(self.box, dtype=np.float64).ravel())
        if len(box) != 3 or not all(math.isfinite(b) and b > 0 for b in box):
            raise LocalProtocolError(
                f"ContentLimits.box: expected 3 positive bounds, got {self.box!r}")
        if not (math.isfinite(self.norm_max) and self.norm_max > 0):
            raise LocalProtocolError(f"ContentLimits.norm_max: expected > 0, got {self.norm_max!r}")
        if not 1 <= self.max_count <= MAX_SAMPLES_PER_FRAME:
            raise LocalProtocolError(
                f"ContentLimits.max_count: expected 1..{MAX_SAMPLES_PER_FRAME}, "
                f"got {self.max_count!r}"
            )
        object.__setattr__(self, "box", box)
        object.__setattr__(self, "norm_max", float(self.norm_max))
        box_array = _check_box(np.array(box, dtype=np.float64))
        box_array.setflags(write=False)
        object.__setattr__(self, "_box_array", box_array)

    @classmethod
    def from_limits(cls, limits: Any, max_count: int = MAX_SAMPLES_PER_FRAME) -> ContentLimits:
        """From a scenario's ``Limits`` (anything with ``.box`` and ``.input_norm_max``)."""
        return cls(tuple(limits.box), float(limits.input_norm_max), max_count)

    def _codes_inside(self, codes: tuple[int, ...]) -> bool:
        """True only if every sample of ``codes`` (ints in [-127, 127]) passes the norm check
        of :func:`check_content`, in its very arithmetic: a table lookup per sample."""
        bound = self._bound or self._build_bound()
        return not any(map(gt, map(abs, codes[2::3]),
                           map(getitem, map(bound.__getitem__, codes[0::3]), codes[1::3])))

    def _build_bound(self) -> list[list[int]]:
        """The table, shared by equal limits (each codec of a process has its own)."""
        key = (self.box, self.norm_max)
        bound = _BOUNDS.get(key)
        if bound is None:
            bound = _BOUNDS[key] = self._bound_table()
            if len(_BOUNDS) > 64:
                del _BOUNDS[next(iter(_BOUNDS))]
        object.__setattr__(self, "_bound", bound)
        return bound

    def _bound_table(self) -> list[list[int]]:
        # Rule: a sample's norm is sqrt((v0*v0 + v1*v1) + v2*v2), as sample_norms sums a row
        # (tests/test_protocol_fast.py checks that), and it grows with |c2| (the value, its
        # square, a float sum and sqrt are all monotone), so a binary search over c2 finds
        # how many codes pass. Codes are symmetric (value(-c) = -value(c)); a list indexed by
        # a negative code wraps to the entry of its magnitude.
        codes = np.repeat(np.arange(128, dtype=np.float64)[:, None], 3, axis=1)
        v = _values(codes, self._box_array)
        sq = v * v
        s01 = sq[:, 0, None] + sq[None, :, 1]
        threshold = self.norm_max * (1 + NORM_TOLERANCE)
        passing = np.zeros((128, 128), dtype=np.int64)  # codes 0..passing-1 pass
        for step in (128, 64, 32, 16, 8, 4, 2, 1):
            trial = passing + step
            norm = np.sqrt(s01 + sq[np.minimum(trial - 1, 127), 2])
            passing = np.where((trial <= 128) & (norm <= threshold), trial, passing)
        if not np.array_equal(_values(-codes, self._box_array), -v):
            passing[:] = 0  # not symmetric: no sample passes here, the full check decides
        wrap = np.r_[0:128, 0, 127:0:-1]  # list index (code mod 256) -> magnitude
        rows = (passing - 1)[:, wrap].tolist()
        return [rows[i] for i in wrap]


def check_content(message: Message, limits: ContentLimits | None) -> None:
    """Raise InvalidContent if a received message breaks the limits (no limits: nothing to do)."""
    if limits is None or not isinstance(message, InputTrajectory):
        return
    if message.count > limits.max_count:
        raise InvalidContent(
            "count", f"{message.count} samples, at most {limits.max_count} accepted")
    if message.count and not limits._codes_inside(message.codes):
        codes = np.array(message.codes, dtype=np.float64).reshape(-1, 3)
        norms = sample_norms(_values(codes, limits._box_array))  # code_values, box checked
        if norms.max() > limits.norm_max * (1 + NORM_TOLERANCE):
            worst = int(np.argmax(norms))
            raise InvalidContent(
                f"codes[{3 * worst}:{3 * worst + 3}]",
                f"sample {worst} has norm {norms[worst]:.6g} > norm_max {limits.norm_max:g}",
            )
