"""The running system as the tools people use see it: real third-party clients.

* `stmpc demo --foxglove`: the real Foxglove WebSocket client (@foxglove/ws-protocol from npm,
  run with node, subprotocol foxglove.sdk.v1) sees the channels advertised and receives pose
  messages equal to the recorded states.
* `stmpc gcs` (through `run_demo`'s bridges): an unmodified pymavlink mavutil connection with
  the stock common dialect, and MAVProxy (PyPI, headless, non-interactive), see the vehicle's
  HEARTBEAT and LOCAL_POSITION_NED equal to its states; the vehicle<->controller bytes are
  the same with the bridge running as without.
"""

from __future__ import annotations

import json
import math
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from stmpc.logs.reader import read_recording
from stmpc.protocol import VehicleState
from stmpc.bridges.gcs import wrap_pi
from stmpc.demo import DemoConfig, run_demo
from tests.thirdparty import mavproxy, mavproxy_env, node_modules, run_node

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]


def _states(mcap: str) -> list[VehicleState]:
    rec = read_recording(mcap)
    return [m for m in (f.decode() for f in rec.frames_on("state")) if isinstance(m, VehicleState)]


def _lines(stream: Any) -> queue.Queue[str | None]:
    q: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        for line in stream:
            q.put(line)
        q.put(None)

    threading.Thread(target=read, daemon=True).start()
    return q


