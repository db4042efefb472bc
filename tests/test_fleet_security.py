"""The fleet under the project's attacker: any peer that reaches the bus, no key, no
credentials.

- A keyless liveliness token proves nothing: the fleet controller admits a vehicle only on a
  whois answer signed with the key derived for its id (fake tokens are recorded, never
  served), and a vehicle whose id a stranger's token claims starts (one warning line).
- A real duplicate (a live vehicle that answers whois with the id's key) is still refused,
  node against node here (fleet-sim against fleet-sim and against a node:
  tests/test_fleet.py::test_duplicate_vehicle_id_refused_loudly).
- A SIGKILLed fleet controller's solver processes die with it; SIGTERM ends a solver process.
- fleet-sim and bench fleet refuse a --lead-ms that is not a whole number of substeps at
  parse time, in one line.
"""

from __future__ import annotations

import os
import select
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from stmpc.bus.identity import WHOIS_MAX_AGE_S, WhoisAnswerer, verify_whois, whois_answer
from stmpc.protocol import Codec, derive_key, generate_key, load_key
from stmpc.protocol.keys import UPLINK
from tests.test_fleet import Fleet, _stmpc, _wait_token
from tests.procs import wait_in_stderr


@pytest.fixture
def fleet(tmp_path: Path):
    f = Fleet(tmp_path)
    yield f
    f.close()


