"""Identity, the fleet controller, the fleet simulator and the router, as real processes on
loopback (127.0.0.1): one router, every node in client mode."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stmpc.bus.identity import IdentityError, vehicle_sysid
from stmpc.bus.identity import validate_vehicle_id as identity_validate
from stmpc.protocol import generate_key
from stmpc.demo import Child, free_port, spawn_node
from stmpc.fleet_sim import fleet_sysid
from stmpc.simulate import check_desyncs, check_reported, check_sub_bounds, run_inprocess

POLICY = "tube"  # the fleet controller's default rule (controller.fleet.DEFAULT_FLEET_POLICY)


class Fleet:
    """A router on a free loopback port and the nodes around it (client mode)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.key = tmp / "fleet.key"
        generate_key(str(self.key))
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.children: list[Child] = []
        self.router: Child | None = None

    def _spawn(self, name: str, args: list[str]) -> Child:
        c = spawn_node(name, args, self.tmp)
        self.children.append(c)
        return c

    def start_router(self, name: str = "router") -> Child:
        self.router = self._spawn(name, ["router", "--listen", self.endpoint])
        assert self.router.proc.stdout is not None
        line = self.router.proc.stdout.readline()  # {"ready": true, ...} once listening
        assert json.loads(line)["ready"], self.router.stderr()
        return self.router

    def client(self) -> list[str]:
        return ["--mode", "client", "--connect", self.endpoint]

    def controller(self, *extra: str, listening: bool = True) -> Child:
        """A fleet controller; with ``listening`` (the default), returned once it listens (its
        {"ready": true} line), so no vehicle started after it publishes unheard: a first
        offered proof that no controller heard is never attested, and a verifier refuses it."""
        c = self._spawn("controller", ["controller", "--fleet", "--key", str(self.key),
                                       *self.client(), *(["--print-ready"] if listening else []),
                                       *extra])
        if listening:
            assert c.proc.stdout is not None
            ready, _, _ = select.select([c.proc.stdout], [], [], 120)
            line = c.proc.stdout.readline() if ready else ""
            assert line and json.loads(line).get("ready"), c.stderr()
        return c

    def sim(self, *extra: str, name: str = "fleet-sim") -> Child:
        return self._spawn(name, ["fleet-sim", "--key", str(self.key), *self.client(), *extra])

    @staticmethod
    def result(child: Child, timeout_s: float = 120.0) -> dict[str, Any]:
        out, _ = child.proc.communicate(timeout=timeout_s)
        assert child.proc.returncode == 0, child.stderr()
        return json.loads(out.strip().splitlines()[-1])

    def close(self) -> None:
        for c in self.children:
            if c.proc.poll() is None:
                c.proc.kill()
            c.proc.wait(timeout=10)


@pytest.fixture
def fleet(tmp_path: Path):
    f = Fleet(tmp_path)
    yield f
    f.close()


def _stmpc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "stmpc.cli", *args], check=False,
                          capture_output=True,
                          text=True, timeout=60)


# -- identity --------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", ["*", "auv*", "**", "a/b", "$*", "a?b", "", "x" * 65, "é"])
def test_bad_vehicle_ids_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        identity_validate(bad)


def test_good_vehicle_ids() -> None:
    for good in ("auv1", "AUV_2", "x-y", "a" * 64):
        assert identity_validate(good) == good


def test_single_vehicle_wildcard_id_refused_in_one_line() -> None:
    for role in ("vehicle", "controller"):
        out = _stmpc(role, "--unsigned", "--vehicle-id", "*")
        assert out.returncode == 2, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("stmpc: ") and "'*'" in lines[0], lines


def test_a_distinct_sysid_per_vehicle() -> None:
    assert vehicle_sysid("auv7") == 7 and vehicle_sysid("auv1") == 1
    assert vehicle_sysid("auv300") == vehicle_sysid("auv300")  # derived, stable
    assert 1 <= vehicle_sysid("auv300") <= 250 and 1 <= vehicle_sysid("alpha") <= 250
    assert vehicle_sysid("alpha", configured=42) == 42
    with pytest.raises(IdentityError):
        vehicle_sysid("alpha", configured=255)  # the controller's
    ids = [fleet_sysid(i) for i in range(250)]
    assert sorted(ids) == list(range(1, 251))  # 250 vehicles: 250 distinct system ids
    assert fleet_sysid(250) == 1  # past 250 they repeat (the keys keep streams apart)


