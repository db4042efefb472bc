"""Many controllers, one fleet: signed member announcements, rendezvous assignment, the
vehicle's lease and its fence, failover after SIGKILL, controllers started together, and
keyless tokens that neither delay nor deny a real vehicle.

Unit tests drive the sans-IO parts (protocol.member, bus.membership with a clock of the
test's own, a real VehicleRunner under a lease); the fleet tests are real processes (router,
fleet controllers, fleet-sim) on loopback, waiting on the processes' own output."""

from __future__ import annotations

import signal
import subprocess
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from stmpc.bus.membership import LATE_S, Membership
from stmpc.bus.timeouts import LinkTimeouts
from stmpc.controller.bounds_log import read_bounds_log
from stmpc.controller.controller import Controller
from stmpc.controller.policies import make_policy
from stmpc.model.scenario import load_scenario
from stmpc.protocol import Codec, VehicleState, derive_key
from stmpc.protocol.keys import DOWNLINK, UPLINK
from stmpc.protocol.member import (
    Announcement,
    BadAnnouncement,
    MemberKeys,
    assign,
    controller_link_id,
    decode_announcement,
    encode_announcement,
)
from stmpc.simulate import check_desyncs, check_reported
from stmpc.vehicle_sim.runner import VehicleOptions, VehicleRunner
from tests.test_fleet import Fleet
from tests.procs import wait_in_stderr

FLEET_KEY = bytes(range(32))


# -- protocol.member -------------------------------------------------------------------------

def test_an_announcement_verifies_and_nothing_without_the_key_makes_one() -> None:
    keys = MemberKeys(FLEET_KEY)
    a = Announcement("c1", 7, 3, 1_700_000_000_000, standby=True)
    frame = encode_announcement(a, keys)
    assert decode_announcement(frame, MemberKeys(FLEET_KEY)) == a
    # another fleet's key, a flipped bit, another id in the same bytes: all refused
    with pytest.raises(BadAnnouncement):
        decode_announcement(encode_announcement(a, MemberKeys(bytes(32))), keys)
    for i in (3, len(frame) - 70, len(frame) - 1):
        bad = bytearray(frame)
        bad[i] ^= 1
        with pytest.raises(BadAnnouncement):
            decode_announcement(bytes(bad), keys)
    with pytest.raises(BadAnnouncement):
        decode_announcement(frame[:-1], keys)


def test_rendezvous_is_the_same_everywhere_and_moves_only_the_leavers_vehicles() -> None:
    ids = [f"auv{i}" for i in range(1, 201)]
    members = ["c1", "c2", "c3", "c4"]
    before = {v: assign(v, members) for v in ids}
    assert before == {v: assign(v, list(reversed(members))) for v in ids}  # order-free
    assert len(set(before.values())) == 4  # every member has a share
    after = {v: assign(v, ["c1", "c2", "c4"]) for v in ids}
    moved = [v for v in ids if before[v] != after[v]]
    assert moved and all(before[v] == "c3" for v in moved)
    assert assign("auv1", []) is None
    assert controller_link_id("") == 0 and 1 <= controller_link_id("c1") <= 254


# -- bus.membership --------------------------------------------------------------------------

class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _announce(cid: str, seq: int, wall_s: float, inc: int = 1, standby: bool = False) -> bytes:
    return encode_announcement(Announcement(cid, inc, seq, int(wall_s * 1000), standby),
                               MemberKeys(FLEET_KEY))


def test_membership_lives_on_proof_dies_on_silence_or_its_token() -> None:
    clock, wall = Clock(), Clock()
    wall.t = 1_800_000_000.0
    view = Membership(FLEET_KEY, LinkTimeouts(0.0), clock=clock, wall=wall)
    view.on_token("c1", True)  # a token alone makes no member
    assert view.live() == frozenset()
    assert view.on_announcement(_announce("c1", 1, wall.t)) is not None
    assert view.live() == {"c1"}
    assert view.on_announcement(_announce("c1", 1, wall.t)) is None  # the same one again
    assert view.counts["replayed"] == 1
    assert view.on_announcement(_announce("c2", 1, wall.t - 5)) is None  # recorded, old
    assert view.counts["stale"] == 1
    forged = bytearray(_announce("c2", 2, wall.t))
    forged[-1] ^= 1
    assert view.on_announcement(bytes(forged)) is None and view.counts["bad"] == 1
    assert view.live() == {"c1"}
    clock.t += LinkTimeouts(0.0).lease_timeout_s + 0.01  # silence: dead after the lease
    assert view.live() == frozenset()
    view.on_announcement(_announce("c1", 2, wall.t))
    assert view.live() == {"c1"}
    view.on_token("c1", False)  # its token went (killed, cut off): dead at once
    assert view.live() == frozenset()
    assert view.on_announcement(_announce("c1", 3, wall.t)) is None  # ... until it is back
    view.on_token("c1", True)
    view.on_announcement(_announce("c1", 4, wall.t))
    assert view.live() == {"c1"}
    # a standby counts only while no other member is live
    view.on_announcement(_announce("s1", 1, wall.t, standby=True))
    assert view.live() == {"c1"}
    view.on_token("c1", False)
    assert view.live() == {"s1"}


