"""Fleet membership over Zenoh: who the live, proven controllers are.

Keys: a member announces itself on ``stmpc-fleet/member/<id>`` every ``HEARTBEAT_S``
(``protocol.member``: signed with its Ed25519 key) and holds a liveliness token
``stmpc-fleet/alive/<id>`` (``-`` for the default id ""). Both live outside ``stmpc/**``: no
vehicle key (``stmpc/<vehicle>/...``) can match them.

Rules (every view, at a vehicle or at a controller, applies the same):
- A member is live while announcements that verify keep arriving: dead ``lease_timeout_s``
  after the last one arrived (bus.timeouts). Its token only speeds the news of its death: when
  the token goes (its session closed, was killed, or was cut off from the router) the member
  is dead at once, and only a token seen again and a new announcement make it live again. A
  token never makes a member (anyone declares one, with no key).
- An announcement is fresh (its wall clock within ``announce_age_s`` behind this clock, at
  most 1 s ahead) and new (a sequence number above the last of its incarnation); anything else
  is refused and counted. A recorded announcement replayed is old within seconds. A member
  that is live in this view may be ``LATE_S`` later still: a view whose process is starved
  handles its announcements late, and refusing them as stale killed live members (docs/fleet.md).
  So an announcement this view never received can keep a live member live up to ``LATE_S``
  after it was made; a dead member comes back only on a fresh one.
- Announcements go at Zenoh's ``REAL_TIME`` priority: each hop sends them before the
  vehicles' frames it has queued.
- Checking costs an Ed25519 verification (~0.1 ms): at most ``VERIFY_PER_ID_S`` a second per
  id, and ``VERIFY_UNKNOWN_S`` a second for ids not live, are checked; the rest are counted
  (``skipped``) and dropped. A flood of forged announcements on a live member's key can
  therefore make it look dead: its vehicles then go to the next member (never to two).
- A controller announces itself *joining* from its start, and as a member only once it can
  serve: a joining announcement makes no member. Two processes under one id would serve the
  same vehicles with the same keys, which no vehicle can tell apart, so one steps aside: a
  view with ``self_id`` notes an announcement of its own id from another incarnation
  (``duplicate``), and the host stops (controller.fleet) when it is joining itself, or when
  both serve and its incarnation is the higher. Both joining: the higher incarnation stops.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from typing import Any

from stmpc.bus.timeouts import HEARTBEAT_S, LinkTimeouts
from stmpc.protocol.member import (
    Announcement,
    BadAnnouncement,
    MemberKeys,
    encode_announcement,
    parse_announcement,
)

__all__ = ["ANNOUNCE_KEYS", "ALIVE_KEYS", "Announcer", "Membership", "member_chunk",
           "new_incarnation", "subscribe_members"]

ANNOUNCE_KEYS = "stmpc-fleet/member/*"
ALIVE_KEYS = "stmpc-fleet/alive/*"
VERIFY_PER_ID_S = 20  # announcements checked a second per id (4 a second are genuine)
VERIFY_UNKNOWN_S = 100  # ... and for ids not live, all together
LATE_S = 4.0  # a live member's announcements may be this much older than a first one


def new_incarnation() -> int:
    """A process's incarnation: random, 64 bits (two processes under one id differ)."""
    return int.from_bytes(os.urandom(8), "big")


def member_chunk(cid: str) -> str:
    return cid or "-"


def _cid_of(key: Any) -> str:
    chunk = str(key).rsplit("/", 1)[-1]
    return "" if chunk == "-" else chunk


class _Member:
    __slots__ = ("arrived", "heard", "incarnation", "seq", "standby", "token_gone")

    def __init__(self) -> None:
        self.standby = False
        self.arrived = -1e18
        self.heard: float | None = None  # its last announcement's arrival (a token's end kept)
        self.incarnation = -1
        self.seq = -1
        self.token_gone = False


