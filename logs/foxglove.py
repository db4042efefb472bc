"""What Foxglove draws: raw stmpc frames in, Foxglove well-known messages out (sans-IO).

:class:`FoxgloveView` turns the frames of the bus, in the order they are heard, into messages
of Foxglove's well-known schemas, built with the Foxglove SDK's own message classes and
encoded by its encoder (``foxglove-sdk``; ``encode()`` gives the protobuf bytes and
``get_schema()`` the schema record), so Foxglove accepts them by construction:

==================  ==================  =====================================================
topic               schema              content
==================  ==================  =====================================================
``/<vid>/pose``     foxglove.PoseInFrame  each state the vehicle sends, frame ``world``
``/<vid>/plan``     foxglove.PosesInFrame the committed plan of each solve, rolled out from
                                          the state it answers (see :meth:`_plan`)
``/<vid>/scene``    foxglove.SceneUpdate  ξ_f (ellipse), the target, one marker per trigger,
                                          the vehicle (an arrow in frame ``<vid>``)
``/tf``             foxglove.FrameTransform ``enu`` -> ``world`` (fixed) and ``world`` ->
                                          ``<vid>`` at each state
``/log``            foxglove.Log          one line per mode transition
==================  ==================  =====================================================

Frames (docs/logs.md, "Frames"): ``world`` is the scenario's plane, x north, y east, heading =
yaw clockwise from north seen from above (the NED horizontal plane; eq. 6 is Fossen's 3-DOF
kinematics in it), z down (0: depth is not modelled). Foxglove's 3D panel draws z up, so a
fixed transform ``enu`` -> ``world`` (180° about (1, 1, 0)/√2) lets the panel show the plane
as a map (north up, east right) with ``enu`` as its display frame.

Times: a view message's log time and header stamp are on the vehicle's clock, placed on the
wall clock at the run's start: ``anchor + time_ms``, with ``anchor`` = the log time of the
vehicle's first frame minus its ``time_ms``. In lockstep a run lasts milliseconds of wall
clock; on the vehicle's clock playback shows it at the pace the vehicle lived it.

Rule: the view is derived from the raw frames (the record), like the JSON mirror: a tool that
rewrites a recording may regenerate it, and bandwidth never counts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    Duration,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from stmpc.logs.channels import MIRROR_SCHEMAS, MIRROR_SUFFIX, decode_frame, mirror_json
from stmpc.model.kinematics import rollout, step_exact
from stmpc.protocol import InputTrajectory, Mode, VehicleState, VehicleStatus, dequantize

__all__ = [
    "ENU_FRAME",
    "LOG_TOPIC",
    "TF_TOPIC",
    "WORLD_FRAME",
    "FoxgloveView",
    "ViewMessage",
    "heading_quaternion",
    "view_channels",
]

WORLD_FRAME = "world"
ENU_FRAME = "enu"
TF_TOPIC = "/tf"
LOG_TOPIC = "/log"
_NED_TO_ENU = Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)


@dataclass(frozen=True)
class ViewMessage:
    """One message for a Foxglove sink: an MCAP file or a live WebSocket server.

    schema : (name, encoding, data) of the channel's schema record.
    """

    topic: str
    message_encoding: str
    schema: tuple[str, str, bytes]
    data: bytes
    log_time_ns: int


def heading_quaternion(heading_rad: float) -> Quaternion:
    """Rotation about the frame's z axis by ``heading_rad`` (yaw, in the world frame)."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(heading_rad / 2), w=math.cos(heading_rad / 2))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(x: float, y: float, heading: float) -> Pose:
    return Pose(position=Vector3(x=float(x), y=float(y), z=0.0),
                orientation=heading_quaternion(float(heading)))


def _schema_of(message: Any) -> tuple[str, str, bytes]:
    s = type(message).get_schema()
    return (s.name, s.encoding, bytes(s.data))


