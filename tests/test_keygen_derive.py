"""`stmpc keygen --derive VEHICLE KEYFILE OUT --direction D` writes the key a stock MAVLink
tool verifies that vehicle's frames with: a real demo is recorded, and pymavlink (a dialect
module stock mavgen generates from protocol/stmpc.xml here, its own signature check) verifies
every frame the recording holds on ``stmpc/auv1/``; with the fleet key itself, or another
vehicle's key, it verifies none. Without ``--direction`` it writes the vehicle's own key
file, the only key a real vehicle process needs."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _stmpc(*args: str, cwd: Path, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "stmpc.cli", *args], cwd=cwd,
                          check=False, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def _stock_dialect(tmp: Path) -> ModuleType:
    """protocol/stmpc.xml through pymavlink's own mavgen command, as a third party would."""
    out = tmp / "stmpc_stock.py"
    subprocess.run([sys.executable, "-m", "pymavlink.tools.mavgen", "--lang", "Python3",
                    "--wire-protocol", "2.0", "-o", str(out), str(ROOT / "protocol/stmpc.xml")],
                   check=True, capture_output=True, timeout=120)
    spec = importlib.util.spec_from_file_location("stmpc_stock", out)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _frames(mcap: Path, prefix: str) -> list[bytes]:
    from mcap.reader import make_reader

    with mcap.open("rb") as f:
        return [m.data for _, ch, m in make_reader(f).iter_messages()
                if ch.topic.startswith(prefix) and ch.message_encoding == "mavlink2"]


def _verified(dialect: ModuleType, frames: list[bytes], secret: bytes) -> int:
    """How many frames pymavlink accepts with ``secret``: one MAVLink object, as a ground
    station reading the stream in order would hold (its replay check per stream included)."""
    mav: Any = dialect.MAVLink(None)
    mav.signing.secret_key = secret
    mav.robust_parsing = False
    ok = 0
    for frame in frames:
        try:
            msg = mav.decode(bytearray(frame))
        except dialect.MAVError:
            continue
        ok += msg.get_signed() and msg.get_type().startswith("STMPC_")
    return ok


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    base = tmp_path_factory.mktemp("derive")
    assert _stmpc("keygen", "fleet.key", cwd=base).returncode == 0
    run = _stmpc("demo", "--key", "fleet.key", "--out", "runs", "--json", cwd=base)
    assert run.returncode == 0, run.stderr
    return base, base / "fleet.key", json.loads(run.stdout.splitlines()[-1])


def test_every_frame_of_the_vehicle_verifies_with_the_derived_key(
        recording: tuple[Path, Path, dict[str, Any]], tmp_path: Path) -> None:
    """The uplink key verifies its states and statuses, the downlink key its trajectories,
    and neither verifies the other direction's frames."""
    base, fleet_key, summary = recording
    keys = {}
    for direction in ("uplink", "downlink"):
        path = tmp_path / f"auv1-{direction}.key"
        out = _stmpc("keygen", "--derive", "auv1", str(fleet_key), str(path), "--direction",
                     direction, cwd=base)
        assert out.returncode == 0 and out.stderr == "", out.stderr
        assert path.stat().st_mode & 0o777 == 0o600
        keys[direction] = path.read_bytes()
    mcap = base / summary["mcap"]
    up = _frames(mcap, "stmpc/auv1/state") + _frames(mcap, "stmpc/auv1/status")
    down = _frames(mcap, "stmpc/auv1/trajectory")
    published = summary["published_to_vehicle"] + summary["published_to_controller"]
    assert len(up) + len(down) == published > 0  # every frame the run sent is in the recording
    dialect = _stock_dialect(tmp_path)
    assert _verified(dialect, up, keys["uplink"]) == len(up)
    assert _verified(dialect, down, keys["downlink"]) == len(down)
    assert _verified(dialect, up, keys["downlink"]) == _verified(dialect, down,
                                                                 keys["uplink"]) == 0
    assert _verified(dialect, up + down, fleet_key.read_bytes()) == 0


def test_another_vehicles_key_verifies_none(recording: tuple[Path, Path, dict[str, Any]],
                                            tmp_path: Path) -> None:
    base, fleet_key, summary = recording
    assert _stmpc("keygen", "--derive", "auv2", str(fleet_key), str(tmp_path / "auv2.key"),
                  "--direction", "uplink", cwd=base).returncode == 0
    frames = _frames(base / summary["mcap"], "stmpc/auv1/state")
    assert frames
    assert _verified(_stock_dialect(tmp_path), frames, (tmp_path / "auv2.key").read_bytes()) == 0