# -- the fleet through a router --------------------------------------------------------------

@pytest.mark.parametrize("mode", ["threads", "processes"])
def test_fleet_controller_serves_3_vehicles_equal_to_their_single_runs(fleet, seed_scenario,
                                                                       tmp_path, mode) -> None:
    """Lockstep, through a router: each vehicle's run equals run_inprocess with its seed; the
    recording of the whole fleet reports per vehicle (the de-duplication bug: two vehicles'
    plans share trajectory_id and start_ms)."""
    from stmpc.logs.report import report_recording

    fleet.start_router()
    mcap = tmp_path / "fleet.mcap"
    rec = fleet._spawn("recorder", ["record", *fleet.client(), "--out", str(mcap),
                                    "--scenario", "seed", "--print-ready"])
    assert rec.proc.stdout is not None and json.loads(rec.proc.stdout.readline())["ready"]
    ctrl = fleet.controller("--runs", "3", *(["--threads"] if mode == "threads" else []))
    sim = fleet.sim("--vehicles", "3", "--full")
    s, c = fleet.result(sim), fleet.result(ctrl)
    rec.proc.send_signal(signal.SIGINT)
    fleet.result(rec, 30)
    assert s["totals"]["in_terminal_set"] == 3 and s["totals"]["retries"] == 0
    for i in range(3):
        vid = f"auv{i + 1}"
        ref = run_inprocess(seed_scenario, POLICY, i)
        v = s["vehicles"][vid]
        np.testing.assert_allclose(np.array(v["states"]), ref.history.states, atol=1e-6, rtol=0)
        assert c["vehicles"][vid]["trigger_times_s"] == ref.trigger_times_s
        assert c["vehicles"][vid]["solves"] == ref.solves
        assert c["vehicles"][vid]["sysid"] == i + 1 == v["sysid"]
        assert c["vehicles"][vid]["refused"] == {}
        # the certificate's checks from the two processes' reports are the in-process ones
        checks = check_reported(seed_scenario, v["deviations"], c["vehicles"][vid]["bounds"])
        sub = check_sub_bounds(seed_scenario, ref.history, ref.bounds_sub, {})
        assert (checks["bound_checks"], checks["bound_exceedances"]) == sub and sub[0] > 0
        # and the plans' nominals agree across the two processes, as they do in one
        d = check_desyncs(v["deviations"], c["vehicles"][vid]["bounds"])
        assert d["plan_desync_checks"] > 0 and d["plan_desyncs"] == ref.plan_desyncs == 0, d
    assert c["totals"]["vehicles"] == 3 and c["totals"]["ended"] == 3
    r = report_recording(mcap, figures=False)
    refs = [run_inprocess(seed_scenario, POLICY, i) for i in range(3)]
    assert sorted(r["vehicles"]) == ["auv1", "auv2", "auv3"]
    for i, ref in enumerate(refs):
        assert r["vehicles"][f"auv{i + 1}"]["solves"] == ref.solves
        assert r["vehicles"][f"auv{i + 1}"]["trigger_times_s"] == ref.trigger_times_s
    assert r["solves"] == sum(ref.solves for ref in refs) == c["totals"]["solves"]


def test_duplicate_vehicle_id_refused_loudly(fleet, tmp_path) -> None:
    fleet.start_router()
    first = fleet.sim("--vehicles", "2", name="first")  # no controller: it holds its tokens
    with_token = _wait_token(fleet.endpoint, "stmpc/auv2/alive/vehicle")
    assert with_token, first.stderr()
    again = fleet.sim("--vehicles", "3", name="again")  # auv1, auv2 taken
    _, _ = again.proc.communicate(timeout=60)
    assert again.proc.returncode == 2
    lines = again.stderr().strip().splitlines()
    assert len(lines) == 1 and "already on the bus" in lines[0], lines
    single = _stmpc("vehicle", "--key", str(fleet.key), *fleet.client(), "--vehicle-id", "auv1")
    assert single.returncode == 2, single.stderr
    lines = single.stderr.strip().splitlines()
    assert len(lines) == 1 and "'auv1' is already on the bus" in lines[0], lines


