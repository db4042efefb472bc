"""`stmpc gcs`: what a MAVLink ground station on shore sees of each vehicle.

Subscribes on Zenoh (:func:`stmpc.bridges.follow.follow`: subscribers only, nothing is ever
published on the bus) and sends standard MAVLink 2 of the stock ``common`` dialect
(pymavlink's ``dialects.v20.common``, unmodified) to UDP endpoints (default
``udpout:127.0.0.1:14550``, where QGroundControl and MAVProxy listen). Heartbeats are made
here, on the shore side: the vehicle's link carries none of them.

Per vehicle (one MAVLink system per vehicle id; its id is ``--sysid VID=N`` if given, else
the system id in the vehicle's own frames if no other vehicle has it, else the lowest free):

===============================  ===========================================================
component 1 (the vehicle)        HEARTBEAT (MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_GENERIC, 1 Hz
                                 while its token is alive or a frame came in the last 3 s;
                                 custom_mode = :data:`GCS_MODE`), LOCAL_POSITION_NED and ATTITUDE
                                 at each state, STATUSTEXT at each mode change,
                                 NAMED_VALUE_INT ``solves``, ``bytes_up``, ``bytes_down``,
                                 ``frames``, ``refused`` after each frame
component 191 (its controller)   HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID)
                                 while the controller's token is alive or it sent a
                                 trajectory in the last 3 s
===============================  ===========================================================

Frames (docs/logs.md, "Frames"): the world frame is the horizontal plane of NED, so
LOCAL_POSITION_NED is x = x_m (north), y = y_m (east), z = 0 (depth is not modelled), and
ATTITUDE's yaw is the heading wrapped to [-π, π), roll = pitch = 0. ``time_boot_ms`` is the
vehicle's clock (``time_ms``). The velocities (vx, vy, yawspeed) are the input the vehicle is
commanded behind the state, rotated to NED (:meth:`GcsView.commanded`): in MPC the plan's
input over the sample that ends at ``time_ms``, in LOCAL the local law (both need the
scenario), else 0. The state message carries no measured velocity, so these are not one.
"""

from __future__ import annotations

import math
import os
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stmpc.bus.transport import Keys, TransportOptions
from stmpc.logs.channels import TO_VEHICLE, decode_frame, direction, frame_info
from stmpc.model.kinematics import local_law, rotation
from stmpc.protocol import InputTrajectory, Mode, VehicleState, VehicleStatus, dequantize
from stmpc.bridges.verify import MAX_PAYLOAD_BYTES, FrameGate

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported: MAVLink 2

from pymavlink.dialects.v20 import common as mav

__all__ = ["CONTROLLER_COMPONENT", "DEFAULT_OUT", "GCS_MODE", "VEHICLE_COMPONENT", "GcsView",
           "run_gcs_bridge", "wrap_pi"]

DEFAULT_OUT = "udpout:127.0.0.1:14550"
VEHICLE_COMPONENT = mav.MAV_COMP_ID_AUTOPILOT1
CONTROLLER_COMPONENT = mav.MAV_COMP_ID_ONBOARD_COMPUTER
RECENT_S = 3.0

_STATUS = {Mode.WAITING: mav.MAV_STATE_STANDBY, Mode.MPC: mav.MAV_STATE_ACTIVE,
           Mode.LOCAL: mav.MAV_STATE_ACTIVE, Mode.FAILSAFE: mav.MAV_STATE_CRITICAL}

# HEARTBEAT.custom_mode: each vehicle mode as the ArduSub mode a ground station knows, chosen
# for what it means (docs/logs.md, "custom_mode"). Ground stations name a submarine's custom
# modes by ArduSub's table (pymavlink's mode_mapping_sub, which MAVProxy and QGC's ArduSub
# support use), so these are the names the operator reads.
GCS_MODE = {
    Mode.WAITING: 19,  # MANUAL: no autonomy yet, thrusters at zero until the first plan
    Mode.MPC: 4,  # GUIDED: following setpoints planned off board (the shore's trajectory)
    Mode.LOCAL: 16,  # POSHOLD: holding the target with its own feedback law (inside xi_f)
    Mode.FAILSAFE: 9,  # SURFACE: ArduSub's failsafe mode; stmpc stops the thrusters
}
_ARMED = {Mode.MPC, Mode.LOCAL}  # thrusters commanded

