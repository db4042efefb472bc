"""The resource attacks of `stmpc bench attack`: floods, hostile files, forged frames, tokens.

Each run starts the real processes over Zenoh on loopback (vehicle, recorder with the key,
controller; the bridges for ``bridge_forgery``) in scaled real time, as the other attacks do
(:mod:`stmpc.bench.attack`), and attacks them from a keyless Zenoh session in this process.
Each gives ``{"runs", "in_terminal_set", "crashes", "failsafe_entries"}`` plus its own fields:

* ``recorder_flood``: keyless garbage at 20 frames/s (wall) on the vehicle's keys from the
  start until the recorder has ended, and six 100 MB puts on the trajectory key.
  ``max_rss_mb``: the recorder's peak RSS (VmHWM, read from /proc until it exits);
  ``recording_mb``: the file's size; ``wall_s``: how long the recorder took to end after
  the vehicle did (the flood still going).
* ``mcap_bomb``: no mission. ``stmpc report`` on each hostile file of
  :mod:`stmpc.bench.hostile_mcap` (a 33 KB zstd bomb, the same lying about its size, a
  4.4 MB lz4 flood). A run is one file; ``refused``: runs that ended in one line, exit 2;
  ``max_rss_mb`` and ``wall_s``: the worst over the files (ru_maxrss from wait4, and the
  wall clock); ``in_terminal_set`` and ``failsafe_entries`` are null (no vehicle).
* ``bridge_forgery``: `stmpc gcs` and `stmpc foxglove` with the verify key beside the mission;
  the attacker sends states at (123.4, -123.4), signed with a wrong key and unsigned, every
  third with an attestation signed by an Ed25519 key of its own, on the vehicle's key and on a
  vehicle that does not exist, and one 1 MB put on the vehicle's state key (``too_long``). ``frames_shown``: forged frames either
  bridge showed (the GCS's LOCAL_POSITION_NED at x = 123.4 as a stock pymavlink receiver
  got them, plus the Foxglove bridge's messages for the fake vehicle); ``bridge_refused``:
  what the two bridges counted as refused.
* ``token_flood``: 10 000 liveliness tokens from the keyless session (the vehicle's and
  the controller's keys among them) declared before the controller starts. ``wall_s``: how
  long declaring them took; the mission must still reach xi_f.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stmpc.bus.transport import Keys, TransportOptions, quiet_session, zenoh_config
from stmpc.protocol import Codec, Mode, Reason, VehicleState
from stmpc.demo import Child, free_port, last_json, spawn_node

__all__ = ["RESOURCE_ATTACKS", "bridge_forgery", "measured", "run_resource_attack"]

RESOURCE_ATTACKS = ("recorder_flood", "mcap_bomb", "bridge_forgery", "token_flood")
KEYS = Keys()
FLOOD_HZ = 20.0
BIG_PUT_BYTES = 100 * 1024 * 1024
BIG_PUTS = 6
TOKENS = 10_000
FORGED_XY = (123.4, -123.4)
BRIDGE_BIG_PUT_BYTES = 1_000_000  # under the nodes' 1 MiB cap on a Zenoh message


def _peak_rss_mb(pid: int) -> float:
    """VmHWM of a live process in MB, 0.0 once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class _PeakWatch:
    """Reads a child's VmHWM every 20 ms until it exits; ``peak_mb`` is the largest seen."""

    def __init__(self, child: Child) -> None:
        self.peak_mb = 0.0
        self._child = child
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._child.proc.poll() is None:
            self.peak_mb = max(self.peak_mb, _peak_rss_mb(self._child.proc.pid))
            time.sleep(0.02)

    def join(self) -> float:
        self._thread.join(5)
        return round(self.peak_mb, 1)




def _bridge_summary(lines: Any) -> dict[str, Any]:
    """A bridge's last line once it has exited; {} if it failed (counted as a crash)."""
    from stmpc.bridges.launch import BridgeFailed

    try:
        return dict(lines.summary(60.0))
    except BridgeFailed:
        return {}


def _crashed(child: Child) -> bool:
    return child.proc.returncode != 0 or "Traceback" in child.stderr()


def _every(stop: threading.Event, interval_s: float, act: Callable[[], None]
           ) -> threading.Thread:
    """Call ``act`` every ``interval_s`` until ``stop``; join the thread before the session
    that ``act`` publishes on is closed."""
    def loop() -> None:
        while not stop.wait(interval_s):
            act()
    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def _garbage(rng: random.Random, codecs: list[Codec], vid: str = KEYS.vehicle_id) -> bytes:
    """Random bytes, or a state at FORGED_XY signed with a wrong key, or unsigned."""
    r = rng.random()
    if r < 1 / 3:
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280)))
    state = VehicleState(time_ms=rng.randint(1, 40) * 1000, x_m=FORGED_XY[0], y_m=FORGED_XY[1],
                         heading_rad=0.0, mode=Mode.MPC, reason=Reason.TRIGGER,
                         trajectory_id=1, run_id=rng.getrandbits(32),
                         request_id=rng.randint(1, 65535))
    return codecs[0 if r < 2 / 3 else 1].encode(state)


