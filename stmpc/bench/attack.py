"""`stmpc bench attack`: attacks against the real processes, measured.

Each run starts the vehicle, the recorder (with the key: it verifies) and the controller as
real processes over Zenoh on loopback, in scaled real time (as ``stmpc demo --realtime
--time-scale S`` does), and the attacker as a fourth Zenoh session in this process, connected
to the vehicle's endpoint. One JSON object:
``{"attacks": {NAME: {"runs", "in_terminal_set", "crashes", "failsafe_entries"}}}``:
runs, runs whose vehicle ended in xi_f, processes that died (a non-zero exit or a Python
traceback on stderr, of any of the three), and failsafe entries summed over the runs.

The attacks (rates in frames per simulated second, so they scale with the clock):

* ``noise``: a keyless peer publishes garbage at 10/s on the trajectory key and on the state
  key (random bytes, CRC-valid frames signed with a wrong key, unsigned frames).
* ``replay_takeover``: frames recorded from another run signed with the same key, played back
  as answers to each state, by a peer that declares ``alive/controller`` itself before the
  vehicle starts; the genuine controller comes up 0.5 s (wall) later.
* ``loss_noise``: ``--loss 0.5`` on both nodes' senders, and noise at 1/s.
* ``overflow_states``: an insider (it holds the key) sends signed states with
  time_ms = 2**32 - 1, lead_ms = 65535, x = 3e38 (the controller used to die on them).
* ``counters``: an insider re-sends the genuine answers, re-signed, until the vehicle has
  ignored more than 65 535 of them (uint16 status counters used to overflow at END).
* ``frozen_peer``: the vehicle is stopped (SIGSTOP) for ``freeze_s`` wall seconds mid-run.
* ``recorder_injection``: a keyless peer publishes forged trajectories (wrong key, unsigned).
* ``recorder_flood``, ``mcap_bomb``, ``bridge_forgery``, ``token_flood``: floods, hostile
  files, forged frames to the bridges, tokens (:mod:`stmpc.bench.attack_resources`).
* ``insider_future_trajectory``: a holder of the key that signs trajectories sends one, on the
  controller's stream, stamped ten years ahead and naming a wrong run.
* ``insider_future_state``: a fleet-key holder does the same on the vehicle's state stream.
* ``insider_direct``: an insider with the vehicle's keys, connected to the vehicle only, with
  its own controller token, answers states on a second stream id, and once on the
  controller's own; ``divergence_flagged``: runs whose `stmpc report` flags the divergence;
  ``audit_missing``: runs whose recording lacks the vehicle's END audit (report: UNCHECKED).

The recorder gets the verify key only (``stmpc keygen --verify-key``): it holds nothing that
signs.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from dataclasses import dataclass, replace
from typing import Any

from stmpc.bus.transport import (
    CONTROLLER_SYSID,
    Keys,
    TransportOptions,
    close_quietly,
    quiet_session,
    zenoh_config,
)
from stmpc.protocol import (
    Codec,
    InputTrajectory,
    Mode,
    Reason,
    TrajectoryFlags,
    VehicleState,
    derive_key,
    generate_key,
    load_key,
)
from stmpc.protocol.attest import write_verify_key
from stmpc.protocol.keys import DOWNLINK, UPLINK
from stmpc.bench.attack_resources import RESOURCE_ATTACKS, run_resource_attack
from stmpc.demo import Child, _await_ready, free_port, last_json, spawn_node

__all__ = ["ATTACKS", "run_attack_bench"]

KEYS = Keys()


class Attacker:
    """The fourth session: publishes on the vehicle's keys, hears what goes by."""

    def __init__(self, session: Any, fleet_key: bytes, seed: int) -> None:
        import zenoh

        self.session = session
        self.rng = random.Random(seed)
        # for the insider attacks: the keys that sign trajectories and states
        self.vehicle_key = derive_key(fleet_key, KEYS.vehicle_id, DOWNLINK)
        self.state_key = derive_key(fleet_key, KEYS.vehicle_id, UPLINK)
        self.wrong = Codec(system_id=CONTROLLER_SYSID, key=os.urandom(32), clock=time.time)
        self.unsigned = Codec(system_id=CONTROLLER_SYSID, key=None, clock=time.time,
                              require_signed=False)
        block = zenoh.CongestionControl.BLOCK
        self.pub = {k: session.declare_publisher(k, congestion_control=block)
                    for k in (KEYS.trajectory, KEYS.state)}
        self.heard: list[tuple[str, bytes]] = []
        self.states: list[VehicleState] = []
        self.trajectories: list[bytes] = []
        self.on_state: Callable[[VehicleState], None] | None = None
        self.on_trajectory: Callable[[bytes], None] | None = None
        self.sent = 0
        self.extra_sessions: list[Any] = []  # an insider's own sessions, closed at the end
        self.keep: list[Any] = []  # what must live as long as they do (a dropped token goes)
        session.declare_subscriber(f"stmpc/{KEYS.vehicle_id}/*", self._heard)

    def _heard(self, sample: Any) -> None:
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        try:
            msg = Codec(system_id=200, key=None, clock=time.time,
                        require_signed=False).decode(data)
        except Exception:  # noqa: BLE001 - our own garbage, or anything else
            return
        if key == KEYS.trajectory and isinstance(msg, InputTrajectory):
            self.trajectories.append(data)
            if self.on_trajectory is not None:
                self.on_trajectory(data)
        elif key == KEYS.state and isinstance(msg, VehicleState):
            self.states.append(msg)
            if self.on_state is not None:
                self.on_state(msg)

    def put(self, key: str, frame: bytes) -> None:
        self.pub[key].put(frame)
        self.sent += 1

    def garbage(self) -> bytes:
        """Random bytes, or a CRC-valid trajectory signed with a wrong key, or unsigned."""
        r = self.rng.random()
        if r < 1 / 3:
            return bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(1, 280)))
        start = self.rng.randint(0, 45) * 1000
        traj = InputTrajectory(trajectory_id=self.rng.randint(1, 65535), start_ms=start,
                               period_ms=1000, next_trigger_ms=start + 3000,
                               flags=TrajectoryFlags.NONE, event_threshold_cm=0,
                               codes=(127, 0, 0) * 3, target_system=1,
                               run_id=self.rng.getrandbits(32),
                               request_id=self.rng.randint(1, 65535))
        return (self.wrong if r < 2 / 3 else self.unsigned).encode(traj)


