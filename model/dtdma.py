"""A demand-assigned acoustic channel: the shore is the master and grants slots on demand.

The same half-duplex medium and modem as ``model.tdma`` (its presets: bit rate, propagation
delay, guard), but no fixed cycle. The controller schedules every vehicle's next trigger, so
it knows when each vehicle must speak: with each answer it books that vehicle's next uplink
slot (a grant) and a place in a downlink broadcast that arrives by the trigger, and tells the
vehicle the slot in the answer's part of the broadcast (polled / demand-assigned TDMA, after
the WHOI Micro-Modem's polled mode and goby-acomms' slotted MAC). A vehicle speaks only in its
granted slot or in a contention slot.

Physics (every duration from the preset):
- a transmission of b bytes holds the medium ``acquisition_s + 8 b / bit_rate_bps`` on the
  air, then ``delay_s`` of travel and ``guard_s``: ``occupancy_s(b)``; it is heard
  ``acquisition_s + 8 b / bit_rate_bps + delay_s`` after it starts. ``acquisition_s`` is what
  the preset's fixed slot holds beyond a full frame's airtime, travel and guard (the modem's
  per-packet overhead), so both MACs share one physics;
- an uplink grant holds the medium for the largest state frame (``up_bytes``);
- a broadcast (``protocol.broadcast``: several vehicles' signed answers under one header,
  each with its grant) is booked for a full modem frame (``frame_bytes``) so that answers can
  join it, and is sent at its booked start with what it holds; the rest of its booking idles
  (the master does not re-plan the medium);
- the poll is the grant in the answer's part (2 bytes of broadcast airtime; the contention
  slots lie at fixed times every vehicle knows, so they need no poll);
- contention slots, one every ``contention_every_s``, long enough for the largest vehicle
  frame (``contention_bytes``, a status): a
  vehicle with a frame no grant carries (a START, an EVENT, a status) sends it there; two or
  more at once collide, are lost, and each draws a binary exponential backoff (slots to skip,
  uniform in 0 .. 2^c - 1 after its c-th collision, c <= 3) from a seeded generator.

Not modelled: bit errors and lost frames, multipath and the Doppler of a moving vehicle,
clock drift (all clocks agree), range differences between vehicles (one delay for all), and a
master that re-plans its bookings (an unused booking idles).
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from stmpc.model.tdma import BYTES_PER_SAMPLE, TRAJECTORY_FRAME_BYTES, TdmaProfile
from stmpc.protocol.broadcast import CONTAINER_BYTES, NO_GRANT, PART_BYTES, Part, pack_broadcast

__all__ = ["DemandChannel", "airtime_s", "max_part_samples", "min_lead_s", "occupancy_s"]

_EPS = 1e-9
_MAX_BACKOFF_EXP = 3
_SIGNED_OVERHEAD = 25  # header, CRC and signature of one signed MAVLink 2 frame


def airtime_s(p: TdmaProfile, nbytes: int) -> float:
    """From a transmission's start to its last bit: the modem's overhead, then the bytes."""
    return p.acquisition_s + 8.0 * nbytes / p.rate_bps


def occupancy_s(p: TdmaProfile, nbytes: int) -> float:
    """How long a transmission of ``nbytes`` holds the medium: airtime, travel, guard."""
    return airtime_s(p, nbytes) + p.delay_s + p.guard_s


def min_lead_s(p: TdmaProfile, up_bytes: int) -> float:
    """The shortest lead a grant can give: a state uplinked, then a full broadcast heard."""
    return occupancy_s(p, up_bytes) + airtime_s(p, p.frame_bytes) + p.delay_s


def max_part_samples(p: TdmaProfile) -> int:
    """Input samples of the largest answer one broadcast carries (alone in it)."""
    fixed = TRAJECTORY_FRAME_BYTES - _SIGNED_OVERHEAD + PART_BYTES + CONTAINER_BYTES
    return max(0, (p.frame_bytes - fixed) // BYTES_PER_SAMPLE)


@dataclass
class _Broadcast:
    start: float
    end: float  # booked for a full frame
    booked: int  # bytes: the header and the parts booked
    members: dict[int, int] = field(default_factory=dict)  # vehicle -> bytes booked
    answers: dict[int, object] = field(default_factory=dict)  # vehicle -> message


@dataclass
class _Grant:
    start: float
    end: float
    vehicle: int
    broadcast: _Broadcast | None
    due_s: float  # the trigger its answer is for


@dataclass
class DemandChannel:
    """The medium in simulated time. Vehicles 0..N-1 speak up, the master (N) broadcasts.

    ``send``: a vehicle queues a frame; ``grant``: the master books a vehicle's next uplink
    and its broadcast; ``answer``: the master queues an answer for its broadcast;
    ``advance(t, heard)`` runs the medium up to t (dest -1: heard by the master, -2: a
    broadcast container, which every vehicle hears).
    ``encode(vehicle, message, t_s) -> frame`` signs an answer at its broadcast's start."""

    profile: TdmaProfile
    vehicles: int
    encode: Callable[[int, object, float], bytes]
    up_bytes: int  # what a grant holds the medium for: the largest state frame
    contention_every_s: float
    contention_bytes: int = 0  # what a contention slot holds it for (0: up_bytes)
    seed: int = 0
    tag: Callable[[int], int] = lambda i: i % 250 + 1
    queues: list[deque[tuple[bytes, str | None]]] = field(default_factory=list)
    bookings: list[_Grant | _Broadcast] = field(default_factory=list)
    grants: dict[int, _Grant] = field(default_factory=dict)  # vehicle -> its next uplink
    next_contention: int = 0
    backoff: list[int] = field(default_factory=list)
    collided: list[int] = field(default_factory=list)
    sent_bytes: list[int] = field(default_factory=list)  # per vehicle, both ways, on the air
    airtime_used_s: float = 0.0
    collisions: int = 0
    contention_frames: int = 0
    broadcasts: int = 0
    parts: int = 0
    grants_unused: int = 0
    overflowed: int = 0  # answers moved to a later broadcast for want of room
    contention_taken: int = 0  # contention slots given to a grant or a broadcast
    polls: int = 0  # requests no grant could answer in time, polled at the first free slot
    dropped: int = 0

    def __post_init__(self) -> None:
        n = self.vehicles
        self.queues = [deque() for _ in range(n)]
        self.backoff = [0] * n
        self.collided = [0] * n
        self.sent_bytes = [0] * n
        self._rng = np.random.default_rng(self.seed)
        self._air: list[tuple[float, int, int, int, bytes]] = []  # receptions to come
        self._seq = 0
        self._asked: dict[int, _Broadcast] = {}  # vehicle -> the broadcast its grant booked
        self._take_contention = False
        self._taken: set[int] = set()  # contention slots given to a booking
        self._contention_len = occupancy_s(self.profile,
                                           max(self.up_bytes, self.contention_bytes))
        if self._contention_len >= self.contention_every_s:
            raise ValueError("a contention slot must be shorter than its period")

    # -- the vehicles ---------------------------------------------------------------------
    def send(self, owner: int, frame: bytes, key: str | None = None) -> None:
        if len(frame) > self.profile.frame_bytes:
            self.dropped += 1
            return
        q = self.queues[owner]
        if key is not None:
            for item in [it for it in q if it[1] == key]:
                q.remove(item)
        q.append((frame, key))

    def leave(self, vehicle: int) -> None:
        """The vehicle's mission is over: it sends nothing more (its queue is dropped)."""
        self.queues[vehicle].clear()

    # -- the master's bookings ------------------------------------------------------------
    def _conflicts(self, s: float, e: float) -> list[tuple[float, float]]:
        out = [(b.start, b.end) for b in self.bookings if b.start < e - _EPS and b.end > s + _EPS]
        if self._take_contention:
            return out
        w, c = self.contention_every_s, self._contention_len
        for k in range(max(self.next_contention, math.floor(s / w)), math.floor(e / w) + 1):
            if k * w < e - _EPS and k * w + c > s + _EPS and k not in self._taken:
                out.append((k * w, k * w + c))
        return out

    def _latest_fit(self, length: float, end_max: float, start_min: float) -> float | None:
        e = end_max
        while e - length >= start_min - _EPS:
            hit = self._conflicts(e - length, e)
            if not hit:
                return e - length
            e = min(a for a, _ in hit)
        return None

    def _earliest_fit(self, length: float, start_min: float) -> float:
        s = start_min
        while hit := self._conflicts(s, s + length):
            s = max(b for _, b in hit)
        return s

    def _take(self, s: float, e: float) -> None:
        """Give the contention slots that [s, e) overlaps to a booking (the master announces
        it in the broadcast, which every vehicle hears): counted in ``contention_taken``."""
        w, c = self.contention_every_s, self._contention_len
        for k in range(max(self.next_contention, math.floor(s / w)), math.floor(e / w) + 1):
            if k * w < e - _EPS and k * w + c > s + _EPS and k not in self._taken:
                self._taken.add(k)
                self.contention_taken += 1

    def _book(self, b: _Grant | _Broadcast) -> None:
        self.bookings.append(b)
        self.bookings.sort(key=lambda x: x.start)

    def _full(self) -> float:
        return occupancy_s(self.profile, self.profile.frame_bytes)

    def _arrival_full(self, start: float) -> float:
        return start + airtime_s(self.profile, self.profile.frame_bytes) + self.profile.delay_s

    def grant(self, vehicle: int, due_s: float, part_bytes: int, not_before_s: float,
              max_lead_s: float, sample_s: float) -> float | None:
        """:meth:`_grant` around the contention slots, else over them (the slots it overlaps
        are given to the booking: under load the master keeps the medium for the grants)."""
        us = self._grant(vehicle, due_s, part_bytes, not_before_s, max_lead_s, sample_s)
        if us is None:
            self._take_contention = True
            try:
                us = self._grant(vehicle, due_s, part_bytes, not_before_s, max_lead_s,
                                 sample_s)
            finally:
                self._take_contention = False
            if us is not None:
                g = self.grants[vehicle]
                self._take(g.start, g.end)
                assert g.broadcast is not None
                self._take(g.broadcast.start, g.broadcast.end)
        return us

    def _grant(self, vehicle: int, due_s: float, part_bytes: int, not_before_s: float,
               max_lead_s: float, sample_s: float) -> float | None:
        """Book ``vehicle``'s next uplink and a place for its answer in a broadcast heard by
        ``due_s``; the uplink starts within ``max_lead_s`` (counted in whole samples) of
        ``due_s`` and not before ``not_before_s``. Returns the uplink's start or None. Of the
        options, a broadcast already booked (answers share its header and its airtime), then
        the shortest lead in whole samples."""
        up = occupancy_s(self.profile, self.up_bytes)
        lo = max(not_before_s, due_s - max_lead_s)
        best: tuple[tuple[int, int], float, _Broadcast | None, float] | None = None
        options: list[_Broadcast | None] = [
            b for b in self.bookings if isinstance(b, _Broadcast)
            and self._arrival_full(b.start) <= due_s + _EPS and b.start >= lo + up - _EPS
            and b.booked + part_bytes <= self.profile.frame_bytes]
        options.append(None)
        for b in options:
            if b is None:
                bs = self._new_broadcast_start(due_s, lo + up)
                if bs is None:
                    continue
                us = self._latest_fit(up, bs, lo)
            else:
                bs = b.start
                us = self._latest_fit(up, bs, lo)
            if us is None:
                continue
            lead = math.ceil((due_s - us) / sample_s - _EPS)
            if lead * sample_s > max_lead_s + _EPS or due_s - lead * sample_s < not_before_s - _EPS:
                continue
            rank = (1 if b is None else 0, lead)
            if best is None or rank < best[0]:
                best = (rank, us, b, bs)
        if best is None:
            return None
        _, us, b, bs = best
        if b is None:
            b = _Broadcast(bs, bs + self._full(), CONTAINER_BYTES)
            self._book(b)
        b.members[vehicle] = part_bytes
        b.booked += part_bytes
        g = _Grant(us, us + up, vehicle, b, due_s)
        self._book(g)
        self.grants[vehicle] = g
        return us

    def poll(self, vehicle: int, at_s: float) -> float:
        """No grant answers in time: poll the vehicle at the first free slot from ``at_s``
        (over contention slots if need be), with no broadcast booked: its answer goes in the
        first broadcast to come and is late (the vehicle runs dry until it is heard), but the
        vehicle is heard. Counted in ``polls``."""
        up = occupancy_s(self.profile, self.up_bytes)
        self._take_contention = True
        try:
            us = self._earliest_fit(up, at_s)
        finally:
            self._take_contention = False
        self._take(us, us + up)
        g = _Grant(us, us + up, vehicle, None, math.nan)
        self._book(g)
        self.grants[vehicle] = g
        self.polls += 1
        return us

    def join(self, vehicle: int, at_s: float, due_s: float, part_bytes: int) -> float:
        """Book the slot a vehicle joins in (its START: the master launches the fleet, so it
        knows when each vehicle begins), the first free one from ``at_s``, and a place for its
        answer in a broadcast after it, heard by ``due_s`` where the medium allows. Returns the
        slot's start."""
        up = occupancy_s(self.profile, self.up_bytes)
        us = self._earliest_fit(up, at_s)
        b = next((b for b in self.bookings if isinstance(b, _Broadcast)
                  and b.start >= us + up - _EPS and self._arrival_full(b.start) <= due_s + _EPS
                  and b.booked + part_bytes <= self.profile.frame_bytes), None)
        if b is None:
            bs = self._earliest_fit(self._full(), us + up)
            b = _Broadcast(bs, bs + self._full(), CONTAINER_BYTES)
            self._book(b)
        b.members[vehicle] = part_bytes
        b.booked += part_bytes
        g = _Grant(us, us + up, vehicle, b, math.nan)
        self._book(g)
        self.grants[vehicle] = g
        return us

    def _new_broadcast_start(self, due_s: float, start_min: float) -> float | None:
        """The latest start of a full broadcast heard by ``due_s``, not before ``start_min``."""
        end_max = due_s - self._arrival_full(0.0) + self._full()
        return self._latest_fit(self._full(), end_max, start_min)

    def answer(self, vehicle: int, message: object, part_bytes: int, now_s: float) -> None:
        """Queue ``vehicle``'s answer: in the broadcast booked with the grant its request
        came in, else the earliest one to come with room or a new one, whichever is first."""
        b = self._asked.pop(vehicle, None)
        if b is not None and b.start >= now_s - _EPS and b in self.bookings:
            b.answers[vehicle] = message
            return
        self._place(vehicle, message, part_bytes, now_s)

    def _place(self, vehicle: int, message: object, part_bytes: int, now_s: float) -> None:
        bs = self._earliest_fit(self._full(), now_s)
        for b in self.bookings:
            if isinstance(b, _Broadcast) and now_s - _EPS <= b.start <= bs + _EPS and \
                    b.booked + part_bytes <= self.profile.frame_bytes:
                b.members[vehicle] = b.members.get(vehicle, 0) + part_bytes
                b.booked += part_bytes
                b.answers[vehicle] = message
                return
        self._book(_Broadcast(bs, bs + self._full(), CONTAINER_BYTES + part_bytes,
                              {vehicle: part_bytes}, {vehicle: message}))

    # -- the medium -----------------------------------------------------------------------
    def advance(self, t: float, heard: Callable[[float, int, int, bytes], None]) -> None:
        """Run, in time order, every transmission (grant, broadcast, contention slot) that
        starts before ``t`` and hand ``heard`` each reception due by ``t``, as (arrival,
        owner, dest, bytes), at its instant: what the master hears it answers at once, so an
        answer joins a broadcast that starts later. A reception goes before a transmission
        that starts at the same instant; a transmission at ``t`` waits for the next call
        (what a vehicle queues at ``t`` still goes in it)."""
        while True:
            cs = self.next_contention * self.contention_every_s
            nb = self.bookings[0].start if self.bookings else math.inf
            start = min(cs, nb)
            na = self._air[0][0] if self._air else math.inf
            if na <= t + _EPS and na <= start + _EPS:
                arrival, _, owner, dest, data = heapq.heappop(self._air)
                heard(arrival, owner, dest, data)
                continue
            if start >= t - _EPS:
                return
            if cs <= nb:
                self.next_contention += 1
                if self.next_contention - 1 not in self._taken:
                    self._contend(cs)
                continue
            b = self.bookings.pop(0)
            if isinstance(b, _Grant):
                self._uplink(b)
            else:
                self._broadcast(b)

    def _emit(self, arrival: float, owner: int, dest: int, data: bytes) -> None:
        self._seq += 1
        heapq.heappush(self._air, (arrival, self._seq, owner, dest, data))

    def _heard(self, start: float, nbytes: int) -> float:
        return start + airtime_s(self.profile, nbytes) + self.profile.delay_s

    def _uplink(self, g: _Grant) -> None:
        if self.grants.get(g.vehicle) is g:
            del self.grants[g.vehicle]
        q = self.queues[g.vehicle]
        # the grant carries the vehicle's state, else a frame it has that fits (a status)
        item = next((it for it in q if it[1] == "state"), None) or \
            next((it for it in q if len(it[0]) <= self.up_bytes), None)
        if (item is None or item[1] != "state") and g.broadcast is not None and \
                g.vehicle in g.broadcast.members and g.vehicle not in g.broadcast.answers:
            g.broadcast.booked -= g.broadcast.members.pop(g.vehicle)  # no answer to carry
        if item is None:  # nothing to say: the slot idles
            self.grants_unused += 1
            return
        q.remove(item)
        if g.broadcast is not None and item[1] == "state":
            self._asked[g.vehicle] = g.broadcast
        self._on_air(g.vehicle, g.start, len(item[0]))
        self._emit(self._heard(g.start, len(item[0])), g.vehicle, -1, item[0])

    def _on_air(self, vehicle: int | None, start: float, nbytes: int) -> None:
        self.airtime_used_s += occupancy_s(self.profile, nbytes)
        if vehicle is not None:
            self.sent_bytes[vehicle] += nbytes

    def _eligible(self, i: int) -> bytes | None:
        """The first frame of vehicle i no grant of its carries."""
        for frame, key in self.queues[i]:
            if key != "state" or i not in self.grants:
                return frame
        return None

    def _contend(self, start: float) -> None:
        ready = []
        for i in range(self.vehicles):
            if self._eligible(i) is None:
                continue
            if self.backoff[i]:
                self.backoff[i] -= 1
            else:
                ready.append(i)
        if not ready:
            return
        for i in ready:
            self._on_air(i, start, len(self._eligible(i) or b""))
        if len(ready) > 1:
            self.collisions += 1
            for i in ready:
                self.collided[i] = min(self.collided[i] + 1, _MAX_BACKOFF_EXP)
                self.backoff[i] = int(self._rng.integers(0, 2 ** self.collided[i]))
            return
        i = ready[0]
        frame = self._eligible(i)
        assert frame is not None
        self.queues[i].remove(next(it for it in self.queues[i] if it[0] is frame))
        self.collided[i] = 0
        self.contention_frames += 1
        self._emit(self._heard(start, len(frame)), i, -1, frame)

    def _broadcast(self, b: _Broadcast) -> None:
        chosen: list[tuple[int, bytes]] = []
        room = self.profile.frame_bytes - CONTAINER_BYTES
        late: list[tuple[int, object]] = []
        for v, msg in b.answers.items():
            frame = self.encode(v, msg, b.start)
            cost = len(frame) - _SIGNED_OVERHEAD + PART_BYTES
            if cost > self.profile.frame_bytes - CONTAINER_BYTES:
                self.dropped += 1  # no broadcast can carry it: counted, like any loss
                continue
            if cost > room:
                late.append((v, msg))
                continue
            room -= cost
            chosen.append((v, frame))
        parts = []
        for v, frame in chosen:
            g = self.grants.get(v)
            # the grant: the slot's start, in 10 ms before the trigger the signed plan names
            grant = NO_GRANT if g is None or math.isnan(g.due_s) else \
                min(NO_GRANT - 1, math.ceil((g.due_s - g.start) / 0.01 - _EPS))
            parts.append(Part(self.tag(v), frame, grant))
        for v, msg in late:
            self.overflowed += 1
            self._place(v, msg, b.members.get(v, 0), b.start + _EPS)
        if not parts:
            return
        data = pack_broadcast(parts)
        self.broadcasts += 1
        self.parts += len(parts)
        self.airtime_used_s += occupancy_s(self.profile, len(data))
        share = CONTAINER_BYTES / len(parts)
        for v in b.answers:
            if all(p.tag != self.tag(v) for p in parts):
                continue
            own = next(p for p in parts if p.tag == self.tag(v))
            self.sent_bytes[v] += round(len(own.frame) - _SIGNED_OVERHEAD + PART_BYTES + share)
        self._emit(self._heard(b.start, len(data)), self.vehicles, -2, data)
