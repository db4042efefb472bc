"""`stmpc simulate --json`: exactly one JSON object on stdout, in its documented shape."""

from __future__ import annotations

import json
import subprocess
import sys


def test_simulate_json_shape() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "stmpc.cli", "simulate", "--scenario", "seed",
         "--policy", "structured,fixed", "--seeds", "2", "--json"],
        capture_output=True, text=True, timeout=300, check=True,
    )
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    assert doc["scenario"] == "seed" and doc["samples"] == 45
    assert set(doc["policies"]) == {"structured", "fixed"}
    for p in doc["policies"].values():
        assert set(p["median"]) == {"solves", "cost", "cost_vs_periodic",
                                    "max_deviation_from_periodic_m"}
        assert p["plant"] == "kinematic"
        assert {"bound_exceedances", "bound_checks", "lyapunov_violations", "lyapunov_checks",
                "lyapunov_voided", "lyapunov_superseded"} <= set(p)
        assert isinstance(p["in_terminal_set"], int)
        assert [r["seed"] for r in p["runs"]] == [0, 1]
        for r in p["runs"]:
            assert {"seed", "solves", "cost", "in_terminal_set", "final_state", "trigger_times_s",
                    "max_deviation_from_periodic_m", "lyapunov_violations"} <= set(r)
            assert len(r["final_state"]) == 3
            assert r["solves"] == len(r["trigger_times_s"])


def test_simulate_table_and_bad_policy() -> None:
    ok = subprocess.run([sys.executable, "-m", "stmpc.cli", "simulate", "--policy", "fixed",
                         "--seeds", "1"], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0 and "fixed" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "stmpc.cli", "simulate", "--policy", "nope"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "unknown policy 'nope'" in bad.stderr
