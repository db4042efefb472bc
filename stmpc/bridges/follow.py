"""Follow the bus without adding to it: one Zenoh session, subscribers only.

:func:`follow` declares a subscriber on ``stmpc/**`` and one on the liveliness tokens
``stmpc/*/alive/*`` and hands each frame and each token change to the caller's handlers, in
order, on the calling thread (Zenoh calls back from its own threads; a queue serialises them).
It never declares a publisher, a queryable or a token of its own, so a bridge adds no byte
to the vehicle's link beyond its subscription's declaration. It hands over the frames
(``stmpc/<v>/{state,status,trajectory}``) and the controllers' attestations
(``stmpc/<v>/attest``, :mod:`stmpc.bridges.verify`); a payload longer than ``max_bytes`` is
never copied: ``on_oversize`` gets its key.

With ``until_vehicle_leaves`` it ends as the recorder does (logs.recorder): once the vehicle's
token has come and gone, and the controller's too (or ``linger_s`` later), and no frame that
was shown has come for ``quiet_s`` (at most ``drain_max_s``: a stranger's frames, which the
handler refuses by returning False, never hold the end off), and no frame waits for its
attestation (``pending``; bounded by ``drain_max_s`` too). Otherwise it ends when ``stop`` is
set.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from stmpc.bus.transport import Keys, TransportOptions, zenoh_config
from stmpc.logs.channels import message_kind

__all__ = ["ALIVE_KEY", "SUBSCRIBE_KEY", "follow"]

SUBSCRIBE_KEY = "stmpc/**"
ALIVE_KEY = "stmpc/*/alive/*"

# key, payload, log time (ns since the epoch) -> False if the frame was refused (not shown)
FrameHandler = Callable[[str, bytes, int], bool | None]
AliveHandler = Callable[[str, str, bool], None]  # vehicle id, role, alive


def follow(transport: TransportOptions, keys: Keys, on_frame: FrameHandler, *,
           on_alive: AliveHandler | None = None, stop: threading.Event | None = None,
           until_vehicle_leaves: bool = False, subscribed: threading.Event | None = None,
           vehicle_seen: threading.Event | None = None,
           tick: Callable[[], None] | None = None, tick_s: float = 1.0,
           linger_s: float = 2.0, quiet_s: float = 0.2, drain_max_s: float = 2.0,
           max_bytes: int | None = None, on_oversize: Callable[[str], None] | None = None,
           pending: Callable[[], bool] | None = None) -> bool:
    """Run until stopped (returns True) or, with ``until_vehicle_leaves``, until the vehicle
    has left (returns False).

    subscribed : set once both subscribers are declared.
    vehicle_seen : set when ``keys.vehicle_id``'s token is first seen (then this session is
        connected to the vehicle, and its subscriber declared there).
    tick : called every ``tick_s`` on the calling thread (a bridge's heartbeats).
    """
    import zenoh

    stop = stop or threading.Event()
    inbox: queue.Queue[tuple[str, Any, Any, Any]] = queue.Queue()

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT or not (message_kind(key) or _is_attest(key)):
            return
        if max_bytes is not None and len(sample.payload) > max_bytes:
            inbox.put(("oversize", key, None, None))
            return
        inbox.put(("frame", key, sample.payload.to_bytes(), time.time_ns()))

    def on_token(sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) == 4:
            inbox.put(("alive", parts[1], parts[3], sample.kind == zenoh.SampleKind.PUT))

    def relay_stop() -> None:
        stop.wait()
        inbox.put(("stop", None, None, None))

    threading.Thread(target=relay_stop, daemon=True, name="bridge-stop").start()
    with zenoh.open(zenoh_config(transport)) as session:
        session.declare_subscriber(SUBSCRIBE_KEY, on_sample)
        session.liveliness().declare_subscriber(ALIVE_KEY, on_token, history=True)
        if subscribed is not None:
            subscribed.set()
        return _loop(inbox, keys, on_frame, on_alive, until_vehicle_leaves, vehicle_seen,
                     tick, tick_s, linger_s, quiet_s, drain_max_s, on_oversize,
                     pending or (lambda: False))


def _is_attest(key: str) -> bool:
    parts = key.split("/")
    return len(parts) == 3 and parts[0] == "stmpc" and parts[2] == "attest"


def _loop(inbox: queue.Queue, keys: Keys, on_frame: FrameHandler,
          on_alive: AliveHandler | None, until: bool, vehicle_seen: threading.Event | None,
          tick: Callable[[], None] | None, tick_s: float, linger_s: float, quiet_s: float,
          drain_max_s: float, on_oversize: Callable[[str], None] | None,
          pending: Callable[[], bool]) -> bool:
    seen = False
    controller_alive = False
    left_at: float | None = None
    done = False
    done_at = 0.0
    last_frame = time.monotonic()
    next_tick = time.monotonic() + tick_s
    while True:
        now = time.monotonic()
        if tick is not None and now >= next_tick:
            tick()
            next_tick = now + tick_s
        deadline = next_tick if tick is not None else now + 0.5
        if done:
            done_at = done_at or now
            quiet = now - last_frame >= quiet_s
            if quiet and not pending() or now >= done_at + drain_max_s:
                return False
            # still waiting on an attestation: its arrival wakes the loop
            deadline = min(deadline, done_at + drain_max_s) if quiet else min(
                deadline, last_frame + quiet_s, done_at + drain_max_s)
        elif until and left_at is not None:
            if now >= left_at + linger_s:
                done = True
                continue
            deadline = min(deadline, left_at + linger_s)
        try:
            kind, a, b, c = inbox.get(timeout=max(0.0, deadline - now))
        except queue.Empty:
            continue
        if kind == "stop":
            return True
        if kind == "oversize":
            if on_oversize is not None:
                on_oversize(a)
            continue
        if kind == "frame":
            if on_frame(a, b, c) is not False:
                last_frame = time.monotonic()
            continue
        vid, role, alive = a, b, c
        if on_alive is not None:
            on_alive(vid, role, alive)
        if vid != keys.vehicle_id:
            continue
        if role == "vehicle":
            if alive:
                seen, left_at = True, None
                if vehicle_seen is not None:
                    vehicle_seen.set()
            elif seen:
                left_at = time.monotonic()
        elif role == "controller":
            controller_alive = alive
        if until and left_at is not None and not controller_alive:
            done = True
