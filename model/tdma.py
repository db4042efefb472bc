"""A shared half-duplex acoustic channel under a TDMA MAC: one medium, many vehicles.

The cycle is ``uplink_slots`` uplink slots and then one downlink slot (the topside
controller's broadcast: every vehicle hears it). Only a slot's owner transmits, so frames
never collide. The topside is the master: it reserves uplink slots for the vehicles (each
answer fixes the vehicle's next trigger, so the slot it will ask in; the schedule travels
with the downlink broadcast, modelled here out of band). A slot carries whole frames, at most
``frame_bytes`` in all and ``frames_per_slot`` of them, sent at the slot's start and heard
``delay_s`` later (the slot is sized for the transmission, the propagation and the guard).
Frames that do not fit wait for the owner's next slot (first in, first out); a frame larger
than a slot can carry is dropped and counted. A frame sent with a ``key`` supersedes the one
of that key still queued at its owner (a latest-value queue, as goby-acomms queues with
``max_queue: 1, newest_first``): a vehicle's newer state replaces the stale one it would
otherwise send first, which no answer could use (counted in ``superseded``).

Presets (slot, guard, frame limit) after real modems and their practice:
- ``goby-10s``: 10 s slots of <= 128 B, the slotting goby-acomms deployments use with the
  WHOI Micro-Modem's low-rate frames; one uplink slot a cycle (a 20 s cycle).
- ``whoi-psk-1s``: 1 s slots of one 256 B frame (Micro-Modem PSK rate 5, ~5.4 kbit/s: 0.38 s
  on the air) at 300 m (0.2 s of travel), 0.2 s guard; three uplink slots (a 4 s cycle).
- ``short-10k``: 0.2 s slots of <= 128 B (a 10 kbit/s class short-range modem: 0.1 s on the
  air, 45 m of travel, 0.05 s guard); four uplink slots (a 1 s cycle: one sample).
- ``whoi-fsk-32``: 4 s slots of one 32 B frame (a Micro-Modem FH-FSK class, 100 bit/s): too
  small for a signed stmpc state (53 B); listed because it is what the thinnest modems carry.

Bit rates (``bit_rate_bps``, used by the demand-assigned MAC of ``model.dtdma``): goby-10s
128 bit/s (a 128 B frame is 8 s on the air), whoi-psk-1s 5.4 kbit/s, short-10k 10 kbit/s,
whoi-fsk-32 100 bit/s; what a slot holds beyond a full frame's airtime, travel and guard is
the modem's per-packet overhead (``acquisition_s``: 0.33, 0.22, 0.018, 0.27 s).

Timing rules that follow (``snap_interval``): a request sent in uplink slot j of a cycle is
answered in that cycle's downlink slot, so a plan can start (and the next trigger t_{n+1} can
usefully lie) only on a cycle boundary: the trigger rule's interval is snapped down to a whole
number of cycles (at least one) and capped so that the answer fits one slot; the vehicle asks
in its slot with lead C - j slot (a START, built at its cycle's start, with lead C).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

__all__ = ["PRESETS", "TdmaChannel", "TdmaProfile", "max_samples", "snap_interval"]

TRAJECTORY_FRAME_BYTES = 48  # a signed InputTrajectory without samples (dialect v2)
BYTES_PER_SAMPLE = 3


@dataclass(frozen=True)
class TdmaProfile:
    name: str
    slot_s: float
    guard_s: float
    frame_bytes: int  # what one slot carries in all
    frames_per_slot: int = 1  # MAVLink frames per slot (packed into the modem frame)
    delay_s: float = 0.0  # propagation, one way
    uplink_slots: int = 1  # per cycle, then one downlink slot
    bit_rate_bps: float = 0.0  # the modem's rate; 0: a full frame fills the slot exactly

    def __post_init__(self) -> None:
        if self.slot_s <= 0 or self.guard_s < 0 or self.frame_bytes <= 0:
            raise ValueError("slot_s > 0, guard_s >= 0 and frame_bytes > 0 are required")
        if self.delay_s + self.guard_s >= self.slot_s:
            raise ValueError("a slot must outlast its propagation delay and guard time")
        if self.bit_rate_bps < 0 or self.acquisition_s < -1e-9:
            raise ValueError("a full frame's airtime, travel and guard must fit a slot")

    @property
    def rate_bps(self) -> float:
        if self.bit_rate_bps:
            return self.bit_rate_bps
        return 8.0 * self.frame_bytes / (self.slot_s - self.delay_s - self.guard_s)

    @property
    def acquisition_s(self) -> float:
        """What the slot holds beyond a full frame's airtime, travel and guard: the modem's
        per-packet overhead (detection, preamble), paid by every transmission."""
        return self.slot_s - self.guard_s - self.delay_s - 8.0 * self.frame_bytes / self.rate_bps

    @property
    def cycle_s(self) -> float:
        return (self.uplink_slots + 1) * self.slot_s

    def lead_s(self, uplink_slot: int) -> float:
        """From the start of uplink slot j to the end of the cycle (its downlink slot)."""
        return self.cycle_s - uplink_slot * self.slot_s


PRESETS: dict[str, TdmaProfile] = {
    "goby-10s": TdmaProfile("goby-10s", slot_s=10.0, guard_s=1.0, frame_bytes=128,
                            frames_per_slot=2, delay_s=0.67, uplink_slots=1, bit_rate_bps=128.0),
    "whoi-psk-1s": TdmaProfile("whoi-psk-1s", slot_s=1.0, guard_s=0.2, frame_bytes=256,
                               frames_per_slot=4, delay_s=0.2, uplink_slots=3,
                               bit_rate_bps=5400.0),
    "short-10k": TdmaProfile("short-10k", slot_s=0.2, guard_s=0.05, frame_bytes=128,
                             frames_per_slot=2, delay_s=0.03, uplink_slots=4,
                             bit_rate_bps=10_000.0),
    "whoi-fsk-32": TdmaProfile("whoi-fsk-32", slot_s=4.0, guard_s=0.5, frame_bytes=32,
                               frames_per_slot=1, delay_s=0.67, uplink_slots=1,
                               bit_rate_bps=100.0),
}


def max_samples(profile: TdmaProfile) -> int:
    """Input samples in the largest signed trajectory one slot carries."""
    return max(0, (profile.frame_bytes - TRAJECTORY_FRAME_BYTES) // BYTES_PER_SAMPLE)


def snap_interval(interval: int, period_s: float, cycle_s: float, lead_samples: int,
                  samples_cap: int) -> int:
    """The trigger interval (samples) snapped to the slot: a whole number of cycles, at least
    one, at most ``interval`` where that allows one, and with the plan (interval + lead
    samples) no longer than ``samples_cap``. 0 if not even one cycle fits a slot."""
    per_cycle = cycle_s / period_s
    if abs(per_cycle - round(per_cycle)) > 1e-9:
        raise ValueError("the cycle must be a whole number of sample periods")
    c = round(per_cycle)
    cycles = max(1, interval // c)
    while cycles and cycles * c + lead_samples > samples_cap:
        cycles -= 1
    return cycles * c


@dataclass
class _Queued:
    owner: int
    frame: bytes
    dest: int  # vehicle index for a downlink frame, -1 for the controller
    key: str | None = None  # a newer frame of the same key replaces this one while queued


@dataclass
class TdmaChannel:
    """The medium, in simulated time. Owners 0..N-1 are vehicles, N the controller.

    ``send`` queues a frame at its owner; ``reserve`` gives a vehicle an uplink slot in a
    cycle; ``advance(t)`` runs every slot started by t and returns what was heard, as
    (arrival time, owner, dest, frame)."""

    profile: TdmaProfile
    vehicles: int
    queues: list[deque[_Queued]] = field(default_factory=list)
    reservations: dict[int, int] = field(default_factory=dict)  # global slot -> vehicle
    downlink: dict[int, tuple[int, int]] = field(default_factory=dict)  # cycle -> booked
    next_slot: int = 0
    dropped: int = 0
    carried_bytes: int = 0
    slots_used: int = 0
    polls: int = 0
    superseded: int = 0  # queued frames replaced by a newer one of the same key

    def __post_init__(self) -> None:
        self.queues = [deque() for _ in range(self.vehicles + 1)]

    @property
    def per_cycle(self) -> int:
        return self.profile.uplink_slots + 1

    def send(self, owner: int, frame: bytes, dest: int = -1, key: str | None = None) -> None:
        if len(frame) > self.profile.frame_bytes:
            self.dropped += 1  # can never be sent: counted, like any loss
            return
        q = self.queues[owner]
        if key is not None:
            stale = [item for item in q if item.key == key and item.dest == dest]
            for item in stale:
                q.remove(item)
            self.superseded += len(stale)
        q.append(_Queued(owner, frame, dest, key))

    def slot_start(self, slot: int) -> float:
        return slot * self.profile.slot_s

    def reserve(self, vehicle: int, cycle: int, answer_bytes: int = 0) -> int | None:
        """A free uplink slot j of ``cycle`` for ``vehicle``, and room for its answer
        (``answer_bytes``) in the cycle's downlink slot; None if either is full. The latest
        uplink slot first: the later the request, the shorter the lead it is planned over."""
        if cycle * self.per_cycle < self.next_slot:
            return None  # (part of) that cycle has run
        booked, frames = self.downlink.get(cycle, (0, 0))
        if booked + answer_bytes > self.profile.frame_bytes or \
                frames + 1 > self.profile.frames_per_slot:
            return None
        for j in reversed(range(self.profile.uplink_slots)):
            slot = cycle * self.per_cycle + j
            if slot not in self.reservations:
                self.reservations[slot] = vehicle
                self.downlink[cycle] = (booked + answer_bytes, frames + 1)
                return j
        return None

    def owner_of(self, slot: int) -> int | None:
        """The downlink's (N), the reserving vehicle's, or, for a slot nobody reserved, the
        next vehicle in a round-robin poll (so a vehicle with no slot, e.g. in failsafe,
        is heard within N such slots)."""
        if slot % self.per_cycle == self.profile.uplink_slots:
            return self.vehicles  # the downlink
        if slot in self.reservations:
            return self.reservations[slot]
        if not self.vehicles:
            return None
        self._poll = (getattr(self, "_poll", -1) + 1) % self.vehicles
        self.polls += 1
        return self._poll

    def advance(self, t: float) -> list[tuple[float, int, int, bytes]]:
        """Run every slot that has started by ``t`` (its frames are sent at its start)."""
        out = []
        while self.slot_start(self.next_slot) <= t + 1e-9:
            slot = self.next_slot
            self.next_slot += 1
            owner = self.owner_of(slot)
            self.reservations.pop(slot, None)
            if owner is None:
                continue
            q = self.queues[owner]
            used = n = 0
            while q and n < self.profile.frames_per_slot and \
                    used + len(q[0].frame) <= self.profile.frame_bytes:
                item = q.popleft()
                used += len(item.frame)
                n += 1
                out.append((self.slot_start(slot) + self.profile.delay_s, item.owner,
                            item.dest, item.frame))
            if n:
                self.slots_used += 1
                self.carried_bytes += used
        return out