def view_channels(vehicle_id: str, *, mirrors: bool = True
                  ) -> list[tuple[str, str, tuple[str, str, bytes]]]:
    """(topic, message encoding, schema) of every channel one vehicle's frames can give, so a
    live server can advertise them before the first frame (it has no latching: a message
    logged before a client subscribed is not sent to it)."""
    def sdk(cls: Any) -> tuple[str, str, bytes]:
        s = cls.get_schema()
        return (s.name, s.encoding, bytes(s.data))

    out = [(f"/{vehicle_id}/pose", "protobuf", sdk(PoseInFrame)),
           (f"/{vehicle_id}/plan", "protobuf", sdk(PosesInFrame)),
           (f"/{vehicle_id}/scene", "protobuf", sdk(SceneUpdate)),
           (TF_TOPIC, "protobuf", sdk(FrameTransform)),
           (LOG_TOPIC, "protobuf", sdk(Log))]
    if mirrors:
        for suffix, kind in (("state", VehicleState), ("trajectory", InputTrajectory),
                             ("status", VehicleStatus)):
            name, data = MIRROR_SCHEMAS[kind]
            out.append((f"stmpc/{vehicle_id}/{suffix}{MIRROR_SUFFIX}", "json",
                        (name, "jsonschema", data)))
    return out


def _vehicle_id(key: str) -> str | None:
    parts = key.split("/")
    return parts[1] if len(parts) == 3 and parts[0] == "stmpc" else None


@dataclass
class _Vehicle:
    anchor_ns: int
    states: list[VehicleState] = field(default_factory=list)
    plan: tuple[int, int, np.ndarray] | None = None  # (start_ms, period_ms, inputs) in force
    rollouts: list[np.ndarray] = field(default_factory=list)  # each plan drawn, as states
    seen: set[tuple[int, int, int]] = field(default_factory=set)
    held: list[InputTrajectory] = field(default_factory=list)  # answers heard before their state
    mode: Mode | None = None
    triggers: int = 0
    scene_sent: bool = False


