"""One acoustic channel as real processes over Zenoh (stmpc.bench.channel_procs): the shore,
the vehicles with the slotted medium, and a recorder, on both MACs. In lockstep they give what
the in-process run gives, frame for frame, and the recording holds what the medium carried."""

from __future__ import annotations

import subprocess
import sys

import pytest

from stmpc.bench.channel import run_channel_bench, run_demand_channel, run_shared_channel
from stmpc.bench.channel_procs import run_channel_procs
from stmpc.model.scenario import load_scenario
from stmpc.model.tdma import PRESETS

TDMA_SAME = ("sent_bytes", "dropped", "superseded", "slots_used", "carried_bytes",
             "unreserved", "snapped")
DTDMA_SAME = ("sent_bytes", "dropped", "refused", "collisions", "contention_frames",
              "broadcasts", "parts", "grants_unused", "overflowed", "polls",
              "contention_taken", "airtime_used_s", "unreserved", "snapped")


@pytest.mark.parametrize(("mac", "scenario", "preset", "policy", "seeds"), [
    ("tdma", "seed", "whoi-psk-1s", "tube", [0, 1, 2]),
    ("tdma", "current", "short-10k", "structured", [3, 4, 5, 6]),
    ("dtdma", "seed", "whoi-psk-1s", "tube", [0, 1, 2]),
    # polls, collisions in the contention slots, broadcasts that overflow
    ("dtdma", "gusty", "short-10k", "tube", list(range(12))),
])
def test_real_processes_on_the_slotted_link_equal_the_in_process_run(
        mac: str, scenario: str, preset: str, policy: str, seeds: list[int]) -> None:
    sc, profile = load_scenario(scenario), PRESETS[preset]
    ref = (run_shared_channel if mac == "tdma" else run_demand_channel)(sc, policy, seeds,
                                                                        profile)
    got = run_channel_procs(sc, policy, seeds, profile, mac=mac)
    same = TDMA_SAME if mac == "tdma" else DTDMA_SAME
    assert {k: got[k] for k in same} == {k: ref[k] for k in same}
    # the recording holds every frame the water published, per vehicle; on the fixed cycle
    # those are the bytes on the air (a broadcast's parts are published as the signed frames
    # each vehicle rebuilds, so there they are more than the air's share)
    assert got["recorded_bytes"] == got["published_bytes"] and sum(got["sent_bytes"]) > 0
    if mac == "tdma":
        assert got["published_bytes"] == got["sent_bytes"]
    for mine, theirs in zip(got["runs"], ref["runs"], strict=True):
        assert mine == theirs
    assert all(r["in_terminal_set"] for r in got["runs"])
    # the bounds were checked, from the two processes' reports, and held
    assert sum(r["bound_checks"] for r in got["runs"]) > 0
    assert sum(r["bound_exceedances"] for r in got["runs"]) == 0


@pytest.mark.parametrize("mac", ["tdma", "dtdma"])
def test_bench_channel_with_processes_carries_what_it_carries_in_process(mac: str) -> None:
    sc = load_scenario("seed")
    kw = {"preset": "short-10k", "seeds": 2, "max_vehicles": 3, "policies": ("tube",),
          "mac": mac}
    ref = run_channel_bench(sc, **kw)
    got = run_channel_bench(sc, processes=True, **kw)
    assert got.pop("processes") is True
    mine, theirs = got["policies"]["tube"], ref["policies"]["tube"]
    assert mine == theirs and mine["vehicles_carried"] >= 1


@pytest.mark.parametrize(("args", "named"), [
    (["channel-master", "--key", "/nonexistent", "--vehicles", "1"], "--key"),
    (["channel-master", "--key", "KEY", "--vehicles", "1", "--policy", "zzz"], "--policy"),
    (["channel-sim", "--key", "KEY", "--seeds", "0,-1"], "--seeds"),
    (["channel-sim", "--key", "KEY", "--seeds", "0", "--mac", "x"], "--mac"),
])
def test_a_bad_channel_flag_is_one_line_and_exit_2(tmp_path, args, named) -> None:
    from stmpc.protocol import generate_key

    generate_key(tmp_path / "k")
    args = [str(tmp_path / "k") if a == "KEY" else a for a in args]
    out = subprocess.run([sys.executable, "-m", "stmpc.cli", *args, "--preset", "short-10k"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and named in out.stderr


def test_envelopes_that_are_not_the_mediums_are_refused_and_counted(tmp_path) -> None:
    """A stranger on the emulator's keys (loopback, unsigned envelopes): the master refuses
    and counts what does not parse, answers nothing for it, still answers the medium's next
    envelope, and ends on END as usual."""
    import json
    import threading

    import zenoh

    from stmpc.bench.channel_procs import DOWN, END, UP, _pack, _unpack
    from stmpc.bench.tdma_link import TdmaMedium
    from stmpc.protocol import load_key
    from stmpc.bus.transport import TransportOptions, zenoh_config
    from stmpc.demo import free_port
    from stmpc.protocol import generate_key

    key = tmp_path / "fleet.key"
    generate_key(key)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bad = [b"", b"\x00\x00\x00\x00", b"\xff\xff\xff\xff{", _pack({"t": 3}),
           _pack({"t": "hear"}), _pack({"t": "hear", "owner": 9, "next_slot": 0, "seq": 1},
                                       b"not a frame"), _pack({"t": "sign", "owner": 0})]
    with zenoh.open(zenoh_config(TransportOptions(listen=(endpoint,)))) as session:
        answers: list[bytes] = []
        answered = threading.Event()
        session.declare_subscriber(DOWN, lambda s: (answers.append(s.payload.to_bytes()),
                                                    answered.set()))
        proc = subprocess.Popen([sys.executable, "-m", "stmpc.cli", "channel-master", "--preset",
                                 "short-10k", "--key", str(key), "--vehicles", "1", "--connect",
                                 endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            up = session.declare_publisher(UP, congestion_control=zenoh.CongestionControl.BLOCK)
            end = session.declare_publisher(END, congestion_control=zenoh.CongestionControl.BLOCK)
            matched = threading.Event()
            listeners = [p.declare_matching_listener(
                lambda st: matched.set() if st.matching and end.matching_status.matching
                and up.matching_status.matching else None) for p in (up, end)]
            if up.matching_status.matching and end.matching_status.matching:
                matched.set()
            assert matched.wait(60), proc.stderr  # the master subscribes to both
            for env in bad:
                up.put(env)
            # then the medium's own first frame: its answer says every envelope before it
            # was handled (the master takes them in order; END comes on another key)
            medium = TdmaMedium(load_scenario("seed"), [0], PRESETS["short-10k"],
                                load_key(key))
            start = medium.codecs[0].encode(medium.vehicles[0].begin()[0])
            up.put(_pack({"t": "hear", "owner": 0, "next_slot": 0, "seq": 1}, start))
            assert answered.wait(60), proc.stderr
            end.put(b"")
            out, err = proc.communicate(timeout=60)
            for listener in listeners:
                listener.undeclare()
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["malformed_envelopes"] == len(bad)
    assert len(answers) == 1 and _unpack(answers[0])[0]["seq"] == 1  # the START's answer
