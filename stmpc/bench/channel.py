"""`stmpc bench channel`: how many vehicles ONE emulated acoustic channel (a TDMA preset of
``model.tdma``) carries to xi_f, per trigger policy.

In process and in simulated time (the channel, not the CPU, is the limit here): N vehicles
(each a real :class:`Vehicle` with its own signing key and codec) and their N
:class:`Controller` objects topside share one half-duplex medium; every frame is encoded,
queued for its owner's slot, carried or held by the slot's byte and frame limits, and decoded
on arrival. Vehicle i's clock starts at its own slot and it asks with lead L_i (the time from
its slot to the downlink slot's end), so requests leave in its slot; every policy's interval
is snapped to the slot (:class:`controller.slots.SlotPolicy`), ``periodic`` included (it then
asks every cycle).

A size N is carried when every vehicle reaches xi_f in every trial; the trials at N give
``seeds`` vehicle-runs at least (seeds 0, 1, ... handed out N at a time), so each size is
judged on >= 20 disturbance draws by default. ``vehicles_carried`` is the largest N carried,
found by trying N = 1, 2, ... up to the first that is not (the count is not monotone in
principle; the first failure is where it stops, and the JSON says which N failed).
"""

from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import replace
from typing import Any

from stmpc.controller.controller import Controller
from stmpc.controller.ocp import Ocp
from stmpc.controller.fleet import set_lead
from stmpc.controller.policies import make_policy
from stmpc.controller.slots import GrantPolicy
from stmpc.model.dtdma import DemandChannel, max_part_samples, min_lead_s, occupancy_s
from stmpc.model.scenario import Scenario
from stmpc.model.tdma import BYTES_PER_SAMPLE, PRESETS, TRAJECTORY_FRAME_BYTES, TdmaProfile
from stmpc.protocol import (Codec, ContentLimits, InputTrajectory, Mode, VehicleState,
                            VehicleStatus, derive_key, wire_size)
from stmpc.protocol.broadcast import NO_GRANT, PART_BYTES, unpack_broadcast
from stmpc.protocol.errors import RemoteProtocolError
from stmpc.protocol.wire import CRC_LEN, HEADER_LEN, LAYOUTS, SIGNATURE_LEN
from stmpc.simulate import check_sub_bounds, plan_desync
from stmpc.bench.tdma_link import TdmaMaster, TdmaMedium
from stmpc.vehicle_sim.vehicle import Vehicle

__all__ = ["DEFAULT_PRESET", "MACS", "POLICIES", "brief", "run_channel_bench",
           "run_demand_channel", "run_shared_channel"]

DEFAULT_PRESET = "whoi-psk-1s"
POLICIES = ("tube", "structured", "periodic", "fixed")
MACS = ("tdma", "dtdma")


def run_shared_channel(scenario: Scenario, policy: str, seeds: list[int],
                       profile: TdmaProfile) -> dict[str, Any]:
    """N = len(seeds) vehicles on one channel; per vehicle: in xi_f, late plans, dry samples.
    The shore (:class:`TdmaMaster`) and the vehicles with the medium (:class:`TdmaMedium`) in
    this process; ``stmpc.bench.channel_procs`` runs the same two in two processes."""
    fleet_key = os.urandom(32)
    master = TdmaMaster(scenario, policy, len(seeds), profile, fleet_key)
    medium = TdmaMedium(scenario, seeds, profile, fleet_key)
    desyncs = [0] * len(seeds)

    def accepted(i: int, traj: InputTrajectory) -> None:
        desyncs[i] += int(plan_desync(medium.vehicles[i], master.controllers[i], traj) > 1e-9)

    medium.run(master.hear, accepted)
    runs = _runs(scenario, medium.vehicles, master.controllers, desyncs)
    return {"runs": runs, **medium.figures(), "unreserved": master.unreserved,
            "snapped": sum(c.policy.snapped for c in master.controllers)}


