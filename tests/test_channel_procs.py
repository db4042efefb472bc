"""One TDMA channel as real processes over Zenoh (stmpc.bench.channel_procs): the shore, the
vehicles with the slotted medium, and a recorder. In lockstep they give what the in-process run
gives, frame for frame, and the recording holds what the medium carried."""

from __future__ import annotations

import subprocess
import sys

import pytest

from stmpc.bench.channel import run_channel_bench, run_shared_channel
from stmpc.bench.channel_procs import run_shared_channel_procs
from stmpc.model.scenario import load_scenario
from stmpc.model.tdma import PRESETS

SAME = ("sent_bytes", "dropped", "superseded", "slots_used", "carried_bytes", "unreserved",
        "snapped")


@pytest.mark.parametrize(("scenario", "preset", "policy", "seeds"), [
    ("seed", "whoi-psk-1s", "tube", [0, 1, 2]),
    ("current", "short-10k", "structured", [3, 4, 5, 6]),
])
def test_real_processes_on_the_slotted_link_equal_the_in_process_run(
        scenario: str, preset: str, policy: str, seeds: list[int]) -> None:
    sc, profile = load_scenario(scenario), PRESETS[preset]
    ref = run_shared_channel(sc, policy, seeds, profile)
    got = run_shared_channel_procs(sc, policy, seeds, profile)
    assert {k: got[k] for k in SAME} == {k: ref[k] for k in SAME}
    # the recording holds exactly the bytes the medium carried, per vehicle
    assert got["recorded_bytes"] == got["sent_bytes"] and sum(got["sent_bytes"]) > 0
    for mine, theirs in zip(got["runs"], ref["runs"], strict=True):
        assert mine == {k: v for k, v in theirs.items() if k != "plan_desyncs"}
        assert mine["in_terminal_set"]
    # the bounds were checked, from the two processes' reports, and held
    assert sum(r["bound_checks"] for r in got["runs"]) > 0
    assert sum(r["bound_exceedances"] for r in got["runs"]) == 0


def test_bench_channel_with_processes_carries_what_it_carries_in_process() -> None:
    sc = load_scenario("seed")
    kw = {"preset": "short-10k", "seeds": 2, "max_vehicles": 3, "policies": ("tube",)}
    ref = run_channel_bench(sc, **kw)
    got = run_channel_bench(sc, processes=True, **kw)
    assert got.pop("processes") is True
    mine, theirs = got["policies"]["tube"], ref["policies"]["tube"]
    theirs.pop("plan_desyncs")  # (not checked across processes: not reported)
    assert mine == theirs and mine["vehicles_carried"] >= 1


def test_processes_take_the_fixed_cycle_mac_only() -> None:
    out = subprocess.run([sys.executable, "-m", "stmpc.cli", "bench", "channel", "--processes",
                          "--mac", "dtdma", "--json"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and "--processes" in out.stderr