def _wait_line(q: queue.Queue[str | None], needle: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            break
        if line is None:
            break
        seen.append(line)
        if needle in line:
            return line
    raise AssertionError(f"{needle!r} not seen within {timeout_s} s; saw {seen[-10:]}")


# -- Foxglove, live -------------------------------------------------------------------------

def test_a_foxglove_client_sees_the_demo_live(tmp_path: Path) -> None:
    node_modules()  # install (or skip) before the demo starts
    demo = subprocess.Popen(
        [sys.executable, "-m", "stmpc.cli", "demo", "--foxglove", "--foxglove-port", "0",
         "--json", "--out", str(tmp_path)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        err = _lines(demo.stderr)
        line = _wait_line(err, "stmpc demo: foxglove: ws://127.0.0.1:", 60)
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        client = run_node("ws_client.js", str(port), "90", timeout=120)
        out, _ = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert client.returncode == 0, client.stderr
    got = json.loads(client.stdout)
    assert demo.returncode == 0, out
    summary = json.loads(out.splitlines()[-1])
    assert got["end"] == "closed"  # the bridge closed the server when the vehicle left
    assert got["errors"] == []
    advertised = {a["topic"]: a for a in got["advertised"]}
    for topic, name in (("/auv1/pose", "foxglove.PoseInFrame"),
                        ("/auv1/plan", "foxglove.PosesInFrame"),
                        ("/auv1/scene", "foxglove.SceneUpdate"), ("/tf", "foxglove.FrameTransform"),
                        ("/log", "foxglove.Log"), ("stmpc/auv1/state/json", "stmpc.VehicleState")):
        assert advertised[topic]["schemaName"] == name
    # every state arrived as a pose, equal to what the recorder stored
    states = _states(summary["mcap"])
    poses = [m["msg"]["pose"] for m in got["messages"] if m["topic"] == "/auv1/pose"]
    assert len(poses) == len(states) > 3
    for p, s in zip(poses, states, strict=True):
        assert (p["position"]["x"], p["position"]["y"]) == (s.x_m, s.y_m)
        q = p["orientation"]
        assert math.isclose(2 * math.atan2(q["z"], q["w"]), s.heading_rad, abs_tol=1e-9)
    mirrors = [m["msg"] for m in got["messages"] if m["topic"] == "stmpc/auv1/state/json"]
    assert [m["x_m"] for m in mirrors] == [s.x_m for s in states]
    bridge = summary["bridges"]["foxglove"]
    assert bridge["messages"]["/auv1/pose"] == len(states)
    # no history on a live server: the fixed scene and enu -> world come again with each state,
    # so a client that joins late still draws xi_f and the target
    xi_f = [m for m in got["messages"] if m["topic"] == "/auv1/scene"
            and any(e["id"] == "auv1/xi_f" for e in m["msg"]["entities"])]
    enu = [m for m in got["messages"] if m["topic"] == "/tf"
           and m["msg"]["parentFrameId"] == "enu"]  # camelCase: protobufjs fromDescriptor
    assert len(xi_f) == len(enu) >= len(states)  # with the first frame and each state


# -- MAVLink ground stations ------------------------------------------------------------------

def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Receiver:
    """A stock pymavlink mavutil connection (common dialect) on udpin, read on a thread."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
        self.messages: list[Any] = []
        self.bad = 0
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            with self._cond:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                else:
                    self.messages.append(m)
                self._cond.notify_all()

    def wait(self, predicate: Any, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.messages), timeout_s)

    def of(self, kind: str, comp: int | None = None) -> list[Any]:
        return [m for m in self.messages if m.get_type() == kind
                and (comp is None or m.get_srcComponent() == comp)]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.conn.close()


@pytest.fixture(scope="module")
def gcs_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("gcs")
    direct = Receiver(_udp_port())
    via: Receiver | None = None
    mp: subprocess.Popen | None = None
    skip = None
    outs = ["--out", f"udpout:127.0.0.1:{direct.conn.port.getsockname()[1]}"]
    try:
        try:
            command = mavproxy()
        except pytest.skip.Exception as exc:
            skip = str(exc)
        else:
            master, via = _udp_port(), Receiver(_udp_port())
            mp = subprocess.Popen(
                [*command, f"--master=udpin:127.0.0.1:{master}",
                 f"--out=udpout:127.0.0.1:{via.conn.port.getsockname()[1]}",
                 "--daemon", "--no-state", "--default-modules="],
                cwd=tmp, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True, env=mavproxy_env())
            mp_lines = _lines(mp.stdout)
            _wait_line(mp_lines, "Waiting for heartbeat", 60)  # its master socket is bound
            outs += ["--out", f"udpout:127.0.0.1:{master}"]
        summary = run_demo(DemoConfig(out_dir=str(tmp / "with"), bridges=[["gcs", *outs]]))
        plain = run_demo(DemoConfig(out_dir=str(tmp / "without")))
        sent = summary["bridges"]["gcs"]["sent"]
        direct.wait(lambda ms: len(ms) >= sum(sent.values()), 10)
        detected = None
        if via is not None and mp is not None:
            n = sent["LOCAL_POSITION_NED"]
            via.wait(lambda ms: sum(m.get_type() == "LOCAL_POSITION_NED" for m in ms) >= n, 10)
            detected = _wait_line(mp_lines, "Detected vehicle", 10)
            mode_line = _wait_line(mp_lines, "Mode ", 10)  # MAVProxy announces the mode
        yield {"summary": summary, "plain": plain, "direct": direct, "via": via,
               "mavproxy_skip": skip, "detected": detected,
               "mode_line": mode_line if via is not None else None}
    finally:
        if mp is not None:
            mp.terminate()
            try:
                mp.wait(10)
            except subprocess.TimeoutExpired:
                mp.kill()
                mp.wait()
        direct.close()
        if via is not None:
            via.close()


def _check_vehicle(rx: Receiver, summary: dict[str, Any]) -> None:
    hb = rx.of("HEARTBEAT", 1)
    assert hb and all(m.type == mavutil.mavlink.MAV_TYPE_SUBMARINE and m.get_srcSystem() == 1
                      for m in hb)
    ctl = rx.of("HEARTBEAT", mavutil.mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    assert ctl and all(m.type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER for m in ctl)
    states = _states(summary["mcap"])
    lp = rx.of("LOCAL_POSITION_NED")
    # NED: x north = world x, y east = world y, z down = 0; time_boot_ms = the vehicle's clock
    assert [(m.time_boot_ms, m.x, m.y, m.z) for m in lp] == [
        (s.time_ms, s.x_m, s.y_m, 0.0) for s in states]
    att = rx.of("ATTITUDE")
    assert len(att) == len(states)
    for m, s in zip(att, states, strict=True):
        assert math.isclose(m.yaw, wrap_pi(s.heading_rad), abs_tol=1e-6)
        assert m.roll == m.pitch == 0.0


def test_pymavlink_common_sees_the_vehicle(gcs_run: dict[str, Any]) -> None:
    rx, summary = gcs_run["direct"], gcs_run["summary"]
    assert rx.bad == 0
    _check_vehicle(rx, summary)
    texts = [m.text for m in rx.of("STATUSTEXT")]
    # one line for the first state, then one per mode change the vehicle made
    assert len(texts) == 1 + len(summary["vehicle"]["transitions"])
    assert "MPC->LOCAL" in texts[-1]
    solves = [m.value for m in rx.of("NAMED_VALUE_INT") if m.name == "solves"]
    assert solves[-1] == summary["solves"]
    up = [m.value for m in rx.of("NAMED_VALUE_INT") if m.name == "bytes_up"]
    assert up[-1] == summary["bytes_to_vehicle"]


def test_mavproxy_sees_the_vehicle(gcs_run: dict[str, Any]) -> None:
    if gcs_run["via"] is None:
        pytest.skip(f"MAVProxy could not be installed: {gcs_run['mavproxy_skip']}")
    assert "Detected vehicle 1:1" in gcs_run["detected"]
    _check_vehicle(gcs_run["via"], gcs_run["summary"])


def test_ground_stations_name_the_modes_by_the_documented_mapping(gcs_run: dict[str, Any]
                                                                  ) -> None:
    """custom_mode (stmpc.bridges.gcs.GCS_MODE, docs/logs.md): MPC is GUIDED, LOCAL is
    POSHOLD, WAITING MANUAL, FAILSAFE SURFACE, never ArduSub's STABILIZE or ALT_HOLD; the
    names come from pymavlink's own table for a submarine, and MAVProxy announces them."""
    from stmpc.protocol import Mode
    from stmpc.bridges.gcs import GCS_MODE

    assert {mavutil.mode_mapping_sub[GCS_MODE[m]] for m in Mode} == {
        "MANUAL", "GUIDED", "POSHOLD", "SURFACE"}
    rx = gcs_run["direct"]
    names = [mavutil.mode_string_v10(m) for m in rx.of("HEARTBEAT", 1)]
    # a heartbeat at each mode change: the run went MPC -> LOCAL, so both are seen
    assert "GUIDED" in names and names[-1] == "POSHOLD", names
    assert set(names) <= {"MANUAL", "GUIDED", "POSHOLD", "SURFACE"}
    if gcs_run["via"] is None:
        pytest.skip(f"MAVProxy could not be installed: {gcs_run['mavproxy_skip']}")
    announced = gcs_run["mode_line"].split("Mode ", 1)[1].split()[0]
    assert announced in ("MANUAL", "GUIDED", "POSHOLD"), gcs_run["mode_line"]
    via = [mavutil.mode_string_v10(m) for m in gcs_run["via"].of("HEARTBEAT", 1)]
    assert "GUIDED" in via and "STABILIZE" not in via and "ALT_HOLD" not in via


def test_the_bridge_adds_no_byte_to_the_vehicles_link(gcs_run: dict[str, Any]) -> None:
    with_bridge, without = gcs_run["summary"], gcs_run["plain"]
    # the recorder hears all of stmpc/**: the bridge published nothing there
    assert with_bridge["recorded"]["messages"] == without["recorded"]["messages"]
    assert with_bridge["recorded"]["bytes"] == without["recorded"]["bytes"]
    assert (with_bridge["bytes_to_vehicle"], with_bridge["bytes_to_controller"]) == (
        without["bytes_to_vehicle"], without["bytes_to_controller"])
    heard = with_bridge["bridges"]["gcs"]["heard"]["auv1"]
    assert (heard["bytes_up"], heard["bytes_down"]) == (
        with_bridge["bytes_to_vehicle"], with_bridge["bytes_to_controller"])


# -- the frame mapping and the system ids, without processes -----------------------------------

def _frames_for(vid: str, heading: float, sysid: int = 1) -> tuple[bytes, bytes]:
    from stmpc.protocol import Codec, InputTrajectory, Mode, Reason, TrajectoryFlags, VehicleState
    from stmpc.protocol.packing import quantize
    from stmpc.protocol.samples import SEED_BOX, SEED_NORM_MAX

    vehicle = Codec(system_id=sysid, key=None, clock=lambda: 1.7e9, require_signed=False)
    controller = Codec(system_id=255, key=None, clock=lambda: 1.7e9, require_signed=False)
    plan = controller.encode(InputTrajectory(
        trajectory_id=1, start_ms=0, period_ms=1000, next_trigger_ms=3000,
        flags=TrajectoryFlags.DUAL_MODE, event_threshold_cm=0,
        codes=quantize([[1.0, 0.0, 0.0]] * 3, SEED_BOX, SEED_NORM_MAX), target_system=sysid))
    state = vehicle.encode(VehicleState(time_ms=3000, x_m=10.0, y_m=-4.0, heading_rad=heading,
                                        mode=Mode.MPC, reason=Reason.TRIGGER, trajectory_id=1))
    return plan, state


def test_world_is_ned_heading_east_moves_east() -> None:
    """World x = north, y = east, heading = yaw clockwise from north: a vehicle heading east
    (pi/2) that surges forward moves east by the kinematics, and the GCS shows yaw +90 deg
    and a velocity east."""
    import numpy as np

    from stmpc.model.kinematics import step_exact
    from stmpc.model.scenario import load_scenario
    from stmpc.bridges.gcs import GcsView

    x = step_exact(np.array([0.0, 0.0, math.pi / 2]), np.array([1.0, 0.0, 0.0]), 1.0)
    assert abs(x[0]) < 1e-12 and math.isclose(x[1], 1.0)  # +y = east
    view = GcsView(load_scenario("seed"))
    plan, state = _frames_for("auv1", 3 * math.pi / 2)  # heading 270 deg = west
    view.frame("stmpc/auv1/trajectory", plan, 0.0)
    out = {m.get_type(): m for _, _, m in view.frame("stmpc/auv1/state", state, 0.0)}
    lp, att = out["LOCAL_POSITION_NED"], out["ATTITUDE"]
    assert (lp.x, lp.y, lp.z) == (10.0, -4.0, 0.0)
    assert math.isclose(att.yaw, -math.pi / 2, abs_tol=1e-6)  # wrapped to [-pi, pi)
    surge = 64 * 2.0 / 127  # 1 m/s quantized: code round(1 / 2 * 127) = 64, box 2 m/s
    assert math.isclose(lp.vy, -surge, rel_tol=1e-6) and abs(lp.vx) < 1e-6  # heading west


def test_each_vehicle_gets_its_own_system_id() -> None:
    from stmpc.bridges.gcs import GcsView

    view = GcsView(sysids={"auv3": 7})
    for vid in ("auv1", "auv2", "auv3"):
        _, state = _frames_for(vid, 0.0, sysid=1)  # all three send as system 1
        view.frame(f"stmpc/{vid}/state", state, 0.0)
    assert {v: s.sysid for v, s in view.systems.items()} == {"auv1": 1, "auv2": 2, "auv3": 7}
    beats = view.tick(0.0)
    assert sorted({s for s, _, _ in beats}) == [1, 2, 7]


# -- a fleet: one MAVLink system per vehicle ---------------------------------------------------

def test_a_ground_station_sees_each_vehicle_of_a_fleet(tmp_path: Path) -> None:
    """Three vehicles (stmpc fleet-sim) and the fleet controller through a router; `stmpc gcs`
    on the router: pymavlink sees three systems, each a submarine whose LOCAL_POSITION_NED
    follows that vehicle's recorded states."""
    import signal

    from tests.test_fleet import Fleet

    from stmpc.protocol import load_key
    from stmpc.protocol.attest import write_verify_key

    fleet = Fleet(tmp_path)
    verify_key = write_verify_key(tmp_path / "verify.key", load_key(str(fleet.key)))
    rx = Receiver(_udp_port())
    try:
        fleet.start_router()
        gcs = fleet._spawn("gcs", ["gcs", *fleet.client(), "--key", str(verify_key),
                                   "--print-ready", "--out",
                                   f"udpout:127.0.0.1:{rx.conn.port.getsockname()[1]}"])
        lines = _lines(gcs.proc.stdout)
        _wait_line(lines, '"ready"', 60)
        mcap = tmp_path / "fleet.mcap"
        rec = fleet._spawn("recorder", ["record", *fleet.client(), "--out", str(mcap),
                                        "--scenario", "seed", "--print-ready"])
        assert rec.proc.stdout is not None and json.loads(rec.proc.stdout.readline())["ready"]
        # structured: 8 states a run to compare (the fleet's default, tube, sends 3)
        ctrl = fleet.controller("--runs", "3", "--policy", "structured")
        sim = fleet.sim("--vehicles", "3")
        fleet.result(sim)
        fleet.result(ctrl)
        for child in (rec, gcs):
            child.proc.send_signal(signal.SIGINT)
        fleet.result(rec, 30)
        gcs.proc.wait(30)
        summary = json.loads(_wait_line(lines, '"systems"', 10))
        assert summary["systems"] == {"auv1": 1, "auv2": 2, "auv3": 3}
        # the bridge checked every frame with the public key only; none was refused
        assert summary["gate"]["verified"] and summary["gate"]["refused"] == {}
        rx.wait(lambda ms: len(ms) >= sum(summary["sent"].values()), 10)
        recording = read_recording(mcap)
        for vid, sysid in summary["systems"].items():
            hb = [m for m in rx.of("HEARTBEAT", 1) if m.get_srcSystem() == sysid]
            assert hb and all(m.type == mavutil.mavlink.MAV_TYPE_SUBMARINE for m in hb)
            states = [m for m in (f.decode() for f in recording.frames
                                  if f.key == f"stmpc/{vid}/state")
                      if isinstance(m, VehicleState)]
            lp = [(m.time_boot_ms, m.x, m.y) for m in rx.of("LOCAL_POSITION_NED")
                  if m.get_srcSystem() == sysid]
            assert lp == [(s.time_ms, s.x_m, s.y_m) for s in states] and len(lp) > 3
    finally:
        rx.close()
        fleet.close()


# -- bad input: one line, exit 2, nothing started -----------------------------------------------

@pytest.mark.parametrize("args, says", [
    (["gcs", "--out", "udp:127.0.0.1:14550"], "argument --out: expected udpout:HOST:PORT"),
    (["gcs", "--out", "udpout:127.0.0.1:0"], "a UDP port is 1..65535"),
    (["gcs", "--sysid", "auv1=255"], "a MAVLink system id is 1..254"),
    (["gcs", "--sysid", "auv1=3", "--sysid", "auv2=3"], "two vehicles given the same system id"),
    (["foxglove", "--port", "65536"], "a TCP port is 0..65535"),
    (["demo", "--gcs", "udpout:nohost:1"], "HOST must be an IPv4 address"),
    (["gcs"], "--key FILE is required: a bridge shows only frames a controller attested"),
    (["foxglove", "--port", "0"], "--key FILE is required"),
])
def test_bad_bridge_arguments_are_one_line(args: list[str], says: str) -> None:
    out = subprocess.run([sys.executable, "-m", "stmpc.cli", *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"stmpc: {args[0]}: ") and says in lines[0]


@pytest.mark.parametrize("command", ["gcs", "foxglove"])
def test_a_bridge_refuses_a_key_that_signs(tmp_path: Path, command: str) -> None:
    """A bridge holds no key that signs: the fleet key and a vehicle's derived key (32-byte
    signing keys) are refused as `record --key` refuses them; the verify key is taken."""
    from stmpc.protocol import derive_key, generate_key, load_key

    fleet = tmp_path / "fleet.key"
    generate_key(str(fleet))
    derived = tmp_path / "auv1.key"
    generate_key(str(derived), key=derive_key(load_key(str(fleet)), "auv1", "uplink"))
    for signing in (fleet, derived):
        out = subprocess.run([sys.executable, "-m", "stmpc.cli", command, "--key", str(signing)],
                             cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"stmpc: {command}: argument --key: ")
        assert "a 32-byte signing key, not a verify key" in lines[0]
