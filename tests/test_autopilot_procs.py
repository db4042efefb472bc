"""The vehicle as a companion computer commanding the stand-in ArduSub, as real processes:
`stmpc autopilot-sim` (lockstep), `stmpc vehicle --autopilot URL --arm`, the controller, the
recorder, and MAVProxy (from PyPI, tests/thirdparty.py) attached to the stand-in as the GCS.

Times in the assertions are the autopilot's (``time_boot_ms``): in lockstep the stand-in's
clock advances with the companion's setpoints, and free-runs once the companion is quiet."""

from __future__ import annotations

import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stmpc.demo import DemoConfig, DemoFailed, run_demo, spawn_node
from stmpc.model.scenario import load_scenario
from tests.procs import Nodes, wait_in_stderr
from tests.test_bridges import Receiver, _lines, _udp_port, _wait_line
from tests.thirdparty import mavproxy, mavproxy_env

from pymavlink import mavutil  # isort: skip (MAVLINK20 set by tests.test_bridges)

ARMED = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
GUIDED = 4


def _rx_url(rx: Receiver) -> str:
    return f"udpout:127.0.0.1:{rx.conn.port.getsockname()[1]}"


@pytest.fixture(scope="module")
def mission(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """One demo through the stand-in with its pilot-input failsafe on (FS_PILOT_INPUT = 2)
    and MAVProxy as its GCS throughout, and the same demo without an autopilot."""
    tmp = tmp_path_factory.mktemp("autopilot")
    command = mavproxy()  # installs it, or skips with the reason
    master, via = _udp_port(), Receiver(_udp_port())
    mp = subprocess.Popen(
        [*command, f"--master=udpin:127.0.0.1:{master}", f"--out={_rx_url(via)}",
         "--daemon", "--no-state", "--default-modules="],
        cwd=tmp, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, env=mavproxy_env())
    try:
        mp_lines = _lines(mp.stdout)
        _wait_line(mp_lines, "Waiting for heartbeat", 60)  # its master socket is bound
        summary = run_demo(DemoConfig(out_dir=str(tmp / "ap"), autopilot_sim=True,
                                      extra_autopilot=["--gcs", f"udpout:127.0.0.1:{master}",
                                                       "--fs-pilot-input", "2"]))
        detected = _wait_line(mp_lines, "Detected vehicle", 10)
        n = summary["autopilot"]["stand_in"]["counts"]["setpoints_flown"]
        via.wait(lambda ms: sum(m.get_type() == "POSITION_TARGET_LOCAL_NED" for m in ms) > n, 10)
        # and the stand-in's last position, relayed (beside four busy loops the test once read
        # the GCS's messages before it had come)
        end = summary["final_state"][:2]
        via.wait(lambda ms: any(m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == 1
                                and np.allclose([m.x, m.y], end, atol=1e-6) for m in ms), 10)
        plain = run_demo(DemoConfig(out_dir=str(tmp / "plain")))
        yield {"summary": summary, "plain": plain, "via": via, "detected": detected}
    finally:
        mp.terminate()
        try:
            mp.wait(10)
        except subprocess.TimeoutExpired:
            mp.kill()
            mp.wait()
        via.close()


def test_the_mission_reaches_xi_f_through_the_stand_in_with_the_same_counts(
        mission: dict[str, Any]) -> None:
    s, plain = mission["summary"], mission["plain"]
    assert s["in_terminal_set"] and plain["in_terminal_set"]
    for key in ("solves", "controller_wakeups", "trigger_times_s", "samples", "dry_samples"):
        assert s[key] == plain[key], key
    assert np.allclose(s["final_state"], plain["final_state"], atol=1e-4)
    ap = s["autopilot"]
    # one setpoint per substep (5 a sample), and the zero one when the run ends
    assert ap["setpoints_sent"] == s["samples"] * 5 + 1
    assert ap["setpoint_rate_hz"] >= 2.0
    # the pilot-input failsafe was on, and the keep-alive kept it quiet: never disarmed
    assert (ap["mode"], ap["armed"], ap["timeouts"], ap["failsafes"]) == ("GUIDED", True, 0, [])
    assert ap["stand_in"]["counts"]["setpoints_flown"] == ap["setpoints_sent"]


def test_mavproxy_sees_the_vehicle_throughout(mission: dict[str, Any]) -> None:
    """MAVProxy (the GCS, on the stand-in's second link) detects system 1, and what it relays
    is the stand-in's HEARTBEAT (a submarine, ArduPilot, armed in GUIDED from the companion's
    --arm to the end), its navigation ending where the vehicle reported its final state, and
    the companion's own heartbeat, routed by the stand-in."""
    assert "Detected vehicle 1:1" in mission["detected"]
    via, s = mission["via"], mission["summary"]
    hb = via.of("HEARTBEAT", 1)
    assert hb and all(m.get_srcSystem() == 1 and m.type == mavutil.mavlink.MAV_TYPE_SUBMARINE
                      and m.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA for m in hb)
    first = next(i for i, m in enumerate(hb) if m.base_mode & ARMED)
    assert all(m.base_mode & ARMED and m.custom_mode == GUIDED for m in hb[first:])
    # in the stand-in's time order (time_boot_ms): a datagram that comes late is where it
    # was sent, not where it arrived
    lp = sorted((m for m in via.of("LOCAL_POSITION_NED") if m.get_srcSystem() == 1),
                key=lambda m: m.time_boot_ms)
    # relayed over UDP through MAVProxy: at least one position per sample reaches the GCS
    # (the stand-in streams one per substep; a loaded machine may drop some datagrams)
    assert len(lp) > s["samples"]
    # the navigation reaches where the vehicle reported its final state: to within one
    # substep's travel at the speed limit, since the datagram of the final position itself may
    # be one a loaded machine drops (a loaded run relayed none within 1e-6 m); what the GCS
    # hears after that is the stand-in's free run once the companion went quiet (its plant
    # drifts in the scenario's disturbance until the demo stops it; the likely cause, not
    # reproduced, of a loaded run whose last relayed position was 0.13 m on), never more
    # positions than it stepped
    seed = load_scenario("seed")
    step_m = seed.limits.input_norm_max * seed.dt / seed.disturbance.substeps
    final = np.asarray(s["final_state"][:2])
    end = [i for i, m in enumerate(lp) if np.hypot(m.x - final[0], m.y - final[1]) <= step_m]
    assert end, min(np.hypot(m.x - final[0], m.y - final[1]) for m in lp)
    moved = [m for m in lp[end[-1] + 1:]
             if not np.allclose([m.x, m.y], [lp[end[-1]].x, lp[end[-1]].y], atol=1e-6)]
    assert len(moved) <= s["autopilot"]["stand_in"]["free_run_steps"], (
        lp[end[-1]].time_boot_ms, [(m.time_boot_ms, float(np.hypot(m.x - final[0],
                                                                   m.y - final[1])))
                                   for m in moved])
    assert all(m.time_boot_ms > lp[end[-1]].time_boot_ms for m in moved)
    companion = [m for m in via.of("HEARTBEAT", 191) if m.get_srcSystem() == 255]
    assert companion and companion[0].type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER


def test_without_the_keepalive_the_stand_in_disarms_and_the_vehicle_says_so(
        tmp_path: Path) -> None:
    rx = Receiver(_udp_port())
    try:
        with pytest.raises(DemoFailed) as failed:
            run_demo(DemoConfig(out_dir=str(tmp_path), autopilot_sim=True,
                                extra_vehicle=["--no-keepalive"],
                                extra_autopilot=["--gcs", _rx_url(rx), "--fs-pilot-input", "2"]))
        assert (failed.value.name, failed.value.code) == ("vehicle", 1)
        said = [ln for ln in str(failed.value).splitlines() if "disarmed" in ln]
        assert said == ["vehicle: autopilot disarmed at t=3 s in GUIDED (its last STATUSTEXT: "
                        "'Disarming motors (pilot input failsafe)'); the MANUAL_CONTROL "
                        "keep-alive is off: set FS_PILOT_INPUT=0 or drop --no-keepalive"]
        assert rx.wait(lambda ms: any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                                      and not m.base_mode & ARMED for m in ms[1:]), 10)
        texts = [m.text for m in rx.of("STATUSTEXT")]
        assert "Lost manual control" in texts
    finally:
        rx.close()


