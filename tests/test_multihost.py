"""Multi-host: vehicle, controller and router in three network namespaces made here, joined
by veth pairs on a private test subnet (addresses inside the namespaces only), every node in
client mode: the vehicle and the controller have no route to each other, only to the router.
Skipped, with the reason, where namespaces cannot be made (not root, no `ip`, no netns)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stmpc.protocol import generate_key
from stmpc.simulate import run_inprocess

PORT = 7447


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=False,
                          timeout=20)


class Hosts:
    """Namespaces r (router) and one per leaf role (default v, the vehicle, and c, the
    controller); a veth pair between each leaf and r, a subnet each."""

    def __init__(self, leaves: tuple[str, ...] = ("v", "c")) -> None:
        tag = f"{os.getpid() % 100000}"
        self.leaves = leaves
        self.ns = {role: f"stmpc-{role}{tag}" for role in ("r", *leaves)}
        net = 100 + os.getpid() % 100  # 10.231.<net>.0/24, 10.232.<net>.0/24, ...
        self.addr: dict[str, str] = {}
        for i, role in enumerate(leaves):
            self.addr["r" + role] = f"10.{231 + i}.{net}.1"
            self.addr[role] = f"10.{231 + i}.{net}.2"
        self.procs: list[subprocess.Popen[str]] = []

    def up(self) -> str | None:
        """None when ready, else why namespaces cannot be made here."""
        if os.geteuid() != 0:
            return "network namespaces need root"
        if shutil.which("ip") is None:
            return "the `ip` tool (iproute2) is not installed"
        for name in self.ns.values():
            out = _ip("netns", "add", name)
            if out.returncode:
                return f"ip netns add failed: {out.stderr.strip()}"
            _ip("-n", name, "link", "set", "lo", "up")
        r = self.ns["r"]
        for role, peer in ((leaf, "r" + leaf) for leaf in self.leaves):
            ns = self.ns[role]
            a, b = f"{role}0", f"r{role}0"
            steps = [
                ("-n", ns, "link", "add", a, "type", "veth", "peer", "name", b, "netns", r),
                ("-n", ns, "addr", "add", f"{self.addr[role]}/24", "dev", a),
                ("-n", ns, "link", "set", a, "up"),
                ("-n", r, "addr", "add", f"{self.addr[peer]}/24", "dev", b),
                ("-n", r, "link", "set", b, "up"),
            ]
            for step in steps:
                out = _ip(*step)
                if out.returncode:
                    return f"ip {' '.join(step)}: {out.stderr.strip()}"
        return None

    def spawn(self, role: str, args: list[str], tmp: Path, name: str) -> subprocess.Popen[str]:
        err = (tmp / f"{name}.stderr").open("w")
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[role], sys.executable, "-m",
                              "stmpc.cli", *args], stdout=subprocess.PIPE, stderr=err,
                             text=True, start_new_session=True)
        self.procs.append(p)
        return p

    def router(self, tmp: Path, name: str = "router") -> subprocess.Popen[str]:
        listen = [a for leaf in self.leaves for a in ("--listen",
                                                      f"tcp/{self.addr['r' + leaf]}:{PORT}")]
        p = self.spawn("r", ["router", "--allow-remote", *listen], tmp, name)
        assert p.stdout is not None
        line = p.stdout.readline()
        assert line and json.loads(line)["ready"], (tmp / f"{name}.stderr").read_text()
        return p

    def down(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
        for name in self.ns.values():
            _ip("netns", "del", name)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    h = Hosts()
    why = h.up()
    if why is not None:
        h.down()
        pytest.skip(f"cannot make network namespaces here: {why}")
    yield h
    h.down()


def _result(p: subprocess.Popen[str], tmp: Path, name: str, timeout_s: float = 120) -> Any:
    out, _ = p.communicate(timeout=timeout_s)
    assert p.returncode == 0, (tmp / f"{name}.stderr").read_text()
    return json.loads(out.strip().splitlines()[-1])


def test_no_route_between_vehicle_and_controller(hosts) -> None:
    # the premise: only the router connects them
    ping = subprocess.run(["ip", "netns", "exec", hosts.ns["v"], "ping", "-c", "1", "-W", "1",
                           hosts.addr["c"]], capture_output=True, text=True, check=False)
    assert ping.returncode != 0


def test_seed_scenario_through_the_router_equals_the_in_process_run(hosts, tmp_path,
                                                                     seed_scenario) -> None:
    key = tmp_path / "fleet.key"
    generate_key(str(key))
    hosts.router(tmp_path)
    ctrl = hosts.spawn("c", ["controller", "--fleet", "--key", str(key), "--mode", "client",
                             "--connect", f"tcp/{hosts.addr['rc']}:{PORT}", "--runs", "1"],
                       tmp_path, "controller")
    sim = hosts.spawn("v", ["fleet-sim", "--vehicles", "1", "--key", str(key), "--mode",
                            "client", "--connect", f"tcp/{hosts.addr['rv']}:{PORT}", "--full"],
                      tmp_path, "vehicle")
    s = _result(sim, tmp_path, "vehicle")
    c = _result(ctrl, tmp_path, "controller")
    ref = run_inprocess(seed_scenario, "tube", 0)  # the fleet default
    v = s["vehicles"]["auv1"]
    np.testing.assert_allclose(np.array(v["states"]), ref.history.states, atol=1e-6, rtol=0)
    assert c["vehicles"]["auv1"]["trigger_times_s"] == ref.trigger_times_s
    assert v["in_terminal_set"] and v["retries"] == 0


def test_router_killed_and_restarted_mid_run_across_hosts(hosts, tmp_path) -> None:
    key = tmp_path / "fleet.key"
    generate_key(str(key))
    router = hosts.router(tmp_path)
    ctrl = hosts.spawn("c", ["controller", "--fleet", "--key", str(key), "--mode", "client",
                             "--connect", f"tcp/{hosts.addr['rc']}:{PORT}", "--runs", "1",
                             "--time-scale", "0.2"], tmp_path, "controller")
    sim = hosts.spawn("v", ["fleet-sim", "--vehicles", "1", "--key", str(key), "--mode",
                            "client", "--connect", f"tcp/{hosts.addr['rv']}:{PORT}",
                            "--realtime", "--time-scale", "0.2"], tmp_path, "vehicle")
    # mid-run: the controller says so on stderr once it sent the vehicle its second plan
    err = tmp_path / "controller.stderr"
    _wait_file_or_exit(sim, lambda: _served(tmp_path), 60)
    os.kill(router.pid, signal.SIGKILL)
    router.wait(timeout=10)
    hosts.router(tmp_path, "router2")
    s = _result(sim, tmp_path, "vehicle")
    c = _result(ctrl, tmp_path, "controller")
    v = s["vehicles"]["auv1"]
    assert v["samples"] == 45 and v["failsafe_entries"] >= 1 and v["accepted"] >= 2, v
    assert c["totals"]["ended"] == 1, err.read_text()  # it waited: END came after the outage


def _served(tmp: Path) -> bool:
    return "under way" in (tmp / "controller.stderr").read_text()


def _wait_file_or_exit(p: subprocess.Popen[str], ready: Any, timeout_s: float) -> None:
    import time

    deadline = time.monotonic() + timeout_s
    while not ready():
        assert p.poll() is None, "the vehicle exited before the run was under way"
        assert time.monotonic() < deadline, "the run did not get under way"
        try:
            p.wait(timeout=0.1)  # a bounded wait on the process, not a sleep
        except subprocess.TimeoutExpired:
            pass
