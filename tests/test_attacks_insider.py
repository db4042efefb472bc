"""Insiders (they hold keys), through Zenoh against the real vehicle, controller and recorder
processes: one future-stamped frame costs nothing, and a vehicle driven behind the recorder's
back is flagged by `stmpc report`. Each attack is witnessed to have arrived (its refusal is
counted where it landed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from stmpc.logs.report import report_recording
from stmpc.protocol import generate_key
from stmpc.bench.attack import _one_run


def _run(attack: str, tmp_path: Path, seed: int = 0) -> dict:
    key = tmp_path / "fleet.key"
    generate_key(str(key))
    return _one_run(attack, seed, tmp_path, key, 0.1, [], 0.0, 0)


def test_a_trajectory_stamped_ten_years_ahead_costs_the_mission_nothing(tmp_path) -> None:
    r = _run("insider_future_trajectory", tmp_path)
    v, c, rec = r["vehicle"], r["controller"], r["recorder"]
    assert r["crashes"] == 0
    assert v["refused"] == {"future": 1}  # it arrived, and moved nothing
    assert v["in_terminal_set"] and v["accepted"] >= 5
    assert rec["refused"] == {"unattested": 1}  # no controller vouched for it
    report = report_recording(tmp_path / "insider_future_trajectory-0.mcap", figures=False)
    assert report["solves"] == c["solves"] > 0  # the recording is not poisoned either
    assert not report["audit"]["divergent"]


def test_a_state_stamped_ten_years_ahead_costs_the_mission_nothing(tmp_path) -> None:
    r = _run("insider_future_state", tmp_path)
    v, c = r["vehicle"], r["controller"]
    assert r["crashes"] == 0
    assert c["refused"] == {"future": 1}
    assert v["in_terminal_set"] and v["refused"] == {}
    assert c["solves"] > 0 and c["trajectories_sent"] >= v["accepted"] > 0


def test_an_insider_behind_the_recorders_back_is_refused_and_flagged(tmp_path) -> None:
    r = _run("insider_direct", tmp_path)
    v, rec = r["vehicle"], r["recorder"]
    assert r["crashes"] == 0
    assert v["refused"].get("not_pinned", 0) >= 1  # its second stream: refused
    assert rec["refused"] == {}  # the recorder never heard it
    report = report_recording(tmp_path / "insider_direct-0.mcap", figures=False)
    audit = report["audit"]["vehicles"]["auv1"]
    assert r["divergence_flagged"] and report["audit"]["divergent"]
    # what the vehicle applied: one plan more than the recording holds (the insider's, on the
    # controller's own stream), and frames it received that the recorder never saw. The
    # insider's plan and the genuine answer to the same state race on one stream: the one
    # signed first and heard second is refused as a replay (beside four busy loops the
    # genuine answer was, once; or the insider's can be, and then the plans match)
    replays = v["refused"].get("replay", 0)
    assert audit["vehicle_plans"] + replays == audit["recorded_plans"] + 1, (audit, v["refused"])
    assert not audit["plans_match"] or (replays and
                                        audit["vehicle_plans"] == audit["recorded_plans"])
    assert audit["vehicle_received_frames"] > audit["recorded_frames"]
    assert v["plans_accepted"] == audit["vehicle_plans"]


def test_a_genuine_recording_agrees_with_the_vehicles_audit(tmp_path) -> None:
    """The control: the shipped demo, its recorder given the verify key (it holds no key
    that signs), nothing refused, every frame attested, no divergence."""
    p = subprocess.run([sys.executable, "-m", "stmpc.cli", "demo", "--json", "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=180,
                       check=False)
    assert p.returncode == 0, p.stderr
    demo = json.loads(p.stdout.strip().splitlines()[-1])
    assert demo["recorded"]["refused"] == {} and demo["recorded"]["verified"] > 0
    report = report_recording(demo["mcap"], figures=False)
    assert report["verified"] and report["refused"] == {}
    assert report["solves"] == demo["solves"]
    audit = report["audit"]["vehicles"]["auv1"]
    assert audit["plans_match"] and not report["audit"]["divergent"]
    assert audit["vehicle_plans"] == audit["recorded_plans"] == demo["solves"]
