"""The two sides of one demand-assigned channel (``model.dtdma``), apart, as
``stmpc.bench.tdma_link`` has them for the fixed cycle: in one process
(``stmpc.bench.channel.run_demand_channel``) or in two over Zenoh
(``stmpc.bench.channel_procs``), through the same code.

- :class:`DemandMaster` is the shore: the Controllers and their codecs. It hears a vehicle's
  frame, answers it, and books the vehicle's next uplink (a grant) through the medium's
  bookings, which it reaches through ``booking`` (the channel itself in one process, a call
  over Zenoh in two). It signs an answer when the medium broadcasts it (``sign``).
- :class:`DemandMedium` is the water: the vehicles, their codecs and the medium
  (:class:`model.dtdma.DemandChannel`, which holds every booking).

Both keep one simulated clock: the signing stamps are a shared epoch plus simulated time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol

from stmpc.controller.controller import Controller
from stmpc.controller.fleet import set_lead
from stmpc.controller.policies import make_policy
from stmpc.controller.slots import GrantPolicy
from stmpc.model.dtdma import DemandChannel, max_part_samples, min_lead_s, occupancy_s
from stmpc.model.scenario import Scenario
from stmpc.model.tdma import BYTES_PER_SAMPLE, TRAJECTORY_FRAME_BYTES, TdmaProfile
from stmpc.protocol import (Codec, ContentLimits, InputTrajectory, VehicleState,
                            VehicleStatus, derive_key, wire_size)
from stmpc.protocol.broadcast import NO_GRANT, PART_BYTES, unpack_broadcast
from stmpc.protocol.errors import RemoteProtocolError
from stmpc.protocol.wire import CRC_LEN, HEADER_LEN, LAYOUTS, SIGNATURE_LEN
from stmpc.vehicle_sim.vehicle import Vehicle

__all__ = ["Booking", "DemandMaster", "DemandMedium", "DemandPlan", "max_frame",
           "part_bytes_of"]


class Booking(Protocol):
    """What the shore asks of the medium's bookings (``DemandChannel``'s own methods)."""

    def grant(self, vehicle: int, due_s: float, part_bytes: int, not_before_s: float,
              max_lead_s: float, sample_s: float) -> float | None: ...

    def poll(self, vehicle: int, at_s: float) -> float: ...


def max_frame(kind: type) -> int:
    """The largest signed frame of a message kind."""
    lay = next(lay for lay in LAYOUTS.values() if lay.kind is kind)
    return HEADER_LEN + lay.max_len + CRC_LEN + SIGNATURE_LEN


def part_bytes_of(msg: InputTrajectory) -> int:
    return wire_size(msg, signed=True) - HEADER_LEN - CRC_LEN - SIGNATURE_LEN + PART_BYTES


class DemandPlan:
    """The timing both sides derive from the scenario and the preset, the same way."""

    def __init__(self, scenario: Scenario, profile: TdmaProfile, n: int) -> None:
        period_s = scenario.dt
        self.period_ms = scenario.run.period_ms
        self.up_bytes = max_frame(VehicleState)
        self.lead_min = max(1, math.ceil(min_lead_s(profile, self.up_bytes) / period_s - 1e-9))
        self.cap = min(max_part_samples(profile), scenario.ocp.horizon_samples)
        self.status_bytes = max_frame(VehicleStatus)
        # a contention slot every 5 of its lengths at most (<= 20 % of the medium), whole
        # samples
        self.every = math.ceil(5 * occupancy_s(profile, self.status_bytes) / period_s
                               - 1e-9) * period_s
        launch_ms = round(profile.cycle_s * 1000)  # one START a TDMA cycle, as on fixed TDMA
        self.start_lead_ms = (self.lead_min + 1) * self.period_ms
        sub_ms = self.period_ms // scenario.disturbance.substeps
        # each vehicle begins a contention slot's length into its launch cycle (on the
        # substep grid): past the contention slot there, where the cycle is a whole number
        join_ms = -(-round(occupancy_s(profile, self.status_bytes) * 1000) // sub_ms) * sub_ms
        self.offsets_ms = [i * launch_ms + join_ms for i in range(n)]
        self.limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)


def _grant(channel: Booking, i: int, reply: InputTrajectory, offset_ms: int,
           period_ms: int, lead_ms: int, unreserved: list[int]) -> InputTrajectory:
    """Grant vehicle i's next uplink for ``reply``'s next trigger; move t_{n+1} earlier to
    the nearest instant a grant exists for if need be; failing that, poll the vehicle when it
    asks at the plan's end (a late answer, counted in ``unreserved``). The answer is booked at
    its own size plus 2 samples."""
    need = part_bytes_of(reply) + 2 * BYTES_PER_SAMPLE
    start, wanted = reply.start_ms, reply.next_trigger_ms
    end = start + reply.count * reply.period_ms
    # the rule's trigger or an earlier one: the MAC never moves a trigger later than the rule
    # decided (that would stretch every rule, periodic too, to what the channel allows)
    for due in range(wanted, start, -period_ms):
        # any lead that leaves the request after this plan's start (the vehicle tracks it)
        us = channel.grant(i, (offset_ms + due) / 1000, need, (offset_ms + start) / 1000,
                           math.inf, period_ms / 1000)
        if us is not None:
            if due != wanted:
                reply = replace(reply, next_trigger_ms=due)
            return reply
    # none in time: the vehicle asks at the plan's end with its lead as it is (no grant in its
    # part); poll it then, at the first free slot (a late answer, not a lost vehicle)
    channel.poll(i, (offset_ms + end - lead_ms) / 1000)
    unreserved[0] += 1
    return replace(reply, next_trigger_ms=end)


def _keys(fleet_key: bytes, i: int) -> tuple[bytes, bytes]:
    return (derive_key(fleet_key, f"auv{i + 1}", "uplink"),
            derive_key(fleet_key, f"auv{i + 1}", "downlink"))


class DemandMaster:
    """The shore of a demand-assigned channel: vehicle i's START slot and its answer's place
    are booked at launch (the master launches the fleet); with every answer after, it grants
    the vehicle's next uplink: the latest slot whose broadcast is heard by t_{n+1}, one already
    booked first (else an earlier trigger, never a later one; else a poll at the first free
    slot once the vehicle asks at the plan's end: a late answer)."""

    def __init__(self, scenario: Scenario, policy: str, n: int, profile: TdmaProfile,
                 fleet_key: bytes, epoch: float) -> None:
        self.plan = p = DemandPlan(scenario, profile, n)
        self.sim = 0.0
        self.epoch = epoch
        self.controllers: list[Controller] = []
        self.codecs: list[Codec] = []
        for i in range(n):
            pol = GrantPolicy(make_policy(policy, scenario), p.lead_min, p.lead_min + 2, p.cap)
            c = Controller(scenario, pol, lead_ms=p.start_lead_ms)  # (its shared_ocp copy)
            pol.current_lead = lambda c=c: c.min_interval
            self.controllers.append(c)
            up, down = _keys(fleet_key, i)
            self.codecs.append(Codec(system_id=255, key=down, verify_key=up,
                                     clock=lambda: self.epoch + self.sim, limits=p.limits))
        self.answers: list[InputTrajectory] = []  # by reference: what sign() encodes
        self.refused = 0
        self.unreserved = [0]
        self.run_ids = [0] * n

    def hear(self, owner: int, frame: bytes, arrival: float,
             booking: Booking) -> tuple[int, int] | None:
        """Vehicle ``owner``'s frame heard at ``arrival``: (a reference to the answer, its
        part's size) for the medium to place in a broadcast, or None."""
        self.sim = arrival
        try:
            msg = self.codecs[owner].decode(frame)
        except RemoteProtocolError:
            self.refused += 1
            return None
        if not isinstance(msg, VehicleState):
            return None
        c = self.controllers[owner]
        self.run_ids[owner] = msg.run_id
        set_lead(c, msg.lead_ms)
        reply = c.on_state(msg)
        if reply is None:
            return None
        reply = replace(reply, target_system=owner % 250 + 1, run_id=msg.run_id,
                        request_id=msg.request_id)
        if reply.count:
            reply = _grant(booking, owner, reply, self.plan.offsets_ms[owner],
                           self.plan.period_ms, msg.lead_ms, self.unreserved)
        self.answers.append(reply)
        return len(self.answers) - 1, part_bytes_of(reply)

    def sign(self, owner: int, ref: int, t_s: float) -> bytes:
        """The answer ``ref``, signed at ``t_s`` (its broadcast's start)."""
        self.sim = t_s
        return self.codecs[owner].encode(self.answers[ref])


class DemandMedium:
    """The vehicles and the medium: vehicle i begins at i TDMA cycles of the preset (one START
    a cycle, a fleet launched in turn) and sends its START in the slot booked at launch; it
    reads its grant in its part of the broadcast and asks that many whole samples before
    t_{n+1}."""

    def __init__(self, scenario: Scenario, seeds: list[int], profile: TdmaProfile,
                 fleet_key: bytes, epoch: float, mac_seed: int = 0) -> None:
        self.scenario = scenario
        n = len(seeds)
        self.plan = p = DemandPlan(scenario, profile, n)
        self.sim = 0.0
        self.vehicles = [Vehicle(scenario, seed, lead_ms=p.start_lead_ms, slotted=True)
                         for seed in seeds]
        self.codecs = []
        for i in range(n):
            up, down = _keys(fleet_key, i)
            self.codecs.append(Codec(system_id=i % 250 + 1, key=up, verify_key=down,
                                     clock=lambda: epoch + self.sim, limits=p.limits))
        self.sign: Callable[[int, int, float], bytes] = lambda i, ref, t: b""
        self.channel = DemandChannel(profile, n, lambda i, ref, t: self.sign(i, ref, t),
                                     p.up_bytes, p.every, p.status_bytes, seed=mac_seed)
        start_part = PART_BYTES + TRAJECTORY_FRAME_BYTES - 25 + BYTES_PER_SAMPLE * p.cap
        for i in range(n):  # each START's slot and its answer's place, booked at launch
            self.channel.join(i, p.offsets_ms[i] / 1000,
                              (p.offsets_ms[i] + p.start_lead_ms) / 1000, start_part)
        self.refused = 0

    def run(self, hear: Callable[[int, bytes, float], tuple[int, int] | None],
            sign: Callable[[int, int, float], bytes],
            accepted: Callable[[int, InputTrajectory], None] = lambda i, t: None,
            carried: Callable[[int, str, bytes], None] = lambda i, k, f: None) -> None:
        """Run every vehicle to its end. ``hear(owner, frame, arrival)`` is the shore;
        ``sign(owner, ref, t_s)`` signs an answer it made; ``accepted(i, plan)`` is told of
        each plan vehicle i takes; ``carried(i, kind, frame)`` of each frame heard to or from
        vehicle i (an answer: its rebuilt signed frame)."""
        self.sign = sign
        n = len(self.vehicles)
        channel, vehicles, period_ms = self.channel, self.vehicles, self.plan.period_ms
        tick = self.scenario.dt / self.scenario.disturbance.substeps
        by_tag: dict[int, list[int]] = {}
        for i in range(n):
            by_tag.setdefault(i % 250 + 1, []).append(i)
        kinds: dict[bytes, str] = {}

        def heard(arrival: float, owner: int, dest: int, data: bytes) -> None:
            self.sim = arrival
            if dest == -1:  # the master hears vehicle `owner`
                carried(owner, kinds.pop(data, "state"), data)
                got = hear(owner, data, arrival)
                if got is not None:
                    channel.answer(owner, got[0], got[1], arrival)
                return
            try:
                parts = unpack_broadcast(data)
            except RemoteProtocolError:
                self.refused += 1
                return
            for part in parts:
                for i in by_tag.get(part.tag, []):
                    try:
                        traj = self.codecs[i].decode(part.frame)
                    except RemoteProtocolError:
                        self.refused += 1
                        continue
                    carried(i, "trajectory", part.frame)
                    if not isinstance(traj, InputTrajectory) or not vehicles[i].receive(traj):
                        continue
                    accepted(i, traj)
                    if part.grant != NO_GRANT:  # ask the whole samples before t_{n+1} named
                        vehicles[i].lead_ms = -(-part.grant * 10 // period_ms) * period_ms

        started = [False] * n
        left = [False] * n
        g = 0
        while not all(v.done for v in vehicles):
            now = g * tick
            now_ms = round(now * 1000)
            channel.advance(now, heard)
            self.sim = now
            for i, v in enumerate(vehicles):
                if v.done and not left[i]:
                    left[i] = True
                    channel.leave(i)
                if v.done or now_ms < self.plan.offsets_ms[i]:
                    continue
                out = [] if started[i] else v.begin()
                started[i] = True
                out += v.substep()
                for msg in out:
                    # latest-value queues: a newer state or status replaces the one queued
                    key = "state" if isinstance(msg, VehicleState) else "status"
                    frame = self.codecs[i].encode(msg)
                    kinds[frame] = key
                    channel.send(i, frame, key=key)
            g += 1

    def figures(self, master_refused: int = 0) -> dict[str, Any]:
        c, p = self.channel, self.plan
        return {"sent_bytes": c.sent_bytes, "dropped": c.dropped,
                "refused": self.refused + master_refused, "collisions": c.collisions,
                "contention_frames": c.contention_frames, "broadcasts": c.broadcasts,
                "parts": c.parts, "grants_unused": c.grants_unused,
                "overflowed": c.overflowed, "polls": c.polls,
                "contention_taken": c.contention_taken, "airtime_used_s": c.airtime_used_s,
                "lead_min_samples": p.lead_min, "samples_cap": p.cap,
                "contention_every_s": p.every}

