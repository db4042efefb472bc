"""The demand-assigned channel (model.dtdma), its broadcast container (protocol.broadcast),
the slot rule on it (controller.slots.GrantPolicy) and `stmpc bench channel --mac dtdma`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from stmpc.controller.slots import GrantPolicy
from stmpc.model.dtdma import DemandChannel, airtime_s, max_part_samples, min_lead_s, \
    occupancy_s
from stmpc.model.tdma import PRESETS
from stmpc.protocol import Codec, InputTrajectory, TrajectoryFlags, derive_key
from stmpc.protocol.broadcast import CONTAINER_BYTES, NO_GRANT, PART_BYTES, Part, \
    pack_broadcast, part_bytes, unpack_broadcast
from stmpc.protocol.errors import BadSignature, MalformedFrame

ROOT = Path(__file__).resolve().parents[1]
EPOCH = 1.8e9  # a fixed signing clock: every part of a container is stamped at one instant
KEY = bytes(range(32))


def _codecs(i: int) -> tuple[Codec, Codec]:
    """(shore, vehicle) codecs of vehicle i: its own downlink key."""
    down = derive_key(KEY, f"auv{i + 1}", "downlink")
    up = derive_key(KEY, f"auv{i + 1}", "uplink")
    clock = lambda: EPOCH  # noqa: E731
    return (Codec(system_id=255, key=down, verify_key=up, clock=clock),
            Codec(system_id=i + 1, key=up, verify_key=down, clock=clock))


def _plan(i: int, samples: int = 6) -> InputTrajectory:
    return InputTrajectory(i + 1, 1000, 1000, 1000 * (samples + 1), TrajectoryFlags.NONE, 0,
                           tuple(range(3 * samples)), target_system=i + 1, run_id=7,
                           request_id=1)


def test_a_container_carries_each_vehicles_signed_answer_for_fewer_bytes() -> None:
    shores, cars = zip(*(_codecs(i) for i in range(3)), strict=True)
    frames = [shores[i].encode(_plan(i, samples=4 + i)) for i in range(3)]
    data = pack_broadcast([Part(i + 1, f, grant=100 * i) for i, f in enumerate(frames)])
    assert len(data) == CONTAINER_BYTES + sum(part_bytes(f) for f in frames)
    assert len(data) == sum(len(f) for f in frames) - 3 * (25 - PART_BYTES) + CONTAINER_BYTES
    assert len(data) < sum(len(f) for f in frames)  # 13 + 14 k against 25 k of overhead
    parts = unpack_broadcast(data)
    assert [p.frame for p in parts] == frames  # rebuilt to the byte
    assert [p.grant for p in parts] == [0, 100, 200]
    for i, p in enumerate(parts):
        assert cars[i].decode(p.frame) == _plan(i, samples=4 + i)  # its own key verifies it
    with pytest.raises(BadSignature):  # a part is bound to its vehicle: another key refuses it
        _codecs(1)[1].decode(parts[0].frame)


def test_a_changed_byte_fails_the_parts_signature_or_the_containers_crc() -> None:
    shore, car = _codecs(0)
    data = bytearray(pack_broadcast([Part(1, shore.encode(_plan(0)))]))
    payload_at = 11 + 8  # the container's header, then the part's
    forged = bytearray(data)
    forged[payload_at] ^= 0x01
    with pytest.raises(MalformedFrame):  # noise: the container's CRC
        unpack_broadcast(bytes(forged))
    from stmpc.protocol.wire import crc16

    forged[-2:] = crc16(bytes(forged[:-2]), 0).to_bytes(2, "little")  # a forger fixes the CRC
    (part,) = unpack_broadcast(bytes(forged))
    with pytest.raises(BadSignature):
        car.decode(part.frame)
    for cut in (bytes(data[:-3]), bytes(data) + b"\0", b"\xb5"):
        with pytest.raises(MalformedFrame):
            unpack_broadcast(cut)


def test_a_container_refuses_frames_stamped_apart() -> None:
    a, _ = _codecs(0)
    b = Codec(system_id=255, key=derive_key(KEY, "auv2", "downlink"), clock=lambda: EPOCH + 1)
    with pytest.raises(ValueError):
        pack_broadcast([Part(1, a.encode(_plan(0))), Part(2, b.encode(_plan(1)))])


WHOI = PRESETS["whoi-psk-1s"]


def _channel(n: int, seed: int = 0) -> DemandChannel:
    shores = [_codecs(i)[0] for i in range(n)]

    def encode(i: int, msg: object, t_s: float) -> bytes:
        return shores[i].encode(msg)  # type: ignore[arg-type]

    return DemandChannel(WHOI, n, encode, up_bytes=62, contention_every_s=4.0,
                         contention_bytes=71, seed=seed)


def test_airtime_is_the_presets_physics() -> None:
    # a full frame fills the fixed slot: acquisition + airtime + travel + guard = 1 s
    assert occupancy_s(WHOI, WHOI.frame_bytes) == pytest.approx(WHOI.slot_s)
    assert airtime_s(WHOI, 54) == pytest.approx(WHOI.acquisition_s + 8 * 54 / 5400)
    assert min_lead_s(WHOI, 62) == pytest.approx(
        occupancy_s(WHOI, 62) + airtime_s(WHOI, 256) + WHOI.delay_s)
    assert max_part_samples(WHOI) == (256 - 48 + 25 - PART_BYTES - CONTAINER_BYTES) // 3
    assert max_part_samples(PRESETS["whoi-fsk-32"]) == 0


def test_grants_book_an_uplink_and_one_shared_broadcast_heard_by_the_trigger() -> None:
    ch = _channel(2)
    heard: list[tuple[float, int, int, bytes]] = []
    u0 = ch.grant(0, due_s=10.0, part_bytes=40, not_before_s=5.0, max_lead_s=5.0, sample_s=1.0)
    u1 = ch.grant(1, due_s=10.0, part_bytes=40, not_before_s=5.0, max_lead_s=5.0, sample_s=1.0)
    assert u0 is not None and u1 is not None and u1 < u0  # the second one slots in before
    ch.send(0, b"\xfd" + b"s" * 52, key="state")
    ch.send(1, b"\xfd" + b"t" * 52, key="state")
    ch.advance(9.99, lambda *a: heard.append(a))
    ups = [h for h in heard if h[2] == -1]
    assert sorted(h[1] for h in ups) == [0, 1]
    for arrival, owner, _, frame in ups:  # heard airtime + travel after the granted start
        start = u0 if owner == 0 else u1
        assert arrival == pytest.approx(start + airtime_s(WHOI, len(frame)) + WHOI.delay_s)
    for owner in (0, 1):
        ch.answer(owner, _plan(owner), 40, now_s=max(a for a, *_ in ups))
    ch.advance(10.0, lambda *a: heard.append(a))
    (down,) = [h for h in heard if h[2] == -2]  # one container for both answers
    assert down[0] <= 10.0 + 1e-9
    assert [p.tag for p in unpack_broadcast(down[3])] == [1, 2]
    assert ch.broadcasts == 1 and ch.parts == 2


def test_a_grant_the_vehicle_does_not_use_idles_and_frees_its_part() -> None:
    ch = _channel(1)
    assert ch.grant(0, 10.0, 40, 5.0, 5.0, 1.0) is not None
    ch.advance(10.0, lambda *a: pytest.fail("nothing was sent"))
    assert ch.grants_unused == 1 and ch.broadcasts == 0


def test_contention_collides_backs_off_seeded_and_delivers_both() -> None:
    def run(seed: int) -> list[tuple[float, int]]:
        ch = _channel(2, seed=seed)
        got: list[tuple[float, int]] = []
        ch.send(0, b"\xfd" + b"a" * 40, key="status")  # neither has a grant: contention
        ch.send(1, b"\xfd" + b"b" * 40, key="status")
        ch.advance(200.0, lambda arr, owner, dest, data: got.append((arr, owner)))
        assert ch.collisions >= 1 and ch.contention_frames == 2
        return got

    first = run(3)
    assert sorted(o for _, o in first) == [0, 1]
    assert first[0][0] > 4.0  # the first slot (t = 0) collided
    assert run(3) == first  # seeded: the same draw every time


def test_grant_policy_bounds_the_interval_and_keeps_a_certified_promise() -> None:
    from stmpc.controller.policies import TriggerDecision

    class Inner:
        name, dual_mode = "inner", True

        def __init__(self, m: int) -> None:
            self.m = m

        def decide(self, ctx: object) -> TriggerDecision:
            return TriggerDecision(self.m, self.m, 3.0, TrajectoryFlags.DUAL_MODE,
                                   certified=((2, 0.5, 11), (self.m, 3.0, 20)))

    up = GrantPolicy(Inner(1), min_samples=2, lead_samples=4, samples_cap=30).decide(None)
    assert up.interval_samples == 2 and up.promise is None  # lengthened: nothing claimed
    kept = GrantPolicy(Inner(7), 2, 4, 30).decide(None)  # type: ignore[arg-type]
    assert kept.interval_samples == 7 and kept.promise == 3.0 and kept.send_samples == 11
    capped = GrantPolicy(Inner(40), 2, 4, 30).decide(None)  # type: ignore[arg-type]
    assert capped.interval_samples == 30 and capped.send_samples == 30


def test_vehicles_on_a_demand_channel_reach_xi_f_within_their_bounds(seed_scenario) -> None:
    from stmpc.bench.channel import run_demand_channel

    out = run_demand_channel(seed_scenario, "tube", [0, 1, 2], WHOI)
    runs = out["runs"]
    assert all(r["in_terminal_set"] and r["dry_samples"] == 0 for r in runs)
    assert sum(r["bound_checks"] for r in runs) > 100
    assert sum(r["bound_exceedances"] for r in runs) == 0
    assert out["refused"] == 0 and out["dropped"] == 0
    assert out["parts"] > out["broadcasts"]  # answers shared a header
    again = run_demand_channel(seed_scenario, "tube", [0, 1, 2], WHOI)
    assert again["sent_bytes"] == out["sent_bytes"]  # deterministic


def _cli(*args: str) -> dict | list:
    proc = subprocess.run([sys.executable, "-m", "stmpc.cli", "bench", "channel", *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_bench_channel_json_is_the_schema_and_says_why_none_is_carried() -> None:
    out = _cli("--preset", "short-10k", "--scenario", "current", "--mac", "dtdma",
               "--seeds", "1", "--max-vehicles", "1", "--json")
    assert isinstance(out, dict)
    assert list(out) == ["preset", "scenario", "mac", "policies"]
    assert (out["preset"], out["scenario"], out["mac"]) == ("short-10k", "current", "dtdma")
    for r in out["policies"].values():
        assert set(r) <= {"vehicles_carried", "bits_per_vehicle_mission", "dry_samples",
                          "in_terminal_set", "reason"}
        assert ("reason" in r) == (r["vehicles_carried"] == 0)
        assert r["bits_per_vehicle_mission"] > 8 * 62  # at least one state and its answer
    thin = _cli("--preset", "whoi-fsk-32", "--scenario", "seed", "--mac", "tdma", "--json")
    assert all(r["vehicles_carried"] == 0 and "does not fit" in r["reason"]
               for r in thin["policies"].values())
    slow = _cli("--preset", "goby-10s", "--scenario", "seed", "--mac", "dtdma", "--json")
    assert all(r["vehicles_carried"] == 0 and "15 samples of lead" in r["reason"]
               for r in slow["policies"].values())  # 128 bit/s: no plan fits its lead


def test_bench_channel_all_scenarios_is_a_list_of_rows() -> None:
    rows = _cli("--preset", "whoi-fsk-32", "--scenario", "all", "--mac", "dtdma", "--json")
    assert isinstance(rows, list)
    assert [r["scenario"] for r in rows] == ["seed", "current", "rotating", "gusty"]
    assert all(r["preset"] == "whoi-fsk-32" and r["mac"] == "dtdma" for r in rows)


def test_bench_channel_refuses_an_unknown_mac_in_one_line() -> None:
    proc = subprocess.run([sys.executable, "-m", "stmpc.cli", "bench", "channel", "--mac",
                           "aloha"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          check=False)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert proc.stderr.startswith("stmpc: ") and "Traceback" not in proc.stderr


def test_a_request_no_grant_answers_in_time_is_polled_at_the_first_free_slot() -> None:
    ch = _channel(2)
    u0 = ch.grant(0, due_s=10.0, part_bytes=40, not_before_s=7.0, max_lead_s=5.0,
                  sample_s=1.0)
    assert u0 is not None
    b0 = ch.grants[0].broadcast
    # vehicle 1 asks when vehicle 0's slot starts: its poll takes the first free slot after
    us = ch.poll(1, at_s=u0)
    up = occupancy_s(WHOI, 62)
    assert us >= u0 + up - 1e-9 and ch.polls == 1
    assert us + up <= b0.start + 1e-9 or us >= b0.end - 1e-9  # on a free stretch
    heard: list[tuple[float, int, int, bytes]] = []
    ch.send(0, b"\xfd" + b"s" * 52, key="state")
    ch.send(1, b"\xfd" + b"t" * 52, key="state")

    def on_heard(arrival: float, owner: int, dest: int, data: bytes) -> None:
        heard.append((arrival, owner, dest, data))
        if dest == -1:
            ch.answer(owner, _plan(owner), 40, now_s=arrival)

    ch.advance(30.0, on_heard)
    downs = [h for h in heard if h[2] == -2]
    tags = [p.tag for d in downs for p in unpack_broadcast(d[3])]
    assert sorted(tags) == [1, 2]  # both answered, the polled one in the first broadcast after
    late = next(d for d in downs if any(p.tag == 2 for p in unpack_broadcast(d[3])))
    assert late[0] > us
    (part,) = [p for p in unpack_broadcast(late[3]) if p.tag == 2]
    assert part.grant == NO_GRANT  # a poll names no slot: the vehicle keeps its lead