def _every(stop: threading.Event, interval_s: float, act: Callable[[], None]) -> threading.Thread:
    def loop() -> None:
        while not stop.wait(interval_s):
            try:
                act()
            except Exception as exc:
                if not stop.is_set():
                    raise RuntimeError(f"attacker failed: {exc!r}") from exc
                return
    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def _crashed(child: Child) -> bool:
    return child.proc.returncode != 0 or "Traceback" in child.stderr()




def _one_run(attack: str, seed: int, work: Path, key: Path, time_scale: float,
             donor: list[bytes], freeze_s: float, counters_frames: int) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fleet_key = load_key(str(key))
    verify_key = work / "verify.key"
    if not verify_key.exists():
        write_verify_key(verify_key, fleet_key)
    common = ["--scenario", "seed", "--key", str(key)]
    loss = ["--loss", "0.5"] if attack == "loss_noise" else []
    scale = ["--realtime", "--time-scale", str(time_scale)]
    children: list[Child] = []
    stop = threading.Event()
    tag = f"{attack}-{seed}"
    v = spawn_node(f"vehicle-{tag}", ["vehicle", *common, *loss, *scale, "--seed", str(seed),
                                      "--listen", endpoint], work, registry=children)
    conf = zenoh_config(TransportOptions(connect=(endpoint,)))
    with quiet_session(conf) as session:
        atk = Attacker(session, fleet_key, seed)
        token = None
        takeover = attack == "replay_takeover"
        if takeover:  # the stranger's token is there before anyone else
            token = session.liveliness().declare_token(KEYS.controller_alive)
        rec = spawn_node(f"recorder-{tag}", [
            "record", "--connect", endpoint, "--out", str(work / f"{tag}.mcap"),
            "--scenario", "seed", "--policy", "structured", "--seed", str(seed), "--key",
            str(verify_key), "--until-vehicle-leaves", "--print-ready"], work, registry=children)
        if not takeover:
            _await_ready(rec, 60.0, watch=(v,))  # recording before anyone answers the vehicle
        if takeover:
            replays = iter(donor * 4)

            def answer_with_recording(state: VehicleState) -> None:
                frame = next(replays, None)
                if frame is not None:
                    atk.put(KEYS.trajectory, frame)
            atk.on_state = answer_with_recording
            time.sleep(0.5)  # the takeover: the genuine controller comes later
        c = spawn_node(f"controller-{tag}", ["controller", *common, *loss, "--policy",
                                             "structured", "--connect", endpoint,
                                             "--time-scale", str(time_scale), "--link-seed",
                                             str(1000 + seed)], work, registry=children)
        if takeover:
            _await_ready(rec, 60.0, watch=(v,))
        per_sim_s = time_scale  # wall seconds per simulated second
        if attack in ("noise", "loss_noise"):
            rate = 10.0 if attack == "noise" else 1.0
            _every(stop, per_sim_s / rate, lambda: atk.put(KEYS.trajectory, atk.garbage()))
            _every(stop, per_sim_s / rate, lambda: atk.put(KEYS.state, atk.garbage()))
        elif attack == "recorder_injection":
            _every(stop, per_sim_s / 2, lambda: atk.put(KEYS.trajectory, atk.garbage()))
        elif attack == "overflow_states":
            insider = Codec(system_id=1, key=atk.state_key, link_id=7, clock=time.time)
            bad = [VehicleState(2**32 - 1, 0.0, 0.0, 0.0, Mode.MPC, Reason.TRIGGER, 1,
                                run_id=1, request_id=1),
                   VehicleState(1000, 3e38, -3e38, 1e30, Mode.MPC, Reason.TRIGGER, 1,
                                run_id=1, request_id=2),
                   VehicleState(2000, 0.0, 0.0, 0.0, Mode.MPC, Reason.TRIGGER, 1,
                                run_id=1, request_id=3, lead_ms=65535)]
            cycle = iter(bad * 1000)
            _every(stop, per_sim_s / 2, lambda: atk.put(KEYS.state, insider.encode(next(cycle))))
        elif attack == "counters":
            # on the controller's own stream (the vehicle pins it): each copy is ignored
            insider = Codec(system_id=CONTROLLER_SYSID, key=atk.vehicle_key, clock=time.time)
            flood = threading.Event()
            atk.on_trajectory = lambda data: flood.set()

            def flood_copies() -> None:
                if not flood.wait(60):
                    return
                msg = Codec(system_id=200, key=None, clock=time.time,
                            require_signed=False).decode(atk.trajectories[0])
                for _ in range(counters_frames):
                    if stop.is_set():
                        return
                    atk.put(KEYS.trajectory, insider.encode(msg))
            threading.Thread(target=flood_copies, daemon=True).start()
        elif attack == "frozen_peer":
            heard = threading.Event()
            atk.on_trajectory = lambda data: heard.set()

            def freeze() -> None:
                if heard.wait(60) and not stop.wait(5 * per_sim_s):
                    os.kill(v.proc.pid, signal.SIGSTOP)
                    try:
                        stop.wait(freeze_s)
                    finally:
                        os.kill(v.proc.pid, signal.SIGCONT)
            threading.Thread(target=freeze, daemon=True).start()
        setup = INSIDERS.get(attack)
        if setup is not None:
            setup(atk, stop, endpoint, fleet_key)
        timeout = 45 * time_scale + freeze_s + 120
        vr = last_json(v, timeout)
        stop.set()
        if token is not None:
            token.undeclare()
        for extra in atk.extra_sessions:
            close_quietly(extra)
        cr = last_json(c, 60)
        rr = last_json(rec, 60)
    crashes = sum(_crashed(x) for x in (v, c, rec))
    for x in children:
        if x.proc.poll() is None:
            x.proc.kill()
    out = {"in_terminal_set": bool(vr.get("in_terminal_set")), "crashes": crashes,
           "failsafe_entries": int(vr.get("failsafe_entries", 0)),
           "vehicle": vr, "controller": cr, "recorder": rr}
    if attack == "insider_direct":
        out["divergence_flagged"], out["audit_missing"] = _audit_flags(work / f"{tag}.mcap")
    return out


