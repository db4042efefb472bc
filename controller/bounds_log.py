"""A fleet member's bounds, streamed as it answers (``controller --fleet --bounds-log PATH``).

A member reports every Controller's bounds at the end of its run (``Controller.bound_record``),
so a member that is killed or frozen takes them with it, and its plans, the ones a failover
puts most at risk, would go unchecked. With a bounds log the member appends, before it
publishes each answer, one JSON line: the vehicle, the bound of that plan and of its lead
(``Controller.answer_bound_record``), and the vehicle's eq. 24 figures at this member so far.
Whoever checks the run (``stmpc bench fleet``) reads the lines back with :func:`read_bounds_log`.

Rule: a line is written and flushed before the plan it is about goes out: a plan the vehicle
ran has its bound on disk, whenever the member dies after. A line cut short by the kill is
skipped and counted. What the log holds is not secret (bounds and counts, no key).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any


class BoundsLog:
    """Append-only, one line per answer; safe to call from the member's worker threads."""

    def __init__(self, path: str | Path) -> None:
        self._file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed by close()
        self._lock = threading.Lock()

    def write(self, vehicle_id: str, bound: dict[str, Any], eq24: list[int]) -> bool:
        """Append one line; False once closed (the member is shutting down: the caller then
        does not send the plan, which would go out with no bound on disk)."""
        line = json.dumps({"vehicle": vehicle_id, "bound": bound, "eq24": list(eq24)},
                          separators=(",", ":"))
        with self._lock:
            if self._file.closed:
                return False
            self._file.write(line + "\n")
            self._file.flush()  # in the OS before the plan leaves: a SIGKILL keeps it
        return True

    def close(self) -> None:
        with self._lock:
            self._file.close()


def read_bounds_log(path: str | Path) -> dict[str, Any]:
    """``{"bounds": {vehicle: [record, ...]}, "eq24": {vehicle: [v, c, voided, unknown]},
    "cut": lines that did not parse}``: the eq. 24 figures are each vehicle's last line's."""
    bounds: dict[str, list[dict[str, Any]]] = {}
    eq24: dict[str, list[int]] = {}
    cut = 0
    p = Path(path)
    if not p.exists():
        return {"bounds": bounds, "eq24": eq24, "cut": 0}
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
            vid, bound, figs = row["vehicle"], row["bound"], row["eq24"]
        except (ValueError, KeyError, TypeError):
            cut += 1  # the last line of a member killed while writing it
            continue
        bounds.setdefault(vid, []).append(bound)
        eq24[vid] = figs
    return {"bounds": bounds, "eq24": eq24, "cut": cut}