def test_a_live_members_late_announcements_keep_it_live_and_nothing_else_is_late() -> None:
    """A view handles a live member's announcements up to LATE_S late (its process starved:
    a backlog) and keeps it live; a first announcement, or one of a member already dead in
    this view, must be fresh."""
    clock, wall = Clock(), Clock()
    wall.t = 1_800_000_000.0
    lease = LinkTimeouts(0.0).lease_timeout_s
    view = Membership(FLEET_KEY, LinkTimeouts(0.0), clock=clock, wall=wall)
    assert view.on_announcement(_announce("c1", 1, wall.t)) is not None
    for n in range(2, 12):  # a backlog: each handled 3 s after it was made
        clock.t += 0.25
        wall.t += 0.25
        assert view.on_announcement(_announce("c1", n, wall.t - 3.0)) is not None
    assert view.live() == {"c1"} and view.counts["stale"] == 0
    assert view.on_announcement(_announce("c1", 12, wall.t - LATE_S - 1.5)) is None  # too late
    assert view.on_announcement(_announce("c2", 1, wall.t - 2.0)) is None  # a first one
    assert view.counts["stale"] == 2
    clock.t += lease + 0.01  # c1 silent: dead after the lease, as before ...
    wall.t += lease + 0.01
    assert view.live() == frozenset()
    assert view.on_announcement(_announce("c1", 13, wall.t - 2.0)) is None  # ... back on a
    assert view.on_announcement(_announce("c1", 14, wall.t)) is not None  # fresh one only
    assert view.live() == {"c1"}


def test_a_joining_announcement_makes_no_member_and_a_second_process_under_one_id_is_noted(
        ) -> None:
    clock, wall = Clock(), Clock()
    wall.t = 1_800_000_000.0
    keys = MemberKeys(FLEET_KEY)

    def joining(cid: str, seq: int, inc: int) -> bytes:
        return encode_announcement(Announcement(cid, inc, seq, int(wall.t * 1000),
                                                joining=True), keys)

    frame = joining("c2", 1, 9)
    assert decode_announcement(frame, keys).joining is True
    view = Membership(FLEET_KEY, LinkTimeouts(0.0), self_id="c1", self_incarnation=5,
                      clock=clock, wall=wall)
    assert view.on_announcement(frame) is None and view.live() == {"c1"}
    assert view.counts["joining"] == 1
    assert view.on_announcement(_announce("c2", 2, wall.t, inc=9)) is not None  # joined
    assert view.live() == {"c1", "c2"}
    assert view.on_announcement(_announce("c1", 1, wall.t, inc=5)) is None  # our own
    assert view.duplicate is None
    assert view.on_announcement(joining("c1", 1, 6)) is None  # another process, our id
    assert view.duplicate == (6, True) and view.counts["duplicate"] == 1
    view.duplicate = None
    assert view.on_announcement(_announce("c1", 2, wall.t, inc=6)) is None
    assert view.duplicate == (6, False) and view.live() == {"c1", "c2"}
    view.duplicate = None
    old = encode_announcement(Announcement("c1", 7, 1, int((wall.t - 5) * 1000)), keys)
    forged = bytearray(joining("c1", 1, 8))
    forged[-1] ^= 1
    for bad in (old, bytes(forged)):  # a recorded one, a forged one: no duplicate
        assert view.on_announcement(bad) is None
    assert view.duplicate is None


