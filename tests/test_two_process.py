"""The vehicle and the controller as two real processes over Zenoh on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stmpc.model.scenario import load_scenario
from stmpc.protocol import Mode, Reason, VehicleState
from stmpc.simulate import check_desyncs, check_reported, check_sub_bounds, run_inprocess
from tests.procs import Nodes, failsafe_budget_s, interrupted_report, listen_bus


@pytest.fixture
def nodes(tmp_path: Path):
    n = Nodes(tmp_path)
    yield n
    n.close()


@pytest.mark.parametrize(("policy", "seed"), [("structured", 0), ("periodic", 3), ("event", 5),
                                            ("tube", 2)])
def test_lockstep_two_process_equals_in_process(seed_scenario, nodes, policy, seed) -> None:
    v = nodes.vehicle("--seed", str(seed))
    c = nodes.controller("--policy", policy)
    vr, cr = nodes.report(v), nodes.report(c)
    ref = run_inprocess(seed_scenario, policy, seed)
    assert cr["trigger_times_s"] == ref.trigger_times_s
    assert cr["solves"] == ref.solves
    # the certificate's checks, from the two processes' reports, are the in-process ones
    checks = check_reported(seed_scenario, vr["deviations"], cr["bounds"])
    sub = check_sub_bounds(seed_scenario, ref.history, ref.bounds_sub, {})
    assert (checks["bound_checks"], checks["bound_exceedances"]) == sub
    assert checks["bound_checks"] > 0 if policy in ("structured", "tube") else True
    assert (cr["lyapunov_checks"], cr["lyapunov_violations"]) == (ref.lyapunov_checks,
                                                                   ref.lyapunov_violations)
    np.testing.assert_allclose(np.array(vr["states"]), ref.history.states, atol=1e-6, rtol=0)
    assert vr["samples"] == seed_scenario.run.samples
    # wake-ups: one per trigger, plus one for the shut-down (the vehicle's token goes away)
    # one wake-up per trigger, and at most one more: the shut-down (the vehicle's token going
    # away), which a controller that already left on the vehicle's verified END never sees
    assert len(cr["intervals"]) <= cr["wakeups"] <= len(cr["intervals"]) + 1
    assert cr["refused"] == {} and vr["refused"] == {}


def test_lockstep_two_process_in_a_steady_current_checks_every_promise(nodes) -> None:
    """bluerov2 (a steady 0.14 m/s current): the vehicle holds its plan's estimate (theory
    §7), so the real processes check every promise, as in process, and agree on every
    plan's nominal."""
    sc = load_scenario("bluerov2")
    v = nodes.vehicle("--scenario", "bluerov2", "--seed", "1")
    c = nodes.controller("--scenario", "bluerov2", "--policy", "tube")
    vr, cr = nodes.report(v), nodes.report(c)
    ref = run_inprocess(sc, "tube", 1)
    assert cr["trigger_times_s"] == ref.trigger_times_s and cr["solves"] == ref.solves
    assert (cr["lyapunov_checks"], cr["lyapunov_violations"], cr["promises_voided"]) == (
        ref.lyapunov_checks, 0, 0) and ref.lyapunov_checks > 0
    d = check_desyncs(vr["deviations"], cr["bounds"])
    assert d["plan_desync_checks"] > 0 and d["plan_desyncs"] == 0, d


def test_controller_may_start_first(seed_scenario, nodes) -> None:
    c = nodes.controller("--policy", "fixed")
    v = nodes.vehicle("--seed", "1")
    vr, cr = nodes.report(v), nodes.report(c)
    assert vr["in_terminal_set"] and cr["solves"] == run_inprocess(seed_scenario, "fixed", 1).solves


def test_realtime_runs_on_the_wall_clock(nodes) -> None:
    # 0.2 s per sample: the 200 ms lead is 40 ms of wall clock (the vehicle lengthens it
    # to the round trips it measures)
    v = nodes.vehicle("--realtime", "--time-scale", "0.2", "--seed", "2")
    c = nodes.controller("--lead-ms", "200")
    t0 = time.monotonic()
    vr, cr = nodes.report(v), nodes.report(c)
    assert vr["samples"] == 45 and vr["in_terminal_set"]
    assert vr["wall_s"] >= 45 * 0.2 * 0.95 and time.monotonic() - t0 >= 45 * 0.2
    assert cr["solves"] >= 2
    # the bound, checked at every substep of the run as it went on the wall clock (a plan
    # accepted after its start is not checked: its tube's premise did not hold)
    checks = check_reported(load_scenario("seed"), vr["deviations"], cr["bounds"])
    assert checks["bound_checks"] > 0 and checks["bound_exceedances"] == 0, checks
    # the nominal the vehicle measured its deviation from is the one the bound is about
    d = check_desyncs(vr["deviations"], cr["bounds"])
    assert d["plan_desync_checks"] > 0 and d["plan_desyncs"] == 0, d
    # the buffer runs dry only after an answer came later than its plan's start (or was
    # asked again): on a loaded machine a round trip may outgrow the lead the vehicle sized
    assert vr["dry_samples"] == 0 or vr["late_trajectories"] + vr["retries"] > 0, vr