def run_demand_channel(scenario: Scenario, policy: str, seeds: list[int],
                       profile: TdmaProfile, mac_seed: int = 0) -> dict[str, Any]:
    """N = len(seeds) vehicles on one demand-assigned channel (``model.dtdma``).

    Vehicle i begins at i TDMA cycles of the preset (one START a cycle, as on fixed TDMA: a
    fleet launched in turn) and sends its START in a slot booked for it at launch; the master
    answers in the first broadcast to come and, with every answer, grants the vehicle's next
    uplink: the latest slot whose broadcast is heard by t_{n+1}, one already booked first (else
    an earlier trigger, never a later one; else a poll at the first free slot once the vehicle
    asks at the plan's end: a late answer). The vehicle reads its grant in its part of the
    broadcast and asks that many whole samples before t_{n+1}. Every policy's interval is at least the shortest lead a grant gives
    (:class:`controller.slots.GrantPolicy`), ``periodic`` included."""
    n = len(seeds)
    period_s = scenario.dt
    period_ms = scenario.run.period_ms
    tick = period_s / scenario.disturbance.substeps
    up_bytes = _max_frame(VehicleState)
    lead_min = max(1, math.ceil(min_lead_s(profile, up_bytes) / period_s - 1e-9))
    cap = min(max_part_samples(profile), scenario.ocp.horizon_samples)
    status_bytes = _max_frame(VehicleStatus)
    # a contention slot every 5 of its lengths at most (<= 20 % of the medium), whole samples
    every = math.ceil(5 * occupancy_s(profile, status_bytes) / period_s - 1e-9) * period_s
    launch_ms = round(profile.cycle_s * 1000)  # one START a TDMA cycle, as on fixed TDMA
    start_lead_ms = (lead_min + 1) * period_ms
    sub_ms = period_ms // scenario.disturbance.substeps
    # each vehicle begins a contention slot's length into its launch cycle (on the substep
    # grid): past the contention slot there, where the cycle is a whole number of them
    join_ms = -(-round(occupancy_s(profile, status_bytes) * 1000) // sub_ms) * sub_ms
    fleet_key = os.urandom(32)
    limits = ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples)
    epoch = time.time()  # signing stamps: this run's epoch plus simulated time
    sim = [0.0]

    def clock() -> float:
        return epoch + sim[0]

    vehicles, controllers, vcodecs, ccodecs, offsets_ms = [], [], [], [], []
    for i, seed in enumerate(seeds):
        vehicles.append(Vehicle(scenario, seed, lead_ms=start_lead_ms, slotted=True))
        pol = GrantPolicy(make_policy(policy, scenario), lead_min, lead_min + 2, cap)
        controllers.append(Controller(scenario, pol, lead_ms=start_lead_ms,
                                      ocp=copy.copy(_ocp(scenario))))
        pol.current_lead = lambda c=controllers[-1]: c.min_interval
        up = derive_key(fleet_key, f"auv{i + 1}", "uplink")
        down = derive_key(fleet_key, f"auv{i + 1}", "downlink")
        vcodecs.append(Codec(system_id=i % 250 + 1, key=up, verify_key=down, clock=clock,
                             limits=limits))
        ccodecs.append(Codec(system_id=255, key=down, verify_key=up, clock=clock,
                             limits=limits))
        offsets_ms.append(i * launch_ms + join_ms)

    def encode(i: int, msg: object, t_s: float) -> bytes:
        sim[0] = t_s
        return ccodecs[i].encode(msg)  # type: ignore[arg-type]

    channel = DemandChannel(profile, n, encode, up_bytes, every, status_bytes,
                            seed=mac_seed)
    start_part = PART_BYTES + TRAJECTORY_FRAME_BYTES - 25 + BYTES_PER_SAMPLE * cap
    for i in range(n):  # each START's slot and its answer's place, booked at launch
        channel.join(i, offsets_ms[i] / 1000, (offsets_ms[i] + start_lead_ms) / 1000,
                     start_part)
    desyncs = [0] * n
    refused = [0]
    unreserved = [0]
    by_tag: dict[int, list[int]] = {}
    for i in range(n):
        by_tag.setdefault(i % 250 + 1, []).append(i)

    def heard(arrival: float, owner: int, dest: int, data: bytes) -> None:
        sim[0] = arrival
        if dest == -1:  # the master hears vehicle `owner`
            try:
                msg = ccodecs[owner].decode(data)
            except RemoteProtocolError:
                refused[0] += 1
                return
            if not isinstance(msg, VehicleState):
                return
            set_lead(controllers[owner], msg.lead_ms)
            reply = controllers[owner].on_state(msg)
            if reply is None:
                return
            reply = replace(reply, target_system=owner % 250 + 1, run_id=msg.run_id,
                            request_id=msg.request_id)
            if reply.count:
                reply = _grant(channel, owner, reply, offsets_ms[owner], period_ms,
                               msg.lead_ms, unreserved)
            channel.answer(owner, reply, part_bytes_of(reply), arrival)
            return
        try:
            parts = unpack_broadcast(data)
        except RemoteProtocolError:
            refused[0] += 1
            return
        for part in parts:
            for i in by_tag.get(part.tag, []):
                try:
                    traj = vcodecs[i].decode(part.frame)
                except RemoteProtocolError:
                    refused[0] += 1
                    continue
                if not isinstance(traj, InputTrajectory) or not vehicles[i].receive(traj):
                    continue
                desyncs[i] += int(plan_desync(vehicles[i], controllers[i], traj) > 1e-9)
                if part.grant != NO_GRANT:  # ask the whole samples before t_{n+1} it names
                    vehicles[i].lead_ms = -(-part.grant * 10 // period_ms) * period_ms

    started = [False] * n
    left = [False] * n
    g = 0
    while not all(v.done for v in vehicles):
        now = g * tick
        now_ms = round(now * 1000)
        channel.advance(now, heard)
        sim[0] = now
        for i, v in enumerate(vehicles):
            if v.done and not left[i]:
                left[i] = True
                channel.leave(i)
            if v.done or now_ms < offsets_ms[i]:
                continue
            out = [] if started[i] else v.begin()
            started[i] = True
            out += v.substep()
            for msg in out:
                # latest-value queues: a newer state or status replaces the one still queued
                key = "state" if isinstance(msg, VehicleState) else "status"
                channel.send(i, vcodecs[i].encode(msg), key=key)
        g += 1
    runs = _runs(scenario, vehicles, controllers, desyncs)
    return {"runs": runs, "sent_bytes": channel.sent_bytes, "dropped": channel.dropped,
            "refused": refused[0], "collisions": channel.collisions,
            "contention_frames": channel.contention_frames, "broadcasts": channel.broadcasts,
            "parts": channel.parts, "grants_unused": channel.grants_unused,
            "overflowed": channel.overflowed, "unreserved": unreserved[0],
            "polls": channel.polls, "contention_taken": channel.contention_taken,
            "airtime_used_s": channel.airtime_used_s, "lead_min_samples": lead_min,
            "samples_cap": cap, "contention_every_s": every,
            "snapped": sum(c.policy.snapped for c in controllers)}


_OCPS: dict[int, tuple[Scenario, Ocp]] = {}


def _ocp(scenario: Scenario) -> Ocp:
    """One built OCP per scenario, shared by the controllers of every run (each holds a
    copy with its own warm start, as the fleet controller's do: its CasADi functions are
    built once; one thread calls them)."""
    key = id(scenario)
    if key not in _OCPS or _OCPS[key][0] is not scenario:
        _OCPS.clear()
        _OCPS[key] = (scenario, Ocp(scenario))
    return _OCPS[key][1]


def _max_frame(kind: type) -> int:
    """The largest signed frame of a message kind."""
    lay = next(lay for lay in LAYOUTS.values() if lay.kind is kind)
    return HEADER_LEN + lay.max_len + CRC_LEN + SIGNATURE_LEN


def part_bytes_of(msg: InputTrajectory) -> int:
    return wire_size(msg, signed=True) - HEADER_LEN - CRC_LEN - SIGNATURE_LEN + PART_BYTES


def _grant(channel: DemandChannel, i: int, reply: InputTrajectory, offset_ms: int,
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


def _runs(scenario: Scenario, vehicles: list[Vehicle], controllers: list[Controller],
          desyncs: list[int]) -> list[dict[str, Any]]:
    runs = []
    for v, c, d in zip(vehicles, controllers, desyncs, strict=True):
        checked, exceeded = check_sub_bounds(scenario, v.history, c.bounds_sub,
                                             c.lead_bounds_sub, late_starts=v.late_starts)
        first = next((t[0] for t in v.transitions if t[2] == Mode.MPC), None)
        runs.append({"in_terminal_set": bool(scenario.in_terminal_set(v.history.states[v.k])),
                     "late": v.late, "dry_samples": v.dry_samples, "plan_desyncs": d,
                     "first_plan_sample": first,
                     "bound_checks": checked, "bound_exceedances": exceeded,
                     "eq24_checks": c.lyapunov_checks, "eq24_violations": c.lyapunov_violations})
    return runs


def _carried(scenario: Scenario, policy: str, profile: TdmaProfile, draws: int,
             max_vehicles: int, mac: str = "tdma", processes: bool = False) -> dict[str, Any]:
    """The largest N carried (every vehicle in xi_f and 0 dry samples in every trial at N),
    trying N = 1, 2, ... up to the first N not carried. Bits per vehicle-mission (both ways,
    every transmission) over the trials at the largest N carried (N = 1 if none); dry samples
    and vehicles in xi_f of the trial that failed (of the last trial where none failed)."""
    if processes:
        from stmpc.bench.channel_procs import run_shared_channel_procs as run
    else:
        run = run_shared_channel if mac == "tdma" else run_demand_channel
    best = 0
    failed_at = None
    checks = {"bound_checks": 0, "bound_exceedances": 0, "eq24_checks": 0,
              "eq24_violations": 0, "late_plans": 0,
              "plan_desyncs": 0}  # over every run made for this policy
    unchecked: set[str] = set()
    bits: list[int] = []
    last: list[dict[str, Any]] = []
    dropped = 0
    for n in range(1, max_vehicles + 1):
        trials = math.ceil(draws / n)
        ok = True
        at_n: list[int] = []
        for r in range(trials):
            res = run(scenario, policy, list(range(r * n, (r + 1) * n)), profile)
            for one in res["runs"]:
                for key in checks:
                    got = one.get("late" if key == "late_plans" else key)
                    if got is None:  # a check this runner does not make: not counted
                        unchecked.add(key)
                    else:
                        checks[key] += got
            at_n += [8 * b for b in res["sent_bytes"]]
            last, dropped = res["runs"], res["dropped"]
            # carried: in xi_f at the end, and never out of plan on the way (a vehicle that
            # sat in failsafe for want of a slot was not carried, even if it got there)
            if not all(one["in_terminal_set"] and one["dry_samples"] == 0
                       for one in res["runs"]):
                ok = False
                break
        if ok or n == 1:
            bits = at_n
        if not ok:
            failed_at = n
            break
        best = n
    out = {"vehicles_carried": best,
           "bits_per_vehicle_mission": round(sum(bits) / len(bits)) if bits else 0,
           "dry_samples": sum(one["dry_samples"] for one in last),
           "in_terminal_set": sum(one["in_terminal_set"] for one in last),
           "first_failure_at": failed_at,
           **{k: v for k, v in checks.items() if k not in unchecked}}
    if best == 0:
        one = last[0]
        first = one["first_plan_sample"]
        ran = "no plan ran" if first is None else f"the first plan ran from sample {first}"
        out["reason"] = (f"N = 1 is not carried: {ran} (of {scenario.run.samples} samples); "
                         f"{'in' if one['in_terminal_set'] else 'not in'} xi_f at the end, "
                         f"{one['dry_samples']} dry samples, {one['late']} late plans, "
                         f"frames dropped as larger than the channel carries: {dropped}")
    return out


def _infeasible(profile: TdmaProfile, mac: str, horizon: int,
                period_s: float) -> str | None:
    """Why no vehicle can be carried on this preset at all, or None."""
    state = _max_frame(VehicleState)
    if state > profile.frame_bytes:
        return (f"the largest signed state ({state} B) does not fit one "
                f"{profile.frame_bytes} B frame")
    if mac == "tdma":
        return None
    cap = min(max_part_samples(profile), horizon)
    lead = max(1, math.ceil(min_lead_s(profile, state) / period_s - 1e-9))
    if cap < 2 * lead:
        return (f"a request and its answer take {min_lead_s(profile, state):.1f} s on the air "
                f"({lead} samples of lead), a plan covers its interval and the lead past it "
                f"(>= {2 * lead} samples), one {profile.frame_bytes} B broadcast carries {cap}")
    return None


JSON_KEYS = ("vehicles_carried", "bits_per_vehicle_mission", "dry_samples", "in_terminal_set")


def run_channel_bench(scenario: Scenario, preset: str | None = None, seeds: int = 20,
                      max_vehicles: int = 32,
                      policies: tuple[str, ...] = POLICIES,
                      progress: Any = None, mac: str = "tdma",
                      processes: bool = False) -> dict[str, Any]:
    name = preset or DEFAULT_PRESET
    if name not in PRESETS:
        raise ValueError(f"unknown TDMA preset {name!r} (known: {', '.join(PRESETS)})")
    if mac not in MACS:
        raise ValueError(f"unknown MAC {mac!r} (known: {', '.join(MACS)})")
    if processes and mac != "tdma":
        raise ValueError("--processes runs the fixed-cycle MAC (tdma) only: the demand-"
                         "assigned one is not built for processes")
    profile = PRESETS[name]
    out: dict[str, Any] = {}
    why = _infeasible(profile, mac, scenario.ocp.horizon_samples, scenario.dt)
    for p in policies:
        if why is not None:
            r: dict[str, Any] = {"vehicles_carried": 0, "bits_per_vehicle_mission": 0,
                                 "dry_samples": 0, "in_terminal_set": 0, "reason": why}
        else:
            r = _carried(scenario, p, profile, seeds, max_vehicles, mac, processes)
        if progress is not None:
            progress(f"channel {name} {mac} {scenario.name}: {p}: {r['vehicles_carried']} "
                     f"vehicles carried (first failure at N = {r.get('first_failure_at')})")
        out[p] = r
    return {"preset": name, "scenario": scenario.name, "mac": mac, "policies": out,
            **({"processes": True} if processes else {})}


def brief(result: dict[str, Any]) -> dict[str, Any]:
    """The --json form: per policy the four figures (and the reason when none is carried)."""
    return {**result, "policies": {
        p: {k: r[k] for k in (*JSON_KEYS, "reason") if k in r}
        for p, r in result["policies"].items()}}