def test_the_lease_timeout_grows_with_the_link() -> None:
    slow = LinkTimeouts(4.0)  # 2 s each way
    assert slow.open_timeout_ms >= 2 * 4000 + 2000  # two round trips to open, with room
    assert slow.whois_s > 4.0
    # timed from arrival, the lease does not grow with the delay (only its variation would)
    assert slow.lease_timeout_s == LinkTimeouts(0.0).lease_timeout_s == 1.0
    assert LinkTimeouts(4.0, lease_s=9.0).lease_timeout_s == 9.0
    assert "lease 1.00 s (derived)" in slow.describe("x")
    # the target: 2 s plus one round trip, silent or killed
    assert slow.failover_killed_s < slow.failover_bound_s <= 2.0 + 4.0
    assert LinkTimeouts(0.0).failover_bound_s <= 2.0


# -- the vehicle's fence (a real VehicleRunner, lockstep, signed) -----------------------------

def _leased_runner(scenario: Any) -> tuple[VehicleRunner, list[Any]]:
    sent: list[Any] = []
    vid = "auv1"
    r = VehicleRunner(scenario, VehicleOptions(seed=0), lambda m, f: sent.append(m),
                      key=derive_key(FLEET_KEY, vid, UPLINK),
                      verify_key=derive_key(FLEET_KEY, vid, DOWNLINK), system_id=1)
    r.use_lease(lambda cid: derive_key(FLEET_KEY, vid, DOWNLINK, cid))
    return r, sent


def _started_under_c1(scenario: Any) -> tuple[VehicleRunner, frozenset[str], VehicleState,
                                               list[Any]]:
    """A leased runner whose holder is c1 of {c1, c2}, started: (runner, members, its first
    request, what it sent)."""
    r, sent = _leased_runner(scenario)
    members = frozenset({"c1", "c2"})
    r.set_holder("c1", members)
    r.start(0.0)
    start = sent[-1]
    assert isinstance(start, VehicleState)
    return r, members, start, sent


def _plan(r: VehicleRunner, scenario: Any, state: VehicleState, cid: str) -> bytes:
    c = Controller(scenario, make_policy("tube", scenario), lead_ms=state.lead_ms)
    reply = c.on_state(state)
    assert reply is not None
    reply = replace(reply, target_system=r.system_id, run_id=state.run_id,
                    request_id=state.request_id)
    codec = Codec(system_id=255, key=derive_key(FLEET_KEY, "auv1", DOWNLINK, cid),
                  link_id=controller_link_id(cid), clock=time.time)
    return codec.encode(reply)


def test_the_vehicle_takes_plans_from_its_holder_only_and_of_this_epoch(seed_scenario) -> None:
    r, members, start, sent = _started_under_c1(seed_scenario)
    r.frame(_plan(r, seed_scenario, start, "c2"))  # not the holder: refused
    assert r.codec.refused == {} and r.lease is not None
    assert r.lease.refused() == {"not_holder": 1} and r.vehicle.accepted == 0
    r.frame(_plan(r, seed_scenario, start, "c1"))
    assert r.vehicle.accepted == 1
    r.publish(r.vehicle.retry())  # it asks again (a request of epoch 1), still in sample 0
    asked = sent[-1]
    assert isinstance(asked, VehicleState) and r.vehicle.awaiting_ms is not None
    n = len(sent)
    r.set_holder("c2", members)  # the holder changes while it waits for an answer
    assert len(sent) == n + 2  # it asked the new holder at once (a retry goes out twice)
    retry = sent[-1]
    assert retry.request_id != asked.request_id
    r.frame(_plan(r, seed_scenario, asked, "c1"))  # the old holder: refused
    # the new one, for the request of epoch 1 that c1 answered: refused
    r.frame(_plan(r, seed_scenario, start, "c2"))
    assert r.lease.refused() == {"not_holder": 2, "old_epoch": 1} and r.codec.refused == {}
    assert r.vehicle.accepted == 1
    # the new holder's plans, for epoch 1's unanswered request and for this epoch's, in the
    # sample whose plan came from c1: refused (hand-over), each
    assert r.vehicle.k == 0
    r.frame(_plan(r, seed_scenario, asked, "c2"))
    r.frame(_plan(r, seed_scenario, retry, "c2"))
    assert r.lease.refused()["handover"] == 2 and r.vehicle.accepted == 1
    fig = r.finish().lease
    assert fig is not None and fig["double_control"] == 0 and fig["epoch"] == 2
    assert fig["accepted_by"] == {"c1": 1}


