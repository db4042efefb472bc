"""Link emulation as a wrapper around a sender: delay, jitter, loss and a bandwidth cap.

An acoustic modem carries 100 bit/s to a few kbit/s and sound travels about 1500 m/s, so a
1 km link adds about 0.67 s each way. The wrapper sits between a node and its Zenoh
publisher, so a fault test runs every real part; frames it drops are counted, never hidden.
"""

from __future__ import annotations

import heapq
import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["PRESETS", "EmulatedSender", "LinkProfile", "parse_link"]


@dataclass(frozen=True)
class LinkProfile:
    """One direction of a link. delay_s: one-way latency; bandwidth_bps: 0 = unlimited."""

    name: str = "ideal"
    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    bandwidth_bps: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"link loss must be in [0, 1), got {self.loss}")
        if self.delay_s < 0 or self.jitter_s < 0 or self.bandwidth_bps < 0:
            raise ValueError("link delay, jitter and bandwidth must be >= 0")

    def with_loss(self, loss: float) -> LinkProfile:
        return LinkProfile(self.name, self.delay_s, self.jitter_s, loss, self.bandwidth_bps)

    @property
    def ideal(self) -> bool:
        return not (self.delay_s or self.jitter_s or self.bandwidth_bps)

    def round_trip_s(self, up_bytes: int = 45 + 47, down_bytes: int = 41 + 3 * 20) -> float:
        """Worst one-request round trip: both delays and jitters, and the transmissions of a
        state behind one queued status frame, and of an answer of up to 20 samples."""
        tx = (up_bytes + down_bytes) * 8 / self.bandwidth_bps if self.bandwidth_bps else 0.0
        return 2 * (self.delay_s + self.jitter_s) + tx

    def lead_ms(self, step_ms: int, period_ms: int, solve_s: float = 0.05) -> int:
        """How long before it is needed the vehicle must ask (:func:`lead_for`), so that the
        answer is in the buffer in time."""
        return lead_for((self.round_trip_s() + solve_s) * 1000, step_ms, period_ms)


def lead_for(need_ms: float, step_ms: int, period_ms: int) -> int:
    """The lead for a round trip of ``need_ms``: whole plant substeps (``step_ms``) up to one
    sample, whole samples (``period_ms``) beyond.

    Rule: a lead longer than one sample is whole samples, so that it can be tracked
    (docs/theory.md §4.6): over an untracked lead that long the open-loop bound certifies no
    interval, so the controller makes no promise and eq. 24 has nothing to check (measured:
    the acoustic-400 demo on a 4.6 s lead, 0 checks). Rounding up costs less than a sample."""
    lead = step_ms * max(1, math.ceil(need_ms / step_ms - 1e-9))
    if lead > period_ms:
        lead = period_ms * math.ceil(lead / period_ms - 1e-9)
    return lead


# The longest lead a controller plans over, in sample periods: the vehicle refuses to ask with
# a longer one (bus.cli.check_lead) and the controller refuses a state that names one
# (controller.node.plausible), so the two never disagree about it.
MAX_LEAD_PERIODS = 10


PRESETS: dict[str, LinkProfile] = {
    "ideal": LinkProfile("ideal"),
    # 1 km at 1500 m/s, a 400 bit/s modem (e.g. a low-rate FSK acoustic link)
    "acoustic-400": LinkProfile("acoustic-400", delay_s=1000 / 1500, jitter_s=0.05,
                                bandwidth_bps=400),
    # 100 bit/s, 2 km: the thinnest modems
    "acoustic-100": LinkProfile("acoustic-100", delay_s=2000 / 1500, jitter_s=0.1,
                                bandwidth_bps=100),
    # a few kbit/s short range
    "acoustic-5k": LinkProfile("acoustic-5k", delay_s=300 / 1500, jitter_s=0.02,
                               bandwidth_bps=5000),
}


def parse_link(name: str | None, loss: float = 0.0) -> LinkProfile:
    if name is None:
        return PRESETS["ideal"].with_loss(loss)
    if name not in PRESETS:
        raise ValueError(f"unknown link preset {name!r} (known: {', '.join(PRESETS)})")
    return PRESETS[name].with_loss(loss or PRESETS[name].loss)


class EmulatedSender:
    """Calls ``deliver(frame)`` after the profile's delay; drops with probability ``loss``.

    Rule: frames leave in order of their delivery time; with a bandwidth cap each frame
    occupies the link for len * 8 / bps seconds and queues behind the previous one.
    """

    def __init__(self, deliver: Callable[[bytes], None], profile: LinkProfile, seed: int = 0,
                 clock: Callable[[], float] = time.monotonic, time_scale: float = 1.0) -> None:
        """``time_scale``: wall seconds per link second (a time-scaled real-time run scales
        its link with it, so delays and transmission times keep their share of a sample)."""
        self.deliver = deliver
        self.profile = profile
        self.time_scale = time_scale
        self.sent = 0
        self.dropped = 0
        self._rng = random.Random(seed)
        self._clock = clock
        self._busy_until = 0.0
        self._heap: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._cv = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        if profile.delay_s or profile.jitter_s or profile.bandwidth_bps:
            self._thread = threading.Thread(target=self._run, name="link", daemon=True)
            self._thread.start()

    def send(self, frame: bytes) -> None:
        self.sent += 1
        if self.profile.loss and self._rng.random() < self.profile.loss:
            self.dropped += 1
            return
        if self._thread is None:
            self.deliver(frame)
            return
        now = self._clock()
        start = max(now, self._busy_until)
        bps = self.profile.bandwidth_bps
        tx = len(frame) * 8 / bps * self.time_scale if bps else 0.0
        self._busy_until = start + tx
        jitter = self._rng.uniform(0, self.profile.jitter_s) if self.profile.jitter_s else 0.0
        at = start + tx + (self.profile.delay_s + jitter) * self.time_scale
        with self._cv:
            heapq.heappush(self._heap, (at, self._seq, frame))
            self._seq += 1
            self._cv.notify()

    def _run(self) -> None:
        with self._cv:
            while not self._closed:
                if not self._heap:
                    self._cv.wait()
                    continue
                at, _, frame = self._heap[0]
                wait = at - self._clock()
                if wait > 0:
                    self._cv.wait(wait)
                    continue
                heapq.heappop(self._heap)
                self._cv.release()
                try:
                    self.deliver(frame)
                finally:
                    self._cv.acquire()

    def close(self, flush_s: float = 0.0) -> None:
        """Stop; frames still in flight after ``flush_s`` seconds are lost (as at sea)."""
        deadline = self._clock() + flush_s
        with self._cv:
            while self._heap and self._clock() < deadline:
                self._cv.wait(0.01)
            self.dropped += len(self._heap)  # never delivered: counted, like any loss
            self._heap.clear()
            self._closed = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
