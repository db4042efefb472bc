"""Who a vehicle is on the bus: its id (in every key name), its MAVLink system id, and the
start-up check that no other live session holds the same id.

Rules (stated once, here):
- A vehicle id is 1..64 characters of ``[A-Za-z0-9_-]``: no ``*``, ``$``, ``/`` or ``?``, so it
  is one chunk of a Zenoh key expression that matches itself only (``--vehicle-id '*'``
  would subscribe to every vehicle and mix their signing streams).
- MAVLink system ids: the controller signs as 255 (``CONTROLLER_SYSID``); a vehicle takes
  the one configured, else the digits its id ends with (``auv7`` -> 7, in 1..250), else one
  derived from the id (CRC-32 mod 250 + 1). A fleet simulator numbers its vehicles 1..250 in
  order. Past 250 vehicles system ids repeat: MAVLink 2 has one byte for it. What keeps the
  streams apart is then the per-vehicle, per-direction signing keys (``protocol.derive_key``)
  and the key names, never the system id: a frame signed for one vehicle fails the signature check of
  every other, whatever its system id says.
- A duplicate id is refused at start-up, on proof only: before declaring its own liveliness
  token, a node asks the bus (``liveliness().get``) whether a token for the id is already
  alive. A token is not proof (any peer can declare one, with no key), so the node then asks
  ``stmpc/<id>/whois`` (:func:`whois_key`), the queryable every running vehicle declares, and
  refuses to start (one line, exit 2) only if an answer verifies with the key derived for the
  id: a freshly signed :class:`VehicleStatus` (:func:`whois_answer`), checked by a new codec
  whose new-stream age window (``WHOIS_MAX_AGE_S``) refuses a recorded old answer. A token
  with no such answer costs one warning line and the node starts. Without keys
  (``--unsigned``) nothing can be proved, and a token alone is refused, as before. The check
  cannot see a node that starts at the same instant, nor one on a network it cannot reach.
- The fleet controller admits a vehicle on the same proof (controller/fleet.py), never on
  its token alone.
"""

from __future__ import annotations

import re
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterable
from typing import Any

# The one definition of a valid id (1..64 of [A-Za-z0-9_-]) lives with the other argument
# checks; it is re-exported here, where identity is decided.
from stmpc.bus.args import validate_vehicle_id

__all__ = [
    "MAX_VEHICLE_SYSID",
    "WHOIS_MAX_AGE_S",
    "WHOIS_TIMEOUT_S",
    "IdentityError",
    "WhoisAnswerer",
    "alive_elsewhere",
    "alive_keys",
    "ask_whois",
    "check_duplicates",
    "refuse_duplicate",
    "sweep_whois",
    "validate_vehicle_id",
    "vehicle_sysid",
    "verify_signed",
    "verify_whois",
    "whois_key",
]

WHOIS_TIMEOUT_S = 1.5  # how long a starting node waits for the answers to its whois query
# a whois answer's signature may be this far behind the asker's clock (a few seconds of
# clock skew and round trip): an answer recorded earlier and replayed is refused
WHOIS_MAX_AGE_S = 10.0
WHOIS_CACHE_S = 0.25  # an answer is signed at most this often per vehicle (a query flood)

MAX_VEHICLE_SYSID = 250  # 251..254 left free (ground tools), 255 the controller


class IdentityError(ValueError):
    """An id that cannot name a vehicle, or one already on the bus."""


def vehicle_sysid(vehicle_id: str, configured: int | None = None) -> int:
    """The MAVLink system id a vehicle signs with (see the module rules)."""
    if configured is not None:
        if not 1 <= configured <= MAX_VEHICLE_SYSID:
            raise IdentityError(f"system id {configured} is outside 1..{MAX_VEHICLE_SYSID}")
        return configured
    validate_vehicle_id(vehicle_id)
    digits = re.search(r"(\d+)$", vehicle_id)
    if digits and 1 <= int(digits.group(1)) <= MAX_VEHICLE_SYSID:
        return int(digits.group(1))
    return zlib.crc32(vehicle_id.encode()) % MAX_VEHICLE_SYSID + 1


def alive_elsewhere(session: Any, key: str, timeout_s: float = 1.0) -> list[str]:
    """Keys of live liveliness tokens matching ``key`` (ask BEFORE declaring your own: the
    session's own token is reported too)."""
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s)
            if r.ok is not None]