def test_the_new_holder_answers_a_request_nobody_answered_of_the_earlier_epoch(
        seed_scenario) -> None:
    """A silent failover: c1 never answers the first request; the vehicle's view moves the
    lease to c2, whose answer to that request (heard before the change: it answers it as
    soon as its own view moves the lease) is taken, a round trip before an answer to the
    vehicle's own ask at the change could come. Once a plan came, that request is answered:
    another of its epoch is refused."""
    r, members, start, sent = _started_under_c1(seed_scenario)
    r.set_holder("c2", members.difference({"c1"}))  # c1 is silent: its lease ran out
    assert r.lease is not None and r.lease.epoch == 2
    # c1 wakes and answers: no longer a live member, its key verifies nothing here
    r.frame(_plan(r, seed_scenario, start, "c1"))
    assert r.lease.refused() == {"bad_signature": 1} and r.vehicle.accepted == 0
    r.frame(_plan(r, seed_scenario, start, "c2"))  # epoch 1's request, unanswered: taken
    assert r.vehicle.accepted == 1 and r.lease.refused() == {"bad_signature": 1}
    r.frame(_plan(r, seed_scenario, start, "c2"))  # answered now: another answer is refused
    assert r.lease.refused() == {"bad_signature": 1, "old_epoch": 1}
    assert r.vehicle.accepted == 1
    fig = r.finish().lease
    assert fig is not None and fig["accepted_by"] == {"c2": 1} and fig["double_control"] == 0


def test_a_new_holder_claims_nothing_over_a_lead_on_the_plan_it_did_not_send(
        seed_scenario) -> None:
    """In process: a fresh Controller takes over at the vehicle's second request (a
    failover), 1 s lead. The vehicle runs the old holder's plan over the lead, which the new
    one does not know (it predicts zero input there), so that answer claims no bound and no
    decrease; its next answers, over its own plan, are certified as usual, and every bound
    claimed holds at every sample and substep. That answer goes without TRACK: over a
    tracked lead the next plan would start at the closed loop on its nominal, which the two
    sides do not share (it desynced every later plan of the vehicle)."""
    from stmpc.simulate import CodecPair, check_bounds, plan_desync
    from stmpc.vehicle_sim.vehicle import Vehicle

    sc, lead = seed_scenario, 1000
    v = Vehicle(sc, 0, lead_ms=lead)
    old, new = (Controller(sc, make_policy("tube", sc), lead_ms=lead) for _ in range(2))
    codecs = CodecPair(sc)
    asks, outbox = 0, v.begin()
    compared = desyncs = 0
    while not v.done:
        for msg in outbox:
            state = codecs.controller.decode(codecs.vehicle.encode(msg))
            if not isinstance(state, VehicleState):
                continue
            asks += 1
            holder = old if asks < 2 else new
            reply = holder.on_state(state)
            if reply is not None:
                traj = codecs.vehicle.decode(codecs.controller.encode(reply))
                if v.receive(traj) and traj.start_ms in holder.bounds_sub:  # a claim
                    compared += 1
                    desyncs += int(plan_desync(v, holder, traj) > 1e-9)
        outbox = v.substep()
    assert compared > 2 and desyncs == 0  # the claimed plans: their nominals agree
    assert old.unknown_leads == 0 and new.unknown_leads == 1
    first = min(new.bounds)
    assert new.bounds[first] == () and first not in new.bounds_sub  # claimed nothing
    assert any(new.bounds[t] for t in new.bounds if t != first)  # later: certified
    bounds = {**old.bounds, **new.bounds}
    sub = {**old.bounds_sub, **new.bounds_sub}
    leads = {**old.lead_bounds_sub, **new.lead_bounds_sub}
    checks, exceeded = check_bounds(sc, v.history, bounds, sub, v.lead_ms,
                                    lead_bounds_sub=leads, late_starts=v.late_starts)
    assert checks > 100 and exceeded == 0
    assert new.lyapunov_violations == 0 and sc.in_terminal_set(v.history.states[-1])


