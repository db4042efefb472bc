"""Start a bridge as a child of `stmpc demo` and wait until it follows the bus.

A bridge prints JSON lines on stdout (stmpc.bridges.cli): ``{"listening": ...}``, then
``{"ready": true}``, and its summary last. A thread reads them as they come (select on a
buffered text pipe can miss a second line already read into the buffer), so the demo can
wait for the ready line with a timeout while watching the other children, and take the
summary at the end.
"""

from __future__ import annotations

import json
import queue
import subprocess
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["BridgeFailed", "BridgeLines"]


class BridgeFailed(RuntimeError):
    """The bridge exited, or was not ready in time (``code`` -1)."""

    def __init__(self, code: int, why: str) -> None:
        super().__init__(why)
        self.code = code


class BridgeLines:
    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[dict[str, Any]] = []
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._eof = threading.Event()
        threading.Thread(target=self._read, daemon=True, name="bridge-stdout").start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                obj = json.loads(line)
            except ValueError:
                continue
            if isinstance(obj, dict):
                self.lines.append(obj)
                self._queue.put(obj)
        self._eof.set()
        self._queue.put(None)

    def wait_ready(self, timeout_s: float, on_line: Callable[[dict[str, Any]], None],
                   alive: Callable[[], bool]) -> None:
        """Block until ``{"ready": true}``; ``on_line`` gets every line before it. Raises
        BridgeFailed if the bridge ends first, ``alive()`` turns False, or the time is up."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BridgeFailed(-1, f"(not ready within {timeout_s} s)")
            try:
                obj = self._queue.get(timeout=min(left, 0.2))
            except queue.Empty:
                if not alive():
                    raise BridgeFailed(-1, "(another process ended while it waited)") from None
                continue
            if obj is None:
                raise BridgeFailed(self.proc.wait(), "(exited before it was ready)")
            if obj.get("ready"):
                return
            on_line(obj)

    def summary(self, timeout_s: float) -> dict[str, Any]:
        """The last line, once the bridge has exited (it is killed after ``timeout_s``)."""
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise BridgeFailed(-9, f"(did not finish within {timeout_s} s)") from None
        if code != 0:
            raise BridgeFailed(code, "")
        self._eof.wait(5.0)  # the reader has taken the last line (the summary)
        return self.lines[-1] if self.lines else {}
