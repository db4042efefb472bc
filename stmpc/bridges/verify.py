"""What a bridge may show: only frames a controller attested; the rest are refused and counted.

Rule: a bridge holds no key that signs. ``--key VERIFY_KEY`` is a controller's public key
(``stmpc keygen --verify-key``), the same file `stmpc record --key` takes, and a signing key
(the fleet key, a derived key, a vehicle's key file) is refused the same way. The decision is the recorder's own
(:class:`logs.verdict.Judge`): a controller attests, on ``stmpc/<v>/attest``, every trajectory
it signed and every state and status it verified (signature, replay window, the scenario's
ranges: :mod:`protocol.attest`), so the vehicle's states are judged as the trajectories are. A
frame is shown once its attestation came (whichever of the two arrives first); a frame not
attested within :data:`HOLD_S` is refused as ``unattested``, the same bytes again as
``replay``, an attestation no public key verifies as ``bad_attestation``, a payload longer than
any attestation as ``too_long`` (never copied).

:class:`FrameGate` applies it, counts refusals per reason, and says when there is news to
report to the operator (the GCS bridge as STATUSTEXT, the Foxglove bridge as a Log message),
at most once per report period, so a flood cannot flood the operator in turn.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any

from stmpc.logs.verdict import Judge, Release, split_refused
from stmpc.protocol.attest import ATTESTATION_LEN

__all__ = ["HOLD_S", "MAX_PAYLOAD_BYTES", "FrameGate", "attestation_gate"]

# the longest payload a bridge looks at: an attestation carrying a 280-byte MAVLink 2 frame
MAX_PAYLOAD_BYTES = ATTESTATION_LEN + 280
# A live view waits less than the recorder (logs.verdict.HOLD_S, 15 s), which keeps the record:
# a frame attested more than this late is stale for the operator, and the refused count
# reaches the operator this soon.
HOLD_S = 5.0


def _is_attestation(key: str) -> bool:
    return key.endswith("/attest")


def attestation_gate(verify_key_path: str, hold_s: float = HOLD_S) -> FrameGate:
    """The gate of a bridge given a verify-key file (``--key``)."""
    from stmpc.protocol.attest import Verifier, load_verify_keys

    return FrameGate(Judge(Verifier(load_verify_keys(verify_key_path)), hold_s=hold_s))


class FrameGate:
    """``offer(key, frame, log_time_ns)``: the frames to show now. ``judge`` None: every
    frame is shown as received (``--unverified``, said in the summary); attestations are
    never shown."""

    def __init__(self, judge: Judge | None) -> None:
        self.judge = judge
        self.shown = 0
        self._own: Counter[str] = Counter()  # refused before the judge (too_long)
        self._reported = 0
        self._wait_ms = [0.0, 0.0]  # receipt -> shown (wall): the longest, the sum

    def offer(self, key: str, frame: bytes, log_time_ns: int) -> list[Release]:
        if self.judge is None:
            if _is_attestation(key):
                return []
            self.shown += 1
            return [Release(key, frame, log_time_ns, None)]
        return self._show(self.judge.offer(key, frame, log_time_ns, None))

    def refuse(self, reason: str) -> None:
        """A frame refused before it reached the judge (a payload over MAX_PAYLOAD_BYTES)."""
        self._own[reason] += 1

    def expired(self, final: bool = False) -> list[Release]:
        """What the judge decided by the clock: frames never attested are refused (counted);
        with ``final``, a status whose attestation carried it is shown."""
        return [] if self.judge is None else self._show(self.judge.expired(final))

    def pending(self) -> bool:
        """A frame waits for its attestation."""
        return self.judge is not None and self.judge.next_due() is not None

    def _show(self, releases: list[Release]) -> list[Release]:
        out = [r for r in releases if split_refused(r.key) is None and
               not _is_attestation(r.key)]
        now_ns = time.time_ns()
        for r in out:
            wait_ms = max(0.0, (now_ns - r.log_time_ns) / 1e6)
            self._wait_ms = [max(self._wait_ms[0], wait_ms), self._wait_ms[1] + wait_ms]
        self.shown += len(out)
        return out

    @property
    def refused(self) -> Counter[str]:
        return self._own + (self.judge.refused if self.judge is not None else Counter())

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    def news(self) -> str | None:
        """A line for the operator if frames were refused since the last one, else None."""
        refused = self.refused
        total = sum(refused.values())
        if total == self._reported:
            return None
        self._reported = total
        reasons = ", ".join(f"{r} {n}" for r, n in refused.most_common())
        return f"refused {total} frames ({reasons})"

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"verified": self.judge is not None, "shown": self.shown,
                               "refused": dict(self.refused)}
        if self.judge is not None and self.shown:  # how long a frame waited for its attestation
            out["attestation_wait_ms"] = {"max": round(self._wait_ms[0], 1),
                                          "mean": round(self._wait_ms[1] / self.shown, 1)}
        return out
