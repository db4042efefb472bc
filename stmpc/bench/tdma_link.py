"""The two sides of one fixed-cycle TDMA channel (``model.tdma``), apart, so that they run in
one process (``stmpc.bench.channel.run_shared_channel``) or in two over Zenoh
(``stmpc.bench.channel_procs``) through the same code.

- :class:`TdmaMaster` is the shore: the N Controllers, their codecs, and the schedule (which
  uplink slot each vehicle asks in, room for its answer in the downlink). It hears a vehicle's
  frame and returns the signed answer, the slot it reserved for the vehicle's next request, and
  the lead that request goes with.
- :class:`TdmaMedium` is the water: the N vehicles, their codecs, and the medium, slot by slot,
  in simulated time. It carries each frame in its owner's slot and hands what the shore hears
  to ``hear``.

The schedule travels with the downlink broadcast in a real deployment; here it is handed back
beside the answer (out of band), and the medium applies it before the next slot runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from stmpc.controller.controller import Controller
from stmpc.controller.fleet import set_lead
from stmpc.controller.policies import make_policy
from stmpc.controller.slots import SlotPolicy
from stmpc.model.scenario import Scenario
from stmpc.model.tdma import TdmaChannel, TdmaProfile, max_samples
from stmpc.protocol import (Codec, ContentLimits, InputTrajectory, VehicleState, derive_key)
from stmpc.vehicle_sim.vehicle import Vehicle

__all__ = ["Heard", "TdmaMaster", "TdmaMedium", "cycle_samples"]


@dataclass(frozen=True)
class Heard:
    """What the shore does with one frame it heard: its answer (a signed frame, or None), the
    global uplink slot it reserved for the vehicle's next request (or None), and the lead, ms,
    that request goes with, for the answer of that trajectory id (or None)."""

    answer: bytes | None = None
    slot: int | None = None
    trajectory_id: int = 0
    lead_ms: int | None = None


def cycle_samples(scenario: Scenario, profile: TdmaProfile) -> int:
    cycle_ms = round(profile.cycle_s * 1000)
    if cycle_ms % scenario.run.period_ms:
        raise ValueError(f"preset {profile.name}: its {profile.cycle_s} s cycle is not a whole "
                         f"number of {scenario.dt} s samples")
    return cycle_ms // scenario.run.period_ms


def _codec(fleet_key: bytes, i: int, side: str, limits: ContentLimits) -> Codec:
    up = derive_key(fleet_key, f"auv{i + 1}", "uplink")
    down = derive_key(fleet_key, f"auv{i + 1}", "downlink")
    if side == "vehicle":
        return Codec(system_id=i % 250 + 1, key=up, verify_key=down, clock=time.time,
                     limits=limits)
    return Codec(system_id=255, key=down, verify_key=up, clock=time.time, limits=limits)


class TdmaMaster:
    """The shore side: vehicle i starts at the beginning of cycle i, so its START goes in that
    cycle's first uplink slot (reserved here); every later request goes in the slot reserved
    when its previous answer was made (the latest free one by t_{n+1}, else an earlier cycle,
    else a later one the plan still covers; failing all three, the request waits for a free
    slot)."""

    def __init__(self, scenario: Scenario, policy: str, n: int, profile: TdmaProfile,
                 fleet_key: bytes) -> None:
        self.scenario, self.profile = scenario, profile
        c_samples = cycle_samples(scenario, profile)
        self.cycle_ms = c_samples * scenario.run.period_ms
        cap = min(max_samples(profile), scenario.ocp.horizon_samples)
        limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
        self.booking = TdmaChannel(profile, n)  # the schedule: reservations, downlink room
        self.controllers: list[Controller] = []
        self.codecs: list[Codec] = []
        self.offsets_ms = [i * self.cycle_ms for i in range(n)]
        for i in range(n):
            pol = SlotPolicy(make_policy(policy, scenario), scenario.dt, profile.cycle_s,
                             c_samples, cap)
            self.controllers.append(Controller(scenario, pol, lead_ms=self.cycle_ms))
            self.codecs.append(_codec(fleet_key, i, "controller", limits))
            self.booking.reserve(i, i)
        self.unreserved = 0
        self.run_ids = [0] * n  # each vehicle's run, as its states name it

    def hear(self, owner: int, frame: bytes, next_slot: int) -> Heard:
        """Vehicle ``owner``'s frame, heard while the medium's next slot is ``next_slot``."""
        self.booking.next_slot = next_slot
        msg = self.codecs[owner].decode(frame)
        if not isinstance(msg, VehicleState):
            return Heard()
        c = self.controllers[owner]
        self.run_ids[owner] = msg.run_id
        set_lead(c, msg.lead_ms)
        reply = c.on_state(msg)
        if reply is None:
            return Heard()
        reply = replace(reply, target_system=owner % 250 + 1, run_id=msg.run_id,
                        request_id=msg.request_id)
        slot = lead = None
        if reply.count:
            # the next answer is booked at the size of this one, plus 2 samples
            need = len(self.codecs[owner].encode(reply)) + 6
            reply, slot, lead = self._reserve(owner, reply, need)
            if lead is None:
                self.unreserved += 1
        return Heard(self.codecs[owner].encode(reply), slot, reply.trajectory_id, lead)

    def _reserve(self, i: int, reply: InputTrajectory,
                 need: int) -> tuple[InputTrajectory, int | None, int | None]:
        """Reserve vehicle i's next uplink slot for ``reply``; move t_{n+1} to it if need be.
        Returns the (possibly re-timed) reply, the global slot and the lead the vehicle asks
        with (None, None: no slot)."""
        profile, cycle_ms = self.profile, self.cycle_ms
        slot_ms = round(profile.slot_s * 1000)
        first = reply.start_ms // cycle_ms  # cycles (vehicle clock) ending at (k + 1) C
        end_ms = reply.start_ms + reply.count * reply.period_ms  # the plan's inputs run out
        wanted = reply.next_trigger_ms // cycle_ms - 1
        latest = (end_ms - cycle_ms) // cycle_ms - 1  # still covered with a lead up to C
        order = list(range(wanted, first - 1, -1)) + list(range(wanted + 1, latest + 1))
        for k in order:
            cycle = k + self.offsets_ms[i] // cycle_ms
            j = self.booking.reserve(i, cycle, need)
            if j is not None:
                t_next = (k + 1) * cycle_ms
                if t_next != reply.next_trigger_ms:
                    reply = replace(reply, next_trigger_ms=t_next)
                lead = cycle_ms - j * slot_ms
                # measured at the sample boundary at or before the slot: a lead of whole
                # samples, which the vehicle tracks (theory 4.6); the state waits for its slot
                lead = -(-lead // reply.period_ms) * reply.period_ms
                return reply, cycle * self.booking.per_cycle + j, lead
        return reply, None, None


class TdmaMedium:
    """The vehicles and the medium, in simulated time: vehicle i's clock starts at its own
    cycle, and it asks with the lead its last answer's reservation gave (a START: lead C)."""

    def __init__(self, scenario: Scenario, seeds: list[int], profile: TdmaProfile,
                 fleet_key: bytes) -> None:
        self.scenario, self.profile = scenario, profile
        n = len(seeds)
        self.cycle_ms = cycle_samples(scenario, profile) * scenario.run.period_ms
        limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
        self.channel = TdmaChannel(profile, n)
        self.vehicles = [Vehicle(scenario, seed, lead_ms=self.cycle_ms, slotted=True)
                         for seed in seeds]
        self.codecs = [_codec(fleet_key, i, "vehicle", limits) for i in range(n)]
        self.offsets_ms = [i * self.cycle_ms for i in range(n)]  # one START a cycle
        for i in range(n):
            self.channel.reserve(i, i)
        self.sent_bytes = [0] * n  # per vehicle, both ways: its frames and the frames to it

    def run(self, hear: Callable[[int, bytes, int], Heard],
            accepted: Callable[[int, InputTrajectory], None] = lambda i, t: None,
            carried: Callable[[int, str, bytes], None] = lambda i, k, f: None) -> None:
        """Run every vehicle to its end; ``hear(owner, frame, next_slot)`` is the shore,
        ``accepted(i, plan)`` is told of each plan vehicle i takes, and ``carried(i, kind,
        frame)`` of each frame the medium delivers to or from vehicle i ("state", "status" or
        "trajectory"), at its arrival."""
        n = len(self.vehicles)
        tick = self.scenario.dt / self.scenario.disturbance.substeps
        channel, vehicles = self.channel, self.vehicles
        next_lead: dict[tuple[int, int], int] = {}  # (vehicle, trajectory id) -> next lead
        kinds: dict[bytes, str] = {}  # an uplink frame queued -> what it is
        pending: list[tuple[float, int, int, bytes]] = []
        started = [False] * n
        g = 0
        while not all(v.done for v in vehicles):
            now = g * tick
            now_ms = round(now * 1000)
            keep = []
            for arrival, owner, dest, frame in pending:
                if arrival > now + 1e-9:
                    keep.append((arrival, owner, dest, frame))
                    continue
                self.sent_bytes[owner if dest < 0 else dest] += len(frame)
                carried(owner if dest < 0 else dest,
                        kinds.pop(frame, "state") if dest < 0 else "trajectory", frame)
                if dest < 0:  # at the shore, from vehicle `owner`
                    h = hear(owner, frame, channel.next_slot)
                    if h.slot is not None:
                        channel.reservations[h.slot] = owner
                    if h.lead_ms is not None:
                        next_lead[(owner, h.trajectory_id)] = h.lead_ms
                    if h.answer is not None:
                        channel.send(n, h.answer, dest=owner)
                    continue
                traj = self.codecs[dest].decode(frame)
                if isinstance(traj, InputTrajectory) and vehicles[dest].receive(traj):
                    accepted(dest, traj)
                    lead = next_lead.pop((dest, traj.trajectory_id), None)
                    if lead is not None:
                        vehicles[dest].lead_ms = lead
            pending = keep
            for i, v in enumerate(vehicles):
                if v.done or now_ms < self.offsets_ms[i]:
                    continue
                out = [] if started[i] else v.begin()
                started[i] = True
                out += v.substep()
                for msg in out:
                    # a newer state supersedes a queued older one (its answer would be late)
                    key = "state" if isinstance(msg, VehicleState) else None
                    frame = self.codecs[i].encode(msg)
                    kinds[frame] = key or "status"
                    channel.send(i, frame, key=key)
            pending += channel.advance(now)
            g += 1

    def figures(self) -> dict[str, Any]:
        c = self.channel
        return {"sent_bytes": self.sent_bytes, "dropped": c.dropped,
                "superseded": c.superseded, "slots_used": c.slots_used,
                "carried_bytes": c.carried_bytes, "cycle_s": self.profile.cycle_s}