def _wait_token(endpoint: str, key: str, timeout_s: float = 30.0) -> bool:
    import zenoh

    from stmpc.bus.transport import TransportOptions, zenoh_config

    seen = threading.Event()
    conf = zenoh_config(TransportOptions(mode="client", connect=(endpoint,)))
    with zenoh.open(conf) as session:
        session.liveliness().declare_subscriber(
            key, lambda s: seen.set() if s.kind == zenoh.SampleKind.PUT else None, history=True)
        return seen.wait(timeout_s)


def test_router_killed_and_restarted_mid_run_the_run_completes(fleet) -> None:
    """Real time (x0.2): the router dies (SIGKILL) after the first plans; vehicles go to
    failsafe, the controller waits, a new router on the same port, and the run completes."""
    router = fleet.start_router()
    ctrl = fleet.controller("--runs", "2", "--time-scale", "0.2")  # lead: the states' own
    sim = fleet.sim("--vehicles", "2", "--realtime", "--time-scale", "0.2", "--lead-ms", "200")
    # mid-run: wait until both vehicles have a plan (their trigger requests are on the bus)
    assert _wait_states(fleet.endpoint, 4), sim.stderr()
    os.kill(router.proc.pid, signal.SIGKILL)
    router.proc.wait(timeout=10)
    fleet.start_router("router2")
    s, c = fleet.result(sim), fleet.result(ctrl)
    assert s["totals"]["started"] == 2
    for v in s["vehicles"].values():
        assert v["samples"] == 45  # the run completes
        assert v["failsafe_entries"] >= 1  # the outage was felt ...
        assert v["accepted"] >= 2  # ... and plans came again after it
    # the controller waited: it saw both END statuses, which come after the outage
    assert c["totals"]["ended"] == 2


def _wait_states(endpoint: str, n: int, timeout_s: float = 60.0) -> bool:
    import zenoh

    from stmpc.bus.transport import TransportOptions, zenoh_config

    count = [0]
    done = threading.Event()

    def on(sample: Any) -> None:
        count[0] += 1
        if count[0] >= n:
            done.set()

    conf = zenoh_config(TransportOptions(mode="client", connect=(endpoint,)))
    with zenoh.open(conf) as session:
        session.declare_subscriber("stmpc/*/state", on)
        return done.wait(timeout_s)


def test_two_routers_carry_a_fleet_between_sites(fleet, seed_scenario) -> None:
    """Site A's router and site B's (B --connect A): the vehicles on A, the controller on B;
    lockstep runs equal their in-process runs."""
    fleet.start_router("router-a")
    b_endpoint = f"tcp/127.0.0.1:{free_port()}"
    b = fleet._spawn("router-b", ["router", "--listen", b_endpoint, "--connect",
                                  fleet.endpoint])
    assert b.proc.stdout is not None and json.loads(b.proc.stdout.readline())["ready"]
    ctrl = fleet._spawn("controller", ["controller", "--fleet", "--key", str(fleet.key),
                                       "--mode", "client", "--connect", b_endpoint,
                                       "--runs", "2"])
    sim = fleet.sim("--vehicles", "2", "--full")  # on router A
    s, c = fleet.result(sim), fleet.result(ctrl)
    for i in range(2):
        ref = run_inprocess(seed_scenario, POLICY, i)
        v = s["vehicles"][f"auv{i + 1}"]
        np.testing.assert_allclose(np.array(v["states"]), ref.history.states, atol=1e-6, rtol=0)
        assert c["vehicles"][f"auv{i + 1}"]["trigger_times_s"] == ref.trigger_times_s