class Stranger:
    """A keyless peer on the router: liveliness tokens and whois queryables of its own."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        from stmpc.bus.transport import TransportOptions, zenoh_config

        self.session = zenoh.open(zenoh_config(TransportOptions(mode="client",
                                                                connect=(endpoint,))))
        self.tokens: list[Any] = []
        self.queryables: list[Any] = []

    def token(self, vid: str) -> None:
        self.tokens.append(self.session.liveliness().declare_token(f"stmpc/{vid}/alive/vehicle"))

    def answer(self, vid: str, frame: bytes) -> None:
        """Answer every whois query for ``vid`` with ``frame`` (a forged or replayed one)."""
        key = f"stmpc/{vid}/whois"
        self.queryables.append(self.session.declare_queryable(
            key, lambda q: q.reply(key, frame)))

    def close(self) -> None:
        self.session.close()


def _signed_long_ago(key: bytes, sysid: int, age_s: float) -> bytes:
    """A whois answer signed with the right key ``age_s`` ago (recorded, then replayed)."""
    then = time.time() - age_s
    return whois_answer(Codec(system_id=sysid, key=key, link_id=1, clock=lambda: then))


# -- the proof itself (no bus) ---------------------------------------------------------------

def test_whois_answer_verifies_only_with_the_ids_key_and_only_fresh() -> None:
    fleet_key = bytes(range(32))
    k1, k2 = derive_key(fleet_key, "auv1", UPLINK), derive_key(fleet_key, "auv2", UPLINK)
    w = WhoisAnswerer()
    w.add("auv1", k1, 1)
    frame = w.answer("auv1")
    assert frame is not None and verify_whois(frame, k1)
    assert not verify_whois(frame, k2)  # another id's key
    assert not verify_whois(frame, derive_key(bytes(32), "auv1", UPLINK))  # another fleet's key
    assert not verify_whois(_signed_long_ago(k1, 1, WHOIS_MAX_AGE_S + 5), k1)  # replayed
    assert not verify_whois(b"\xfd" + bytes(40), k1) and not verify_whois(b"", k1)
    assert w.answer("auv2") is None  # not hosted: no answer
    w.remove("auv1")
    assert w.answer("auv1") is None  # left: it answers no more


# -- finding 1: fake tokens are not admitted ---------------------------------------------------

FAKES = 200


def test_fake_tokens_are_never_served_and_a_real_vehicle_is(fleet) -> None:
    """200 keyless tokens (one of them with a queryable answering a frame signed with the
    wrong key, one with an answer replayed from long ago) while the controller runs: it
    serves the one real vehicle only, and counts the fakes. The old controller built a
    Controller, codec and publisher for every token and admitted them in FIFO order. (Tokens
    declared before the controller started are not read at all: it takes no wildcard
    history, tests/test_fleet_lease.py.)"""
    fleet.start_router()
    ctrl = fleet.controller("--runs", "1")
    wait_in_stderr(ctrl, "announced", 60.0)
    stranger = Stranger(fleet.endpoint)
    try:
        for i in range(FAKES):
            stranger.token(f"fake{i}")
        stranger.token("bad.id")  # not an id: refused, counted
        wrong = derive_key(bytes(32), "fake0", UPLINK)  # not the fleet's key
        stranger.answer("fake0", whois_answer(Codec(system_id=1, key=wrong, link_id=1,
                                                    clock=time.time)))
        right = derive_key(load_key(str(fleet.key)), "fake1", UPLINK)
        stranger.answer("fake1", _signed_long_ago(right, 1, WHOIS_MAX_AGE_S + 30))
        assert _wait_token(fleet.endpoint, f"stmpc/fake{FAKES - 1}/alive/vehicle")
        sim = fleet.sim("--vehicles", "1", "--prefix", "real")
        s = fleet.result(sim)
        c = fleet.result(ctrl)
    finally:
        stranger.close()
    assert s["totals"]["in_terminal_set"] == 1
    assert sorted(c["vehicles"]) == ["real1"], sorted(c["vehicles"])[:5]
    assert c["totals"]["vehicles"] == 1 and c["totals"]["ended"] == 1
    assert c["unverified_waiting"] == FAKES  # recorded (cheaply), never admitted
    assert c["unverified_dropped"] == 0
    assert c["bad_id_count"] == 1 and c["bad_ids"] == ["bad.id"]


# -- finding 2: a token is not proof; a live vehicle is ------------------------------------------

def test_a_strangers_token_for_our_id_warns_and_the_vehicles_start(fleet) -> None:
    """A keyless token for auv1 and a queryable replaying an old signed answer: the fleet-sim
    (auv1, auv2) starts with one warning line, the controller serves both (the stranger's
    token hid auv1's own, liveliness aggregates by key: the controller asks again), and a
    one-vehicle node with the id starts too. The old nodes exited 2 on the token."""
    fleet.start_router()
    stranger = Stranger(fleet.endpoint)
    try:
        stranger.token("auv1")
        right = derive_key(load_key(str(fleet.key)), "auv1", UPLINK)
        stranger.answer("auv1", _signed_long_ago(right, 1, WHOIS_MAX_AGE_S + 30))
        assert _wait_token(fleet.endpoint, "stmpc/auv1/alive/vehicle")
        ctrl = fleet.controller("--runs", "2")
        sim = fleet.sim("--vehicles", "2")
        s = fleet.result(sim)
        c = fleet.result(ctrl)
        assert s["totals"]["in_terminal_set"] == 2
        assert sorted(c["vehicles"]) == ["auv1", "auv2"]
        warn = [ln for ln in sim.stderr().splitlines() if "unverified" in ln]
        assert warn == ["stmpc: fleet-sim: an unverified token claims id 'auv1': starting "
                        "anyway"], sim.stderr()
        one = fleet._spawn("controller1", ["controller", "--key", str(fleet.key),
                                           *fleet.client()])
        vehicle = fleet._spawn("vehicle", ["vehicle", "--key", str(fleet.key),
                                           *fleet.client(), "--vehicle-id", "auv1"])
        v = fleet.result(vehicle)
        assert v["in_terminal_set"], vehicle.stderr()
        assert [ln for ln in vehicle.stderr().splitlines() if "unverified" in ln] == [
            "stmpc: vehicle: an unverified token claims id 'auv1': starting anyway"]
        one.proc.terminate()
    finally:
        stranger.close()


def test_a_real_duplicate_one_vehicle_node_is_still_refused(fleet) -> None:
    fleet.start_router()
    first = fleet._spawn("first", ["vehicle", "--key", str(fleet.key), *fleet.client(),
                                   "--vehicle-id", "auv5", "--wait-controller-s", "120"])
    assert _wait_token(fleet.endpoint, "stmpc/auv5/alive/vehicle"), first.stderr()
    again = _stmpc("vehicle", "--key", str(fleet.key), *fleet.client(), "--vehicle-id", "auv5")
    assert again.returncode == 2, again.stderr
    lines = again.stderr.strip().splitlines()
    assert len(lines) == 1 and "'auv5' is already on the bus" in lines[0], lines
    # a vehicle of another fleet (another key) cannot verify auv5's answer: it warns, starts
    other = fleet.tmp / "other.key"
    generate_key(str(other))
    stranger = fleet._spawn("other", ["vehicle", "--key", str(other), *fleet.client(),
                                      "--vehicle-id", "auv5"])
    assert _wait(lambda: "an unverified token claims id 'auv5'" in stranger.stderr(), 60), \
        stranger.stderr()
    assert stranger.proc.poll() is None  # started: waiting for its controller


# -- finding 6: solver processes die with the controller ---------------------------------------

def _children(pid: int) -> list[int]:
    kids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d))
    return kids


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state in ("Z", "X")


def _wait(cond: Any, timeout_s: float) -> bool:
    """``cond`` over a process's state or output (/proc, a stderr file), re-read every 50 ms
    until it holds or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    tick = threading.Event()  # never set: a bounded wait between two reads
    while time.monotonic() < deadline:
        if cond():
            return True
        tick.wait(0.05)
    return bool(cond())


def _exits(pid: int, timeout_s: float) -> bool:
    """Whether process ``pid`` (not our child) ends within ``timeout_s``: its pidfd turns
    readable when it does, so this waits on the exit itself."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        ready, _, _ = select.select([fd], [], [], timeout_s)
        return bool(ready) or _gone(pid)
    finally:
        os.close(fd)


def _catches(pid: int, signum: int) -> bool:
    """Whether ``pid`` has a handler for ``signum`` (SigCgt in /proc/PID/status)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    except OSError:
        pass
    return False


def _workers(fleet) -> tuple[Any, list[int]]:
    fleet.start_router()
    ctrl = fleet.controller("--workers", "2")
    assert _wait(lambda: len(_children(ctrl.proc.pid)) == 2, 120), ctrl.stderr()
    return ctrl, _children(ctrl.proc.pid)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_solver_processes_die_with_a_sigkilled_controller(fleet) -> None:
    ctrl, workers = _workers(fleet)
    try:
        os.kill(ctrl.proc.pid, signal.SIGKILL)
        ctrl.proc.wait(timeout=30)
        for w in workers:
            assert _exits(w, 30), "a solver process outlived its controller"
    finally:
        for w in workers:  # (the old code's orphans: not left behind)
            if not _gone(w):
                os.kill(w, signal.SIGKILL)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_sigterm_ends_a_solver_process_itself(fleet) -> None:
    """A solver process does not keep the controller's SIGTERM handler (inherited by fork:
    it wrote to the parent's signal pipe, so an orphan ignored SIGTERM for ever)."""
    ctrl, workers = _workers(fleet)
    try:
        for w in workers:
            assert _wait(lambda w=w: not _catches(w, signal.SIGTERM), 30), \
                "a solver process catches SIGTERM"
        os.kill(workers[0], signal.SIGTERM)
        assert _exits(workers[0], 30), "a solver process ignored SIGTERM"
        assert ctrl.proc.poll() is None and not _gone(workers[1])  # it died, nobody else
    finally:
        for w in workers:
            if not _gone(w):
                os.kill(w, signal.SIGKILL)


# -- finding 7: --lead-ms refused at parse time ---------------------------------------------

@pytest.mark.parametrize("cmd", [["fleet-sim"], ["fleet-sim", "--realtime"],
                                 ["bench", "fleet", "--vehicles", "1"],
                                 ["bench", "fleet", "--overload", "--vehicles", "1"]])
def test_fleet_lead_not_whole_substeps_refused_in_one_line(cmd: list[str], tmp_path) -> None:
    key = tmp_path / "k.key"
    generate_key(str(key))
    extra = ["--key", str(key)] if cmd[0] == "fleet-sim" else []
    out = _stmpc(*cmd, *extra, "--lead-ms", "7")
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--lead-ms 7: not a whole number of substeps" in lines[0], lines