def test_members_number_their_plans_from_their_own_start(seed_scenario) -> None:
    """A member's Controllers start their trajectory ids where its id puts them, so two
    members' plans for one vehicle do not share ids (the lone default starts at 1)."""
    from stmpc.controller.fleet import first_trajectory_id

    starts = {cid: first_trajectory_id(cid) for cid in ("", "c1", "c2", "c3", "c4")}
    assert starts[""] == 1 and len(set(starts.values())) == 5
    assert all(1 <= v <= 65535 for v in starts.values())
    from stmpc.protocol import Mode, Reason

    state = VehicleState(time_ms=0, x_m=-12.0, y_m=9.0, heading_rad=0.5, mode=Mode.WAITING,
                         reason=Reason.START, trajectory_id=0, lead_ms=200)
    c = Controller(seed_scenario, make_policy("tube", seed_scenario), lead_ms=200,
                   first_trajectory_id=starts["c1"])
    reply = c.on_state(state)
    assert reply is not None and reply.trajectory_id == starts["c1"]
    last = Controller(seed_scenario, make_policy("tube", seed_scenario),
                      first_trajectory_id=65535)
    assert last._trajectory(0, (), c._prev_decision, 0, state).trajectory_id == 65535
    assert last._trajectory(0, (), c._prev_decision, 0, state).trajectory_id == 1  # wraps


# -- real processes: failover, start together, keyless tokens --------------------------------

@pytest.fixture
def fleet(tmp_path: Path):
    f = Fleet(tmp_path)
    yield f
    f.close()


def _controller(fleet: Fleet, cid: str, runs: int, *extra: str) -> Any:
    return fleet._spawn(f"controller-{cid}", [
        "controller", "--fleet", "--key", str(fleet.key), *fleet.client(), "--controller-id",
        cid, "--runs", str(runs), "--time-scale", "0.2", "--until-idle", "5", *extra])


def _sim(fleet: Fleet, n: int) -> Any:
    return fleet.sim("--vehicles", str(n), "--realtime", "--time-scale", "0.2",
                     "--launch-window", "1")


@pytest.mark.parametrize("death", [signal.SIGKILL, signal.SIGSTOP], ids=["killed", "frozen"])
def test_one_controller_dies_the_other_takes_its_vehicles_no_double_control(
        fleet, death: signal.Signals) -> None:
    """Killed: the router drops its token at once. Frozen (SIGSTOP, a silent death): its
    session and token stay, it only stops announcing, and the other's view runs its lease
    out; the new holder answers the last request it heard from each vehicle taken over."""
    n = 4
    ids = [f"auv{i}" for i in range(1, n + 1)]
    share = [v for v in ids if assign(v, ["c1", "c2"]) == "c1"]
    assert share and len(share) < n  # (the hash gives each a share of these four)
    fleet.start_router()
    log = fleet.tmp / "bounds-c1.jsonl"
    c1 = _controller(fleet, "c1", n, "--bounds-log", str(log))
    c2 = _controller(fleet, "c2", n)
    for c in (c1, c2):
        wait_in_stderr(c, "announced", 60)
    sim = _sim(fleet, n)
    wait_in_stderr(c1, "under way", 90)  # c1 has sent a vehicle its second plan
    c1.proc.send_signal(death)
    killed_at = time.time()
    out = fleet.result(sim, 180)
    r2 = fleet.result(c2, 60)
    if death == signal.SIGSTOP:
        c1.proc.kill()
    assert out["totals"]["in_terminal_set"] == n
    assert out["totals"]["double_control"] == 0
    # the survivor's plans, checked at every substep against what the vehicles did (c1's
    # report is lost with it: its plans are not checked, and not counted)
    checks = [check_reported(load_scenario("seed"), out["vehicles"][v]["deviations"],
                             r2["vehicles"].get(v, {}).get("bounds", [])) for v in ids]
    assert sum(c["bound_checks"] for c in checks) > 0
    assert sum(c["bound_exceedances"] for c in checks) == 0, checks
    # c1's plans too, from what it streamed before each went out (controller.bounds_log):
    # every plan of c1's a vehicle ran adds its checks ("under way" can be a repeat of c1's
    # first answer, which the vehicle may not have run before the death)
    streamed = read_bounds_log(log)
    assert streamed["cut"] == 0 and set(streamed["bounds"]) <= set(share)
    both = [check_reported(load_scenario("seed"), out["vehicles"][v]["deviations"],
                           [*r2["vehicles"].get(v, {}).get("bounds", []),
                            *streamed["bounds"].get(v, [])]) for v in ids]
    ran_c1 = [(v, start) for v in share
              for start, tid in out["vehicles"][v]["deviations"]["plan_ids"].items()
              if any(r["plan_ids"].get(start) == tid for r in streamed["bounds"].get(v, []))]
    extra = sum(c["bound_checks"] for c in both) - sum(c["bound_checks"] for c in checks)
    assert extra > 0 if ran_c1 else extra == 0, (extra, ran_c1)
    same = [check_desyncs(out["vehicles"][v]["deviations"],
                          [*r2["vehicles"].get(v, {}).get("bounds", []),
                           *streamed["bounds"].get(v, [])]) for v in ids]
    assert sum(d["plan_desync_checks"] for d in same) > 0
    assert sum(d["plan_desyncs"] for d in same) == 0, same
    assert sum(c["bound_exceedances"] for c in both) == 0, both
    for v in share:  # every vehicle of c1's went to c2 after the kill, and c2 drove it
        lease = out["vehicles"][v]["lease"]
        assert lease["holder"] == "c2"
        assert any(h[0] >= killed_at - 0.5 and h[1] == "c2" for h in lease["history"])
        assert lease["accepted_by"].get("c2", 0) >= 1
    for v in set(ids) - set(share):
        assert out["vehicles"][v]["lease"]["accepted_by"].get("c1", 0) == 0