def test_edf_serves_what_can_still_be_on_time_before_the_overdue() -> None:
    import heapq

    from stmpc.controller.fleet import pop_feasible_first

    heap: list[tuple[float, int, str]] = []
    for deadline, vid in ((1.0, "late1"), (2.0, "late2"), (5.0, "soon"), (9.0, "later")):
        heapq.heappush(heap, (deadline, len(heap), vid))
    now = 3.0  # late1 and late2 are overdue
    assert [pop_feasible_first(heap, now) for _ in range(4)] == ["soon", "later", "late1",
                                                                "late2"]
    heapq.heappush(heap, (4.0, 9, "x"))
    assert pop_feasible_first(heap, 3.0) == "x"  # plain EDF when nothing is overdue


def test_a_vehicle_leaving_ends_its_state_not_the_process(fleet, seed_scenario) -> None:
    """auv1 runs (seed 0) and leaves; the controller stays; auv1 comes back as a new run
    (seed 1, a new run_id): a fresh Controller, equal to its in-process run; then the
    controller exits on --until-idle, only once no vehicle is left (5 s after)."""
    fleet.start_router()
    ctrl = fleet.controller("--until-idle", "5")  # (the second run starts well within 5 s)
    first = fleet.result(fleet.sim("--vehicles", "1", "--full", name="first"))
    assert ctrl.proc.poll() is None  # the vehicle left; the controller did not
    second = fleet.result(fleet.sim("--vehicles", "1", "--first-seed", "1", "--full",
                                    name="second"))
    c = fleet.result(ctrl, 60)
    for out, seed in ((first, 0), (second, 1)):
        ref = run_inprocess(seed_scenario, POLICY, seed)
        np.testing.assert_allclose(np.array(out["vehicles"]["auv1"]["states"]),
                                   ref.history.states, atol=1e-6, rtol=0)
    v = c["vehicles"]["auv1"]
    assert v["runs"] == 2
    refs = [run_inprocess(seed_scenario, POLICY, s) for s in (0, 1)]
    assert v["trigger_times_s"] == refs[0].trigger_times_s + refs[1].trigger_times_s


def test_a_vehicle_waiting_before_the_fleet_controller_is_found_by_its_first_sweep(
        fleet) -> None:
    """A one-vehicle node on the bus first (its token up, waiting for a controller): the fleet
    controller, started after it, reads no token history, and finds it by the whois sweep it
    sends at start; the run ends in xi_f."""
    fleet.start_router()
    v = fleet._spawn("vehicle", ["vehicle", "--key", str(fleet.key), *fleet.client(),
                                 "--vehicle-id", "auv1"])
    assert _wait_token(fleet.endpoint, "stmpc/auv1/alive/vehicle"), v.stderr()
    ctrl = fleet.controller("--runs", "1")
    vr, cr = fleet.result(v, 120), fleet.result(ctrl, 60)
    assert vr["in_terminal_set"] and vr["samples"] == 45, v.stderr()
    assert list(cr["vehicles"]) == ["auv1"] and cr["totals"]["ended"] == 1, cr


def test_one_vehicle_and_its_controller_wait_out_a_router_outage(fleet) -> None:
    """The one-vehicle processes in client mode (real time x0.2): the router dies mid-run and
    a new one comes up on the same port; the vehicle goes to failsafe, both wait, the run
    completes in xi_f and the controller exits only then."""
    router = fleet.start_router()
    c = fleet._spawn("controller", ["controller", "--key", str(fleet.key), *fleet.client(),
                                    "--time-scale", "0.2"])
    v = fleet._spawn("vehicle", ["vehicle", "--key", str(fleet.key), *fleet.client(),
                                 "--realtime", "--time-scale", "0.2"])
    assert _wait_states(fleet.endpoint, 3), v.stderr()
    os.kill(router.proc.pid, signal.SIGKILL)
    router.proc.wait(timeout=10)
    fleet.start_router("router2")
    vr, cr = fleet.result(v, 60), fleet.result(c, 60)
    assert vr["samples"] == 45 and vr["failsafe_entries"] >= 1 and vr["in_terminal_set"]
    assert cr["ended"] and cr["solves"] >= 2
