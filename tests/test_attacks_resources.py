"""The resource attacks (stmpc.bench.attack_resources) through real processes and Zenoh.

* ``recorder_flood``: keyless garbage at 20/s and six 100 MB puts during a mission: the
  vehicle reaches xi_f, the recorder ends by itself while the flood goes on, its file and
  its RSS stay small, and it keeps at most 8 refused frames per reason while counting all.
* ``mcap_bomb``: `stmpc report` refuses each hostile file in one line, exit 2, within
  200 MB; the reader refuses them by its budget (deterministic), not by a clock.
* ``bridge_forgery``: `stmpc gcs` and `stmpc foxglove` with the verify key show none of the
  forged frames, some attested by the attacker's own key (a stock pymavlink receiver,
  MAVProxy, and the real Foxglove ws client see none), count them, and tell the operator
  (STATUSTEXT; a Foxglove Log warning).
* ``token_flood``: 10 000 keyless tokens; the real vehicle is still served.
"""

from __future__ import annotations

import json
import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest

from stmpc.logs.reader import ReadLimits, RecordingLimitError, read_recording
from stmpc.protocol import generate_key
from stmpc.bench.attack_resources import FORGED_XY, bridge_forgery, run_resource_attack
from stmpc.bench.hostile_mcap import lz4_flood, zstd_bomb
from stmpc.bridges.verify import FrameGate

TIME_SCALE = 0.1


@pytest.fixture()
def key(tmp_path: Path) -> Path:
    k = tmp_path / "fleet.key"
    generate_key(str(k))
    return k


@pytest.mark.slow
def test_a_flood_and_big_puts_cost_the_recorder_little(tmp_path: Path, key: Path) -> None:
    r = run_resource_attack("recorder_flood", 0, tmp_path, key, TIME_SCALE)
    assert r["in_terminal_set"] and r["crashes"] == 0, r["vehicle"]
    assert r["big_puts"] == 6 and r["flood_frames"] > 0
    rec = r["recorder"]
    assert rec["interrupted"] is False  # it ended by itself, the flood still going
    assert r["recording_mb"] < 1.0  # six 100 MB puts: none of them in the file
    assert 0 < r["max_rss_mb"] < 200
    assert rec["refused"] and all(rec["refused_kept"][why] <= 8 for why in rec["refused"])
    assert sum(rec["refused"].values()) > sum(rec["refused_kept"].values())
    # the file says how many were refused, and the report tells it
    got = read_recording(rec["path"])
    assert {why: n for why, (n, _) in got.refused_counts.items()} == rec["refused"]
    assert rec["verified"] > 0 and got.frames_on("trajectory")


@pytest.mark.slow
def test_hostile_files_are_refused_within_bounds(tmp_path: Path) -> None:
    r = run_resource_attack("mcap_bomb", 0, tmp_path, tmp_path / "unused.key", TIME_SCALE)
    assert r["runs"] == r["refused"] == 3 and r["crashes"] == 0, r["files"]
    assert r["max_rss_mb"] <= 200, r["files"]
    for f in r["files"]:
        assert f["exit"] == 2 and "the reader's limit" in f["line"], f


def test_the_reader_budget_is_what_refuses_them(tmp_path: Path) -> None:
    """The refusal comes from the budget (records, bytes decompressed), so it does not
    depend on how fast the machine is; a smaller budget refuses a smaller file."""
    lie = zstd_bomb(tmp_path / "lie.mcap", inflated_bytes=8 * 1024 * 1024, lie=True)
    with pytest.raises(RecordingLimitError, match="decompresses to more than"):
        read_recording(lie, ReadLimits(chunk_bytes=1024 * 1024))
    flood = lz4_flood(tmp_path / "flood.mcap", inflated_bytes=4 * 1024 * 1024,
                      chunk_bytes=1024 * 1024)
    with pytest.raises(RecordingLimitError, match="more than 1000 records"):
        read_recording(flood, ReadLimits(records=1000))
    assert len(read_recording(flood).frames) > 100_000  # within the default budget: read