def _targets(rx: Receiver, since_ms: int) -> list[tuple[int, float, float, float]]:
    return [(m.time_boot_ms, m.vx, m.vy, m.yaw_rate) for m in rx.of("POSITION_TARGET_LOCAL_NED")
            if m.time_boot_ms >= since_ms]


def test_a_stopped_controller_leaves_the_autopilot_holding_then_a_dead_companion_disarms_it(
        tmp_path: Path) -> None:
    """SIGKILL the controller mid-mission: the companion's failsafe sends zero setpoints, and
    the stand-in's target is zero (velocity and yaw rate) within ArduSub's 3 s setpoint
    timeout and stays zero: nothing keeps it moving. Then SIGKILL the companion: the stand-in
    free-runs (5 s of quiet, then 4x real time), and its pilot-input failsafe disarms it 3 s
    after the last keep-alive."""
    nodes = Nodes(tmp_path)
    rx = Receiver(_udp_port())
    port = _udp_port()
    sim = spawn_node("autopilot-sim", [
        "autopilot-sim", "--lockstep", "--lockstep-wait-s", "5", "--speedup", "4",
        "--companion", f"udpin:127.0.0.1:{port}", "--gcs", _rx_url(rx), "--print-ready"], tmp_path)
    nodes.children.append(sim)
    try:
        assert sim.proc.stdout is not None and "ready" in sim.proc.stdout.readline()
        vehicle = nodes.vehicle("--autopilot", f"udpout:127.0.0.1:{port}", "--arm",
                                "--answer-timeout-s", "0.3")
        ctrl = nodes.controller()

        def seen(t_ms: int) -> bool:
            return rx.wait(lambda ms: any(m.get_type() == "LOCAL_POSITION_NED"
                                          and m.time_boot_ms >= t_ms for m in ms), 60)

        assert seen(6000), vehicle.stderr()
        moving = _targets(rx, 0)
        assert any(vx or vy for _, vx, vy, _ in moving)  # it was flying the plan
        # lockstep runs far faster than real time: the stand-in is held (SIGSTOP), so the
        # vehicle waits on its navigation (10 s at most), while the controller dies and the
        # vehicle hears its token go, as in real time the loss arrives within a sample
        sim.proc.send_signal(signal.SIGSTOP)
        ctrl.proc.send_signal(signal.SIGKILL)
        ctrl.proc.wait(10)
        wait_in_stderr(vehicle, "a controller token went away", 8)
        t_kill = max(t for t, *_ in _targets(rx, 0))
        sim.proc.send_signal(signal.SIGCONT)
        assert seen(t_kill + 3000), vehicle.stderr()
        zero = next(t for t, vx, vy, rate in _targets(rx, t_kill) if vx == vy == rate == 0.0)
        assert zero - t_kill <= 3000  # within ArduSub's velocity-setpoint timeout
        assert seen(zero + 3200), vehicle.stderr()  # and held for longer than the timeout
        assert all(vx == vy == rate == 0.0 for t, vx, vy, rate in _targets(rx, zero))
        # the companion dies: only the autopilot's own failsafes are left
        vehicle.proc.send_signal(signal.SIGKILL)
        vehicle.proc.wait(10)
        assert rx.wait(lambda ms: "Lost manual control" in [
            m.text for m in ms if m.get_type() == "STATUSTEXT"], 30)
        assert rx.wait(lambda ms: any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                                      and not m.base_mode & ARMED for m in ms[-20:]), 10)
        sim.proc.send_signal(signal.SIGINT)
        out = Nodes.report(sim, 30)
        assert [f["kind"] for f in out["failsafes"]] == ["pilot_input"]
        assert out["free_run_steps"] > 0 and not out["armed"]
    finally:
        nodes.close()
        rx.close()


