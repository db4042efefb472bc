"""Arrays in a JSON report, exact and small: little-endian bytes in base64 (a float64 is 8
bytes, where a JSON list holds ~20 characters and a Python list ~32 bytes of memory per value,
NaN included). The certificate's checks across processes carry thousands per vehicle."""

from __future__ import annotations

import base64

import numpy as np

__all__ = ["pack", "unpack"]


def pack(a: np.ndarray, dtype: str = "<f8") -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def unpack(text: str, dtype: str = "<f8") -> np.ndarray:
    return np.frombuffer(base64.b64decode(text, validate=True), dtype=dtype).copy()
