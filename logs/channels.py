"""What a recording's channels are: keys, directions, encodings, and the JSON mirror.

A recording has, per Zenoh key that carried a sample:

* a raw channel, topic = the key, message encoding :data:`MESSAGE_ENCODING`, whose messages
  are the samples' payloads byte for byte (one MAVLink 2 frame each, signed as sent); its
  schema record (encoding :data:`SCHEMA_ENCODING`) holds the dialect XML, ``protocol/stmpc.xml``;
* a mirror channel, topic = key + :data:`MIRROR_SUFFIX`, JSON with a jsonschema, decoded from
  the same frame without verifying its signature (a recorder holds no key), so that Foxglove
  can plot state and inputs.

Rule: the raw channels are the record; mirrors are derived from them and may be regenerated.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from protocol import (
    Codec,
    InputTrajectory,
    Message,
    ProtocolError,
    VehicleState,
    VehicleStatus,
    dequantize,
)
from protocol.wire import HEADER, HEADER_LEN, IFLAG_SIGNED, MAGIC_V2, SIGNATURE_LEN

__all__ = [
    "MESSAGE_ENCODING",
    "MIRROR_SCHEMAS",
    "MIRROR_SUFFIX",
    "OTHER",
    "SCHEMA_ENCODING",
    "SCHEMA_NAME",
    "TO_CONTROLLER",
    "TO_VEHICLE",
    "FrameInfo",
    "decode_frame",
    "dialect_xml",
    "direction",
    "frame_info",
    "message_kind",
    "mirror_json",
]

MESSAGE_ENCODING = "mavlink2"
SCHEMA_ENCODING = "mavlink2-dialect-xml"
SCHEMA_NAME = "stmpc"
MIRROR_SUFFIX = "/json"

TO_VEHICLE = "to_vehicle"
TO_CONTROLLER = "to_controller"
OTHER = "other"

_KIND_BY_SUFFIX: dict[str, type] = {
    "state": VehicleState,
    "status": VehicleStatus,
    "trajectory": InputTrajectory,
}


def message_kind(key: str) -> type | None:
    """The message type a key carries (``stmpc/<vehicle>/state`` -> VehicleState), or None."""
    parts = key.split("/")
    if len(parts) != 3 or parts[0] != "stmpc":
        return None
    return _KIND_BY_SUFFIX.get(parts[2])


def direction(key: str) -> str:
    """:data:`TO_VEHICLE` for trajectory keys, :data:`TO_CONTROLLER` for state and status."""
    kind = message_kind(key)
    if kind is InputTrajectory:
        return TO_VEHICLE
    if kind in (VehicleState, VehicleStatus):
        return TO_CONTROLLER
    return OTHER


def dialect_xml() -> bytes:
    """The dialect's XML, as the schema record of every raw channel."""
    return resources.files("protocol").joinpath("stmpc.xml").read_bytes()


@dataclass(frozen=True)
class FrameInfo:
    """The header and signature block of one MAVLink 2 frame (read, never verified).

    signing_timestamp : 10 us units since 2015-01-01 UTC, or None for an unsigned frame.
    """

    seq: int
    system_id: int
    component_id: int
    msgid: int
    signed: bool
    link_id: int | None
    signing_timestamp: int | None

    @property
    def stream(self) -> tuple[int, int, int]:
        """The signing stream (system_id, component_id, link_id) as receivers key it."""
        return (self.system_id, self.component_id, self.link_id or 0)


def frame_info(frame: bytes) -> FrameInfo | None:
    """Header fields of a MAVLink 2 frame, or None if ``frame`` does not look like one."""
    if len(frame) < HEADER_LEN or frame[0] != MAGIC_V2:
        return None
    _, _, incompat, _, seq, sysid, compid, id_lo, id_hi = HEADER.unpack_from(frame)
    signed = bool(incompat & IFLAG_SIGNED) and len(frame) >= HEADER_LEN + SIGNATURE_LEN
    return FrameInfo(
        seq=seq,
        system_id=sysid,
        component_id=compid,
        msgid=id_lo | id_hi << 16,
        signed=signed,
        link_id=frame[-SIGNATURE_LEN] if signed else None,
        signing_timestamp=int.from_bytes(frame[-12:-6], "little") if signed else None,
    )


def _offline_codec() -> Codec:
    # key=None: signed and unsigned frames alike are decoded and nothing is authenticated.
    # The recorder and the readers hold no key, so no key can ever reach a log.
    return Codec(system_id=254, key=None, clock=lambda: 0.0, require_signed=False)


def decode_frame(frame: bytes) -> Message | None:
    """The message in one raw frame, or None if it is not a well-formed stmpc frame.

    The signature is not verified: this is for reading what was on the bus.
    """
    try:
        return _offline_codec().decode(frame)
    except ProtocolError:
        return None


# -- JSON mirror ---------------------------------------------------------------------------

def _frame_json(info: FrameInfo) -> dict[str, Any]:
    return {
        "seq": info.seq,
        "system_id": info.system_id,
        "component_id": info.component_id,
        "msgid": info.msgid,
        "signed": info.signed,
        "signing_timestamp": info.signing_timestamp,
        "bytes": 0,  # filled in by mirror_json
    }