Out = tuple[int, int, Any]  # (system id, component id, pymavlink message)


def wrap_pi(angle: float) -> float:
    """``angle`` in [-π, π)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass
class _System:
    sysid: int
    vehicle_alive: bool = False
    controller_alive: bool = False
    vehicle_heard: float = -math.inf
    controller_heard: float = -math.inf
    mode: Mode | None = None
    plans: list[InputTrajectory] = field(default_factory=list)
    solves: set[tuple[int, int, int]] = field(default_factory=set)
    bytes_up: int = 0
    bytes_down: int = 0
    frames: int = 0
    refused: int = 0
    time_ms: int = 0


class GcsView:
    """Frames and token changes in, MAVLink ``common`` messages out (sans-IO).

    scenario : optional; with it the local law's input is the commanded velocity in LOCAL.
    sysids : fixed system ids per vehicle id.
    """

    def __init__(self, scenario: Any | None = None, sysids: dict[str, int] | None = None) -> None:
        self.scenario = scenario
        self._fixed = dict(sysids or {})
        self.systems: dict[str, _System] = {}

    def system(self, vid: str, hint: int | None = None) -> _System | None:
        """The system of ``vid``, made on first use; None once all 254 ids are taken."""
        s = self.systems.get(vid)
        if s is None:
            used = {x.sysid for x in self.systems.values()} | {
                n for v, n in self._fixed.items() if v != vid}
            sysid = self._fixed.get(vid)
            if sysid is None:
                sysid = hint if hint and 1 <= hint <= 254 and hint not in used else next(
                    (n for n in range(1, 255) if n not in used), None)
                if sysid is None:
                    return None
            s = self.systems[vid] = _System(sysid)
        return s

    def notice(self, vid: str, text: str) -> list[Out]:
        """A STATUSTEXT (warning) to the operator from ``vid``'s system, cut to MAVLink's 50
        characters (the bridge's refused counts)."""
        s = self.system(vid)
        if s is None:
            return []
        return [(s.sysid, VEHICLE_COMPONENT, mav.MAVLink_statustext_message(
            mav.MAV_SEVERITY_WARNING, text.encode()[:50], 0, 0))]

    # -- input -----------------------------------------------------------------------------

    def alive(self, vid: str, role: str, alive: bool, now: float) -> list[Out]:
        """A token came or went. Rule: a token proves nothing (anyone may declare one), so it
        never makes a system appear: only a shown frame or ``--sysid`` does."""
        if role not in ("vehicle", "controller"):
            return []
        if vid not in self.systems and vid not in self._fixed:
            return []
        s = self.system(vid)
        if s is None:
            return []
        if role == "vehicle":
            first = alive and not s.vehicle_alive
            s.vehicle_alive = alive
            return self._heartbeats(s, now) if first else []
        first = alive and not s.controller_alive
        s.controller_alive = alive
        return self._heartbeats(s, now) if first else []

    def frame(self, key: str, payload: bytes, now: float) -> list[Out]:
        parts = key.split("/")
        message = decode_frame(payload)
        info = frame_info(payload)
        if len(parts) != 3 or message is None or info is None:
            return []
        vid = parts[1]
        if isinstance(message, InputTrajectory):
            s = self.system(vid, message.target_system or None)
        else:
            s = self.system(vid, info.system_id)
        if s is None:
            return []
        s.frames += 1
        out: list[Out] = []
        if direction(key) == TO_VEHICLE:
            s.bytes_up += len(payload)
            s.controller_heard = now
            assert isinstance(message, InputTrajectory)
            if message.count:
                s.solves.add((message.trajectory_id, message.start_ms, message.run_id))
                s.plans = [p for p in s.plans[-3:] if p.start_ms < message.start_ms] + [message]
        else:
            s.bytes_down += len(payload)
            fresh = now - s.vehicle_heard > RECENT_S and not s.vehicle_alive
            s.vehicle_heard = now
            if fresh:
                out += self._heartbeats(s, now)
            if isinstance(message, VehicleState):
                s.time_ms = message.time_ms
                out += self._state(s, message)
                out += self._mode(vid, s, message.mode, message.reason.name, message.time_ms)
            elif isinstance(message, VehicleStatus):
                s.time_ms = message.time_ms
                s.refused = message.refused_frames
                out += self._mode(vid, s, message.mode, message.reason.name, message.time_ms)
        return out + self._counters(s)

    def tick(self, now: float) -> list[Out]:
        """The 1 Hz heartbeats."""
        out: list[Out] = []
        for s in self.systems.values():
            out += self._heartbeats(s, now)
        return out

    # -- pieces ----------------------------------------------------------------------------

    def _heartbeats(self, s: _System, now: float) -> list[Out]:
        out: list[Out] = []
        if s.vehicle_alive or now - s.vehicle_heard <= RECENT_S:
            mode = s.mode if s.mode is not None else Mode.WAITING
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if mode in _ARMED:
                base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED
            out.append((s.sysid, VEHICLE_COMPONENT, mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_GENERIC, base, GCS_MODE[mode],
                _STATUS[mode], 3)))
        if s.controller_alive or now - s.controller_heard <= RECENT_S:
            out.append((s.sysid, CONTROLLER_COMPONENT, mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                mav.MAV_STATE_ACTIVE, 3)))
        return out

    def commanded(self, s: _System, m: VehicleState) -> np.ndarray:
        """The body-frame input (mu, nu, omega) behind the state (see module doc): in LOCAL
        the local law at the state (with the scenario); in MPC the plan's input over the
        sample that ends at ``time_ms`` (a trigger state is sent at the end of its plan, and
        the next plan is not yet known); else 0."""
        x = np.array([m.x_m, m.y_m, m.heading_rad])
        if self.scenario is None:
            return np.zeros(3)
        if m.mode == Mode.LOCAL:
            return local_law(x, self.scenario.K, np.array(self.scenario.run.target_state))
        if m.mode == Mode.MPC:
            for p in reversed(s.plans):
                k = (m.time_ms - 1 - p.start_ms) // p.period_ms
                if p.start_ms < m.time_ms <= p.next_trigger_ms and 0 <= k < p.count:
                    return dequantize(p.codes, self.scenario.limits.box)[k]
        return np.zeros(3)

    def _state(self, s: _System, m: VehicleState) -> list[Out]:
        u = self.commanded(s, m)
        v = rotation(float(m.heading_rad)) @ u  # world (NED) velocity of the commanded input
        return [
            (s.sysid, VEHICLE_COMPONENT, mav.MAVLink_local_position_ned_message(
                m.time_ms, float(m.x_m), float(m.y_m), 0.0, float(v[0]), float(v[1]), 0.0)),
            (s.sysid, VEHICLE_COMPONENT, mav.MAVLink_attitude_message(
                m.time_ms, 0.0, 0.0, wrap_pi(float(m.heading_rad)), 0.0, 0.0, float(v[2]))),
        ]

    def _mode(self, vid: str, s: _System, mode: Mode, reason: str, t_ms: int) -> list[Out]:
        if mode == s.mode:
            return []
        before = s.mode.name if s.mode is not None else "START"
        s.mode = mode
        severity = mav.MAV_SEVERITY_WARNING if mode == Mode.FAILSAFE else mav.MAV_SEVERITY_INFO
        text = f"{vid} {before}->{mode.name} {reason} t={t_ms / 1000:g}s"[:50]
        # and a heartbeat at once: a ground station shows the new mode now, not at the tick
        beat = [o for o in self._heartbeats(s, s.vehicle_heard)  # heard: now, in frame()
                if o[1] == VEHICLE_COMPONENT]
        return [(s.sysid, VEHICLE_COMPONENT,
                 mav.MAVLink_statustext_message(severity, text.encode(), 0, 0)), *beat]

    def _counters(self, s: _System) -> list[Out]:
        return [(s.sysid, VEHICLE_COMPONENT,
                 mav.MAVLink_named_value_int_message(s.time_ms, name.encode(), value))
                for name, value in (("solves", len(s.solves)), ("bytes_up", s.bytes_up),
                                    ("bytes_down", s.bytes_down), ("frames", s.frames),
                                    ("refused", s.refused))]