@pytest.mark.parametrize(("argv", "fragment"), [
    (["--derive", "a/b", "fleet.key", "x.key"], "--derive: a vehicle id is 1 to 64"),
    (["--derive", "auv1", "missing.key", "x.key"], "--derive: missing.key: cannot open"),
    (["--derive", "auv1", "fleet.key", "fleet.key", "--force"], "is KEYFILE itself"),
    (["x.key", "--derive", "auv1", "fleet.key", "y.key"], "give no PATH beside it"),
    ([], "PATH: missing"),
])
def test_bad_derive_arguments_are_one_line_and_exit_2(tmp_path: Path, argv: list[str],
                                                      fragment: str) -> None:
    assert _stmpc("keygen", "fleet.key", cwd=tmp_path).returncode == 0
    fleet = (tmp_path / "fleet.key").read_bytes()
    out = _stmpc("keygen", *argv, cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert out.stderr.startswith("stmpc: keygen: ") and fragment in out.stderr, out.stderr
    assert (tmp_path / "fleet.key").read_bytes() == fleet
    assert not (tmp_path / "x.key").exists() and not (tmp_path / "y.key").exists()


def test_a_vehicle_runs_on_its_own_key_file(tmp_path: Path) -> None:
    """`keygen --derive VEHICLE FLEET OUT` (no --direction) writes the vehicle's only key: a
    real vehicle process given that file and no fleet key completes the run with a real
    controller holding the fleet key, every frame accepted both ways."""
    from stmpc.protocol import derive_key, load_key
    from stmpc.protocol.keys import VEHICLE_KEY_TAG, load_vehicle_keys
    from tests.procs import Nodes

    nodes = Nodes(tmp_path)
    own = tmp_path / "auv1-vehicle.key"
    out = _stmpc("keygen", "--derive", "auv1", str(nodes.key), str(own), cwd=tmp_path)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    assert own.stat().st_mode & 0o777 == 0o600
    assert own.read_bytes().startswith(VEHICLE_KEY_TAG.encode())
    fleet = load_key(str(nodes.key))
    assert load_vehicle_keys(own, "auv1") == (derive_key(fleet, "auv1", "uplink"),
                                               derive_key(fleet, "auv1", "downlink"))
    assert fleet.hex() not in own.read_text()
    try:
        v = spawn_vehicle(nodes, own)
        c = nodes.controller()
        vr, cr = nodes.report(v), nodes.report(c)
    finally:
        nodes.close()
    assert vr["in_terminal_set"] and vr["accepted"] > 0 and vr["refused"] == {}, vr
    assert cr["trajectories_sent"] >= vr["accepted"] and cr["refused"] == {}, cr


def spawn_vehicle(nodes: Any, key: Path) -> Any:
    """The vehicle of ``nodes`` with ``key`` as its only key (no fleet key in its argv)."""
    from stmpc.demo import spawn_node

    child = spawn_node("vehicle", ["vehicle", "--key", str(key), "--listen", nodes.endpoint],
                       nodes.tmp)
    nodes.children.append(child)
    return child


@pytest.mark.parametrize(("argv", "fragment"), [
    (["controller", "--key", "auv1.key"], "one vehicle's key file (stmpc keygen --derive), "
                                           "not the fleet key: only `stmpc vehicle` takes it"),
    (["vehicle", "--key", "auv1.key", "--vehicle-id", "auv2"],
     "auv1.key: the key file of vehicle auv1, not of auv2 (--vehicle-id)"),
    (["record", "--key", "auv1.key"], "a vehicle signing key, not a verify key"),
    (["gcs", "--key", "auv1.key"], "a vehicle signing key, not a verify key"),
])
def test_a_vehicle_key_file_goes_to_its_vehicle_only(tmp_path: Path, argv: list[str],
                                                     fragment: str) -> None:
    assert _stmpc("keygen", "fleet.key", cwd=tmp_path).returncode == 0
    assert _stmpc("keygen", "--derive", "auv1", "fleet.key", "auv1.key",
                  cwd=tmp_path).returncode == 0
    out = _stmpc(*argv, cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert out.stderr.startswith(f"stmpc: {argv[0]}: ") and fragment in out.stderr, out.stderr
