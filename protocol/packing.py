"""Quantization of input trajectories to int8 codes against the vehicle's known bounds.

Scale: ``code_i = round(u_i / box_i * 127)``, clipped to [-127, 127]; ``value_i = code_i *
box_i / 127``. The box is [mu_bar, nu_bar, omega_bar] (m/s, m/s, rad/s, body frame), and the
vehicle and the controller load it from the same scenario, so it is never sent.

Guarantees of :func:`quantize` (tested in tests/test_protocol_packing.py):

1. Every dequantized sample lies in the box and has ``||value|| <= norm_max`` (2-norm over the
   three components, as the paper's ||u|| <= u_bar), computed exactly as :func:`dequantize`
   computes it.
2. For an input inside the box and the norm ball, ``|u_i - value_i| <= box_i / 254`` for every
   component that plain rounding left alone. When rounding pushes a sample's norm over
   ``norm_max``, its codes are stepped one code toward zero until it is inside: first the
   components that were rounded *away from zero* (largest value first; one step leaves such a
   value no farther from zero than the input's, so after at most 3 steps the norm is at most the
   input's), then, only if float rounding still leaves it a hair outside, a component not yet
   stepped. So each component is stepped at most once and a stepped component's error is at
   most ``box_i / 127``.
3. An input outside the box is clipped to it; an input outside the norm ball (a solver's
   tolerance) is then pulled in by further one-code steps of the largest component. The bounds
   in 2 do not apply to such inputs, but guarantee 1 still does.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from .errors import LocalProtocolError
from .messages import _INT8S, CODE_MAX, MAX_SAMPLES_PER_FRAME

__all__ = ["code_values", "dequantize", "quantize", "quantize_values", "sample_norms"]


def _check_box(box: np.ndarray) -> np.ndarray:
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (3,) or not (np.isfinite(b).all() and (b > 0).all()):
        raise LocalProtocolError(f"box must be 3 positive finite bounds, got {box!r}")
    return b


def _values(codes: np.ndarray, box: np.ndarray) -> np.ndarray:
    """:func:`code_values` of int codes for a checked box (no checks, the same arithmetic:
    np.minimum(np.maximum(.)) is np.clip's definition, the float product the same)."""
    return np.minimum(np.maximum(codes * (box / CODE_MAX), -box), box)


# Per box, tables of what _values and its square give for each code: a code's entry for
# component j is at code + _OFFSETS[j]. Looking a code up gives the very float _values computes.
_OFFSETS = np.array([128, 384, 640])
_Tables = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
_TABLES: dict[bytes, _Tables] = {}


def _tables(box: Any) -> _Tables | None:
    """(box, box / 127, values, squares, -|values|) of a box; None where ``_check_box``
    refuses it, or box / 127 underflows to 0: the general code runs then (and raises)."""
    try:
        b = np.asarray(box, dtype=np.float64)
    except Exception:  # noqa: BLE001 - _check_box says what is wrong
        return None
    if b.shape != (3,):
        return None
    key = b.tobytes()
    tables = _TABLES.get(key)
    if tables is None:
        scale = b / CODE_MAX
        if not (np.isfinite(b).all() and (b > 0).all() and (scale > 0).all()):
            return None
        v = _values(np.repeat(np.arange(-128.0, 128.0)[:, None], 3, axis=1), b).T.ravel()
        tables = (b.copy(), scale, v, v * v, -np.abs(v))
        for t in tables:
            t.setflags(write=False)
        if len(_TABLES) >= 64:
            _TABLES.clear()
        _TABLES[key] = tables
    return tables


def code_values(codes: np.ndarray, box: np.ndarray) -> np.ndarray:
    """ndarray, same shape as ``codes`` (..., 3): ``code * box / 127``.

    The one definition of a code's value, used by quantize's norm check, by dequantize and by
    the decoder's checks. Rule: the result is clipped to the box, because ``127 * (box / 127)``
    can exceed ``box`` by one ulp; the clip moves nothing else.
    """
    return _values(np.asarray(codes, dtype=np.float64), _check_box(box))


def sample_norms(values: np.ndarray) -> np.ndarray:
    """ndarray, shape (n,): the 2-norm of each row. One function, so that quantize's check,
    the decoder's check and the tests all round the same way."""
    v = np.asarray(values, dtype=np.float64)
    norms: np.ndarray = np.sqrt(np.sum(v * v, axis=1))
    return norms


def quantize(inputs: np.ndarray, box: np.ndarray, norm_max: float) -> tuple[int, ...]:
    """Quantize an input trajectory to int8 codes.

    Parameters
    ----------
    inputs : ndarray, shape (n, 3)
        Body-frame inputs [mu_mps, nu_mps, omega_radps] per sample.
    box : ndarray, shape (3,)
        Per-component bounds [mu_bar, nu_bar, omega_bar], all > 0.
    norm_max : float
        Bound on each sample's 2-norm, > 0.

    Returns
    -------
    tuple of int, length 3n, sample-major [mu0, nu0, om0, mu1, ...], each in [-127, 127].

    Raises
    ------
    LocalProtocolError
        Non-finite inputs, a wrong shape, or bad bounds.
    """
    return quantize_values(inputs, box, norm_max)[0]


def quantize_values(inputs: np.ndarray, box: np.ndarray, norm_max: float
                    ) -> tuple[tuple[int, ...], np.ndarray]:
    """(:func:`quantize`, its :func:`dequantize`): the codes and the values they stand for,
    shape (n, 3), without turning the codes back into an array. Same arguments and errors."""
    u = np.asarray(inputs, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 3:
        raise LocalProtocolError(f"inputs must have shape (n, 3), got {u.shape}")
    if not np.isfinite(u).all():
        raise LocalProtocolError("inputs contain a non-finite value")
    if not (np.isfinite(norm_max) and norm_max > 0):
        raise LocalProtocolError(f"norm_max must be positive and finite, got {norm_max!r}")
    tables = _tables(box)
    if tables is not None:
        _, scale, v, sq, _ = tables
        exact = u / scale
        r = np.rint(exact)
        np.minimum(np.maximum(r, -CODE_MAX, out=r), CODE_MAX, out=r)  # np.clip, no NaN here
        codes = r.astype(np.int64)
        idx = codes + _OFFSETS
        s = sq.take(idx)
        over = (np.sqrt((s[:, 0] + s[:, 1]) + s[:, 2]) > norm_max).nonzero()[0]  # as
        if over.size:  # sample_norms sums a row (tests/test_protocol_fast.py checks that)
            codes[over] = _pull_inside(codes[over], exact[over], tables, norm_max)
            idx = codes + _OFFSETS
        return tuple(codes.ravel().tolist()), v.take(idx)
    b = _check_box(box)
    exact = u / (b / CODE_MAX)
    codes = np.clip(np.rint(exact), -CODE_MAX, CODE_MAX).astype(np.int64)
    values = _values(codes, b)
    over = np.flatnonzero(sample_norms(values) > norm_max)
    if over.size:
        codes[over] = _pull_inside_box(codes[over], exact[over], b, norm_max)
        values[over] = _values(codes[over], b)
    return tuple(codes.ravel().tolist()), values  # Python ints, as int(c) of each gave


_STEPS = np.arange(4)[None, :, None]  # 0..3 one-code steps, broadcast over (rows, steps, 3)


def _pull_inside(codes: np.ndarray, exact: np.ndarray, tables: _Tables, norm_max: float
                 ) -> np.ndarray:
    """Step codes toward zero until each sample's norm is <= norm_max (guarantees 2, 3).

    Rows are the samples over the norm. Each row still over the norm moves, one step at a
    time, one code of its largest-magnitude candidate one LSB toward zero, preferring a
    component rounded away from zero and not yet stepped, then any nonzero one not yet
    stepped, then any nonzero one (ties go to the first component).

    The first two tiers never see a magnitude change (a component leaves them when it is
    stepped), so their order is fixed up front: rounded-outward components by magnitude,
    then the other nonzero ones by magnitude (a stable sort keeps ties on the first
    component). All of a row's up to 3 such steps are tried at once and the first that
    lands inside is kept; the rare row still outside after them (an input outside the norm
    ball) goes on one step at a time in :func:`_pull_rest`.

    Values and their squares are looked up in the box's :func:`_tables`.
    """
    b, _, _, sq, negmag = tables
    c = codes  # a copy already (codes[over])
    # the tiers as two keys: (zero, not rounded outward) is (0, 0), (0, 1), (1, 1) for tiers
    # 0, 1, 2 (a zero code is never rounded outward); then by magnitude, then by component
    keys = (negmag.take(c + _OFFSETS), np.abs(c) <= np.abs(exact), c == 0)
    order = np.lexsort(keys)
    # Most rows (99 % of plans on the norm bound, all their rows) are inside after their
    # first step; the rows are over the norm, so that step is the one the trials below pick.
    rows, first = np.arange(len(c)), order[:, 0]
    one = c.copy()
    one[rows, first] -= np.sign(c[rows, first])
    s = sq.take(one + _OFFSETS)
    if (np.sqrt((s[:, 0] + s[:, 1]) + s[:, 2]) <= norm_max).all():
        return one
    rank = order.argsort(axis=1)  # each component's place in the step order
    # a zero component has sign 0: stepping it changes nothing, so no tier test is needed
    trials = c[:, None, :] - np.sign(c)[:, None, :] * (rank[:, None, :] < _STEPS)
    s = sq.take(trials + _OFFSETS)
    inside = np.sqrt((s[..., 0] + s[..., 1]) + s[..., 2]) <= norm_max  # (rows, 0..3 steps)
    out = trials[rows, inside.argmax(axis=1)]
    if not inside[:, -1].all():
        rest = np.flatnonzero(~inside[:, -1])
        out[rest] = _pull_rest(trials[rest, -1], b, norm_max)
    return out


def _pull_inside_box(codes: np.ndarray, exact: np.ndarray, box: np.ndarray, norm_max: float
                     ) -> np.ndarray:
    """:func:`_pull_inside` computing the values, for a box without tables."""
    c = codes.copy()
    outward = np.abs(c) > np.abs(exact)  # rounded away from zero
    tier = np.where(outward, 0, np.where(c != 0, 1, 2))
    order = np.lexsort((-np.abs(_values(c, box)), tier))
    rank = np.argsort(order, axis=1)  # each component's place in its row's step order
    eligible = tier < 2
    trials = c[:, None, :] - np.sign(c)[:, None, :] * (
        (rank[:, None, :] < _STEPS) & eligible[:, None, :])  # (rows, 0..3 steps, 3)
    m = len(c)
    inside = ~(sample_norms(_values(trials.reshape(-1, 3), box)).reshape(m, 4) > norm_max)
    rows = np.arange(m)
    out = trials[rows, np.argmax(inside, axis=1)]
    rest = np.flatnonzero(~inside[:, -1])
    if rest.size:
        out[rest] = _pull_rest(trials[rest, -1], box, norm_max)
    return out


def _pull_rest(codes: np.ndarray, box: np.ndarray, norm_max: float) -> np.ndarray:
    """Rows whose every nonzero component has been stepped once and that are still over the
    norm: step the largest-magnitude nonzero component (the first of equals) one code toward
    zero until inside."""
    c = codes.copy()
    rows = np.arange(len(c))
    while True:
        active = sample_norms(_values(c, box)) > norm_max
        if not active.any():
            return c
        magnitude = np.where(c != 0, np.abs(_values(c, box)), -1.0)
        i = np.argmax(magnitude, axis=1)
        r = rows[active]
        c[r, i[active]] -= np.sign(c[r, i[active]])


def dequantize(codes: tuple[int, ...], box: np.ndarray) -> np.ndarray:
    """Values of int8 codes: ndarray, shape (len(codes) // 3, 3), ``code * box / 127``.

    Raises LocalProtocolError if the length is not a multiple of 3 or a code is outside
    [-127, 127].
    """
    n, rest = divmod(len(codes), 3) if type(codes) is tuple else (0, 1)
    if not rest and n <= MAX_SAMPLES_PER_FRAME:  # a frame's codes: look their values up
        try:
            raw = _INT8S[n].pack(*codes)
        except struct.error:
            raw = b"\x80"  # the general code below says what is wrong
        tables = _tables(box) if b"\x80" not in raw else None
        if tables is not None:
            return tables[2].take(np.frombuffer(raw, np.int8).reshape(-1, 3) + _OFFSETS)
    c = np.asarray(codes, dtype=np.int64)
    if c.ndim != 1 or c.size % 3:
        raise LocalProtocolError(f"codes must be a flat sequence of 3n ints, got {c.shape}")
    if c.size and (c.max() > CODE_MAX or c.min() < -CODE_MAX):
        raise LocalProtocolError("codes must be in [-127, 127]")
    return _values(c.reshape(-1, 3).astype(np.float64), _check_box(box))
