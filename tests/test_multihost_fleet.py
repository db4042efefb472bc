"""Two fleet controllers in two network namespaces, the vehicles in a third and the router in
a fourth (made here, veth pairs to the router only): one controller is SIGKILLed mid-run and
the other takes its vehicles, with no sample in which two controllers drove a vehicle.
Skipped, with the reason, where namespaces cannot be made (tests/test_multihost.py)."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from stmpc.protocol import generate_key
from stmpc.protocol.member import assign
from tests.test_multihost import PORT, Hosts, _result, _wait_file_or_exit


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    h = Hosts(leaves=("v", "c", "d"))
    why = h.up()
    if why is not None:
        h.down()
        pytest.skip(f"cannot make network namespaces here: {why}")
    yield h
    h.down()


def test_two_sites_of_controllers_one_killed_the_other_takes_over(hosts, tmp_path: Path) -> None:
    n = 4
    share = [f"auv{i}" for i in range(1, n + 1) if assign(f"auv{i}", ["c1", "c2"]) == "c1"]
    key = tmp_path / "fleet.key"
    generate_key(str(key))
    hosts.router(tmp_path)
    ctrl = {}
    for cid, role in (("c1", "c"), ("c2", "d")):
        ctrl[cid] = hosts.spawn(role, [
            "controller", "--fleet", "--key", str(key), "--mode", "client", "--connect",
            f"tcp/{hosts.addr['r' + role]}:{PORT}", "--controller-id", cid, "--runs", str(n),
            "--time-scale", "0.2", "--until-idle", "5"], tmp_path, f"controller-{cid}")
    for cid in ctrl:
        _wait_file_or_exit(ctrl[cid], lambda c=cid: "announced" in
                           (tmp_path / f"controller-{c}.stderr").read_text(), 60)
    sim = hosts.spawn("v", ["fleet-sim", "--vehicles", str(n), "--key", str(key), "--mode",
                            "client", "--connect", f"tcp/{hosts.addr['rv']}:{PORT}",
                            "--realtime", "--time-scale", "0.2", "--launch-window", "1"],
                      tmp_path, "vehicle")
    _wait_file_or_exit(sim, lambda: "under way" in
                       (tmp_path / "controller-c1.stderr").read_text(), 90)
    os.kill(ctrl["c1"].pid, signal.SIGKILL)
    s = _result(sim, tmp_path, "vehicle", 180)
    _result(ctrl["c2"], tmp_path, "controller-c2")
    assert s["totals"]["in_terminal_set"] == n
    assert s["totals"]["double_control"] == 0
    for v in share:
        lease = s["vehicles"][v]["lease"]
        assert lease["holder"] == "c2" and lease["accepted_by"].get("c2", 0) >= 1, lease
