"""Zenoh access control (bus.access): with it on, a trajectory published under another
identity never reaches the vehicle, and the lockstep run still completes.

Real vehicle (and controller) processes on loopback, with the configs bus.access writes.
Every "never arrives" is witnessed by something that does arrive: the vehicle asks again
(a RETRY state) instead of proceeding, and its report counts every frame its subscriber got.
Each case also runs with authentication only (``access_control=False``), where the same
intruder does get through: the tests can tell the difference.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import stat
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from stmpc.bus.access import ROLES, Identity, session_config, vehicle_acl, write_access_configs
from stmpc.bus.transport import Keys
from stmpc.controller.node import CONTROLLER_SYSID
from stmpc.protocol import (
    Codec,
    InputTrajectory,
    Mode,
    ProtocolError,
    Reason,
    TrajectoryFlags,
    VehicleState,
)
from stmpc.protocol.keys import UPLINK
from stmpc.simulate import run_inprocess
from tests.procs import Nodes, failsafe_budget_s, interrupted_report
from tests.test_security_e2e import PlayedController, vehicle_key

KEYS = Keys()
WILDCARD_KEYS = ("stmpc/auv1/*", "stmpc/*/trajectory", "stmpc/**")  # also match the vehicle's


@pytest.fixture
def nodes(tmp_path: Path):
    n = Nodes(tmp_path)
    yield n
    n.close()


def zconfig(source: Path | dict[str, Any]) -> Any:
    """A zenoh.Config from a config file or from a dict (as bus.access builds them)."""
    import zenoh

    if isinstance(source, Path):
        return zenoh.Config.from_file(str(source))
    return zenoh.Config.from_json5(json.dumps(source))


def zopen(source: Path | dict[str, Any]) -> Any:
    import zenoh

    return zenoh.open(zconfig(source))


def wait_matched(pub: Any, timeout_s: float = 10.0) -> None:
    """Wait (on an event) until the publisher sees a matching subscriber."""
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda s: matched.set() if s.matching else None)
    if not (pub.matching_status.matching or matched.wait(timeout_s)):
        raise TimeoutError("no subscriber matched")
    listener.undeclare()


class Intruder:
    """A session publishing validly signed trajectories (it holds the signing key) on the
    trajectory key and on wildcards matching it."""

    def __init__(self, session: Any, key: bytes) -> None:
        self.session = session
        self.codec = Codec(system_id=CONTROLLER_SYSID, key=key, clock=time.time)
        # BLOCK: a frame dropped here would make 'never reaches the vehicle' pass vacuously
        self.pub = session.declare_publisher(KEYS.trajectory, express=True,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent_ids: list[int] = []
        self._next_id = 40000

    def answer(self, state: VehicleState, period_ms: int = 1000) -> None:
        """A plausible answer to ``state``: full surge for 5 samples, then ask again."""
        for key in (KEYS.trajectory, *WILDCARD_KEYS):
            self._next_id += 1
            # an insider: it holds the key and names the vehicle, run and request it answers
            traj = InputTrajectory(trajectory_id=self._next_id, start_ms=state.time_ms,
                                   period_ms=period_ms,
                                   next_trigger_ms=state.time_ms + 5 * period_ms,
                                   flags=TrajectoryFlags.NONE, event_threshold_cm=0,
                                   codes=(127, 0, 0) * 5, target_system=1,
                                   run_id=state.run_id, request_id=state.request_id)
            frame = self.codec.encode(traj)
            if key == KEYS.trajectory:
                self.pub.put(frame)
            else:
                self.session.put(key, frame)
            self.sent_ids.append(self._next_id)


def test_configs_are_valid_zenoh_configs_and_private(tmp_path: Path) -> None:
    import zenoh

    paths = write_access_configs(tmp_path, "tcp/127.0.0.1:7447")
    assert set(paths) == {*ROLES, "dictionary", "vehicle-dictionary", "controller-dictionary"}
    for path in paths.values():
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600  # they hold passwords
    for role in ROLES:
        zenoh.Config.from_file(str(paths[role]))  # Zenoh itself accepts every file
    def users(p: Path) -> list[str]:
        return [ln.split(":")[0] for ln in p.read_text().splitlines()]

    # each acceptor knows only who connects to it; no file holds another role's password
    # that its role does not need (the recorder's and the intruder's hold only their own)
    assert users(paths["dictionary"]) == ["controller", "recorder", "intruder"]
    assert users(paths["controller-dictionary"]) == ["recorder"]
    pw = {u: _password(paths["dictionary"], u) for u in ("controller", "recorder", "intruder")}
    for role in ("recorder", "intruder"):
        text = paths[role].read_text()
        assert "dictionary_file" not in text
        assert [u for u, p in pw.items() if p in text] == [role]
    acl = vehicle_acl(KEYS)
    writers = [p for p in acl["policies"] if "controller-publishes" in p["rules"]]
    assert acl["default_permission"] == "deny" and writers == [
        {"id": "controller", "rules": ["controller-publishes"], "subjects": ["controller"]}]
    assert ".json5" in paths["vehicle"].name and "access_control" in paths["vehicle"].read_text()
    assert "access_control" not in paths["controller"].read_text()
    with pytest.raises(ValueError):
        Identity("ctl:1", "pw")


@pytest.mark.parametrize("identity", [None, Identity("controller", "not-the-password")],
                         ids=["no-credentials", "wrong-password"])
def test_unauthenticated_session_gets_no_transport(tmp_path: Path, identity) -> None:
    import zenoh

    from stmpc.demo import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    paths = write_access_configs(tmp_path, endpoint)
    with zopen(paths["vehicle"]):
        # Client mode, so that a refused connection is an error rather than a silent retry.
        conf = session_config(connect=[endpoint], identity=identity)
        conf["mode"] = "client"
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(zconfig(conf))
        good = session_config(connect=[endpoint], identity=Identity(
            "recorder", _password(paths["dictionary"], "recorder")))
        good["mode"] = "client"
        zenoh.open(zconfig(good)).close()  # the positive control: the right password connects


def _password(dictionary: Path, user: str) -> str:
    for line in dictionary.read_text().splitlines():
        name, _, password = line.partition(":")
        if name == user:
            return password
    raise KeyError(user)


@pytest.mark.parametrize("acl", [True, False], ids=["acl", "auth-only"])
def test_trajectory_under_another_identity_never_reaches_the_vehicle(seed_scenario, nodes,
                                                                      acl) -> None:
    paths = write_access_configs(nodes.tmp / "zenoh", nodes.endpoint, access_control=acl)
    v = nodes.vehicle("--seed", "0", "--zenoh-config", str(paths["vehicle"]),
                      "--answer-timeout-s", "1")
    key = vehicle_key(nodes)
    intruder = Intruder(zopen(paths["intruder"]), key)
    # Not authenticated at all: peer mode, so it opens, but it never gets a transport.
    anonymous = Intruder(zopen(session_config(connect=[nodes.endpoint])), key)
    wait_matched(intruder.pub)  # the vehicle's subscriber is visible to the intruder
    pc = PlayedController(seed_scenario, key, zconfig(paths["controller"]),
                          verify_key=vehicle_key(nodes, direction=UPLINK))
    try:
        start = pc.next_state()
        assert start is not None and start.reason == Reason.START
        intruder.answer(start)
        anonymous.answer(start)
        after = pc.next_state(5.0)
        assert after is not None
        if acl:
            # Nothing arrived: after its answer timeout the vehicle asks again, from t = 0.
            assert (after.reason, after.time_ms, after.trajectory_id) == (Reason.RETRY, 0, 0)
        else:
            # The control: without the ACL the intruder's trajectory is executed.
            assert after.trajectory_id in intruder.sent_ids and after.time_ms == 5000
        pc.run(first=after)  # the genuine controller answers, and the vehicle proceeds
    finally:
        pc.close()
        intruder.session.close()
        anonymous.session.close()
    r = nodes.report(v)
    genuine = len(pc.answers)
    assert genuine >= 2 and r["samples"] == seed_scenario.run.samples
    if acl:
        assert r["frames_received"] == genuine  # the vehicle's subscriber got only these
        assert r["accepted"] == genuine and r["ignored"] == 0 and r["refused"] == {}
        assert {s.trajectory_id for s in pc.states} <= {t.trajectory_id for t, _ in pc.answers
                                                       } | {0}
        assert r["in_terminal_set"]
    else:
        # Authentication alone keeps the anonymous session out, not the other identity.
        assert r["frames_received"] == genuine + len(intruder.sent_ids)


@pytest.mark.parametrize("acl", [True, False], ids=["acl", "auth-only"])
def test_lockstep_run_with_access_control_completes_despite_an_intruder(seed_scenario, nodes,
                                                                       acl) -> None:
    paths = write_access_configs(nodes.tmp / "zenoh", nodes.endpoint, access_control=acl)
    v = nodes.vehicle("--seed", "3", "--zenoh-config", str(paths["vehicle"]))
    intruder = Intruder(zopen(paths["intruder"]), vehicle_key(nodes))
    heard: queue.Queue[bytes] = queue.Queue()
    intruder.session.declare_subscriber(KEYS.state, lambda s: heard.put(s.payload.to_bytes()))
    wait_matched(intruder.pub)
    c = nodes.controller("--policy", "periodic", "--zenoh-config", str(paths["controller"]))
    listener = Codec(system_id=200, key=vehicle_key(nodes, direction=UPLINK), clock=time.time)
    try:
        while v.proc.poll() is None:  # answer every state the intruder hears, racing
            try:
                frame = heard.get(timeout=0.2)
            except queue.Empty:
                continue
            try:  # its own puts on wildcards (stmpc/auv1/*) come back here: not states
                msg = listener.decode(frame)
            except ProtocolError:
                continue
            if isinstance(msg, VehicleState):
                intruder.answer(msg)
    finally:
        intruder.session.close()
    vr, cr = nodes.report(v), nodes.report(c)
    assert len(intruder.sent_ids) >= 4 * 3  # it heard states and raced the controller
    if not acl:  # the control: authentication alone lets the intruder's frames in
        assert vr["frames_received"] > cr["trajectories_sent"]
        return
    ref = run_inprocess(seed_scenario, "periodic", 3)
    assert vr["frames_received"] == cr["trajectories_sent"]
    assert vr["refused"] == {} and vr["ignored"] == 0 and cr["refused"] == {}
    assert cr["trigger_times_s"] == ref.trigger_times_s
    np.testing.assert_allclose(np.array(vr["states"]), ref.history.states, atol=1e-6, rtol=0)


@pytest.mark.parametrize("acl", [True, False], ids=["acl", "auth-only"])
def test_spoofed_controller_liveliness_never_reaches_the_vehicle(nodes, acl) -> None:
    paths = write_access_configs(nodes.tmp / "zenoh", nodes.endpoint, access_control=acl)
    # the intruder is on the bus first: the vehicle's wait (4 s) starts with the vehicle, so a
    # slow session open on a loaded host cannot outlast it
    intruder = zopen(paths["intruder"])
    states: queue.Queue[bytes] = queue.Queue()
    sub = intruder.declare_subscriber(KEYS.state, lambda s: states.put(s.payload.to_bytes()))
    pub = intruder.declare_publisher(KEYS.trajectory,
                                     congestion_control=zenoh.CongestionControl.BLOCK)
    v = nodes.vehicle("--zenoh-config", str(paths["vehicle"]), "--wait-controller-s", "4")
    wait_matched(pub, timeout_s=60.0)
    token = intruder.liveliness().declare_token(KEYS.controller_alive)
    try:
        if acl:
            # The vehicle never sees a controller: it gives up after its wait, and never starts.
            v.proc.wait(timeout=15)
            assert v.proc.returncode != 0
            assert "no controller" in v.stderr()
            assert states.empty()
        else:
            states.get(timeout=10)  # the control: the spoofed token starts the vehicle
    finally:
        token.undeclare()
        sub.undeclare()
        intruder.close()


def test_controller_killed_with_access_control_on_failsafe_within_1s(nodes) -> None:
    """The ACL lets the controller's token through, and so its loss: SIGKILL still shows."""
    paths = write_access_configs(nodes.tmp / "zenoh", nodes.endpoint)
    v = nodes.vehicle("--realtime", "--zenoh-config", str(paths["vehicle"]))
    observer = zopen(paths["recorder"])
    heard: queue.Queue[tuple[float, bytes]] = queue.Queue()
    observer.declare_subscriber(KEYS.state,
                                lambda s: heard.put((time.monotonic(), s.payload.to_bytes())))
    codec = Codec(system_id=200, key=vehicle_key(nodes, direction=UPLINK), clock=time.time)
    c = nodes.controller("--lead-ms", "200", "--zenoh-config", str(paths["controller"]))

    def expect(reason: Reason, timeout_s: float) -> tuple[float, VehicleState]:
        deadline = time.monotonic() + timeout_s
        while True:
            t, frame = heard.get(timeout=max(0.0, deadline - time.monotonic()))
            msg = codec.decode(frame)
            if isinstance(msg, VehicleState) and msg.reason == reason:
                return t, msg

    try:
        expect(Reason.TRIGGER, 30)  # engaged: a trajectory got through the ACL
        killed = time.monotonic()
        os.kill(c.proc.pid, signal.SIGKILL)
        t, msg = expect(Reason.FAILSAFE_ENTERED, 30)
        assert msg.mode == Mode.FAILSAFE
    finally:
        observer.close()
    vr = interrupted_report(v)
    assert t - killed <= failsafe_budget_s(vr), (t - killed, vr["max_lag_ms"])