def alive_keys(session: Any, keys: list[str], timeout_s: float = 1.0) -> list[str]:
    """The keys of ``keys`` with a live liveliness token: one exact query each, all at once.
    Rule: never one wildcard query (``stmpc/*/alive/vehicle``): with 10 000 keyless tokens on
    the bus it matches them all, and its 10 000 replies held the router for tens of seconds
    (measured: a session's liveliness queries and subscriptions got nothing for 20 s)."""
    import zenoh

    found: list[str] = []
    pending = [len(keys)]
    done = threading.Event()
    lock = threading.Lock()

    def on_reply(r: Any) -> None:
        if r.ok is not None:
            with lock:
                found.append(str(r.ok.key_expr))

    def on_done() -> None:
        with lock:
            pending[0] -= 1
            if pending[0] <= 0:
                done.set()

    if not keys:
        return []
    for k in keys:
        session.liveliness().get(k, zenoh.handlers.Callback(on_reply, on_done),
                                 timeout=timeout_s)
    done.wait(timeout_s + 1.0)
    with lock:
        return list(found)


def whois_key(vehicle_id: str) -> str:
    """The key of the queryable a running vehicle answers ``who holds this id`` on."""
    return f"stmpc/{vehicle_id}/whois"


def whois_answer(codec: Any) -> bytes:
    """A fresh signed frame (a VehicleStatus) from ``codec``, the vehicle's whois codec."""
    from stmpc.protocol import Mode, Reason, VehicleStatus

    return codec.encode(VehicleStatus(time_ms=0, mode=Mode.WAITING, reason=Reason.START,
                                      samples=0, dry_samples=0, refused_frames=0,
                                      trajectories_accepted=0, trajectories_ignored=0))


def verify_whois(frame: bytes, key: bytes, clock: Callable[[], float] = time.time) -> bool:
    """True if ``frame`` is a VehicleStatus signed with ``key`` no more than WHOIS_MAX_AGE_S
    behind ``clock`` (a new codec: a new stream, judged by its age)."""
    from stmpc.protocol import Codec, LocalProtocolError, ProtocolError, VehicleStatus

    try:
        codec = Codec(system_id=254, key=key, clock=clock, require_signed=True,
                      new_stream_max_age_s=WHOIS_MAX_AGE_S)
        return isinstance(codec.decode(frame), VehicleStatus)
    except (ProtocolError, LocalProtocolError):
        return False


def verify_signed(frame: bytes, key: bytes, clock: Callable[[], float] = time.time) -> bool:
    """True if ``frame`` is a VehicleStatus or a VehicleState signed with ``key``, no more than
    WHOIS_MAX_AGE_S behind ``clock`` (as :func:`verify_whois`)."""
    from stmpc.protocol import (
        Codec,
        LocalProtocolError,
        ProtocolError,
        VehicleState,
        VehicleStatus,
    )

    try:
        codec = Codec(system_id=254, key=key, clock=clock, require_signed=True,
                      new_stream_max_age_s=WHOIS_MAX_AGE_S)
        return isinstance(codec.decode(frame), (VehicleStatus, VehicleState))
    except (ProtocolError, LocalProtocolError):
        return False


class WhoisAnswerer:
    """The whois answers of the vehicles a session hosts (one or many): each vehicle's own
    codec (its derived key and system id, a stream of its own: link id 1), an answer signed
    at most every WHOIS_CACHE_S per vehicle. Declared before the vehicle's token."""

    def __init__(self) -> None:
        self._codecs: dict[str, Any] = {}
        self._cache: dict[str, tuple[float, bytes]] = {}
        self._lock = threading.Lock()
        self.queryable: Any = None

    def add(self, vehicle_id: str, key: bytes | None, system_id: int) -> None:
        from stmpc.protocol import Codec

        self._codecs[vehicle_id] = Codec(system_id=system_id, key=key, link_id=1,
                                         clock=time.time, require_signed=key is not None)

    def remove(self, vehicle_id: str) -> None:
        """It left (its token withdrawn): it answers no more."""
        self._codecs.pop(vehicle_id, None)

    def answer(self, vehicle_id: str) -> bytes | None:
        codec = self._codecs.get(vehicle_id)
        if codec is None:
            return None
        now = time.monotonic()
        with self._lock:
            cached = self._cache.get(vehicle_id)
            if cached is None or now - cached[0] > WHOIS_CACHE_S:
                cached = (now, whois_answer(codec))
                self._cache[vehicle_id] = cached
        return cached[1]

    def declare(self, session: Any, key_expr: str) -> None:
        """One queryable on ``key_expr`` (a vehicle's whois key, or ``stmpc/*/whois``)."""

        def on_query(query: Any) -> None:
            vid = str(query.key_expr).split("/")[1]
            # a sweep (stmpc/*/whois): every vehicle hosted here answers, each on its own key
            for one in (list(self._codecs) if vid == "*" else [vid]):
                frame = self.answer(one)
                if frame is not None:
                    try:
                        query.reply(whois_key(one), frame)
                    except Exception:  # noqa: BLE001 - the asker went away
                        return

        self.queryable = session.declare_queryable(key_expr, on_query)