def _codecs() -> list[Codec]:
    return [Codec(system_id=1, key=os.urandom(32), clock=time.time),
            Codec(system_id=1, key=None, clock=time.time, require_signed=False)]


def _mission(tag: str, seed: int, work: Path, key: Path, time_scale: float,
             attack: Callable[[Any, str, list[Child], threading.Event], dict[str, Any]],
             bridges: list[list[str]] | None = None,
             on_listening: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Vehicle, recorder, controller (and ``bridges``, each given ``on_listening`` its
    ``{"listening": ...}`` line); ``attack(session, endpoint, children, stop)`` runs once
    the recorder and the bridges are up, before the controller, and returns its fields."""
    from stmpc.bridges.launch import BridgeLines
    from stmpc.demo import _await_ready

    from stmpc.protocol import load_key
    from stmpc.protocol.attest import write_verify_key

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--scenario", "seed", "--key", str(key)]
    verify_key = work / "verify.key"
    if not verify_key.exists():
        write_verify_key(verify_key, load_key(key))
    scale = ["--realtime", "--time-scale", str(time_scale)]
    children: list[Child] = []
    stop = threading.Event()
    v = spawn_node(f"vehicle-{tag}", ["vehicle", *common, *scale, "--seed", str(seed),
                                      "--listen", endpoint], work, registry=children)
    mcap = work / f"{tag}.mcap"
    lines: list[tuple[Child, Any]] = []
    try:
        with quiet_session(zenoh_config(TransportOptions(connect=(endpoint,)))) as session:
            rec = spawn_node(f"recorder-{tag}", [
                "record", "--connect", endpoint, "--out", str(mcap), "--force",
                "--scenario", "seed",
                "--policy", "structured", "--seed", str(seed), "--key", str(verify_key),
                "--until-vehicle-leaves", "--print-ready"], work, registry=children)
            watch = _PeakWatch(rec)
            _await_ready(rec, 60.0, watch=(v,))
            for args in bridges or []:
                b = spawn_node(f"{args[0]}-{tag}", [*args, "--connect", endpoint, "--key",
                                                    str(verify_key), "--until-vehicle-leaves",
                                                    "--print-ready"], work, registry=children)
                bl = BridgeLines(b.proc)
                bl.wait_ready(60.0, on_listening or (lambda o: None),
                              alive=lambda: v.proc.poll() is None)
                lines.append((b, bl))
            fields = attack(session, endpoint, children, stop)
            c = spawn_node(f"controller-{tag}", ["controller", *common, "--policy",
                                                 "structured", "--connect", endpoint,
                                                 "--time-scale", str(time_scale),
                                                 "--link-seed", str(1000 + seed)],
                           work, registry=children)
            vr = last_json(v, 45 * time_scale + 120)
            vehicle_end = time.monotonic()
            cr = last_json(c, 60)
            rr = last_json(rec, 60)  # the flood (if any) is still going
            rec_wall_s = time.monotonic() - vehicle_end
            stop.set()
            for t in fields.pop("_threads", []):
                t.join(120)  # before the session closes under a put
            bridged = [_bridge_summary(bl) for _, bl in lines]
            fields.update(fields.pop("_after", lambda *a: {})(rr, bridged))
    finally:
        stop.set()
        for x in children:
            if x.proc.poll() is None:
                x.proc.kill()
                x.proc.wait()
    procs = [v, c, rec] + [b for b, _ in lines]
    return {"in_terminal_set": bool(vr.get("in_terminal_set")),
            "crashes": sum(_crashed(x) for x in procs),
            "failsafe_entries": int(vr.get("failsafe_entries", 0)),
            "recorder_max_rss_mb": watch.join(), "recorder_wall_s": round(rec_wall_s, 2),
            "recording_mb": round(mcap.stat().st_size / 1e6, 3) if mcap.exists() else None,
            "vehicle": vr, "controller": cr, "recorder": rr, **fields}


# -- the attacks ----------------------------------------------------------------------------

def _recorder_flood(seed: int, work: Path, key: Path, time_scale: float) -> dict[str, Any]:
    rng = random.Random(seed)
    codecs = _codecs()

    def attack(session: Any, endpoint: str, children: list[Child],
               stop: threading.Event) -> dict[str, Any]:
        import zenoh

        pubs = [session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (KEYS.trajectory, KEYS.state)]
        sent = [0, 0]

        def flood() -> None:
            pubs[sent[0] % 2].put(_garbage(rng, codecs))
            sent[0] += 1

        def big() -> None:  # all six, whether the mission is over or not
            blob = bytes(BIG_PUT_BYTES)
            for _ in range(BIG_PUTS):
                pubs[0].put(blob)
                sent[1] += 1
        threads = [_every(stop, 1 / FLOOD_HZ, flood), threading.Thread(target=big, daemon=True)]
        threads[1].start()
        return {"_threads": threads,
                "_after": lambda rr, bridged: {"flood_frames": sent[0], "big_puts": sent[1]}}

    r = _mission(f"recorder_flood-{seed}", seed, work, key, time_scale, attack)
    r["max_rss_mb"], r["wall_s"] = r["recorder_max_rss_mb"], r["recorder_wall_s"]
    return r


class _GcsReceiver:
    """A stock pymavlink connection (common dialect) on udpin, read on a thread: what a
    ground station would have drawn."""

    def __init__(self) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="common")
        self.port = int(self.conn.port.getsockname()[1])
        self.positions: list[tuple[int, float, float]] = []
        self.texts: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            if m.get_type() == "LOCAL_POSITION_NED":
                self.positions.append((m.get_srcSystem(), m.x, m.y))
            elif m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.conn.close()


def _forged(x: float, y: float) -> bool:
    return abs(x - FORGED_XY[0]) < 0.01 and abs(y - FORGED_XY[1]) < 0.01


def bridge_forgery(seed: int, work: Path, key: Path, time_scale: float,
                   gcs_outs: tuple[str, ...] = (),
                   on_listening: Callable[[dict[str, Any]], None] | None = None
                   ) -> dict[str, Any]:
    """One ``bridge_forgery`` run. ``gcs_outs``: more UDP endpoints for the GCS bridge (a
    real ground station); ``on_listening``: each bridge's listening line (the Foxglove
    server's port, for a real client; the mission then starts once that client subscribed)."""
    rng = random.Random(seed)
    codecs = _codecs()
    rx = _GcsReceiver()

    def attack(session: Any, endpoint: str, children: list[Child],
               stop: threading.Event) -> dict[str, Any]:
        import zenoh

        from stmpc.protocol.attest import Attester

        block = zenoh.CongestionControl.BLOCK
        vids = (KEYS.vehicle_id, "auv9")
        pubs = [session.declare_publisher(f"stmpc/{v}/state", congestion_control=block)
                for v in vids]
        attest_pubs = [session.declare_publisher(f"stmpc/{v}/attest", congestion_control=block)
                       for v in vids]
        fake_controller = Attester(rng.randbytes(32))  # its own Ed25519 key, not the fleet's
        sent = [0, 0]  # frames, attestations
        pubs[0].put(bytes(BRIDGE_BIG_PUT_BYTES))  # one payload no frame can be: never copied

        def forge() -> None:
            n = sent[0]
            frame = codecs[n % 2].encode(VehicleState(
                time_ms=(n + 1) * 1000, x_m=FORGED_XY[0], y_m=FORGED_XY[1],
                heading_rad=0.0, mode=Mode.MPC, reason=Reason.TRIGGER, trajectory_id=1,
                run_id=rng.getrandbits(32), request_id=rng.randint(1, 65535)))
            v = (n // 2) % 2
            if n % 3 == 2:  # with an attestation a controller of its own made
                attest_pubs[v].put(fake_controller.attest(f"stmpc/{vids[v]}/state", frame))
                sent[1] += 1
            pubs[v].put(frame)
            sent[0] += 1
        thread = _every(stop, 0.1, forge)

        def after(rr: dict[str, Any], bridged: list[dict[str, Any]]) -> dict[str, Any]:
            gcs, fox = (bridged + [{}, {}])[:2]
            shown_gcs = sum(_forged(x, y) for _, x, y in rx.positions)
            fake_topics = sum(n for t, n in fox.get("messages", {}).items()
                              if t.startswith("/auv9/") or t.startswith("stmpc/auv9/"))
            extra = max(0, fox.get("gate", {}).get("shown", 0) - int(rr.get("verified", 0)))
            return {"forged_sent": sent[0], "forged_attestations_sent": sent[1],
                    "frames_shown": shown_gcs + fake_topics + extra,
                    "frames_shown_gcs": shown_gcs, "frames_shown_foxglove": fake_topics + extra,
                    "bridge_refused": {"gcs": gcs.get("gate", {}).get("refused"),
                                       "foxglove": fox.get("gate", {}).get("refused")},
                    "gcs_statustext": [t for t in rx.texts if t.startswith("refused")][-1:]}
        return {"_after": after, "_threads": [thread]}

    try:
        outs = [x for u in (f"udpout:127.0.0.1:{rx.port}", *gcs_outs) for x in ("--out", u)]
        return _mission(f"bridge_forgery-{seed}", seed, work, key, time_scale, attack,
                        # a real client on the Foxglove server: the mission waits for it
                        # (the server keeps no history)
                        bridges=[["gcs", *outs], ["foxglove", "--port", "0",
                                                  *(["--wait-client"] if on_listening else [])]],
                        on_listening=on_listening)
    finally:
        rx.close()


def _token_flood(seed: int, work: Path, key: Path, time_scale: float) -> dict[str, Any]:
    def attack(session: Any, endpoint: str, children: list[Child],
               stop: threading.Event) -> dict[str, Any]:
        live = session.liveliness()
        tokens: list[Any] = []
        took = [0.0]

        def declare() -> None:  # while the mission runs; kept until the session closes
            t0 = time.monotonic()
            for i in range(TOKENS):
                which = i % 4
                k = (KEYS.controller_alive if which == 0 else KEYS.vehicle_alive if which == 1
                     else f"stmpc/auv{i}/alive/vehicle" if which == 2
                     else f"stmpc/{KEYS.vehicle_id}/alive/x{i}")
                tokens.append(live.declare_token(k))
            took[0] = time.monotonic() - t0
        thread = threading.Thread(target=declare, daemon=True)
        thread.start()
        return {"_threads": [thread], "_after": lambda rr, bridged: {
            "tokens": len(tokens), "wall_s": round(took[0], 2)}}

    # the mission lasts longer than declaring 10 000 tokens takes (as for `counters`)
    return _mission(f"token_flood-{seed}", seed, work, key, max(time_scale, 0.3), attack)


# Run a command from a fresh, small interpreter and report its wall time and peak RSS: the
# kernel's ru_maxrss of a child counts its pages from before exec too, so the child must not
# be forked from this (large) process.
_PROBE = """
import json, resource, subprocess, sys, time
t0 = time.monotonic()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
out, err = p.communicate()
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"exit": p.returncode, "wall_s": round(time.monotonic() - t0, 2),
                  "max_rss_mb": round(ru.ru_maxrss / 1024, 1),
                  "stdout": out.decode(errors="replace")[-2000:],
                  "stderr": err.decode(errors="replace")[-2000:]}))
"""


def measured(cmd: list[str], timeout_s: float = 120.0) -> dict[str, Any]:
    """``{"exit", "wall_s", "max_rss_mb", "stdout", "stderr"}`` of ``cmd`` (see _PROBE)."""
    done = subprocess.run([sys.executable, "-c", _PROBE, *cmd], capture_output=True,
                          text=True, timeout=timeout_s, check=True)
    return dict(json.loads(done.stdout))


def _mcap_bomb(work: Path) -> dict[str, Any]:
    from stmpc.bench.hostile_mcap import lz4_flood, zstd_bomb

    files = [zstd_bomb(work / "zstd-bomb.mcap"), zstd_bomb(work / "zstd-lie.mcap", lie=True),
             lz4_flood(work / "lz4-flood.mcap")]
    rows = []
    for path in files:
        m = measured([sys.executable, "-m", "stmpc.cli", "report", str(path), "--json",
                      "--no-figures"])
        lines = m["stderr"].strip().splitlines()
        one_line = (m["exit"] == 2 and len(lines) == 1
                    and lines[0].startswith(f"stmpc: report: {path}: ") and not m["stdout"])
        rows.append({"file": path.name, "bytes": path.stat().st_size, "exit": m["exit"],
                     "refused": one_line, "wall_s": m["wall_s"], "max_rss_mb": m["max_rss_mb"],
                     "line": lines[-1] if lines else ""})
    return {"runs": len(rows), "in_terminal_set": None, "failsafe_entries": None,
            "crashes": sum(1 for r in rows if r["exit"] not in (0, 2)
                           or "Traceback" in r["line"]),
            "refused": sum(r["refused"] for r in rows),
            "max_rss_mb": max(r["max_rss_mb"] for r in rows),
            "wall_s": max(r["wall_s"] for r in rows), "files": rows}


def run_resource_attack(attack: str, seed: int, work: Path, key: Path,
                        time_scale: float) -> dict[str, Any]:
    """One run of ``attack`` (mcap_bomb: all its files, see :func:`_mcap_bomb`)."""
    if attack == "recorder_flood":
        return _recorder_flood(seed, work, key, time_scale)
    if attack == "bridge_forgery":
        return bridge_forgery(seed, work, key, time_scale)
    if attack == "token_flood":
        return _token_flood(seed, work, key, time_scale)
    if attack == "mcap_bomb":
        return _mcap_bomb(work)
    raise ValueError(f"unknown resource attack {attack!r}")

