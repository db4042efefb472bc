"""The size table, the bench and the generator script give what the docs say they give."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from stmpc.protocol import Codec, wire_size
from stmpc.protocol.samples import typical_state, typical_status, typical_trajectory
from stmpc.protocol.sizes import TRAJECTORY_COUNTS, size_table
from stmpc.bench.codec import run_codec_bench

ROOT = Path(__file__).resolve().parents[1]


def test_size_table_matches_encoded_frames_and_the_formula() -> None:
    table = {row["message"]: row for row in size_table()}
    tx = Codec(system_id=1, key=bytes(32), clock=lambda: 1.7e9)
    plain = Codec(system_id=1, key=None, clock=lambda: 1.7e9, require_signed=False)
    # a state with a current estimate uses every byte; in still water its last 4 are cut
    assert table["STMPC_VEHICLE_STATE"]["signed"] == len(tx.encode(typical_state())) == 57
    # an END status carries the vehicle's audit (18 B); a status for another reason does not
    end, other = (table[f"STMPC_VEHICLE_STATUS, {k}"] for k in (
        "END (with the vehicle's audit)", "other reasons"))
    assert end["unsigned"] == len(plain.encode(typical_status())) == 58
    assert end["signed"] == len(tx.encode(typical_status())) == 71
    assert other["unsigned"] == len(plain.encode(typical_status(audit=False))) == 40
    for n in TRAJECTORY_COUNTS:
        row = table[f"STMPC_INPUT_TRAJECTORY, {n} sample{'s' if n > 1 else ''}"]
        assert row["unsigned"] == 35 + 3 * n == wire_size(typical_trajectory(n), signed=False)
        assert row["signed"] == 48 + 3 * n == len(tx.encode(typical_trajectory(n)))


def test_sizes_command_prints_the_table() -> None:
    out = subprocess.run([sys.executable, "-m", "stmpc.protocol.sizes", "--json"], cwd=ROOT,
                         capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == size_table()


def test_bench_reports_rates_for_each_case() -> None:
    out = run_codec_bench(count=50, repeats=1)
    for name in ("state", "trajectory_5", "trajectory_30"):
        assert out[name]["encode_per_s"] > 0 and out[name]["decode_per_s"] > 0
    assert out["trajectory_5"]["frame_bytes"] == 63


def test_fuzz_command_prints_one_json_line() -> None:
    out = subprocess.run([sys.executable, "-m", "stmpc.protocol.fuzz", "--count", "200", "--json"],
                         cwd=ROOT, capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    assert result["inputs"] == 200 and result["crashes"] == 0 and result["hangs"] == 0