class Membership:
    """A view of the live, proven members (thread-safe: Zenoh callbacks feed it, the host's
    loop reads :meth:`live`). ``self_id``: this process is a member itself (always live)."""

    def __init__(self, fleet_key: bytes | MemberKeys, timeouts: LinkTimeouts,
                 self_id: str | None = None,
                 self_standby: bool = False, clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time, self_incarnation: int = -1) -> None:
        # the members' keys: from the fleet key (every id), or a key file's (its group only)
        self.keys = fleet_key if isinstance(fleet_key, MemberKeys) else MemberKeys(fleet_key)
        self.timeouts = timeouts
        self.self_id = self_id
        self.self_incarnation = self_incarnation
        # another process's announcement under self_id: (its incarnation, it is joining)
        self.duplicate: tuple[int, bool] | None = None
        self.self_standby = self_standby
        self._clock, self._wall = clock, wall
        self._members: dict[str, _Member] = {}
        self._lock = threading.Lock()
        self._budget: dict[str, list[float]] = {}  # id -> [second, checks in it]
        self.counts = {"accepted": 0, "bad": 0, "stale": 0, "replayed": 0, "skipped": 0,
                       "joining": 0, "duplicate": 0}

    def _spend(self, cid: str, live: bool, now: float) -> bool:
        key = cid if live else "\x00unknown"
        b = self._budget.setdefault(key, [0.0, 0])
        if now - b[0] >= 1.0:
            b[0], b[1] = now, 0
        b[1] += 1
        return b[1] <= (VERIFY_PER_ID_S if live else VERIFY_UNKNOWN_S)

    def on_announcement(self, data: bytes) -> Announcement | None:
        now = self._clock()
        try:
            a, body, sig = parse_announcement(data)
        except BadAnnouncement:
            self.counts["bad"] += 1
            return None
        if a.controller_id == self.self_id and a.incarnation == self.self_incarnation:
            return None  # our own
        with self._lock:
            m = self._members.get(a.controller_id)
            live = m is not None and self._is_live(m, now)
            if not self._spend(a.controller_id, live, now):
                self.counts["skipped"] += 1
                return None
        if not self.keys.verify(body, sig, a.controller_id):
            self.counts["bad"] += 1
            return None
        wall_ms = self._wall() * 1000
        age_s = self.timeouts.announce_age_s
        with self._lock:  # a live member's next announcements may come a backlog late
            m = self._members.get(a.controller_id)
            if (m is not None and self._is_live(m, now) and a.incarnation == m.incarnation
                    and a.seq > m.seq):
                age_s += LATE_S
        if not (wall_ms - age_s * 1000 <= a.wall_ms <= wall_ms + 1000):
            self.counts["stale"] += 1
            return None
        if a.controller_id == self.self_id:  # (verified, fresh) another process, our id
            self.counts["duplicate"] += 1
            self.duplicate = (a.incarnation, a.joining)
            return None
        if a.joining:
            self.counts["joining"] += 1
            return None  # not a member yet
        with self._lock:
            m = self._members.setdefault(a.controller_id, _Member())
            if a.incarnation == m.incarnation and a.seq <= m.seq:
                self.counts["replayed"] += 1
                return None
            if m.token_gone:
                return None  # its token went: a token seen again comes first
            m.incarnation, m.seq, m.arrived, m.heard = a.incarnation, a.seq, now, now
            m.standby = a.standby
            self.counts["accepted"] += 1
        return a

    def on_token(self, cid: str, alive: bool) -> None:
        with self._lock:
            m = self._members.get(cid)
            if m is None:
                if alive:
                    return  # a token alone: nothing
                m = self._members.setdefault(cid, _Member())
            m.token_gone = not alive
            if not alive:
                m.arrived = -1e18  # dead at once

    def last_heard(self, cid: str) -> float | None:
        """When (this view's clock) the last announcement of ``cid`` that it accepted
        arrived, live or dead now; None: never."""
        with self._lock:
            m = self._members.get(cid)
            return None if m is None else m.heard

    def _is_live(self, m: _Member, now: float) -> bool:
        return not m.token_gone and now - m.arrived <= self.timeouts.lease_timeout_s

    def live(self, now: float | None = None) -> frozenset[str]:
        """The members vehicles are assigned over: the live ones that are not standbys, or,
        when none is, the live standbys."""
        now = self._clock() if now is None else now
        with self._lock:
            ids = {cid: m.standby for cid, m in self._members.items() if self._is_live(m, now)}
        if self.self_id is not None:
            ids[self.self_id] = self.self_standby
        active = frozenset(cid for cid, standby in ids.items() if not standby)
        return active or frozenset(ids)


class Announcer:
    """Announces this controller (its token, and an announcement every HEARTBEAT_S) from a
    thread of its own until :meth:`close`."""

    def __init__(self, session: Any, fleet_key: bytes | MemberKeys, cid: str,
                 standby: bool = False,
                 incarnation: int | None = None, joining: bool = False) -> None:
        self._session = session
        self._standby = standby
        self._joining = joining
        self._keys = fleet_key if isinstance(fleet_key, MemberKeys) else MemberKeys(fleet_key)
        self._cid = cid
        self._inc = new_incarnation() if incarnation is None else incarnation
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        import zenoh

        # Rule: announcements go at the highest priority: every hop sends them ahead of the
        # vehicles' frames queued at DATA (a member busy with its vehicles, or a router
        # forwarding theirs, must not make it look dead)
        self._pub = session.declare_publisher(f"stmpc-fleet/member/{member_chunk(cid)}",
                                              express=True, priority=zenoh.Priority.REAL_TIME)
        self._token: Any = None
        self.announce()  # before the token: a view that sees the token may see us too
        if not joining:
            self._declare_token()
        self._thread = threading.Thread(target=self._run, name="announce", daemon=True)
        self._thread.start()

    def announce(self) -> None:
        with self._lock:  # (its thread, and join)
            self._seq += 1
            self._pub.put(encode_announcement(Announcement(
                self._cid, self._inc, self._seq, int(time.time() * 1000), self._standby,
                self._joining), self._keys))

    def _declare_token(self) -> None:
        self._token = self._session.liveliness().declare_token(
            f"stmpc-fleet/alive/{member_chunk(self._cid)}")

    def join(self) -> None:
        """From now on a member (it was announced joining): at once, then every heartbeat.
        Its token comes now too: a joining process that stops (a duplicate id) leaves no
        token's end behind, which every view would take for the death of the other."""
        self._joining = False
        self.announce()
        self._declare_token()

    def _run(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                self.announce()
            except Exception:  # noqa: BLE001 - the session closing under us
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        try:
            if self._token is not None:
                self._token.undeclare()
            self._pub.undeclare()
        except Exception:  # noqa: BLE001
            pass


def subscribe_members(session: Any, view: Membership,
                      changed: Callable[[], None] | None = None) -> list[Any]:
    """Feed ``view`` from the bus; ``changed()`` after a token came or went or a member's
    first announcement was accepted (the host re-reads ``view.live()``)."""
    import zenoh

    known: set[str] = set()

    def on_announce(sample: Any) -> None:
        a = view.on_announcement(sample.payload.to_bytes())
        if a is not None and a.controller_id not in known:
            known.add(a.controller_id)
            if changed is not None:
                changed()

    def on_alive(sample: Any) -> None:
        cid = _cid_of(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        view.on_token(cid, alive)
        if not alive:
            known.discard(cid)
        if changed is not None:
            changed()

    return [session.declare_subscriber(ANNOUNCE_KEYS, on_announce),
            session.liveliness().declare_subscriber(ALIVE_KEYS, on_alive, history=True)]
