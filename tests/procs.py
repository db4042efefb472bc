"""Functions for tests that start real processes and real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import queue
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from stmpc.bus.transport import Keys, TransportOptions, zenoh_config
from stmpc.protocol import Codec, derive_key, generate_key
from stmpc.protocol.attest import write_verify_key
from stmpc.protocol.keys import DOWNLINK, UPLINK
from stmpc.demo import Child, free_port, spawn_node

__all__ = ["Listener", "Nodes", "failsafe_budget_s", "free_port", "interrupted_report",
           "listen_bus"]


class Nodes:
    """Start vehicle/controller processes on one loopback endpoint with one key."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.key = tmp / "key"
        generate_key(str(self.key))
        self.verify_key = write_verify_key(tmp / "verify.key", self.key.read_bytes())
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.children: list[Child] = []

    def vehicle(self, *extra: str) -> Child:
        c = spawn_node("vehicle", ["vehicle", "--key", str(self.key), "--listen", self.endpoint,
                                   *extra], self.tmp)
        self.children.append(c)
        return c

    def controller(self, *extra: str, name: str = "controller") -> Child:
        c = spawn_node(name, ["controller", "--key", str(self.key), "--connect", self.endpoint,
                              *extra], self.tmp)
        self.children.append(c)
        return c

    @staticmethod
    def report(child: Child, timeout_s: float = 120.0) -> dict[str, Any]:
        out, _ = child.proc.communicate(timeout=timeout_s)
        assert child.proc.returncode == 0, child.stderr()
        return json.loads(out.strip().splitlines()[-1])

    def close(self) -> None:
        for c in self.children:
            if c.proc.poll() is None:
                c.proc.kill()
            c.proc.wait(timeout=10)


def interrupted_report(child: Child, timeout_s: float = 60.0) -> dict[str, Any]:
    """Stop a node mid-run (SIGINT, as Ctrl-C) and return the report it prints then."""
    child.proc.send_signal(signal.SIGINT)
    out, _ = child.proc.communicate(timeout=timeout_s)
    assert child.proc.returncode in (0, 130), child.stderr()
    return json.loads(out.strip().splitlines()[-1])


def failsafe_budget_s(vehicle_report: dict[str, Any]) -> float:
    """The 1 s a vehicle has to enter failsafe once its controller is gone, plus how late its
    own loop ran behind its schedule in that run (``max_lag_ms``, measured by the vehicle on
    the clock it runs on): on a loaded machine the vehicle hears the loss that much later."""
    return 1.0 + vehicle_report["max_lag_ms"] / 1000


class Listener:
    """A third session on the bus, decoding what it hears with the vehicle's keys: states and
    statuses with the uplink key, trajectories with the downlink key."""

    def __init__(self, uplink: bytes, downlink: bytes) -> None:
        self.codecs = {kind: Codec(system_id=200, key=key, clock=time.time, require_signed=True)
                       for kind, key in (("state", uplink), ("status", uplink),
                                         ("trajectory", downlink))}
        self.frames: queue.Queue[tuple[float, str, bytes]] = queue.Queue()

    def expect(self, predicate: Any, timeout_s: float) -> tuple[float, Any]:
        """Wait (on the queue, with a deadline) for a decoded message matching predicate."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                t, key, frame = self.frames.get(timeout=max(remaining, 0.0))
            except queue.Empty:
                raise TimeoutError("no matching message") from None
            codec = self.codecs.get(key.rsplit("/", 1)[-1])
            if codec is None:
                continue  # attestations, whois: not frames of the control path
            try:
                msg = codec.decode(frame)
            except Exception:  # noqa: BLE001 - a listener ignores what it cannot read
                continue
            if predicate(msg):
                return t, msg


@contextmanager
def listen_bus(endpoint: str, key_path: Path, keys: Keys | None = None) -> Iterator[Listener]:
    import zenoh

    keys = keys or Keys()

    # the nodes sign with the vehicle's own key, derived from the fleet key file
    fleet = key_path.read_bytes()
    listener = Listener(derive_key(fleet, keys.vehicle_id, UPLINK),
                        derive_key(fleet, keys.vehicle_id, DOWNLINK))
    conf = zenoh_config(TransportOptions(connect=(endpoint,)))
    with zenoh.open(conf) as session:
        session.declare_subscriber(
            f"stmpc/{keys.vehicle_id}/**",
            lambda s: listener.frames.put((time.monotonic(), str(s.key_expr),
                                           s.payload.to_bytes())))
        yield listener


def await_key_and_child(proc: Any, root: Path, pattern: str, timeout_s: float) -> list[Path]:
    """The key files matching ``root/pattern`` once one exists and a child's stderr file
    (``controller.stderr``) sits beside it, or [] if ``proc`` ended first or ``timeout_s``
    passed: a bounded wait on the command itself between two looks, never a sleep."""
    import subprocess

    deadline = time.monotonic() + timeout_s
    keys: list[Path] = []
    while time.monotonic() < deadline:
        keys = list(root.glob(pattern))
        if keys and list(keys[0].parent.glob("controller.stderr")):
            return keys
        try:
            proc.wait(timeout=0.1)
            return []
        except subprocess.TimeoutExpired:
            continue
    return []


def wait_in_stderr(child: Any, text: str, timeout_s: float) -> None:
    """Until ``text`` is in the child's stderr file; its exit, or the timeout, fails it. Each
    check waits on the child's exit (20 ms at most), not a bare sleep."""
    import subprocess

    deadline = time.monotonic() + timeout_s
    while text not in child.stderr():
        assert time.monotonic() < deadline, f"{text!r} not seen:\n{child.stderr()}"
        try:
            child.proc.wait(timeout=0.02)
        except subprocess.TimeoutExpired:
            continue
        assert text in child.stderr(), f"exited before {text!r}:\n{child.stderr()}"