def test_a_standby_takes_over_a_frozen_member_at_its_lease_not_at_zenohs(fleet) -> None:
    """The standby holds nothing, so every state it hears is another's: its view must still
    be re-read (a silent lease expiry sends no event). Frozen (SIGSTOP), the active member's
    session and token stay for Zenoh's 10 s session lease; the standby must take every
    vehicle long before that, at its own 1 s lease. (Four vehicles at x0.2 do not send states
    densely enough to starve the view as 32 at x1 did, `bench fleet --controllers 1
    --standby --vehicles 32 --freeze-controller-at 15`: the code before passes this too.)"""
    n = 4
    fleet.start_router()
    c1 = _controller(fleet, "c1", n)
    c2 = _controller(fleet, "c2", n, "--standby")
    for c in (c1, c2):
        wait_in_stderr(c, "announced", 60)
    sim = _sim(fleet, n)
    wait_in_stderr(c1, "under way", 90)
    c1.proc.send_signal(signal.SIGSTOP)
    frozen_at = time.time()
    out = fleet.result(sim, 180)
    fleet.result(c2, 60)
    c1.proc.kill()
    assert out["totals"]["in_terminal_set"] == n and out["totals"]["double_control"] == 0
    for v, fig in out["vehicles"].items():
        lease = fig["lease"]
        assert lease["holder"] == "c2" and lease["accepted_by"].get("c2", 0) >= 1, (v, lease)
        firsts = [h[2] for h in lease["history"] if h[1] == "c2" and h[2] is not None]
        assert firsts and firsts[0] - frozen_at < 5.0, (v, lease, frozen_at)


def test_a_member_joining_mid_run_takes_its_share_without_a_dry_sample(fleet) -> None:
    n = 4
    share = [f"auv{i}" for i in range(1, n + 1) if assign(f"auv{i}", ["c1", "c2"]) == "c2"]
    assert share
    fleet.start_router()
    c1 = _controller(fleet, "c1", n)
    wait_in_stderr(c1, "announced", 60)
    sim = _sim(fleet, n)
    wait_in_stderr(c1, "under way", 90)
    c2 = fleet._spawn("controller-c2", [  # it serves only what it learns: no --runs
        "controller", "--fleet", "--key", str(fleet.key), *fleet.client(), "--controller-id",
        "c2", "--time-scale", "0.2", "--until-idle", "3"])
    out = fleet.result(sim, 180)
    fleet.result(c1, 60)
    fleet.result(c2, 60)
    t = out["totals"]
    assert t["in_terminal_set"] == n and t["double_control"] == 0
    assert t["dry_samples"] == 0 and t["failsafe_entries"] == 0
    moved = [v for v in share if out["vehicles"][v]["lease"]["holder"] == "c2"]
    assert moved == share  # every vehicle of its share went to it
    # and it drove those that asked after the join (one in xi_f asks nothing more)
    assert any(out["vehicles"][v]["lease"]["accepted_by"].get("c2", 0) for v in share)


