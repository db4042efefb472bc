"""Every row of the bad-input list, as a real `stmpc` process: exactly one line on
stderr, beginning `stmpc: ` and naming what was wrong, exit status 2, no traceback.

Each row must be refused before anything starts (no session, no child process), so a row
that regressed into a run shows up as a timeout, not as a pass. The demo's exit codes and its
key directory are tested at the end with real (short) demos.
"""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from tests.procs import await_key_and_child

ROOT = Path(__file__).resolve().parents[1]
SEED = (ROOT / "model/scenarios/seed.toml").read_text()
TIMEOUT_S = 60.0  # generous for a loaded machine; a passing row takes well under a second


@pytest.fixture(scope="module")
def d(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One directory of bad (and a few good) inputs, shared by every row."""
    from mcap.writer import Writer

    from stmpc.protocol import generate_key

    d = tmp_path_factory.mktemp("bad")
    (d / "nonutf8.toml").write_bytes(SEED.encode().replace(b'name = "seed"', b'name = "s\xff"'))
    for name, old, new in [("samples_float", "samples = 45 ", "samples = 1e10 "),
                           ("samples_big", "samples = 45 ", "samples = 10000000000 "),
                           ("bound", "bound = 0.5 ", "bound = 1e300 "),
                           ("short", "samples = 45 ", "samples = 3 ")]:
        assert old in SEED
        (d / f"{name}.toml").write_text(SEED.replace(old, new))
    generate_key(d / "good.key")
    generate_key(d / "world.key")
    os.chmod(d / "world.key", 0o644)
    fd = os.open(d / "short.key", os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"\x01" * 16)
    os.close(fd)
    (d / "dir.key").mkdir()
    os.mkfifo(d / "fifo")
    (d / "bad.json5").write_text("{ this is not json")
    (d / "unknown.json5").write_text("{ nosuchkey: 1 }")
    (d / "empty.mcap").write_bytes(b"")
    (d / "text.mcap").write_text("not a recording\n")
    (d / "dir.mcap").mkdir()
    (d / "afile").write_text("a file, not a directory\n")
    with (d / "zero.mcap").open("wb") as f:  # a finished MCAP file with no message
        w = Writer(f)
        w.start()
        w.finish()
    return d


# (id, argv with {d} for the fixture directory, a fragment the one line must contain)
ROWS: list[tuple[str, list[str], str]] = [
    # scenario files, through several commands
    ("scenario-non-utf8", ["simulate", "--scenario", "{d}/nonutf8.toml"], "not UTF-8"),
    ("scenario-samples-1e10", ["simulate", "--scenario", "{d}/samples_float.toml"],
     "run.samples"),
    ("scenario-samples-10e9", ["simulate", "--scenario", "{d}/samples_big.toml"], "uint32"),
    ("scenario-bound-1e300", ["simulate", "--scenario", "{d}/bound.toml"], "disturbance.bound"),
    ("vehicle-scenario-bound", ["vehicle", "--unsigned", "--scenario", "{d}/bound.toml"],
     "disturbance.bound"),
    ("controller-scenario-non-utf8",
     ["controller", "--unsigned", "--scenario", "{d}/nonutf8.toml"], "not UTF-8"),
    ("demo-scenario-samples", ["demo", "--scenario", "{d}/samples_big.toml", "--out",
                               "{d}/runs"], "run.samples"),
    ("bench-scenario-bound", ["bench", "solver", "--scenario", "{d}/bound.toml"],
     "disturbance.bound"),
    ("scenario-missing", ["simulate", "--scenario", "{d}/missing.toml"], "missing.toml"),
    ("simulate-plant-unknown", ["simulate", "--plant", "boat"], "--plant: 'boat'"),
    ("simulate-plant-lag-no-tau", ["simulate", "--plant", "lag"], "time constant"),
    ("simulate-plant-bad-frame", ["simulate", "--plant", "lag:0.5:ned"], "velocity frame"),
    ("scenario-directory", ["simulate", "--scenario", "{d}/dir.key"], "dir.key"),
    ("scenario-unknown-preset", ["simulate", "--scenario", "nosuch"], "nosuch"),
    # seeds
    ("seeds-0", ["simulate", "--seeds", "0"], "--seeds"),
    ("seeds-negative", ["simulate", "--seeds", "-1"], "--seeds"),
    ("seed-negative", ["simulate", "--seed", "-1"], "--seed"),
    ("seeds-not-a-number", ["simulate", "--seeds", "many"], "--seeds"),
    ("bench-bandwidth-0-seeds", ["bench", "bandwidth", "--seeds", "0"], "--seeds"),
    ("bench-loss-0-seeds", ["bench", "loss", "--seeds", "0"], "--seeds"),
    ("bench-latency-0-count", ["bench", "latency", "--count", "0"], "--count"),
    ("bench-solver-0-repeats", ["bench", "solver", "--repeats", "0"], "--repeats"),
    ("bench-codec-0-count", ["bench", "codec", "--count", "0"], "--count"),
    ("fuzz-0-count", ["fuzz", "--count", "0"], "--count"),
    # loss and link
    ("vehicle-loss-1.5", ["vehicle", "--unsigned", "--loss", "1.5"], "--loss"),
    ("controller-loss-negative", ["controller", "--unsigned", "--loss", "-0.1"], "--loss"),
    ("demo-loss-1.0", ["demo", "--loss", "1.0"], "--loss"),
    ("bench-loss-nan", ["bench", "bandwidth", "--loss", "nan"], "--loss"),
    ("vehicle-link-unknown", ["vehicle", "--unsigned", "--link", "nosuch"], "nosuch"),
    ("demo-link-unknown", ["demo", "--link", "nosuch"], "nosuch"),
    ("bench-link-unknown", ["bench", "bandwidth", "--link", "nosuch"], "nosuch"),
    # policies
    ("controller-policy-unknown", ["controller", "--unsigned", "--policy", "nosuch"], "nosuch"),
    ("figures-policy-unknown", ["figures", "--policy", "nosuch", "--out", "{d}/fig"], "nosuch"),
    ("demo-policy-unknown", ["demo", "--policy", "nosuch"], "unknown policy 'nosuch'"),
    ("simulate-policy-unknown", ["simulate", "--policy", "structured,nope"],
     "unknown policy 'nope'"),
    ("simulate-policy-empty", ["simulate", "--policy", ","], "no policy"),
    ("bench-loss-policy-unknown", ["bench", "loss", "--policy", "nosuch"], "nosuch"),
    ("record-policy-unknown", ["record", "--policy", "nosuch"], "nosuch"),
    # ports and endpoints
    ("demo-port-0", ["demo", "--port", "0"], "--port"),
    ("demo-port-70000", ["demo", "--port", "70000"], "--port"),
    ("demo-port-text", ["demo", "--port", "http"], "--port"),
    ("vehicle-listen-no-protocol", ["vehicle", "--unsigned", "--listen", "foo"], "--listen"),
    ("vehicle-listen-port-99999", ["vehicle", "--unsigned", "--listen", "tcp/127.0.0.1:99999"],
     "--listen"),
    ("controller-connect-bad-ip", ["controller", "--unsigned", "--connect",
                                   "tcp/999.0.0.1:7447"], "--connect"),
    ("controller-connect-no-port", ["controller", "--unsigned", "--connect", "tcp/127.0.0.1"],
     "--connect"),
    ("controller-connect-port-0", ["controller", "--unsigned", "--connect", "tcp/127.0.0.1:0"],
     "--connect"),
    ("record-connect-unknown-protocol", ["record", "--connect", "xyz/1.2.3.4:5"], "xyz"),
    ("replay-connect-bad", ["replay", "{d}/zero.mcap", "--connect", "foo"], "--connect"),
    # vehicle ids
    ("vehicle-id-empty", ["vehicle", "--unsigned", "--vehicle-id", ""], "--vehicle-id"),
    ("controller-id-slash", ["controller", "--unsigned", "--vehicle-id", "a/b"],
     "--vehicle-id"),
    ("record-id-wildcard", ["record", "--vehicle-id", "*"], "--vehicle-id"),
    # Zenoh config files
    ("vehicle-zenoh-config-missing", ["vehicle", "--unsigned", "--zenoh-config",
                                      "{d}/missing.json5"], "--zenoh-config"),
    ("controller-zenoh-config-bad-json", ["controller", "--unsigned", "--zenoh-config",
                                          "{d}/bad.json5"], "--zenoh-config"),
    ("vehicle-zenoh-config-unknown-key", ["vehicle", "--unsigned", "--zenoh-config",
                                          "{d}/unknown.json5"], "nosuchkey"),
    ("record-zenoh-config-directory", ["record", "--zenoh-config", "{d}/dir.key"],
     "directory"),
    ("vehicle-zenoh-config-fifo", ["vehicle", "--unsigned", "--zenoh-config", "{d}/fifo"],
     "FIFO"),
    # the lead
    ("vehicle-lead-123", ["vehicle", "--unsigned", "--lead-ms", "123"], "substep"),
    ("controller-lead-123", ["controller", "--unsigned", "--lead-ms", "123"], "substep"),
    ("vehicle-lead-negative", ["vehicle", "--unsigned", "--lead-ms", "-200"], "--lead-ms"),
    ("controller-lead-70000", ["controller", "--unsigned", "--lead-ms", "70000"], "uint16"),
    # time scales and intervals (accepted, meaningless, before they were checked)
    ("vehicle-time-scale-0", ["vehicle", "--unsigned", "--realtime", "--time-scale", "0"],
     "--time-scale"),
    ("controller-time-scale-negative", ["controller", "--unsigned", "--time-scale", "-1"],
     "--time-scale"),
    ("demo-time-scale-0", ["demo", "--realtime", "--time-scale", "0"], "--time-scale"),
    ("bench-loss-time-scale-0", ["bench", "loss", "--time-scale", "0"], "--time-scale"),
    ("vehicle-wait-0", ["vehicle", "--unsigned", "--wait-controller-s", "0"], "--wait"),
    ("simulate-fixed-interval-0", ["simulate", "--fixed-interval", "0"], "--fixed-interval"),
    ("controller-fixed-interval-negative", ["controller", "--unsigned", "--fixed-interval",
                                            "-3"], "--fixed-interval"),
    ("replay-speed-0", ["replay", "{d}/zero.mcap", "--speed", "0"], "--speed"),
    # a lead no controller plans over (review: the vehicle asked, the controller refused, for ever)
    ("vehicle-lead-over-10-periods", ["vehicle", "--unsigned", "--lead-ms", "40000"],
     "over the 10000 ms a controller plans from"),
    ("controller-lead-over-10-periods", ["controller", "--unsigned", "--lead-ms", "10200"],
     "--lead-ms 10200"),
    ("vehicle-link-too-slow", ["vehicle", "--unsigned", "--realtime", "--link", "acoustic-100"],
     "--link acoustic-100"),
    ("demo-link-too-slow", ["demo", "--realtime", "--link", "acoustic-100"],
     "needs a lead of"),
    # keys
    ("keygen-existing", ["keygen", "{d}/good.key"], "exists"),
    ("keygen-no-directory", ["keygen", "{d}/nodir/k.key"], "nodir"),
    ("vehicle-no-key", ["vehicle"], "signing key is required"),
    ("controller-no-key", ["controller"], "signing key is required"),
    ("vehicle-key-missing", ["vehicle", "--key", "{d}/missing.key"], "missing.key"),
    ("vehicle-key-directory", ["vehicle", "--key", "{d}/dir.key"], "directory"),
    ("vehicle-key-short", ["vehicle", "--key", "{d}/short.key"], "16 bytes"),
    ("vehicle-key-world-readable", ["vehicle", "--key", "{d}/world.key"], "0644"),
    ("vehicle-key-fifo", ["vehicle", "--key", "{d}/fifo"], "FIFO"),
    ("controller-key-missing", ["controller", "--key", "{d}/missing.key"], "missing.key"),
    ("controller-key-directory", ["controller", "--key", "{d}/dir.key"], "directory"),
    ("controller-key-short", ["controller", "--key", "{d}/short.key"], "16 bytes"),
    ("controller-key-world-readable", ["controller", "--key", "{d}/world.key"], "0644"),
    ("controller-key-fifo", ["controller", "--key", "{d}/fifo"], "FIFO"),
    ("demo-key-directory", ["demo", "--key", "{d}/dir.key"], "directory"),
    ("demo-key-short", ["demo", "--key", "{d}/short.key"], "16 bytes"),
    ("demo-key-world-readable", ["demo", "--key", "{d}/world.key"], "0644"),
    ("demo-key-fifo", ["demo", "--key", "{d}/fifo"], "FIFO"),
    ("demo-key-no-directory", ["demo", "--key", "{d}/nodir/k.key"], "no directory"),
    # recordings
    *[(f"{cmd}-{kind}", [cmd, f"{{d}}/{kind}.mcap"], f"{kind}.mcap")
      for cmd in ("report", "replay") for kind in ("empty", "text", "missing", "dir")],
    ("replay-fifo", ["replay", "{d}/fifo"], "FIFO"),
    ("replay-verify-0-messages", ["replay", "--verify", "{d}/zero.mcap"], "nothing to verify"),
    # where results go
    ("demo-out-a-file", ["demo", "--out", "{d}/afile"], "not a directory"),
    ("figures-out-under-a-file", ["figures", "--out", "{d}/afile/sub"], "not a directory"),
    ("bench-out-a-file", ["bench", "bandwidth", "--out", "{d}/afile"], "not a directory"),
    ("record-out-a-directory", ["record", "--out", "{d}/dir.key"], "is a directory"),
    ("report-out-a-file", ["report", "{d}/zero.mcap", "--out", "{d}/afile"],
     "not a directory"),
    ("keygen-onto-a-directory", ["keygen", "{d}/dir.key"], "is a directory"),
    # argparse's own errors, one line too
    ("unknown-flag", ["simulate", "--nosuch"], "--nosuch"),
    ("no-command", [], "command"),
    ("bench-no-name", ["bench"], "bench"),
    ("unknown-command", ["nosuch"], "nosuch"),
]


def _run(argv: list[str], cwd: Path, env: dict[str, str] | None = None
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "stmpc.cli", *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=TIMEOUT_S, env=env, check=False,
                          stdin=subprocess.DEVNULL)


def _one_line(out: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in out.stderr + out.stdout, out.stderr
    lines = out.stderr.splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("stmpc: ") and lines[0][len("stmpc: "):].strip(), lines
    return lines[0]


@pytest.mark.parametrize("argv,fragment", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_input_is_one_line_and_exit_2(d: Path, tmp_path: Path, argv: list[str],
                                          fragment: str) -> None:
    out = _run([a.replace("{d}", str(d)) for a in argv], cwd=tmp_path)
    line = _one_line(out)
    assert out.returncode == 2, (out.returncode, line)
    assert fragment in line, line
    assert list(tmp_path.iterdir()) == [], "a refused command left something behind"


def test_row_ids_are_unique() -> None:
    assert len({r[0] for r in ROWS}) == len(ROWS)


def test_a_stray_exception_is_one_line_and_exit_1(tmp_path: Path) -> None:
    """The safety net: an exception that is no bad input (here a bug planted in what the
    command calls) is one line 'internal error' and exit 1; STMPC_DEBUG=1 shows the traceback."""
    code = ("import sys, stmpc.protocol.fuzz as f\n"
            "from stmpc.cli import main\n"
            "def boom(*a, **k): raise RuntimeError('boom')\n"
            "f.run_fuzz = boom\n"
            "sys.exit(main(['fuzz', '--count', '1']))\n")
    cmd = [sys.executable, "-c", code]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT_S,
                         check=False)
    line = _one_line(out)
    assert out.returncode == 1 and line == (
        "stmpc: fuzz: internal error: RuntimeError: boom (STMPC_DEBUG=1 shows where)")
    debug = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, check=False,
                           timeout=TIMEOUT_S, env={**os.environ, "STMPC_DEBUG": "1"})
    assert debug.returncode == 1 and "Traceback" in debug.stderr and "boom" in debug.stderr


def test_load_key_refuses_a_fifo_at_once(tmp_path: Path) -> None:
    """A FIFO with no writer: the open must not wait for one (it used to, for ever)."""
    from stmpc.protocol import load_key
    from stmpc.protocol.errors import LocalProtocolError

    fifo = tmp_path / "key"
    os.mkfifo(fifo)
    with pytest.raises(LocalProtocolError, match="FIFO"):
        load_key(fifo)  # a regression hangs here; pytest's own timeout is the harness's
    assert stat.S_ISFIFO(fifo.stat().st_mode)


# -- the demo: exit codes and the key directory ------------------------------------------------

def _tmpdir_env(tmp: Path) -> dict[str, str]:
    """The demo makes its key directory with tempfile.mkdtemp: under TMPDIR."""
    tmp.mkdir()
    return {**os.environ, "TMPDIR": str(tmp)}


def test_demo_leaves_no_key_behind_and_exits_0_in_xi_f(tmp_path: Path) -> None:
    env = _tmpdir_env(tmp_path / "tmp")
    out = _run(["demo", "--no-record", "--json", "--out", str(tmp_path / "runs")],
               cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stderr
    assert '"in_terminal_set": true' in out.stdout
    assert list((tmp_path / "tmp").iterdir()) == []


def test_demo_exits_1_when_xi_f_is_not_reached(d: Path, tmp_path: Path) -> None:
    """3 samples are too few to reach xi_f from the seed's start: the run is honest, the
    demo says so in one line and exits 1 (it used to exit 0), and removes its key."""
    env = _tmpdir_env(tmp_path / "tmp")
    out = _run(["demo", "--scenario", str(d / "short.toml"), "--no-record", "--json",
                "--out", str(tmp_path / "runs")], cwd=tmp_path, env=env)
    assert out.returncode == 1, out.stderr
    assert "did not reach xi_f" in _one_line(out)
    assert '"in_terminal_set": false' in out.stdout
    assert list((tmp_path / "tmp").iterdir()) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_demo_stopped_removes_its_key_and_children(tmp_path: Path, sig: signal.Signals) -> None:
    """Ctrl-C or SIGTERM while the processes run: status 130, no child left, no key left."""
    env = _tmpdir_env(tmp_path / "tmp")
    demo = subprocess.Popen([sys.executable, "-m", "stmpc.cli", "demo", "--realtime",
                             "--no-record", "--out", str(tmp_path / "runs")], cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    keys = await_key_and_child(demo, tmp_path / "tmp", "stmpc-demo-*/signing.key", TIMEOUT_S)
    assert demo.poll() is None and keys, demo.communicate(timeout=10)
    demo.send_signal(sig)
    _, err = demo.communicate(timeout=TIMEOUT_S)
    assert demo.returncode == 130, err
    assert list((tmp_path / "tmp").iterdir()) == []
    # nothing left running: a child seen right at the demo's exit must be gone within a
    # bounded wait (see tests/test_two_process.py::test_stopped_demo_leaves_no_process)
    deadline = time.monotonic() + 10.0
    while True:
        ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True,
                            check=False).stdout
        if str(keys[0]) not in ps or time.monotonic() > deadline:
            break
        threading.Event().wait(0.05)
    assert str(keys[0]) not in ps


def test_demo_names_a_child_that_fails_while_the_vehicle_waits(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch
                                                                ) -> None:
    """A controller that exits with an error fails the demo at once, named with its status
    and its line (before: the vehicle waited 30 s for it and the vehicle was blamed)."""
    from stmpc.demo import DemoConfig, DemoFailed, run_demo

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where mkdtemp puts the key
    with pytest.raises(DemoFailed) as failed:
        run_demo(DemoConfig(record=False, out_dir=str(tmp_path / "runs"),
                            extra_controller=["--lead-ms", "123"]))
    assert failed.value.name == "controller" and failed.value.code == 2
    assert "--lead-ms 123: not a whole number of substeps" in str(failed.value)
    assert not list(tmp_path.glob("stmpc-demo-*"))