# -- insiders: they hold keys (the fleet key, or the key of one role) ------------------------

TEN_YEARS_S = 10 * 365.25 * 86400


def _first(event: threading.Event, stop: threading.Event, act: Callable[[], None]) -> None:
    """Run ``act`` once, in a thread, when ``event`` is set (unless the run ends first)."""
    def wait() -> None:
        while not event.wait(0.2):
            if stop.is_set():
                return
        act()
    threading.Thread(target=wait, daemon=True).start()


def _future_trajectory(atk: Attacker, stop: threading.Event, endpoint: str,
                       fleet_key: bytes) -> None:
    """A holder of the key that signs trajectories sends ONE trajectory on the controller's
    stream, stamped ten years ahead, naming a wrong run (a copy of a genuine one)."""
    heard = threading.Event()
    atk.on_trajectory = lambda data: heard.set()
    future = Codec(system_id=CONTROLLER_SYSID, key=_insider_key(fleet_key, "trajectory"),
                   clock=lambda: time.time() + TEN_YEARS_S)

    def send() -> None:
        genuine = _plain(atk.trajectories[0])
        atk.put(KEYS.trajectory, future.encode(replace(genuine, run_id=genuine.run_id ^ 1)))
    _first(heard, stop, send)


def _future_state(atk: Attacker, stop: threading.Event, endpoint: str,
                  fleet_key: bytes) -> None:
    """A fleet-key holder sends ONE state on the vehicle's stream, stamped ten years ahead,
    naming a wrong run (a copy of a genuine state)."""
    heard = threading.Event()
    atk.on_trajectory = lambda data: heard.set()
    future = Codec(system_id=1, key=_insider_key(fleet_key, "state"),
                   clock=lambda: time.time() + TEN_YEARS_S)

    def send() -> None:
        genuine = atk.states[-1]
        atk.put(KEYS.state, future.encode(replace(genuine, run_id=genuine.run_id ^ 1,
                                                  request_id=genuine.request_id + 1)))
    _first(heard, stop, send)