def mirror_json(frame: bytes, box: np.ndarray | None = None) -> tuple[type, bytes] | None:
    """(message type, JSON mirror) of one raw frame, or None if the frame does not decode.

    ``box`` ([mu_bar, nu_bar, omega_bar], from the scenario) lets trajectory codes be given
    as inputs in m/s and rad/s; without it only the codes are written.
    """
    message = decode_frame(frame)
    info = frame_info(frame)
    if message is None or info is None:
        return None
    head = _frame_json(info)
    head["bytes"] = len(frame)
    body: dict[str, Any]
    if isinstance(message, VehicleState):
        body = {
            "time_ms": message.time_ms,
            "t_s": message.time_ms / 1000,
            "x_m": message.x_m,
            "y_m": message.y_m,
            "heading_rad": message.heading_rad,
            "mode": int(message.mode),
            "mode_name": message.mode.name,
            "reason": int(message.reason),
            "reason_name": message.reason.name,
            "trajectory_id": message.trajectory_id,
        }
    elif isinstance(message, InputTrajectory):
        body = {
            "trajectory_id": message.trajectory_id,
            "start_ms": message.start_ms,
            "t_s": message.start_ms / 1000,
            "period_ms": message.period_ms,
            "next_trigger_ms": message.next_trigger_ms,
            "interval_s": (message.next_trigger_ms - message.start_ms) / 1000,
            "flags": int(message.flags),
            "flag_names": [f.name for f in type(message.flags) if f and f in message.flags],
            "event_threshold_cm": message.event_threshold_cm,
            "count": message.count,
            "codes": list(message.codes),
        }
        if box is not None and message.count:
            values = dequantize(message.codes, box)
            body["inputs"] = [
                {"surge_mps": float(u[0]), "sway_mps": float(u[1]), "yaw_rate_radps": float(u[2])}
                for u in values
            ]
            body["first_input"] = body["inputs"][0]
    else:
        assert isinstance(message, VehicleStatus)
        body = {
            "time_ms": message.time_ms,
            "t_s": message.time_ms / 1000,
            "mode": int(message.mode),
            "mode_name": message.mode.name,
            "reason": int(message.reason),
            "reason_name": message.reason.name,
            "samples": message.samples,
            "dry_samples": message.dry_samples,
            "refused_frames": message.refused_frames,
            "trajectories_accepted": message.trajectories_accepted,
            "trajectories_ignored": message.trajectories_ignored,
        }
    body["frame"] = head
    return type(message), json.dumps(body, separators=(",", ":")).encode()


def _schema(title: str, description: str, properties: dict[str, Any]) -> bytes:
    frame = {
        "type": "object",
        "description": "MAVLink 2 header and signature block (not verified)",
        "properties": {
            "seq": {"type": "integer"},
            "system_id": {"type": "integer"},
            "component_id": {"type": "integer"},
            "msgid": {"type": "integer"},
            "signed": {"type": "boolean"},
            "signing_timestamp": {"type": ["integer", "null"],
                                  "description": "10 us units since 2015-01-01 UTC"},
            "bytes": {"type": "integer", "description": "frame length on the wire"},
        },
    }
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {**properties, "frame": frame},
    }
    return json.dumps(schema, indent=1).encode()


_INT = {"type": "integer"}
_NUM = {"type": "number"}
_STR = {"type": "string"}
_INPUT = {
    "type": "object",
    "properties": {
        "surge_mps": {"type": "number", "description": "mu, body frame, m/s"},
        "sway_mps": {"type": "number", "description": "nu, body frame, m/s"},
        "yaw_rate_radps": {"type": "number", "description": "omega, rad/s"},
    },
}

MIRROR_SCHEMAS: dict[type, tuple[str, bytes]] = {
    VehicleState: ("stmpc.VehicleState", _schema(
        "VehicleState", "Vehicle to controller: the measured state at a trigger (world frame)", {
            "time_ms": {**_INT, "description": "vehicle clock, ms since the run's epoch"},
            "t_s": {**_NUM, "description": "time_ms / 1000"},
            "x_m": {**_NUM, "description": "world frame, m"},
            "y_m": {**_NUM, "description": "world frame, m"},
            "heading_rad": {**_NUM, "description": "world frame, rad"},
            "mode": _INT, "mode_name": _STR, "reason": _INT, "reason_name": _STR,
            "trajectory_id": _INT,
        })),
    InputTrajectory: ("stmpc.InputTrajectory", _schema(
        "InputTrajectory", "Controller to vehicle: packed inputs for [start_ms, next_trigger_ms)", {
            "trajectory_id": _INT,
            "start_ms": {**_INT, "description": "t_n, vehicle clock ms"},
            "t_s": {**_NUM, "description": "start_ms / 1000"},
            "period_ms": _INT,
            "next_trigger_ms": {**_INT, "description": "t_{n+1}, vehicle clock ms"},
            "interval_s": {**_NUM, "description": "t_{n+1} - t_n, s"},
            "flags": _INT, "flag_names": {"type": "array", "items": _STR},
            "event_threshold_cm": _INT,
            "count": {**_INT, "description": "input samples"},
            "codes": {"type": "array", "items": _INT, "description": "int8, sample-major"},
            "inputs": {"type": "array", "items": _INPUT, "description": "codes * box / 127"},
            "first_input": _INPUT,
        })),
    VehicleStatus: ("stmpc.VehicleStatus", _schema(
        "VehicleStatus", "Vehicle counters, at mode changes and at the end of a run", {
            "time_ms": _INT, "t_s": _NUM,
            "mode": _INT, "mode_name": _STR, "reason": _INT, "reason_name": _STR,
            "samples": _INT, "dry_samples": _INT, "refused_frames": _INT,
            "trajectories_accepted": _INT, "trajectories_ignored": _INT,
        })),
}