def ask_whois(session: Any, vehicle_id: str, on_reply: Callable[[bytes], None],
              on_done: Callable[[], None], timeout_s: float = WHOIS_TIMEOUT_S) -> None:
    """Ask every queryable of ``vehicle_id``'s whois key (no consolidation: a stranger's
    answer on the same key must not hide the vehicle's); ``on_reply`` per answer, in a
    Zenoh thread, then ``on_done`` once the query is over (answered or timed out)."""
    import zenoh

    def reply(r: Any) -> None:
        if r.ok is not None:
            on_reply(r.ok.payload.to_bytes())

    session.get(whois_key(vehicle_id), zenoh.handlers.Callback(reply, on_done),
                target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout_s)


def sweep_whois(session: Any, on_reply: Callable[[str, bytes], None],
                on_done: Callable[[], None], timeout_s: float = WHOIS_TIMEOUT_S) -> None:
    """Ask every vehicle at once (``stmpc/*/whois``): ``on_reply(vehicle_id, frame)`` per
    answer (the id from the reply's key), in a Zenoh thread, then ``on_done``. One query
    however many ids are unproved: a query keyed on an id a stranger chose costs the router
    work that grows with the tokens it holds (measured: 200 such queries a second beside
    10 000 keyless tokens delayed every frame through it by seconds)."""
    import zenoh

    def reply(r: Any) -> None:
        if r.ok is not None:
            parts = str(r.ok.key_expr).split("/")
            if len(parts) == 3 and parts[0] == "stmpc" and parts[2] == "whois":
                on_reply(parts[1], r.ok.payload.to_bytes())

    session.get("stmpc/*/whois", zenoh.handlers.Callback(reply, on_done),
                target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout_s)


def verified_holders(session: Any, keys: dict[str, bytes], timeout_s: float = WHOIS_TIMEOUT_S
                     ) -> set[str]:
    """The ids of ``keys`` (id -> its derived key) that a live vehicle proves it holds: a
    whois answer that verifies with that key. Asked together, bounded by ``timeout_s``."""
    found: set[str] = set()
    lock = threading.Lock()
    left = [len(keys)]
    done = threading.Event()
    if not keys:
        return found

    for vid, key in keys.items():
        def on_reply(frame: bytes, vid: str = vid, key: bytes = key) -> None:
            if verify_whois(frame, key):
                with lock:
                    found.add(vid)

        def on_done() -> None:
            with lock:
                left[0] -= 1
                if left[0] == 0:
                    done.set()

        ask_whois(session, vid, on_reply, on_done, timeout_s)
    done.wait(timeout_s + 1.0)
    with lock:
        return set(found)


def check_duplicates(session: Any, ids: Iterable[str], keys: dict[str, bytes] | None,
                     what: str, tokens: Iterable[str] | None = None) -> None:
    """The start-up check (module rules): IdentityError naming the first id of ``ids`` a live
    vehicle proves it holds; one warning line on stderr for ids claimed only by a token.
    ``keys``: id -> derived key, or None without keys (a token is then refused). ``tokens``:
    the live token keys, if already asked."""
    ids = list(ids)
    if tokens is None:
        tokens = alive_keys(session, [f"stmpc/{i}/alive/vehicle" for i in ids])
    held = {str(k).split("/")[1] for k in tokens}
    taken = [i for i in ids if i in held]
    if not taken:
        return
    if keys is None:
        proved = taken
    else:
        holders = verified_holders(session, {i: keys[i] for i in taken})
        proved = [i for i in taken if i in holders]
    if proved:
        many = f"{len(proved)} of ours are" if len(ids) > 1 else (
            f"stmpc/{proved[0]}/alive/vehicle is alive")
        raise IdentityError(f"vehicle id {proved[0]!r} is already on the bus ({many}); "
                            "refusing to start a second vehicle with it")
    more = f" (and {len(taken) - 1} more)" if len(taken) > 1 else ""
    print(f"stmpc: {what}: an unverified token claims id {taken[0]!r}{more}: starting anyway",
          file=sys.stderr, flush=True)


def refuse_duplicate(session: Any, key: str, vehicle_id: str, timeout_s: float = 1.0,
                     vehicle_key: bytes | None = None, what: str = "vehicle") -> None:
    """IdentityError if a live vehicle proves it holds ``vehicle_id`` (module rules);
    without ``vehicle_key`` (unsigned), if any live session holds ``key`` (its token)."""
    tokens = alive_elsewhere(session, key, timeout_s)
    check_duplicates(session, [vehicle_id], None if vehicle_key is None else
                     {vehicle_id: vehicle_key}, what, tokens)
