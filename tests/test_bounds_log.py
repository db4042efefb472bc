"""A fleet member's bounds log (controller.bounds_log): each answer's bounds as the full
report would give them, read back whole, a line cut by a kill skipped and counted."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from stmpc.controller.bounds_log import BoundsLog, read_bounds_log
from stmpc.model.scenario import load_scenario
from stmpc.simulate import CodecPair
from stmpc.controller.controller import Controller
from stmpc.controller.policies import make_policy
from stmpc.protocol import VehicleState
from stmpc.vehicle_sim.vehicle import Vehicle


def _run_streaming(tmp_path: Path, policy: str = "tube", seed: int = 0
                   ) -> tuple[Controller, Path, int, Vehicle]:
    """A lockstep seed run with a 200 ms lead, each answer's record streamed."""
    s = load_scenario("seed")
    vehicle, controller = Vehicle(s, seed, lead_ms=200), Controller(s, make_policy(policy, s),
                                                                    lead_ms=200)
    codecs, path, answers = CodecPair(s), tmp_path / "b.jsonl", 0
    log = BoundsLog(path)
    outbox = vehicle.begin()
    while not vehicle.done:
        for msg in outbox:
            state = codecs.controller.decode(codecs.vehicle.encode(msg))
            if not isinstance(state, VehicleState):
                continue
            reply = controller.on_state(state)
            if reply is None:
                continue
            log.write("auv1", controller.answer_bound_record(state.run_id, reply, state),
                      [controller.lyapunov_violations, controller.lyapunov_checks, 0, 0])
            answers += 1
            vehicle.receive(codecs.vehicle.decode(codecs.controller.encode(reply)))
        outbox = vehicle.substep()
    log.close()
    return controller, path, answers, vehicle


def test_the_streamed_records_add_up_to_the_full_report(tmp_path: Path) -> None:
    controller, path, answers, _ = _run_streaming(tmp_path)
    got = read_bounds_log(path)
    assert got["cut"] == 0 and answers > 1 and len(got["bounds"]["auv1"]) == answers
    full = controller.bound_record(got["bounds"]["auv1"][0]["run_id"])
    merged: dict[str, dict] = {"bounds_sub": {}, "plan_ids": {}, "lead_bounds_sub": {}}
    for r in got["bounds"]["auv1"]:
        for k in merged:
            merged[k].update(r[k])
    assert merged == {k: full[k] for k in merged} and full["bounds_sub"]  # nothing lost
    assert got["eq24"]["auv1"][1] == controller.lyapunov_checks  # the last line's


def test_a_line_cut_short_is_skipped_and_counted(tmp_path: Path) -> None:
    _, path, answers, _ = _run_streaming(tmp_path)
    text = path.read_text()
    path.write_text(text + text.splitlines()[0][:40])  # killed in the middle of a write
    got = read_bounds_log(path)
    assert got["cut"] == 1 and len(got["bounds"]["auv1"]) == answers
    assert read_bounds_log(tmp_path / "absent.jsonl") == {"bounds": {}, "eq24": {}, "cut": 0}


def test_an_unwritable_bounds_log_is_one_line(tmp_path: Path) -> None:
    key = tmp_path / "k"
    from stmpc.protocol import generate_key
    generate_key(str(key))
    p = subprocess.run([sys.executable, "-m", "stmpc.cli", "controller", "--fleet", "--key",
                        str(key), "--bounds-log", str(tmp_path / "no" / "such" / "b.jsonl")],
                       capture_output=True, text=True, timeout=60, check=False)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "stmpc: controller: --bounds-log: No such file or directory"], p.stderr


def test_every_plan_with_a_nominal_is_compared_and_an_empty_answer_is_not(tmp_path) -> None:
    # structured, seed 1: its last answer is empty ("xi_f by t_n+1"), accepted at a start of
    # its own, with no rollout to compare; every other plan is compared, and agrees
    from stmpc.simulate import check_desyncs
    from stmpc.vehicle_sim.runner import deviation_record
    _, path, _, vehicle = _run_streaming(tmp_path, "structured", 1)
    empty = set(vehicle.plan_ids) - set(vehicle.nominals)
    assert empty and set(vehicle.nominals) < set(vehicle.plan_ids)
    got = check_desyncs(deviation_record(vehicle), read_bounds_log(path)["bounds"]["auv1"])
    assert got == {"plan_desync_checks": len(vehicle.nominals), "plan_desyncs": 0}
