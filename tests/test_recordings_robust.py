"""Damaged recordings, fleet recordings under `replay --verify`, and `record --out` (review
findings 7, 10, 12, 14).

* A corrupted RUN.mcap gives one line `stmpc: report: RUN.mcap: corrupt recording (...)`,
  exit 2 (never `internal error`), or the right answer when only the tail is gone (a file
  cut short reads like one whose writer was killed: complete false, what is whole).
* A chunk whose CRC does not match is not read, the report says `complete: false` and names
  it, and `replay --verify` refuses the file (exit 2) instead of blaming the controller.
* `replay --verify` on a fleet recording verifies each vehicle against a controller of its
  own; `--vehicle-id` picks one.
* `record --out` refuses an existing file without `--force`, and a directory that does not
  exist (nothing is made).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import random
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from stmpc.logs.reader import read_recording
from stmpc.cli import main
from stmpc.demo import DemoConfig, free_port, run_demo

ROOT = Path(__file__).resolve().parents[1]
FOOTER = 1 + 8 + 8 + 8 + 4


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One recorded demo run (structured, seed 0): the real three processes."""
    tmp = tmp_path_factory.mktemp("robust")
    summary = run_demo(DemoConfig(policy="structured", seed=0, record=True, out_dir=str(tmp),
                                  port=free_port()))
    assert summary["mcap"] and Path(summary["mcap"]).is_file()
    return Path(summary["mcap"])