class FoxgloveView:
    """Frames in (:meth:`feed`), :class:`ViewMessage` out. Not thread-safe: one caller at a
    time (the MCAP writer calls it under its lock, the bridge from one queue).

    scenario : model.scenario.Scenario or None. With it the plan is rolled out (the input box
        dequantizes the codes) and ξ_f and the target are drawn; without it only poses,
        transforms, trigger markers and log lines are written.
    mirrors : also emit the JSON mirror of each frame (the live bridge; the MCAP writer writes
        its mirrors itself).
    repeat_static : send the fixed scene (ξ_f, target, vehicle) and ``enu`` -> ``world`` again
        with every state, not only once: a live server keeps no history, and a client that
        joins late would otherwise never get them (the bridge sets it; a recording does not
        need it).
    """

    def __init__(self, scenario: Any | None = None, *, mirrors: bool = False,
                 repeat_static: bool = False) -> None:
        self.scenario = scenario
        self._mirrors = mirrors
        self._repeat = repeat_static
        self._box = scenario.limits.box if scenario is not None else None
        self._vehicles: dict[str, _Vehicle] = {}
        self._enu_sent = False

    def rollouts(self, vehicle_id: str) -> list[np.ndarray]:
        """The plans drawn so far for one vehicle, as arrays of states (x, y, heading)."""
        v = self._vehicles.get(vehicle_id)
        return list(v.rollouts) if v is not None else []

    # -- input -----------------------------------------------------------------------------

    def feed(self, key: str, frame: bytes, log_time_ns: int) -> list[ViewMessage]:
        """The messages one raw frame on ``key`` gives (none for a frame that does not decode)."""
        out: list[ViewMessage] = []
        if self._mirrors:
            mirror = mirror_json(frame, self._box)
            if mirror is not None:
                kind, text = mirror
                name, data = MIRROR_SCHEMAS[kind]
                out.append(ViewMessage(key + MIRROR_SUFFIX, "json", (name, "jsonschema", data),
                                       text, log_time_ns))
        vid = _vehicle_id(key)
        message = decode_frame(frame)
        if vid is None or message is None:
            return out
        t_ms = message.start_ms if isinstance(message, InputTrajectory) else message.time_ms
        v = self._vehicles.get(vid)
        if v is None:
            v = self._vehicles[vid] = _Vehicle(anchor_ns=log_time_ns - t_ms * 1_000_000)
        if not v.scene_sent or (self._repeat and isinstance(message, VehicleState)):
            out += self._static_scene(vid, v, t_ms)
        if isinstance(message, VehicleState):
            out += self._state(vid, v, message)
        elif isinstance(message, VehicleStatus):
            out += self._mode(vid, v, message.mode, message.reason.name, message.time_ms)
        else:
            out += self._trajectory(vid, v, message)
        return out

    # -- pieces ----------------------------------------------------------------------------

    def _msg(self, topic: str, message: Any, t_ns: int) -> ViewMessage:
        return ViewMessage(topic, "protobuf", _schema_of(message), message.encode(), t_ns)

    def _t(self, v: _Vehicle, t_ms: int) -> int:
        return v.anchor_ns + t_ms * 1_000_000

    def _static_scene(self, vid: str, v: _Vehicle, t_ms: int) -> list[ViewMessage]:
        v.scene_sent = True
        t = self._t(v, t_ms)
        out: list[ViewMessage] = []
        if not self._enu_sent or self._repeat:
            self._enu_sent = True
            out.append(self._msg(TF_TOPIC, FrameTransform(
                timestamp=_stamp(t), parent_frame_id=ENU_FRAME, child_frame_id=WORLD_FRAME,
                translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=_NED_TO_ENU), t))
        entities = [SceneEntity(
            timestamp=_stamp(t), frame_id=vid, id=f"{vid}/vehicle", lifetime=Duration(0, 0),
            frame_locked=True,
            arrows=[ArrowPrimitive(pose=_pose(0, 0, 0), shaft_length=1.2, shaft_diameter=0.25,
                                   head_length=0.6, head_diameter=0.6,
                                   color=Color(r=1.0, g=0.55, b=0.0, a=1.0))])]
        s = self.scenario
        if s is not None:
            tx, ty, th = (float(c) for c in s.run.target_state)
            # xi_f at the target heading: e^T P e <= rho_f is an ellipse in (x, y)
            a = math.sqrt(s.rho_f / float(s.P[0, 0]))
            b = math.sqrt(s.rho_f / float(s.P[1, 1]))
            ring = [Point3(x=tx + a * math.cos(k * math.pi / 36), y=ty + b * math.sin(k * math.pi / 36),
                           z=0.0) for k in range(72)]
            entities.append(SceneEntity(
                timestamp=_stamp(t), frame_id=WORLD_FRAME, id=f"{vid}/xi_f",
                lifetime=Duration(0, 0),
                lines=[LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_pose(0, 0, 0),
                                     thickness=0.15, scale_invariant=False, points=ring,
                                     color=Color(r=0.2, g=0.6, b=1.0, a=1.0))],
                texts=[TextPrimitive(pose=_pose(tx, ty + b, 0), billboard=True, font_size=14,
                                     scale_invariant=True, color=Color(r=0.2, g=0.6, b=1.0, a=1.0),
                                     text="ξ_f")]))
            entities.append(SceneEntity(
                timestamp=_stamp(t), frame_id=WORLD_FRAME, id=f"{vid}/target",
                lifetime=Duration(0, 0),
                spheres=[SpherePrimitive(pose=_pose(tx, ty, th), size=Vector3(x=0.8, y=0.8, z=0.8),
                                         color=Color(r=0.1, g=0.8, b=0.2, a=1.0))],
                texts=[TextPrimitive(pose=_pose(tx, ty, th), billboard=True, font_size=14,
                                     scale_invariant=True, color=Color(r=0.1, g=0.8, b=0.2, a=1.0),
                                     text="target")]))
        out.append(self._msg(f"/{vid}/scene", SceneUpdate(entities=entities), t))
        return out

    def _state(self, vid: str, v: _Vehicle, m: VehicleState) -> list[ViewMessage]:
        t = self._t(v, m.time_ms)
        v.states.append(m)
        out = [
            self._msg(f"/{vid}/pose", PoseInFrame(
                timestamp=_stamp(t), frame_id=WORLD_FRAME, pose=_pose(m.x_m, m.y_m, m.heading_rad)),
                t),
            self._msg(TF_TOPIC, FrameTransform(
                timestamp=_stamp(t), parent_frame_id=WORLD_FRAME, child_frame_id=vid,
                translation=Vector3(x=float(m.x_m), y=float(m.y_m), z=0.0),
                rotation=heading_quaternion(float(m.heading_rad))), t),
        ]
        out += self._mode(vid, v, m.mode, m.reason.name, m.time_ms)
        # answers heard before this state (the recorder and a bridge hear the two on two
        # paths): drawn now, from the state each answers; one whose state comes no more (an
        # older request of this run) from the state before its start
        ready = [h for h in v.held if h.run_id == m.run_id and h.request_id <= m.request_id]
        if ready:
            v.held = [h for h in v.held if h not in ready]
            for h in ready:
                out += self._trajectory(vid, v, h, wait=False)
        return out

    def _mode(self, vid: str, v: _Vehicle, mode: Mode, reason: str, t_ms: int
              ) -> list[ViewMessage]:
        if mode == v.mode:
            return []
        before = v.mode.name if v.mode is not None else "(start)"
        v.mode = mode
        t = self._t(v, t_ms)
        level = LogLevel.Warning if mode == Mode.FAILSAFE else LogLevel.Info
        return [self._msg(LOG_TOPIC, Log(
            timestamp=_stamp(t), level=level, name=vid, file="", line=0,
            message=f"{vid}: mode {before} -> {mode.name} (reported at t = {t_ms / 1000:g} s, "
                    f"reason {reason})"), t)]

    def _trajectory(self, vid: str, v: _Vehicle, m: InputTrajectory, wait: bool = True
                    ) -> list[ViewMessage]:
        ident = (m.trajectory_id, m.start_ms, m.run_id)
        if not m.count or ident in v.seen:
            return []  # an empty "enter local" answer, or a retried state answered again
        if wait and m.request_id and not any(
                s.request_id == m.request_id and s.run_id == m.run_id for s in v.states):
            if all((h.trajectory_id, h.start_ms, h.run_id) != ident for h in v.held):
                v.held.append(m)  # its state is not here yet: drawn when it comes
            return []
        v.seen.add(ident)
        t = self._t(v, m.start_ms)
        answered = self._answered(v, m)
        out: list[ViewMessage] = []
        if answered is not None:
            v.triggers += 1
            out.append(self._msg(f"/{vid}/scene", SceneUpdate(entities=[SceneEntity(
                timestamp=_stamp(t), frame_id=WORLD_FRAME, id=f"{vid}/trigger/{v.triggers}",
                lifetime=Duration(0, 0),
                metadata=[],
                spheres=[SpherePrimitive(pose=_pose(answered.x_m, answered.y_m, 0),
                                         size=Vector3(x=0.5, y=0.5, z=0.5),
                                         color=Color(r=0.85, g=0.1, b=0.1, a=1.0))],
                texts=[TextPrimitive(pose=_pose(answered.x_m, answered.y_m, 0), billboard=True,
                                     font_size=12, scale_invariant=True,
                                     color=Color(r=0.85, g=0.1, b=0.1, a=1.0),
                                     text=f"t={answered.time_ms / 1000:g}s")])]), t))
        if self._box is None:
            return out
        inputs = dequantize(m.codes, self._box)
        if answered is not None:
            xs = self._plan(v, answered, m, inputs)
            v.rollouts.append(xs)
            out.append(self._msg(f"/{vid}/plan", PosesInFrame(
                timestamp=_stamp(t), frame_id=WORLD_FRAME,
                poses=[_pose(x[0], x[1], x[2]) for x in xs]), t))
        v.plan = (m.start_ms, m.period_ms, inputs)
        return out

    def _answered(self, v: _Vehicle, m: InputTrajectory) -> VehicleState | None:
        """The state this trajectory answers: the one it names (run_id, request_id), else the
        one at its start, else the last state before its start."""
        if m.request_id:
            for s in reversed(v.states):
                if s.request_id == m.request_id and s.run_id == m.run_id:
                    return s
        before = [s for s in v.states if s.time_ms <= m.start_ms]
        exact = [s for s in before if s.time_ms == m.start_ms]
        return (exact or before or [None])[-1]

    def _plan(self, v: _Vehicle, x0: VehicleState, m: InputTrajectory, inputs: np.ndarray
              ) -> np.ndarray:
        """The committed part of the plan, [start_ms, next_trigger_ms], as nominal states.

        Rolled out open loop without the disturbance (as logs.report draws it), from the
        answered state; a plan that starts ``lead_ms`` after its state is rolled out from that
        state advanced by the previous plan's inputs (zero past its end), which is the
        controller's own prediction (delay compensation).
        """
        x = np.array([x0.x_m, x0.y_m, x0.heading_rad], dtype=float)
        t = x0.time_ms
        while t < m.start_ms:
            u = np.zeros(3)
            end = m.start_ms
            if v.plan is not None:
                start, period, prev = v.plan
                k = (t - start) // period
                if 0 <= k < len(prev):
                    u = prev[k]
                    end = min(end, start + (k + 1) * period)
                elif k < 0:
                    end = min(end, start)
            x = step_exact(x, u, (end - t) / 1000)
            t = end
        steps = max(1, -(-(m.next_trigger_ms - m.start_ms) // m.period_ms))
        return rollout(x, inputs[:steps], m.period_ms / 1000)
