"""The attacks, each through Zenoh against real processes, each one fixed.

Evidence comes from what the processes report (their stdout at exit), what they publish on the
bus, and the recordings; every attack is also witnessed to have arrived (refusal counters that
move), so no test passes because the attack never reached its target.
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stmpc.bus.transport import CONTROLLER_SYSID, Keys, TransportOptions, quiet_session, zenoh_config
from stmpc.logs.reader import read_recording
from stmpc.logs.report import report_recording
from stmpc.logs.writer import McapLog
from stmpc.protocol import Codec, InputTrajectory, Mode, Reason, VehicleState, VehicleStatus, derive_key
from stmpc.protocol.keys import UPLINK
from stmpc.bench.attack import Attacker, _donor, _one_run
from stmpc.demo import Child, spawn_node
from stmpc.simulate import run_inprocess
from tests.procs import Nodes, listen_bus
from tests.test_access_control import wait_matched
from tests.test_security_e2e import played, vehicle_key
from stmpc.vehicle_sim.runner import MAX_BACKOFF_PERIODS

KEYS = Keys()


@pytest.fixture
def nodes(tmp_path: Path):
    n = Nodes(tmp_path)
    yield n
    n.close()


def _no_traceback(*children: Child) -> None:
    for c in children:
        assert "Traceback" not in c.stderr(), c.stderr()


# -- noise, replay takeover: the bench's own harness (real vehicle, recorder, controller) ------

def test_keyless_noise_at_10_per_second_neither_stops_nor_crashes_anything(tmp_path) -> None:
    from stmpc.protocol import generate_key

    key = tmp_path / "fleet.key"
    generate_key(str(key))
    r = _one_run("noise", 0, tmp_path, key, 0.1, [], 0.0, 0)
    v, c = r["vehicle"], r["controller"]
    assert r["crashes"] == 0
    assert sum(v["refused"].values()) >= 100  # ~450 garbage frames sent on each key
    assert sum(c["refused"].values()) >= 100
    assert v["in_terminal_set"]
    # refused noise changes nothing but counters: a failsafe entry (a dry buffer) must come
    # from an answer that came after its plan's start (late, or too late: ignored), as a
    # loaded machine makes some; never from a genuine answer the noise made the vehicle drop
    assert v["failsafe_entries"] == 0 or v["late_trajectories"] + v["ignored"] > 0, v


def test_replay_takeover_from_another_run_is_refused(tmp_path) -> None:
    from stmpc.protocol import generate_key

    key = tmp_path / "fleet.key"
    generate_key(str(key))
    donor = _donor(tmp_path, key, 0.1)
    assert len(donor) >= 5
    r = _one_run("replay_takeover", 1, tmp_path, key, 0.1, donor, 0.0, 0)
    v, c = r["vehicle"], r["controller"]
    assert r["crashes"] == 0
    refused = sum(v["refused"].values())
    assert refused >= 5  # the recorded answers arrived, and were refused
    # every accepted trajectory was the genuine controller's (it sent at least as many)
    assert v["accepted"] <= c["trajectories_sent"]
    # in xi_f, unless the genuine first plan came too late for the run, as a loaded machine
    # makes it: the stranger's token starts the vehicle before the real controller is up,
    # and at x0.1 the whole run is 4.5 s of wall clock; the vehicle then sits in failsafe
    # (safe), which its report says (a first-plan timeout and a failsafe entry)
    assert v["in_terminal_set"] or (v["first_plan_timeouts"] > 0
                                    and v["failsafe_entries"] > 0), v


# -- context binding, deterministic (lockstep, the test plays the controller) -----------------

def test_answers_for_another_vehicle_run_or_request_are_refused_and_counted(seed_scenario,
                                                                           nodes) -> None:
    v = nodes.vehicle("--seed", "0")
    pc = played(seed_scenario, nodes)
    # on the controller's own stream (the vehicle pins it): each copy freshly signed
    relay = Codec(system_id=CONTROLLER_SYSID, key=vehicle_key(nodes), clock=time.time)

    def after_answer(n: int) -> None:
        if n != 2:
            return
        traj, _ = pc.answers[-1]
        fake = dataclasses.replace(traj, trajectory_id=63000)
        pc.inject(relay.encode(dataclasses.replace(fake, run_id=traj.run_id ^ 1)))
        pc.inject(relay.encode(dataclasses.replace(fake, target_system=2)))
        pc.inject(relay.encode(dataclasses.replace(fake, request_id=traj.request_id + 500)))

    try:
        pc.run(after_answer)
    finally:
        pc.close()
    r = nodes.report(v)
    assert r["refused"] == {"wrong_run": 1, "wrong_vehicle": 1, "unknown_request": 1}
    assert r["accepted"] == len(pc.answers) and r["ignored"] == 0
    ref = run_inprocess(seed_scenario, "structured", 0)
    np.testing.assert_allclose(np.array(r["states"]), ref.history.states, atol=1e-6, rtol=0)
    assert r["failsafe_entries"] == 0


# -- the failsafe latch: a vehicle in failsafe keeps asking, backing off, until answered -------

def test_failsafe_keeps_asking_with_backoff_until_a_fresh_plan(seed_scenario, nodes) -> None:
    # 0.25 wall s per vehicle s: the answer to a retry is a solve, and on a loaded host it must
    # still land before the vehicle's next retry (0.1 left it tens of wall ms)
    scale = 0.25
    v = nodes.vehicle("--realtime", "--time-scale", str(scale), "--seed", "0")
    pc = played(seed_scenario, nodes)
    try:
        start = pc.next_state(30)
        assert start is not None
        pc.answer(start)  # one plan, then silence: the buffer runs dry
        retries: list[VehicleState] = []
        failsafe = None
        while len(retries) < 4:
            s = pc.next_state(20)
            assert s is not None, "the vehicle stopped asking"
            if s.reason == Reason.FAILSAFE_ENTERED:
                failsafe = s
            elif failsafe is not None and s.reason == Reason.RETRY and (
                    not retries or retries[-1].request_id != s.request_id):
                retries.append(s)  # (each retry goes out twice: one copy counted)
        assert failsafe is not None and failsafe.mode == Mode.FAILSAFE
        pc.answer(retries[-1])  # a fresh plan for the latest request: the vehicle re-engages
        pc.run()
    finally:
        pc.close()
    r = nodes.report(v)
    assert ["FAILSAFE", "MPC", "trajectory"] in [t[1:] for t in r["transitions"]]
    # The waits are in vehicle time; a host that polled late (max_lag_ms, wall, measured by
    # the vehicle) sends a retry that much later in vehicle time too, at `scale` wall s per s.
    period, substep = 1000, 200
    cap = MAX_BACKOFF_PERIODS * period
    lag = r["max_lag_ms"] / scale + substep
    gaps = np.diff([failsafe.time_ms, *(s.time_ms for s in retries)])
    assert all(g > 0 for g in gaps)
    # it backs off (doubling from the measured timeout: under load that may start at the cap)
    assert gaps[2] > gaps[0] - lag or gaps[0] >= cap, (gaps, r["max_lag_ms"])
    assert max(gaps) <= cap * 1.25 + lag, (gaps, r["max_lag_ms"])  # ...up to 3 periods, jitter


# -- overflow states: signed by an insider, range-checked, never crash the controller ---------

def test_overflowing_signed_states_are_refused_and_the_controller_lives(seed_scenario,
                                                                        nodes) -> None:
    v = nodes.vehicle("--seed", "0")
    insider = Codec(system_id=1, key=vehicle_key(nodes, direction=UPLINK), link_id=7,
                    clock=time.time)
    bad = [VehicleState(2**32 - 1, 0.0, 0.0, 0.0, Mode.MPC, Reason.TRIGGER, 1, run_id=1,
                        request_id=1),
           VehicleState(1000, 3e38, -3e38, 1e30, Mode.MPC, Reason.TRIGGER, 1, run_id=1,
                        request_id=2),
           VehicleState(2000, 0.0, 0.0, 0.0, Mode.MPC, Reason.TRIGGER, 1, run_id=1,
                        request_id=3, lead_ms=65535)]
    import zenoh

    from tests.procs import free_port

    here = f"tcp/127.0.0.1:{free_port()}"  # the controller connects here too: a direct link
    conf = zenoh_config(TransportOptions(connect=(nodes.endpoint,), listen=(here,)))
    with quiet_session(conf) as s:
        pub = s.declare_publisher(KEYS.state, congestion_control=zenoh.CongestionControl.BLOCK)
        c = nodes.controller("--connect", here)
        wait_matched(pub, 30)  # the controller's subscriber is known here: it will hear these
        for msg in bad:
            pub.put(insider.encode(msg))
        vr = nodes.report(v)
    cr = nodes.report(c)
    _no_traceback(v, c)
    assert cr["refused"] == {"time_range": 1, "state_range": 1, "lead_range": 1}
    ref = run_inprocess(seed_scenario, "structured", 0)
    assert cr["trigger_times_s"] == ref.trigger_times_s
    np.testing.assert_allclose(np.array(vr["states"]), ref.history.states, atol=1e-6, rtol=0)


# -- counters: more than 65 535 ignored trajectories, the END status still goes out ----------

def test_more_than_65535_ignored_trajectories_saturate_the_status(seed_scenario, nodes) -> None:
    copies = 65_600
    v = nodes.vehicle("--seed", "0", "--answer-timeout-s", "60")
    pc = played(seed_scenario, nodes)
    relay = Codec(system_id=CONTROLLER_SYSID, key=vehicle_key(nodes), clock=time.time)
    statuses: queue.Queue[VehicleStatus] = queue.Queue()
    listener = Codec(system_id=200, key=vehicle_key(nodes, direction=UPLINK), clock=time.time)
    pc.session.declare_subscriber(
        KEYS.status, lambda smp: statuses.put(listener.decode(smp.payload.to_bytes())))

    def after_answer(n: int) -> None:
        if n == 1:  # duplicates of the first answer: each a fresh signature, each ignored
            traj, _ = pc.answers[-1]
            for _ in range(copies):
                pc.pub.put(relay.encode(traj))
            pc.injected += copies

    end = None
    try:
        pc.run(after_answer)
        # the END status and the token's going away travel apart (pub/sub, liveliness): wait
        # for the status before the session closes (it was lost now and then: a flaky test)
        while end is None or end.reason != Reason.END:
            end = statuses.get(timeout=30)
    finally:
        pc.close()
    r = nodes.report(v)
    # every copy is ignored; so may be one stale answer per retry (a loaded machine may take
    # longer than the vehicle's answer timeout to get through the flood)
    assert copies <= r["ignored"] <= copies + r["retries"], (r["ignored"], r["retries"])
    assert r["samples"] == seed_scenario.run.samples
    assert end.trajectories_ignored == 65535 and end.failsafe_entries == 0


# -- a frozen vehicle: controller and recorder survive it ---------------------------------------

def test_a_frozen_vehicle_is_survived_by_controller_and_recorder(tmp_path, nodes) -> None:
    # a short lease on every node (2 s instead of 10 s), so the freeze is noticed quickly
    conf = tmp_path / "lease.json5"
    conf.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                                "transport": {"link": {"tx": {"lease": 2000}}},
                                "connect": {"retry": {"period_init_ms": 100,
                                                      "period_max_ms": 1000}}}))
    zc = ["--zenoh-config", str(conf)]
    v = nodes.vehicle("--realtime", "--time-scale", "0.1", *zc)
    mcap = tmp_path / "frozen.mcap"
    rec = spawn_node("recorder", ["record", "--connect", nodes.endpoint, "--out", str(mcap),
                                  "--key", str(nodes.verify_key), "--until-vehicle-leaves", *zc],
                     tmp_path)
    nodes.children.append(rec)
    c = nodes.controller(*zc)
    import zenoh

    gone, back = threading.Event(), threading.Event()
    with listen_bus(nodes.endpoint, nodes.key) as bus:
        bus.expect(lambda m: isinstance(m, InputTrajectory), 30)
        with quiet_session(zenoh_config(TransportOptions(connect=(nodes.endpoint,)))) as s:
            def seen(smp: Any) -> None:
                (gone if smp.kind == zenoh.SampleKind.DELETE else back).set()
            s.liveliness().declare_subscriber(KEYS.vehicle_alive, seen)
            os.kill(v.proc.pid, signal.SIGSTOP)
            try:
                assert gone.wait(20), "the frozen vehicle's lease never expired"
            finally:
                os.kill(v.proc.pid, signal.SIGCONT)
        vr = nodes.report(v, timeout_s=60)
    cr, rr = nodes.report(c, timeout_s=60), nodes.report(rec, timeout_s=60)
    _no_traceback(v, c, rec)
    assert vr["samples"] == 45 and cr["ended"] and not rr["interrupted"]
    assert vr["paused_s"] > 1.0  # simulated time paused while the process was stopped
    assert read_recording(mcap).complete


# -- recorder injection: forged frames recorded apart, never counted --------------------------

def test_injected_frames_are_recorded_apart_and_not_counted(tmp_path, nodes) -> None:
    v = nodes.vehicle("--seed", "2")
    mcap = tmp_path / "injected.mcap"
    rec = spawn_node("recorder", ["record", "--connect", nodes.endpoint, "--out", str(mcap),
                                  "--scenario", "seed", "--key", str(nodes.verify_key),
                                  "--until-vehicle-leaves", "--print-ready"], tmp_path)
    nodes.children.append(rec)
    assert rec.proc.stdout is not None and rec.proc.stdout.readline()  # recording
    conf = zenoh_config(TransportOptions(connect=(nodes.endpoint,)))
    with quiet_session(conf) as s:
        atk = Attacker(s, nodes.key.read_bytes(), seed=5)
        atk.on_state = lambda st: [atk.put(KEYS.trajectory, atk.garbage()) for _ in range(3)]
        c = nodes.controller()
        vr = nodes.report(v)
        cr = nodes.report(c)
    rr = nodes.report(rec)
    r = report_recording(mcap, figures=False)
    assert r["verified"] and rr["refused"]
    # every refusal counted in the file; at most 8 a reason kept there as a sample
    counted = {why: c["count"] for why, c in r["refused_by_reason"].items()}
    assert counted == rr["refused"] and sum(counted.values()) >= 3
    assert all(c["kept"] == min(8, c["count"]) for c in r["refused_by_reason"].values())
    assert sum(r["refused"].values()) == sum(c["kept"] for c in r["refused_by_reason"].values())
    assert r["solves"] == cr["solves"]  # the forged ones are named, never counted
    assert vr["in_terminal_set"]


# -- replay: the recorder's clock only, and absurd times refused ------------------------------

def _recording(path: Path, log_times_ns: list[int], publish_times_ns: list[int]) -> Path:
    codec = Codec(system_id=1, key=derive_key(b"\x01" * 32, "auv1", UPLINK), clock=time.time)
    with McapLog(path, metadata={"scenario": "seed"}) as log:
        for i, (lt, pt) in enumerate(zip(log_times_ns, publish_times_ns, strict=True)):
            st = VehicleState(i * 1000, 0.0, 0.0, 0.0, Mode.MPC, Reason.TRIGGER, 0)
            log.write(KEYS.state, codec.encode(st), lt, pt)
        log.finish()
    return path


def test_replay_times_by_the_recorder_clock_not_a_1970_publish_time(tmp_path) -> None:
    from stmpc.logs.replay import replay

    now = time.time_ns()
    path = _recording(tmp_path / "r.mcap", [now + i * 10**7 for i in range(5)],
                      [now, now, 0, now, now])  # one sample stamped 1970 by its publisher
    out = replay(read_recording(path), TransportOptions(listen=("tcp/127.0.0.1:0",)),
                 speed=1.0, wait_subscribers_s=0.0)
    assert out["published"] == 5  # (with publish times it would wait 56 years)


def test_replay_refuses_absurd_log_times_in_one_line(tmp_path) -> None:
    now = time.time_ns()
    for name, times in (("old", [10**9, 2 * 10**9]), ("future", [now, now + 400 * 86400 * 10**9]),
                        ("span", [now - 30 * 86400 * 10**9, now])):
        path = _recording(tmp_path / f"{name}.mcap", times, times)
        p = subprocess.run([sys.executable, "-m", "stmpc.cli", "replay", str(path), "--fast"],
                           capture_output=True, text=True, timeout=60, check=False)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("stmpc: ") and "Traceback" not in p.stderr


def test_report_reads_no_file_a_recording_names(tmp_path) -> None:
    secret = tmp_path / "secret.toml"
    secret.write_text("this is not for the report to read\n")
    path = tmp_path / "named.mcap"
    with McapLog(path, metadata={"scenario": str(secret)}) as log:
        log.finish()
    opened: list[str] = []
    real_open = Path.open

    def spy(self: Path, *a: Any, **k: Any) -> Any:
        opened.append(str(self))
        return real_open(self, *a, **k)

    from stmpc.logs.replay import verify_recording

    Path.open = spy  # type: ignore[method-assign]
    try:
        r = report_recording(path, figures=False)
        with pytest.raises(ValueError, match="not a preset"):
            verify_recording(read_recording(path))
    finally:
        Path.open = real_open  # type: ignore[method-assign]
    assert str(secret) not in opened and r["samples"] is None


# -- a freshly started controller: a state recorded earlier does not open a stream -----------

def test_fresh_controller_refuses_a_state_recorded_earlier(nodes) -> None:
    import zenoh

    from tests.procs import free_port

    here = f"tcp/127.0.0.1:{free_port()}"
    key = vehicle_key(nodes, direction=UPLINK)
    earlier = Codec(system_id=1, key=key, clock=lambda: time.time() - 10.0)  # 10 s ago
    now = Codec(system_id=1, key=key, link_id=2, clock=time.time)
    state = VehicleState(0, -45.0, 15.0, -0.5, Mode.WAITING, Reason.START, 0, run_id=7,
                         request_id=1)
    answers: queue.Queue[bytes] = queue.Queue()
    conf = zenoh_config(TransportOptions(listen=(here,)))
    with quiet_session(conf) as s:
        s.declare_subscriber(KEYS.trajectory, lambda smp: answers.put(smp.payload.to_bytes()))
        pub = s.declare_publisher(KEYS.state, congestion_control=zenoh.CongestionControl.BLOCK)
        c = spawn_node("controller", ["controller", "--key", str(nodes.key), "--connect", here],
                       nodes.tmp)
        nodes.children.append(c)
        wait_matched(pub, 30)
        pub.put(earlier.encode(state))  # replayed to a fresh controller: refused
        pub.put(now.encode(dataclasses.replace(state, request_id=2)))  # fresh: answered
        reply = Codec(system_id=200, key=vehicle_key(nodes), clock=time.time).decode(
            answers.get(timeout=30))
        assert isinstance(reply, InputTrajectory) and reply.request_id == 2
        c.proc.send_signal(signal.SIGINT)
        cr = nodes.report(c)
    assert cr["refused"] == {"replay": 1} and cr["trajectories_sent"] == 1