class _Fanout:
    """A file-like ``write`` that sends each packed frame to every UDP endpoint."""

    def __init__(self, urls: list[str]) -> None:
        from pymavlink import mavutil

        self.links = [mavutil.mavlink_connection(u, dialect="common") for u in urls]
        self.frames = 0
        self.bytes = 0

    def write(self, buf: bytes) -> None:
        for link in self.links:
            link.write(buf)
        self.frames += 1
        self.bytes += len(buf)

    def close(self) -> None:
        for link in self.links:
            link.close()


class _Sender:
    """One pymavlink ``MAVLink`` encoder per (system, component): its own sequence numbers."""

    def __init__(self, out: _Fanout) -> None:
        self._out = out
        self._encoders: dict[tuple[int, int], Any] = {}
        self.sent: Counter[str] = Counter()

    def send(self, items: list[Out]) -> None:
        for sysid, compid, msg in items:
            enc = self._encoders.get((sysid, compid))
            if enc is None:
                enc = self._encoders[(sysid, compid)] = mav.MAVLink(
                    self._out, srcSystem=sysid, srcComponent=compid)
            enc.send(msg)
            self.sent[msg.get_type()] += 1


def run_gcs_bridge(transport: TransportOptions, keys: Keys, *, outs: list[str],
                   scenario: Any | None = None, sysids: dict[str, int] | None = None,
                   until_vehicle_leaves: bool = False, stop: threading.Event | None = None,
                   on_ready: Callable[[], None] | None = None, tick_s: float = 1.0,
                   clock: Callable[[], float] | None = None,
                   gate: FrameGate | None = None) -> dict[str, Any]:
    """Serve until stopped (or the vehicle leaves); the summary: messages sent per type, the
    systems (vehicle id -> system id), what was heard per vehicle, and what the gate let
    through (``gate``: :mod:`stmpc.bridges.verify`; None shows every frame)."""
    import time

    from stmpc.bridges.follow import follow

    now = clock or time.monotonic
    view = GcsView(scenario, sysids)
    gate = gate or FrameGate(None)
    fan = _Fanout(outs)
    sender = _Sender(fan)
    subscribed, seen = threading.Event(), threading.Event()
    stop = stop or threading.Event()

    def announce() -> None:
        subscribed.wait()
        if until_vehicle_leaves:
            while not (seen.wait(0.2) or stop.is_set()):
                pass
        if not stop.is_set() and on_ready is not None:
            on_ready()

    threading.Thread(target=announce, daemon=True, name="gcs-ready").start()
    try:
        def show(releases: list[Any]) -> bool:
            for r in releases:
                sender.send(view.frame(r.key, r.data, now()))
            return bool(releases)

        def on_frame(key: str, payload: bytes, t_ns: int) -> bool:
            return show(gate.offer(key, payload, t_ns))

        def tick(final: bool = False) -> None:
            show(gate.expired(final))
            news = gate.news()  # at most one line a tick: a flood cannot flood the GCS
            if news is not None:
                sender.send(view.notice(keys.vehicle_id, news))
            sender.send(view.tick(now()))

        interrupted = follow(
            transport, keys, on_frame,
            on_alive=lambda v, r, a: sender.send(view.alive(v, r, a, now())),
            stop=stop, until_vehicle_leaves=until_vehicle_leaves, subscribed=subscribed,
            vehicle_seen=seen, tick=tick, tick_s=tick_s, max_bytes=MAX_PAYLOAD_BYTES,
            on_oversize=lambda key: gate.refuse("too_long"), pending=gate.pending)
        # the end: what still waits is decided, and one last heartbeat round (tokens gone,
        # frames recent), so a GCS that was late still sees the vehicle before it times out
        tick(final=True)
    finally:
        fan.close()
    return {
        "outs": outs,
        "systems": {vid: s.sysid for vid, s in view.systems.items()},
        "sent": dict(sender.sent),
        "udp_frames": fan.frames,
        "udp_bytes": fan.bytes,
        "heard": {vid: {"frames": s.frames, "bytes_up": s.bytes_up, "bytes_down": s.bytes_down,
                        "solves": len(s.solves)} for vid, s in view.systems.items()},
        "gate": gate.summary(),
        "interrupted": interrupted,
    }
