"""When the recorder ends (logs.recorder._wait): on the vehicle's end of run, never on a
stranger's token or traffic. Driven through its inbox, as the Zenoh callbacks drive it."""

from __future__ import annotations

import queue
import threading
import time

from stmpc.logs.recorder import _wait


def _inbox(*events: tuple[str, bool]) -> queue.Queue[tuple[str, bool]]:
    q: queue.Queue[tuple[str, bool]] = queue.Queue()
    for e in events:
        q.put(e)
    return q


def test_the_end_status_ends_it_whatever_tokens_say() -> None:
    # the vehicle's token stays (a stranger holds one on its key), the controller's went
    inbox = _inbox(("vehicle", True), ("controller", True), ("controller", False),
                   ("end", True), ("vehicle", True))
    ready = threading.Event()
    assert _wait(inbox, 2.0, ready, lambda: 0.0, quiet_s=0.2) is False
    assert ready.is_set()


def test_a_strangers_ended_token_alone_ends_nothing() -> None:
    inbox = _inbox(("vehicle", True), ("ended", True), ("stop", True))
    assert _wait(inbox, 2.0, threading.Event(), lambda: 0.0, quiet_s=0.2) is True  # stopped


def test_the_drain_is_bounded_even_if_frames_keep_counting() -> None:
    inbox = _inbox(("vehicle", True), ("end", True))
    # the last counted frame is always "now": only drain_max_s ends the drain
    assert _wait(inbox, 2.0, threading.Event(), time.monotonic, quiet_s=0.2,
                 drain_max_s=0.0) is False


class _LateEnd(queue.Queue):
    """An inbox whose END status comes only once the recorder waits on an empty inbox: the
    status (or its attestation) trailing the vehicle's tokens."""

    def __init__(self, *events: tuple[str, bool]) -> None:
        super().__init__()
        for e in events:
            self.put(e)
        self.end_taken = False

    def get(self, block: bool = True, timeout: float | None = None) -> tuple[str, bool]:
        if self.empty() and not self.end_taken:
            self.end_taken = True
            return ("end", True)
        return super().get(block, timeout)


def test_an_end_status_trailing_the_ended_token_is_waited_for() -> None:
    # the vehicle said it ended, then left; no controller; the last counted frame is long
    # past the quiet window: the recorder still waits (up to drain_max_s) for the END
    inbox = _LateEnd(("vehicle", True), ("ended", True), ("vehicle", False))
    assert _wait(inbox, 2.0, threading.Event(), lambda: 0.0, quiet_s=0.0,
                 drain_max_s=30.0) is False
    assert inbox.end_taken


def test_without_the_ended_token_the_quiet_window_ends_it() -> None:
    # a vehicle that vanished without saying it ended (frozen, cut off) and no controller
    # waiting for it: the quiet window, not the drain's bound, ends the recording
    inbox = _LateEnd(("vehicle", True), ("vehicle", False))
    assert _wait(inbox, 0.0, threading.Event(), lambda: 0.0, quiet_s=0.0, grace_s=0.0,
                 drain_max_s=30.0) is False
    assert not inbox.end_taken