def _run(*argv: str) -> tuple[Any, str, str]:
    """(exit status, stdout, stderr) of stmpc in this process; an exception escaping main()
    is returned as its type name."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc: Any = main(list(argv))
        except SystemExit as exc:
            rc = exc.code
        except BaseException as exc:  # noqa: BLE001 - what the test is about
            rc = f"{type(exc).__name__}: {exc}"
    return rc, out.getvalue(), err.getvalue()


def _layout(data: bytes) -> dict[str, int]:
    """Offsets in a finished recording: the first chunk, the metadata record, DataEnd."""
    pos, got = 8, {}
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            got.setdefault("chunk", pos)
            got.setdefault("chunk_len", 9 + length)
        elif opcode == 0x0C:
            got.setdefault("metadata", pos)
        elif opcode == 0x0F:
            got["data_end"] = pos
        elif opcode == 0x02:
            break
        pos += 9 + length
    assert {"chunk", "metadata", "data_end"} <= set(got)
    return got


def _one_line(err: str, command: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"stmpc: {command}: ") and "internal error" not in lines[0]
    return lines[0]


def _without_data_crc(data: bytes) -> bytes:
    """The file as an older stmpc (or another writer) makes it: DataEnd's CRC 0 (not
    computed), so only chunk and summary CRCs tell damage."""
    at = _layout(data)["data_end"] + 9
    return data[:at] + b"\0\0\0\0" + data[at + 4:]


@pytest.mark.parametrize("old_style", [False, True], ids=["data-crc", "no-data-crc"])
def test_a_broken_metadata_string_is_a_corrupt_recording(demo: Path, tmp_path: Path,
                                                         old_style: bool) -> None:
    """A file with a byte of the metadata record that is not UTF-8 ended in
    `internal error: UnicodeDecodeError` (exit 1) from both commands."""
    data = demo.read_bytes()
    data = _without_data_crc(data) if old_style else data
    at = _layout(data)["metadata"] + 9 + 4 + 5 + 4 + 4 + 3  # inside the first key's text
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(data[:at] + b"\x99" + data[at + 1:])
    rc, out, err = _run("report", str(bad), "--json", "--no-figures")
    line = _one_line(err, "report")
    assert rc == 2 and f"{bad}: corrupt recording (" in line and "metadata" in line
    assert json.loads(out)["complete"] is False
    rc, out, err = _run("replay", str(bad), "--verify", "--json")
    line = _one_line(err, "replay")
    assert rc == 2 and "corrupt recording (" in line and out == ""


def test_a_damaged_chunk_is_named_and_never_verified(demo: Path, tmp_path: Path) -> None:
    """A file with 200 bytes zeroed inside the chunk were reported
    `complete: true` and `replay --verify` passed on what was left (or said "difference")."""
    data = demo.read_bytes()
    lay = _layout(data)
    for name, raw in [("zeroed", data), ("zeroed-old", _without_data_crc(data))]:
        at = lay["chunk"] + lay["chunk_len"] // 2
        bad = tmp_path / f"{name}.mcap"
        bad.write_bytes(raw[:at] + bytes(200) + raw[at + 200:])
        rec = read_recording(bad)
        assert not rec.complete and rec.damage[0] == f"chunk at byte {lay['chunk']}: CRC mismatch"
        rc, out, err = _run("report", str(bad), "--json", "--no-figures")
        report = json.loads(out)
        assert rc == 2 and report["complete"] is False and report["damage"] == rec.damage
        assert f"corrupt recording (chunk at byte {lay['chunk']}: CRC mismatch)" in \
            _one_line(err, "report")
        rc, out, err = _run("replay", str(bad), "--verify", "--json")
        assert rc == 2 and out == "" and "CRC mismatch" in _one_line(err, "replay")
    # the intact file: complete, nothing damaged, verified
    rec = read_recording(demo)
    assert rec.complete and rec.damage == [] and rec.statistics_match()
    assert _run("replay", str(demo), "--verify", "--json")[0] == 0


def test_seeded_corruptions_never_end_in_an_internal_error(demo: Path, tmp_path: Path) -> None:
    """A small fixed sweep (seeded): flipped bytes, a
    flipped byte, zeroed runs, truncations. Before: 17 of 210 ended in `internal error`."""
    orig = demo.read_bytes()
    rng = random.Random(20261218)
    cur = tmp_path / "cur.mcap"
    for i in range(48):
        b = bytearray(orig)
        kind = ("flip", "flip1", "zero", "trunc")[i % 4]
        if kind == "flip":
            for _ in range(rng.randint(1, 20)):
                b[rng.randrange(8, len(b))] ^= rng.randrange(1, 256)
        elif kind == "flip1":
            p = rng.randrange(8, len(b))
            b[p] ^= rng.randrange(1, 256)
        elif kind == "zero":
            p = rng.randrange(8, len(b) - 1)
            n = min(rng.randint(1, 500), len(b) - p)
            b[p:p + n] = bytes(n)
        else:
            b = b[:rng.randrange(9, len(b))]
        if bytes(b) == orig:
            continue  # zeroes over zeroes
        cur.write_bytes(bytes(b))
        what = f"case {i} ({kind})"
        rc, out, err = _run("report", str(cur), "--json", "--no-figures")
        if rc == 2:
            line = _one_line(err, "report")
            assert "corrupt recording (" in line or "not an MCAP recording" in line, what
        else:  # only a file cut short reads without damage: like a killed writer's
            assert rc == 0 and kind == "trunc" and err == "", (what, rc, err)
            report = json.loads(out)
            assert report["complete"] is False and report["damage"] == [], what
        rc, out, err = _run("replay", str(cur), "--verify", "--json")
        assert rc in (0, 2), (what, rc, err)  # never 1: a "difference" blamed on the file
        if rc == 2:
            _one_line(err, "replay")
        else:
            assert kind == "trunc" and json.loads(out)["ok"] is True, what


def _killed_copy(rec: Any, frames: list[Any], tmp_path: Path) -> Path:
    """``frames`` of ``rec`` written and flushed, copied as a SIGKILL leaves the file."""
    from stmpc.logs.writer import McapLog

    with McapLog(tmp_path / "writing.mcap", metadata=rec.metadata) as log:
        for f in frames:
            log.write(f.key, f.data, f.log_time_ns, f.publish_time_ns)
        log.flush()
        killed = tmp_path / "killed.mcap"
        killed.write_bytes((tmp_path / "writing.mcap").read_bytes())
    return killed


def test_a_killed_recorder_is_not_a_difference(demo: Path, tmp_path: Path) -> None:
    """A file whose recorder died before the last answer was recorded (found by the sweep
    on a fleet file cut short): verify said "difference: trajectory recorded None" and blamed
    the controller. Now: the states before the end are verified, the rest is named."""
    rec = read_recording(demo)
    ask = lambda m: (m.run_id, m.request_id)  # noqa: E731
    answers = [(i, ask(f.decode())) for i, f in enumerate(rec.frames)
               if f.key.endswith("/trajectory")]
    asked = {}  # request -> where its state was first recorded
    for i, f in enumerate(rec.frames):
        if f.key.endswith("/state"):
            asked.setdefault(ask(f.decode()), i)
    # The cut falls before the first copy of the last answer whose state was recorded before
    # it: the recorder hears the state and the answer on two paths, and under load it can log
    # an answer before the state that asked for it (a kill between them leaves neither).
    first = {a: i for i, a in reversed(answers)}
    last = max(i for a, i in first.items() if asked.get(a, i) < i)
    killed = _killed_copy(rec, rec.frames[:last], tmp_path)  # all before the last trajectory
    cut = read_recording(killed)
    assert not cut.complete and not getattr(cut, "damage", []) and len(cut.frames) == last
    rc, out, err = _run("replay", str(killed), "--verify", "--json")
    got = json.loads(out)
    n = sum(1 for f in cut.frames if f.key.endswith("/trajectory"))
    assert rc == 0 and got["ok"] is True and got["compared"] == n, (out, err)
    distinct = len({a for i, a in answers if i < last})  # (a retry's copies: one answer)
    assert any(f"the recording ends before trajectory #{distinct}" in note
               for note in got["notes"]), got["notes"]


def test_a_kill_after_a_state_logged_before_the_previous_answer_is_the_end_not_a_loss(
        demo: Path, tmp_path: Path) -> None:
    """Under load the recorder logged the last state before the answer to the one before it,
    and was killed before the last answer: verify took that earlier answer, logged after the
    state, for proof that the recording went on, and called the last answer lost on the link
    (a loaded CI run). An answer proves the recording went on only if its request came after."""
    from dataclasses import replace as with_

    rec = read_recording(demo)
    ask = lambda m: (m.run_id, m.request_id)  # noqa: E731
    traj = [i for i, f in enumerate(rec.frames) if f.key.endswith("/trajectory")]
    last, prev = traj[-1], traj[-2]
    lost = ask(rec.frames[last].decode())
    (state_at,) = [i for i, f in enumerate(rec.frames[:last])
                   if f.key.endswith("/state") and ask(f.decode()) == lost][:1]
    frames = list(rec.frames[:last])
    if state_at > prev:  # log the last state just before the previous answer
        moved = frames.pop(state_at)
        frames.insert(prev, with_(moved, log_time_ns=frames[prev].log_time_ns - 1))
    rc, out, err = _run("replay", str(_killed_copy(rec, frames, tmp_path)), "--verify", "--json")
    got = json.loads(out)
    assert rc == 0 and got["ok"] is True and got["difference"] is None, (out, err)
    distinct = len({ask(rec.frames[i].decode()) for i in traj[:-1]})
    assert any(f"the recording ends before trajectory #{distinct}" in note
               for note in got["notes"]), (got["notes"], got.get("timing"))
    assert "lost on the link" not in out


def test_a_recorder_killed_between_an_answer_and_its_state_is_not_a_difference(
        demo: Path, tmp_path: Path) -> None:
    """The recorder hears a state and its answer on two paths; under load it can log the
    answer first and be killed before the state lands. Verify called that answer an extra
    trajectory (a difference); now it names it and verifies the rest."""
    rec = read_recording(demo)
    ask = lambda m: (m.run_id, m.request_id)  # noqa: E731
    last = max(i for i, f in enumerate(rec.frames) if f.key.endswith("/trajectory"))
    lost = ask(rec.frames[last].decode())
    keep = [f for f in rec.frames[:last + 1]  # the last answer, but not the state it answers
            if not (f.key.endswith("/state") and ask(f.decode()) == lost)]
    assert len(keep) < last + 1
    rc, out, err = _run("replay", str(_killed_copy(rec, keep, tmp_path)), "--verify", "--json")
    got = json.loads(out)
    tid = rec.frames[last].decode().trajectory_id
    assert rc == 0 and got["ok"] is True and got["difference"] is None, (out, err)
    assert any(f"the recording ends before the state that asked for trajectory id {tid};"
               in note for note in got["notes"]), got["notes"]
    assert got["compared"] == sum(1 for f in keep if f.key.endswith("/trajectory")) - 1


# -- fleet recordings ---------------------------------------------------------------------

def test_verify_a_fleet_recording_per_vehicle(tmp_path: Path) -> None:
    """A three-vehicle recording: `replay --verify` replayed three vehicles' states as one run
    ("difference" at index 2, start_ms 7000 vs 0) and ignored --vehicle-id."""
    done = subprocess.run([sys.executable, "-m", "stmpc.cli", "demo", "--vehicles", "2",
                           "--out", str(tmp_path), "--port", str(free_port()), "--json"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    (mcap,) = tmp_path.glob("fleet2-*.mcap")
    rec = read_recording(mcap)
    states = {v: sum(1 for f in rec.frames_on("state") if f.key == f"stmpc/{v}/state")
              for v in ("auv1", "auv2")}
    assert all(states.values())
    rc, out, err = _run("replay", str(mcap), "--verify", "--json")
    assert rc == 0, (out, err)
    got = json.loads(out)
    assert got["ok"] is True and sorted(got["vehicles"]) == ["auv1", "auv2"]
    for vid, v in got["vehicles"].items():
        assert v["ok"] and v["vehicle"] == vid and v["states"] == states[vid]
        assert v["compared"] > 0 and v["difference"] is None
    assert got["states"] == sum(states.values())
    rc, out, err = _run("replay", str(mcap), "--verify", "--json", "--vehicle-id", "auv2")
    one = json.loads(out)
    assert rc == 0 and one["vehicle"] == "auv2" and one["states"] == states["auv2"], err
    rc, out, err = _run("replay", str(mcap), "--verify", "--vehicle-id", "auv7")
    assert rc == 2 and "no vehicle 'auv7' in the recording (it holds auv1, auv2)" in \
        _one_line(err, "replay")


# -- record --out -------------------------------------------------------------------------

def _record(*args: str) -> subprocess.CompletedProcess[str]:
    # a refusal must come before any session: a regression shows up as the timeout
    return subprocess.run([sys.executable, "-m", "stmpc.cli", "record", "--connect",
                           f"tcp/127.0.0.1:{free_port()}", *args], capture_output=True,
                          text=True, timeout=30, cwd=ROOT, check=False)


def test_record_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"\x89MCAP0\r\n a recording")
    done = _record("--out", str(existing))
    assert done.returncode == 2 and done.stdout == ""
    assert _one_line(done.stderr, "record") == (
        f"stmpc: record: {existing}: file exists; refusing to overwrite a recording "
        "(pass --force)")
    assert existing.read_bytes() == b"\x89MCAP0\r\n a recording"
    os.symlink(existing, tmp_path / "link.mcap")
    done = _record("--out", str(tmp_path / "link.mcap"), "--force")
    assert done.returncode == 2 and "not a regular file" in _one_line(done.stderr, "record")
    # and the writer itself, as record calls it: never replaces a file it was not told to
    from stmpc.logs.writer import McapLog

    with pytest.raises(FileExistsError):
        McapLog(existing, overwrite=False)
    assert existing.read_bytes() == b"\x89MCAP0\r\n a recording"


def test_record_refuses_a_directory_that_does_not_exist(tmp_path: Path) -> None:
    missing = tmp_path / "no" / "such"
    done = _record("--out", str(missing / "x.mcap"))
    assert done.returncode == 2 and done.stdout == ""
    line = _one_line(done.stderr, "record")
    assert f"{missing / 'x.mcap'}: no directory {missing}" in line
    assert not (tmp_path / "no").exists()