def test_two_controllers_started_together_never_both_drive_a_vehicle(fleet) -> None:
    n = 4
    fleet.start_router()
    sim = _sim(fleet, n)  # the vehicles first, then both controllers at the same instant
    c1 = _controller(fleet, "c1", n)
    c2 = _controller(fleet, "c2", n)
    out = fleet.result(sim, 180)
    r1, r2 = fleet.result(c1, 60), fleet.result(c2, 60)
    assert out["totals"]["in_terminal_set"] == n
    assert out["totals"]["double_control"] == 0
    for vid, v in out["vehicles"].items():
        # its holder at the end is its member; a vehicle that started before it saw both
        # members may have taken its first plans from the other (a hand-over, not double
        # control: double_control counts samples with plans from two)
        assert v["lease"]["holder"] == assign(vid, ["c1", "c2"]), (vid, v["lease"])
        assert sum(v["lease"]["accepted_by"].values()) == v["accepted"], (vid, v["lease"])
    # both served: each answered only its own share
    assert r1["totals"]["trajectories_sent"] > 0 and r2["totals"]["trajectories_sent"] > 0


_IN_USE = "stmpc: controller --fleet: member id c1 is in use by another controller process"


def _stops_as_duplicate(c: Any, timeout_s: float = 60.0) -> None:
    c.proc.communicate(timeout=timeout_s)
    assert c.proc.returncode == 2, c.stderr()
    assert [ln for ln in c.stderr().splitlines() if ln.startswith("stmpc:")] == [
        next(ln for ln in c.stderr().splitlines() if ln.startswith(_IN_USE))], c.stderr()


def test_a_second_process_under_a_members_id_stops_and_never_drives_a_vehicle(fleet) -> None:
    """Two processes under one id would serve the same vehicles with the same keys: no
    vehicle could tell their plans apart. The one that comes second hears the member while it
    is joining, says so in one line and exits 2; the member goes on."""
    n = 2
    fleet.start_router()
    c1 = _controller(fleet, "c1", n)
    wait_in_stderr(c1, "announced", 60)
    sim = _sim(fleet, n)
    wait_in_stderr(c1, "under way", 90)
    dup = _controller(fleet, "c1", n)
    _stops_as_duplicate(dup)
    assert "announced" not in dup.stderr()  # it never served
    out = fleet.result(sim, 180)
    r1 = fleet.result(c1, 60)
    assert out["totals"]["in_terminal_set"] == n and out["totals"]["double_control"] == 0
    assert out["totals"]["failsafe_entries"] == 0
    assert r1["stopped_duplicate"] == "" and r1["membership"]["duplicate"] >= 1


def test_two_processes_started_together_under_one_id_leave_one(fleet) -> None:
    """Both announce themselves joining; the one of the higher incarnation stops before
    either serves, and the other serves the fleet alone."""
    n = 2
    fleet.start_router()
    a, b = _controller(fleet, "c1", n), _controller(fleet, "c1", n)
    deadline = time.monotonic() + 60
    while a.proc.poll() is None and b.proc.poll() is None:
        assert time.monotonic() < deadline, (a.stderr(), b.stderr())
        try:
            a.proc.wait(timeout=0.05)  # (an exit wakes it; then b is polled)
        except subprocess.TimeoutExpired:
            pass
    stopped, kept = (a, b) if a.proc.poll() is not None else (b, a)
    _stops_as_duplicate(stopped, 10)
    assert "announced" not in stopped.stderr()
    sim = _sim(fleet, n)
    out = fleet.result(sim, 180)
    r = fleet.result(kept, 60)
    assert out["totals"]["in_terminal_set"] == n and out["totals"]["double_control"] == 0
    assert r["stopped_duplicate"] == "" and r["totals"]["trajectories_sent"] > 0


