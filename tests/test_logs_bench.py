"""`stmpc bench bandwidth` (real processes, recorded) and `stmpc figures`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from stmpc.logs.reader import read_recording
from stmpc.bench.bandwidth import RunFigures, run_bandwidth_bench
from stmpc.figures import figures_from_simulation

PNG = b"\x89PNG\r\n\x1a\n"
MEDIAN_KEYS = {"solves", "messages", "bytes", "bytes_per_s", "cost"}
POLICY_KEYS = {"median", "in_terminal_set", "ratio_to_periodic", "recorded_equals_published",
               "dry_sample_share", "link_dropped", "bound_checks", "bound_exceedances",
               "truth_bound_checks", "truth_bound_exceedances", "lyapunov_checks",
               "lyapunov_violations", "plan_desync_checks", "plan_desyncs"}


def check_shape(out: dict[str, Any], policies: list[str], seeds: int) -> None:
    assert {"scenario", "seeds", "policies", "link"} <= set(out)
    assert out["scenario"] == "seed" and out["seeds"] == seeds
    assert list(out["policies"]) == policies
    for p in out["policies"].values():
        assert set(p) == POLICY_KEYS
        assert set(p["median"]) == MEDIAN_KEYS
        assert set(p["ratio_to_periodic"]) == {"solves", "bytes"}
        assert isinstance(p["in_terminal_set"], int) and 0 <= p["in_terminal_set"] <= seeds
        assert isinstance(p["recorded_equals_published"], bool)
        assert 0.0 <= p["dry_sample_share"] <= 1.0
    json.dumps(out)  # one JSON object


def test_bench_on_one_seed_and_two_policies(tmp_path: Path) -> None:
    steps: list[str] = []
    out = run_bandwidth_bench("seed", seeds=1, policies=["periodic", "structured"],
                              out_dir=tmp_path, progress=steps.append)
    check_shape(out, ["periodic", "structured"], 1)
    periodic, structured = out["policies"]["periodic"], out["policies"]["structured"]
    assert periodic["ratio_to_periodic"] == {"solves": 1.0, "bytes": 1.0}
    assert periodic["median"]["solves"] == 45
    assert periodic["recorded_equals_published"] and structured["recorded_equals_published"]
    # the figures are the recording's: read the files back and add the payloads up
    details = json.loads((tmp_path / "bandwidth.json").read_text())
    for name, runs in details["runs"].items():
        (run,) = runs
        rec = read_recording(run["mcap"])
        assert out["policies"][name]["median"]["bytes"] == rec.bytes() == run["bytes"]
        assert run["bytes_per_s"] == pytest.approx(rec.bytes() / (45 * 1.0))
    assert structured["ratio_to_periodic"]["bytes"] == pytest.approx(
        structured["median"]["bytes"] / periodic["median"]["bytes"], abs=1e-4)
    assert structured["ratio_to_periodic"]["bytes"] <= 0.3  # the target
    assert structured["median"]["bytes_per_s"] <= 50.0
    assert (tmp_path / "bandwidth.png").read_bytes()[:8] == PNG
    assert steps == ["periodic seed 0", "structured seed 0"]  # one step per run, after it
    # structured's bound, checked at every substep of the real processes' run; periodic
    # claims none: 0 checks, not 0 exceedances
    assert structured["bound_checks"] > 0 and structured["bound_exceedances"] == 0
    assert periodic["bound_checks"] == 0
    # and the two processes agree on every nominal a bound is about (periodic has none)
    assert structured["plan_desync_checks"] > 0 and structured["plan_desyncs"] == 0
    assert periodic["plan_desync_checks"] == 0


def _fake_run(bytes_by_policy: dict[str, list[int]]) -> Any:
    def run(scenario: Any, policy: str, seed: int, link: Any, loss: float, rec_dir: Path
            ) -> RunFigures:
        b = bytes_by_policy[policy][seed]
        return RunFigures(policy, seed, 45, b // 100, b // 50, b, b // 2, b - b // 2, b / 45,
                          1000.0 + seed, seed != 1, 9 * (seed == 2), policy != "bad",
                          {}, {}, 0.1, "")
    return run


def test_medians_ratios_and_shares(tmp_path: Path) -> None:
    fake = _fake_run({"periodic": [4000, 4200, 4100], "structured": [800, 900, 1000],
                      "bad": [100, 100, 100]})
    out = run_bandwidth_bench("seed", seeds=3, policies=["periodic", "structured", "bad"],
                              out_dir=tmp_path, progress=None, run=fake)
    check_shape(out, ["periodic", "structured", "bad"], 3)
    s = out["policies"]["structured"]
    assert s["median"]["bytes"] == 900 and s["median"]["cost"] == 1001.0
    assert s["ratio_to_periodic"]["bytes"] == pytest.approx(900 / 4100, abs=1e-4)
    assert s["in_terminal_set"] == 2  # seed 1 did not reach it
    assert s["dry_sample_share"] == 0  # median of (0, 0, 9/45)
    assert out["policies"]["bad"]["recorded_equals_published"] is False


def test_without_periodic_there_is_no_ratio(tmp_path: Path) -> None:
    out = run_bandwidth_bench("seed", seeds=1, policies=["structured"], out_dir=tmp_path,
                              progress=None, run=_fake_run({"structured": [900]}))
    assert out["policies"]["structured"]["ratio_to_periodic"] == {"solves": None, "bytes": None}


def test_figures_from_simulation(tmp_path: Path, seed_scenario) -> None:
    paths = figures_from_simulation(seed_scenario, "structured", 0, tmp_path)
    assert [Path(p).name for p in paths] == [
        "fig1_x.png", "fig2_y.png", "fig3_path.png", "fig4_triggers.png"]
    for p in paths:
        data = Path(p).read_bytes()
        assert data[:8] == PNG and len(data) > 10_000


@pytest.mark.slow
def test_bench_every_policy_three_seeds(tmp_path: Path) -> None:
    out = run_bandwidth_bench("seed", seeds=3, out_dir=tmp_path, progress=None)
    check_shape(out, ["periodic", "periodic-dual", "seed", "structured", "fixed", "event"], 3)
    assert all(p["recorded_equals_published"] for p in out["policies"].values())
    best = min(r["ratio_to_periodic"]["bytes"] for r in out["policies"].values())
    assert best <= 0.3