def _direct(atk: Attacker, stop: threading.Event, endpoint: str, fleet_key: bytes) -> None:
    """An insider with the vehicle's keys, in a session connected to the vehicle only (no
    listener, no gossip: the recorder and the controller never hear it), with its own
    controller token. Once the genuine controller's first plan is in, it answers every state
    it hears with a plan of its own (hold still) on a second stream id (link 5), and answers
    one of them on the controller's own stream id as well."""
    import zenoh

    conf = zenoh_config(TransportOptions(connect=(endpoint,)))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/gossip/enabled", "false")
    session = zenoh.open(conf)
    atk.extra_sessions.append(session)
    pub = session.declare_publisher(KEYS.trajectory,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    key = _insider_key(fleet_key, "trajectory")
    second = Codec(system_id=CONTROLLER_SYSID, key=key, link_id=5, clock=time.time)
    same = Codec(system_id=CONTROLLER_SYSID, key=key, clock=time.time)
    engaged = threading.Event()
    sent_on_same = [0]
    reader = Codec(system_id=200, key=None, clock=time.time, require_signed=False)

    def on_state(sample: Any) -> None:
        try:
            state = reader.decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - not a state it can use
            return
        if not isinstance(state, VehicleState) or not engaged.is_set() or stop.is_set():
            return
        period = 1000
        start = -(-(state.time_ms + state.lead_ms) // period) * period
        plan = InputTrajectory(trajectory_id=60000 + state.request_id % 5000, start_ms=start,
                               period_ms=period, next_trigger_ms=start + 3 * period,
                               flags=TrajectoryFlags.NONE, event_threshold_cm=0,
                               codes=(0, 0, 0) * 3, target_system=1, run_id=state.run_id,
                               request_id=state.request_id)
        pub.put(second.encode(plan))
        atk.sent += 1
        if sent_on_same[0] < 1 and state.reason == Reason.TRIGGER:
            sent_on_same[0] += 1
            pub.put(same.encode(plan))
            atk.sent += 1

    session.declare_subscriber(KEYS.state, on_state)

    def engage(data: bytes) -> None:
        if not engaged.is_set():  # its own token, kept (a dropped token is undeclared)
            atk.keep.append(session.liveliness().declare_token(KEYS.controller_alive))
            engaged.set()
    atk.on_trajectory = engage


INSIDERS: dict[str, Callable[[Attacker, threading.Event, str, bytes], None]] = {
    "insider_future_trajectory": _future_trajectory,
    "insider_future_state": _future_state,
    "insider_direct": _direct,
}


def _insider_key(fleet_key: bytes, signs: str) -> bytes:
    """The key an insider holding ``fleet_key`` signs ``signs`` ("state"/"trajectory") with."""
    return derive_key(fleet_key, KEYS.vehicle_id, UPLINK if signs == "state" else DOWNLINK)


def _plain(frame: bytes) -> Any:
    return Codec(system_id=200, key=None, clock=time.time, require_signed=False).decode(frame)


def _audit_flags(mcap: Path) -> tuple[bool, bool]:
    """What `stmpc report` says of the run's recording: (divergent: the vehicle accepted, or
    was sent, what the recorder did not see; unchecked: the vehicle's END audit is missing)."""
    from stmpc.logs.report import report_recording

    try:
        audit = report_recording(mcap, figures=False).get("audit") or {}
    except Exception:  # noqa: BLE001 - no recording, no flag
        return False, True
    return bool(audit.get("divergent")), bool(audit.get("unchecked"))


def _donor(work: Path, key: Path, time_scale: float) -> list[bytes]:
    """Trajectory frames of a genuine run (another run, the same key), as an eavesdropper
    would have recorded them."""
    out = _one_run("donor", 99, work, key, time_scale, [], 0.0, 0)
    _ = out
    from stmpc.logs.reader import read_recording

    rec = read_recording(work / "donor-99.mcap")
    return [f.data for f in rec.frames_on("trajectory")]


@dataclass(frozen=True)
class Bench:
    """What every attack's run gets: a work directory, the fleet key file, the clock scale
    (wall s per simulated s), and the options of particular attacks."""

    work: Path
    key: Path
    time_scale: float
    donor: tuple[bytes, ...] = ()
    freeze_s: float = 20.0
    counters_frames: int = 66000


def _mission(name: str, scale_at_least: float = 0.0) -> Callable[[Bench, int], dict[str, Any]]:
    """An attack run by :func:`_one_run`: vehicle, recorder, controller and the attacker."""
    def run(b: Bench, seed: int) -> dict[str, Any]:
        return _one_run(name, seed, b.work, b.key, max(b.time_scale, scale_at_least),
                        list(b.donor), b.freeze_s, b.counters_frames)
    return run


# Rule: an attack is a name and a function (bench, seed) -> one run's result, which holds
# "in_terminal_set" (bool), "crashes" and "failsafe_entries" (ints) and any fields of its own:
# summed over the seeds (a bool counts the runs where it held), except those named "max_*" or
# "wall_s", whose largest value is kept.
ATTACKS: dict[str, Callable[[Bench, int], dict[str, Any]]] = {
    "noise": _mission("noise"),
    "replay_takeover": _mission("replay_takeover"),
    "loss_noise": _mission("loss_noise"),
    "overflow_states": _mission("overflow_states"),
    "counters": _mission("counters", scale_at_least=0.3),
    "frozen_peer": _mission("frozen_peer"),
    "recorder_injection": _mission("recorder_injection"),
    "insider_future_trajectory": _mission("insider_future_trajectory"),
    "insider_future_state": _mission("insider_future_state"),
    "insider_direct": _mission("insider_direct"),
    # stmpc.bench.attack_resources: their rows are made by _resource_row (mcap_bomb: one run)
    **{name: (lambda b, seed, name=name: run_resource_attack(name, seed, b.work, b.key,
                                                              b.time_scale))
       for name in RESOURCE_ATTACKS},
}
_OWN_FIELDS = ("vehicle", "controller", "recorder")  # per-run detail, not aggregated


def _add(row: dict[str, Any], run: dict[str, Any]) -> None:
    for name, value in run.items():
        if name in _OWN_FIELDS or not isinstance(value, (bool, int, float)):
            continue
        if name.startswith("max_") or name == "wall_s":
            row[name] = max(row.get(name, value), value)
        else:
            row[name] = row.get(name, 0) + (int(value) if isinstance(value, bool) else value)


def _resource_row(attack: str, seeds: int, work: Path, key: Path, time_scale: float,
                  progress: Callable[[str], None] | None) -> dict[str, Any]:
    """A resource attack's row: the usual four summed over the seeds (mcap_bomb: one run per
    hostile file, no vehicle), with max_rss_mb and wall_s the worst and frames_shown summed."""
    if attack == "mcap_bomb":
        return run_resource_attack(attack, 0, work, key, time_scale)
    row: dict[str, Any] = {"runs": 0, "in_terminal_set": 0, "crashes": 0,
                           "failsafe_entries": 0}
    for seed in range(seeds):
        r = run_resource_attack(attack, seed, work, key, time_scale)
        row["runs"] += 1
        row["in_terminal_set"] += int(r["in_terminal_set"])
        row["crashes"] += r["crashes"]
        row["failsafe_entries"] += r["failsafe_entries"]
        for k in ("max_rss_mb", "wall_s", "recording_mb"):
            if k in r:
                row[k] = max(row.get(k, 0.0), r[k])
        if "frames_shown" in r:
            row["frames_shown"] = row.get("frames_shown", 0) + r["frames_shown"]
            for k in ("forged_sent", "forged_attestations_sent"):
                row[k] = row.get(k, 0) + r[k]
        if progress is not None:
            progress(f"{attack} seed {seed}: {r['in_terminal_set']}")
    return row


def run_attack_bench(seeds: int = 3, time_scale: float = 0.1,
                     attacks: tuple[str, ...] = tuple(ATTACKS),
                     freeze_s: float = 20.0, counters_frames: int = 66000,
                     progress: Callable[[str], None] | None = None,
                     details: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="stmpc-attack-"))
    try:
        key = work / "fleet.key"
        generate_key(str(key))
        donor = _donor(work, key, time_scale) if "replay_takeover" in attacks else []
        bench = Bench(work, key, time_scale, tuple(donor), freeze_s, counters_frames)
        result: dict[str, Any] = {"attacks": {}}
        for attack in attacks:
            if attack in RESOURCE_ATTACKS:  # stmpc.bench.attack_resources: its own fields
                result["attacks"][attack] = _resource_row(attack, seeds, work, key,
                                                          time_scale, progress)
                continue
            row: dict[str, Any] = {"runs": 0, "in_terminal_set": 0, "crashes": 0,
                                   "failsafe_entries": 0}
            for seed in range(seeds):
                r = ATTACKS[attack](bench, seed)
                row["runs"] += 1
                _add(row, r)
                if details is not None:
                    details.append({"attack": attack, "seed": seed, **{
                        k: r[k] for k in ("in_terminal_set", "crashes", "failsafe_entries")},
                        "vehicle_refused": r.get("vehicle", {}).get("refused"),
                        "vehicle_ignored": r.get("vehicle", {}).get("ignored"),
                        "controller_refused": r.get("controller", {}).get("refused"),
                        "recorder_refused": r.get("recorder", {}).get("refused")})
                if progress is not None:
                    progress(f"{attack} seed {seed}: {r['in_terminal_set']}")
            result["attacks"][attack] = row
        return result
    finally:
        shutil.rmtree(work, ignore_errors=True)