@pytest.mark.slow
def test_a_free_running_stand_in_is_flown_to_xi_f(tmp_path: Path) -> None:
    """No lockstep: the stand-in runs on its own clock (5x real time, as SITL's --speedup) and
    never waits, as ArduSub does not; the vehicle, paced by its navigation, still ends in xi_f
    in GUIDED and armed, with every setpoint flown and none timed out."""
    nodes = Nodes(tmp_path)
    port = _udp_port()
    sim = spawn_node("autopilot-sim", [
        "autopilot-sim", "--speedup", "5", "--companion", f"udpin:127.0.0.1:{port}",
        "--print-ready"], tmp_path)
    nodes.children.append(sim)
    try:
        assert sim.proc.stdout is not None and "ready" in sim.proc.stdout.readline()
        vehicle = nodes.vehicle("--autopilot", f"udpout:127.0.0.1:{port}", "--arm")
        nodes.controller()
        report = Nodes.report(vehicle, 120)
        sim.proc.send_signal(signal.SIGINT)
        out = Nodes.report(sim, 30)
        assert report["in_terminal_set"] and report["samples"] == 45
        ap = report["autopilot"]
        assert (ap["mode"], ap["armed"], ap["lost"]) == ("GUIDED", True, None)
        assert out["timeouts"] == 0 and out["counts"]["setpoints_flown"] == ap["setpoints_sent"]
    finally:
        nodes.close()