def test_keyless_tokens_neither_delay_nor_deny_a_real_vehicle(fleet) -> None:
    """Before anything runs, a keyless session declares a controller token for each real
    vehicle (it used to make the fleet controller refuse them), tokens on the real vehicles'
    own keys (their ids claimed first), member tokens, and 1 000 fake vehicles."""
    import zenoh

    from stmpc.bus.transport import TransportOptions, zenoh_config

    n = 2
    fleet.start_router()
    conf = zenoh_config(TransportOptions(mode="client", connect=(fleet.endpoint,)))
    with zenoh.open(conf) as stranger:
        keys = [f"stmpc/auv{i}/alive/{k}" for i in range(1, n + 1)
                for k in ("controller", "vehicle")]
        keys += ["stmpc-fleet/alive/-", "stmpc-fleet/alive/c1"]
        keys += [f"stmpc/fake{i}/alive/vehicle" for i in range(1000)]
        tokens = [stranger.liveliness().declare_token(k) for k in keys]
        ctrl = fleet.controller("--runs", str(n), "--time-scale", "0.2", "--until-idle", "5")
        wait_in_stderr(ctrl, "announced", 60)
        sim = _sim(fleet, n)
        out = fleet.result(sim, 180)
        c = fleet.result(ctrl, 60)
        for t in tokens:
            t.undeclare()
    assert out["totals"]["in_terminal_set"] == n
    assert out["totals"]["first_plan_timeouts"] == 0
    assert c["duplicates_refused"] == []
    assert c["totals"]["vehicles"] == n  # the fakes were never served


@pytest.mark.slow
def test_two_seconds_each_way_the_fleet_converges(fleet) -> None:
    """The controller reaches the router through a relay that delays every byte 2 s each way
    (a 4 s round trip); every timeout derives from --link-rtt-ms 4000 (a 2 s session open
    could not even open). Real time x1: a 4 s round trip is 4 samples of lead."""
    from stmpc.bench.cut import CutRelay

    n = 2
    fleet.start_router()
    relay = CutRelay(fleet.port, delay_s=2.0)
    try:
        ctrl = fleet._spawn("controller", [
            "controller", "--fleet", "--key", str(fleet.key), "--mode", "client", "--connect",
            relay.endpoint, "--runs", str(n), "--until-idle", "10", "--link-rtt-ms", "4000"])
        sim = fleet.sim("--vehicles", str(n), "--realtime", "--link-rtt-ms", "4000")
        out = fleet.result(sim, 240)
        c = fleet.result(ctrl, 90)
    finally:
        relay.close()
    assert out["totals"]["in_terminal_set"] == n
    assert out["totals"]["ended_in_failsafe"] == 0
    assert c["totals"]["ended"] == n
    assert "session open 14000 ms" in ctrl.stderr() and "lease 1.00 s" in ctrl.stderr()


@pytest.mark.slow
def test_a_silent_death_at_two_seconds_each_way_fails_over_within_the_bound() -> None:
    """The vehicles behind a relay that delays every byte 2 s each way, two members beside
    the router; the first is frozen (SIGSTOP) mid-run. Its vehicles are served again within
    bus.timeouts' silent bound for a 4 s round trip (5.5 s; 9.3 s before the new holder
    answered the request it heard), on the reserve, with no dry sample."""
    from stmpc.bench.fleet import run_fleet_once

    r = run_fleet_once(4, controllers=2, freeze_at_s=20.0, link_delay_ms=2000, lead_ms=4400)
    row = r["row"]
    f = row["failover_silent"]
    assert row["in_terminal_set"] == 4 and row["double_control"] == 0, row
    assert f["reassigned"] >= 1 and f["gaps_measured"] >= 1, row
    assert f["max_gap_s"] <= LinkTimeouts(4.0).failover_bound_s, row
    assert f["dry_samples"] == 0, row
    # both members' plans hold their bounds at every substep (the frozen one's from its
    # bounds log), and the two sides agree on every claimed plan's nominal (5 s leads are
    # tracked: a new holder's first answer over a lead it did not know desynced the rest)
    assert row["bound_checks"] > 0 and row["bound_exceedances"] == 0, row
    assert row["plan_desync_checks"] > 0 and row["plan_desyncs"] == 0, row


@pytest.mark.parametrize("args", [["controller", "--fleet", "--controller-id", "a:b"],
                                  ["bench", "fleet", "--vehicles", "4", "--partition", "5:3"],
                                  ["bench", "fleet", "--vehicles", "4",
                                   "--kill-controller-at", "15"],
                                  ["bench", "fleet", "--vehicles", "4", "--controllers", "2",
                                   "--kill-controller-at", "15", "--freeze-controller-at", "9"],
                                  ["bench", "fleet", "--vehicles", "4", "--controllers", "2",
                                   "--link-delay-ms", "20000"]])
def test_bad_fleet_flags_are_one_line_and_exit_2(args: list[str]) -> None:
    from tests.test_fleet import _stmpc

    out = _stmpc(*args)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stmpc: "), lines