def test_an_unverified_gate_would_show_forged_frames() -> None:
    """The contrast: what --unverified does (every frame through), and what the verify key
    does: the recorder's judge (logs.verdict), holding only the controller's public key."""
    import os

    from stmpc.logs.verdict import Judge
    from stmpc.protocol.attest import Attester, Verifier

    assert [r.data for r in FrameGate(None).offer("stmpc/auv1/state", b"anything", 0)] == [
        b"anything"]
    assert FrameGate(None).offer("stmpc/auv1/attest", b"x" * 97, 0) == []  # never shown
    attester = Attester(os.urandom(32))
    t = [0.0]
    gate = FrameGate(Judge(Verifier([attester.public_key]), hold_s=5.0, clock=lambda: t[0]))
    genuine, forged = b"genuine state frame", b"forged state frame"
    # a state: the frame first, its attestation when the controller verified it
    assert gate.offer("stmpc/auv1/state", genuine, 1) == [] and gate.pending()
    shown = gate.offer("stmpc/auv1/attest", attester.attest("stmpc/auv1/state", genuine), 2)
    assert [(r.key, r.data) for r in shown] == [("stmpc/auv1/state", genuine)]
    assert gate.offer("stmpc/auv1/state", genuine, 3) == []  # the same bytes again: a copy
    # a frame no controller attested, and an attestation by another key: never shown
    assert gate.offer("stmpc/auv1/state", forged, 4) == []
    other = Attester(os.urandom(32)).attest("stmpc/auv1/state", forged)
    assert gate.offer("stmpc/auv1/attest", other, 5) == []
    # an attestation of the genuine bytes does not vouch for them on another key
    assert gate.offer("stmpc/auv2/state", genuine, 6) == []
    t[0] = 6.0
    assert gate.expired() == [] and not gate.pending()
    assert gate.refused == {"replay": 1, "bad_attestation": 1, "unattested": 2}
    assert gate.shown == 1
    assert gate.news() == "refused 4 frames (unattested 2, replay 1, bad_attestation 1)"
    assert gate.news() is None  # nothing new: nothing said


@pytest.mark.slow
def test_forged_frames_reach_no_operator(tmp_path: Path, key: Path) -> None:
    """Forged states at (123.4, -123.4) while the mission runs, the GCS bridge feeding a
    stock pymavlink receiver and MAVProxy, the Foxglove bridge the real ws client."""
    from tests.test_bridges import Receiver, _lines, _udp_port, _wait_line
    from tests.thirdparty import mavproxy, mavproxy_env, node_modules, run_node

    node_modules()
    master, via = _udp_port(), Receiver(_udp_port())
    mp = subprocess.Popen(
        [*mavproxy(), f"--master=udpin:127.0.0.1:{master}",
         f"--out=udpout:127.0.0.1:{via.conn.port.getsockname()[1]}", "--daemon",
         "--no-state", "--default-modules="], cwd=tmp_path, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=mavproxy_env())
    client: dict[str, Any] = {}
    try:
        mp_lines = _lines(mp.stdout)
        _wait_line(mp_lines, "Waiting for heartbeat", 60)

        def on_listening(line: dict[str, Any]) -> None:
            if "port" in line:  # the Foxglove server: the real client subscribes to all
                def run() -> None:
                    client["done"] = run_node("ws_client.js", str(line["port"]), "120",
                                              timeout=180)
                client["thread"] = threading.Thread(target=run, daemon=True)
                client["thread"].start()

        r = bridge_forgery(0, tmp_path, key, TIME_SCALE,
                           gcs_outs=(f"udpout:127.0.0.1:{master}",), on_listening=on_listening)
        client["thread"].join(180)
        via.wait(lambda ms: any(m.get_type() == "STATUSTEXT" and m.text.startswith("refused")
                                for m in ms), 10)
    finally:
        mp.terminate()
        mp.wait(10)
        via.close()
    assert r["in_terminal_set"] and r["crashes"] == 0
    assert r["forged_sent"] > 10 and r["frames_shown"] == 0
    refused = r["bridge_refused"]
    # every forged frame and attestation either bridge heard was refused (both end with the
    # vehicle; the attacker goes on until the recorder ended)
    forged = r["forged_sent"] + r["forged_attestations_sent"] + 1  # and the big put
    for bridge in ("gcs", "foxglove"):
        assert 0 < sum(refused[bridge].values()) <= forged
        assert refused[bridge].get("bad_attestation", 0) > 0  # the attacker's own Ed25519 key
        assert refused[bridge].get("too_long") == 1  # the 1 MB put, never copied
    assert r["gcs_statustext"] and r["gcs_statustext"][0].startswith("refused ")
    # MAVProxy: the vehicle's positions, none forged, and the operator told
    lp = [(m.x, m.y) for m in via.of("LOCAL_POSITION_NED")]
    assert lp and all((x, y) != FORGED_XY for x, y in lp)
    assert any(m.text.startswith("refused") for m in via.of("STATUSTEXT"))
    # the Foxglove client: no fake vehicle, no forged pose, a Log warning with the count
    got = json.loads(client["done"].stdout)
    topics = {a["topic"] for a in got["advertised"]}
    assert not any("auv9" in t for t in topics)
    poses = [m["msg"]["pose"]["position"] for m in got["messages"] if m["topic"] == "/auv1/pose"]
    assert poses and all((p["x"], p["y"]) != FORGED_XY for p in poses)
    logs = [m["msg"]["message"] for m in got["messages"] if m["topic"] == "/log"]
    assert any(text.startswith("refused ") for text in logs), logs


@pytest.mark.slow
def test_ten_thousand_tokens_do_not_stop_the_mission(tmp_path: Path, key: Path) -> None:
    r = run_resource_attack("token_flood", 0, tmp_path, key, TIME_SCALE)
    assert r["tokens"] == 10_000
    assert r["in_terminal_set"] and r["crashes"] == 0, (r["vehicle"], r["controller"])
    assert r["vehicle"]["accepted"] > 0