def test_kill_controller_puts_vehicle_in_failsafe_within_1s(nodes) -> None:
    # Real time, slow clock (the run would last 45 s), so the kill lands mid-run.
    v = nodes.vehicle("--realtime", "--seed", "0")
    c = nodes.controller("--lead-ms", "200")
    with listen_bus(nodes.endpoint, nodes.key) as bus:
        # (the listener may join after the first frames: wait for a trigger, they recur)
        bus.expect(lambda m: isinstance(m, VehicleState) and m.reason == Reason.TRIGGER, 30)
        killed = time.monotonic()
        os.kill(c.proc.pid, signal.SIGKILL)
        t, msg = bus.expect(lambda m: isinstance(m, VehicleState)
                            and m.reason == Reason.FAILSAFE_ENTERED, 30)
        assert msg.mode == Mode.FAILSAFE
    vr = interrupted_report(v)
    assert t - killed <= failsafe_budget_s(vr), (t - killed, vr["max_lag_ms"])


def _pids_with(*markers: str) -> list[int]:
    """Live processes whose command line contains every marker."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmdline = (d / "cmdline").read_bytes().decode(errors="ignore")
        except OSError:
            continue
        if all(m in cmdline for m in markers):
            pids.append(int(d.name))
    return pids


def test_stopped_demo_leaves_no_process(tmp_path: Path) -> None:
    key = tmp_path / "marker.key"  # on every child's command line: how we find them
    demo = subprocess.Popen([sys.executable, "-m", "stmpc.cli", "demo", "--realtime",
                             "--out", str(tmp_path / "runs"), "--key", str(key)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    marker = str(tmp_path)  # in every node's arguments (the recorder gets no signing key)
    deadline = time.monotonic() + 60
    while len(_pids_with(marker)) < 3 and time.monotonic() < deadline:
        try:  # wait on the demo itself, a bounded wait, not a sleep
            demo.wait(timeout=0.2)
            break
        except subprocess.TimeoutExpired:
            continue
    assert demo.poll() is None, demo.communicate()[1]
    assert len(_pids_with(marker)) >= 3
    demo.send_signal(signal.SIGINT)
    _, err = demo.communicate(timeout=30)
    assert demo.returncode == 130, err
    # Rule: nothing is left running. A child seen alive in /proc right at the demo's exit
    # (seen once in four clean-clone CI runs; cause not found) must be gone within a bounded
    # wait; one still there after it is a leak.
    deadline = time.monotonic() + 10.0
    while _pids_with(marker) and time.monotonic() < deadline:
        threading.Event().wait(0.05)
    assert _pids_with(marker) == [], err


def test_demo_names_a_bad_scenario_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((Path(__file__).parents[1] / "model/scenarios/seed.toml").read_text()
                   .replace("samples = 45", "samples = 45\nsampels = 3"))
    out = subprocess.run([sys.executable, "-m", "stmpc.cli", "demo", "--scenario", str(bad),
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "run.sampels: unknown key" in out.stderr


def test_demo_fails_with_the_childs_status_and_stderr(tmp_path: Path) -> None:
    key = tmp_path / "marker.key"
    demo = subprocess.Popen([sys.executable, "-m", "stmpc.cli", "demo", "--realtime",
                             "--no-record", "--out", str(tmp_path), "--key", str(key)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    vehicle: list[int] = []
    while not vehicle and time.monotonic() < deadline:
        vehicle = _pids_with(str(key), "vehicle")
        try:
            demo.wait(timeout=0.1)
            break
        except subprocess.TimeoutExpired:
            continue
    assert vehicle, demo.communicate(timeout=10)
    os.kill(vehicle[0], signal.SIGKILL)
    _, err = demo.communicate(timeout=60)
    assert demo.returncode != 0
    assert "vehicle exited with status -9" in err
    assert _pids_with(str(key)) == []


def test_a_demo_killed_with_sigkill_takes_its_nodes_with_it(tmp_path: Path) -> None:
    """No node outlives the demo, even one killed with no chance to stop its children:
    each node asks the kernel for SIGTERM when its parent dies (bus.args, PR_SET_PDEATHSIG)."""
    key = tmp_path / "marker.key"
    demo = subprocess.Popen([sys.executable, "-m", "stmpc.cli", "demo", "--realtime",
                             "--out", str(tmp_path / "runs"), "--key", str(key)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            # SIGKILLed, the demo cannot remove its work dir: keep it in ours
                            env={**os.environ, "TMPDIR": str(tmp_path)})
    marker = str(tmp_path)  # in every node's arguments (the recorder gets no signing key)
    deadline = time.monotonic() + 60
    while len(_pids_with(marker)) < 4 and time.monotonic() < deadline:  # demo + 3 nodes
        try:
            demo.wait(timeout=0.2)
            break
        except subprocess.TimeoutExpired:
            continue
    assert demo.poll() is None and len(_pids_with(marker)) >= 4
    demo.kill()
    demo.wait(timeout=10)
    deadline = time.monotonic() + 15.0
    while _pids_with(marker) and time.monotonic() < deadline:
        threading.Event().wait(0.05)
    assert _pids_with(marker) == []
