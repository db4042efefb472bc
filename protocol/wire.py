"""MAVLink 2 frame layout: payloads from the generated dialect, CRC, signature block.

Byte layout of one frame (all integers little-endian)::

    0      magic 0xFD
    1      payload length L (1..255; trailing zero bytes are cut, the first byte is kept)
    2      incompat_flags (0x01 = signed; any other bit is refused)
    3      compat_flags
    4      sequence number (advances by one per frame and sender, wraps at 256)
    5, 6   system id, component id
    7..9   message id (24 bit)
    10..   payload (L bytes)
    +2     CRC-16/MCRF4XX over bytes 1..10+L-1 followed by the message's CRC_EXTRA
    +13    if signed: link id (1), timestamp (6, 10 us units since 2015-01-01 UTC),
           signature (6) = first 6 bytes of SHA-256(key + every preceding byte of the frame)

The payload layout (field order, array sizes, CRC_EXTRA) comes from the module mavgen generated
from ``stmpc.xml``, so this file and the XML cannot disagree.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass
from typing import Any

from ._dialect import stmpc as dialect
from .errors import InvalidContent
from .messages import InputTrajectory, InvalidMessage, Message, VehicleState, VehicleStatus

__all__ = [
    "CRC_LEN",
    "HEADER_LEN",
    "IFLAG_SIGNED",
    "LAYOUTS",
    "MAGIC_V1",
    "MAGIC_V2",
    "MAX_PAYLOAD_LEN",
    "SIGNATURE_LEN",
    "SIGNING_EPOCH_S",
    "Layout",
    "crc16",
    "layout_of",
    "pack_payload",
    "signature",
    "unpack_payload",
    "wire_size",
]

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MAX_PAYLOAD_LEN = 255
SIGNING_EPOCH_S = 1_420_070_400  # 2015-01-01T00:00:00Z, the MAVLink signing epoch

HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id lo16, hi8


@dataclass(frozen=True)
class Layout:
    """How one message type sits in a payload (from the generated class ``generated``)."""

    kind: type
    generated: Any
    msgid: int
    crc_extra: int
    payload: struct.Struct
    fields: tuple[tuple[str, int], ...]  # (name, array length or 0) in wire order

    @property
    def max_len(self) -> int:
        return self.payload.size


def _layout(kind: type, generated: Any) -> Layout:
    fields = tuple(zip(generated.ordered_fieldnames, generated.array_lengths, strict=True))
    return Layout(kind, generated, generated.id, generated.crc_extra, generated.unpacker, fields)


LAYOUTS: dict[int, Layout] = {
    lay.msgid: lay
    for lay in (
        _layout(VehicleState, dialect.MAVLink_stmpc_vehicle_state_message),
        _layout(InputTrajectory, dialect.MAVLink_stmpc_input_trajectory_message),
        _layout(VehicleStatus, dialect.MAVLink_stmpc_vehicle_status_message),
    )
}
_BY_KIND: dict[type, Layout] = {lay.kind: lay for lay in LAYOUTS.values()}


def layout_of(message: Message) -> Layout:
    """The layout of a message instance; TypeError for anything that is not one of ours."""
    try:
        return _BY_KIND[type(message)]
    except KeyError:
        raise TypeError(f"not an stmpc message: {type(message).__name__}") from None


def pack_payload(message: Message) -> tuple[Layout, bytes]:
    """The message's payload with trailing zero bytes cut (MAVLink 2), at least one byte."""
    lay = layout_of(message)
    values: list[Any] = []
    for name, length in lay.fields:
        value = getattr(message, name)  # InputTrajectory.count is a property
        if length:
            values.extend(value)
            values.extend([0] * (length - len(value)))
        else:
            values.append(int(value) if name in ("mode", "reason", "flags") else value)
    payload = lay.payload.pack(*values)
    return lay, payload.rstrip(b"\x00") or payload[:1]


def unpack_payload(lay: Layout, payload: bytes) -> Message:
    """Build a message from a (possibly truncated) payload; InvalidContent names a bad field."""
    flat = lay.payload.unpack(payload.ljust(lay.max_len, b"\x00"))
    values: dict[str, Any] = {}
    i = 0
    for name, length in lay.fields:
        if length:
            values[name] = flat[i : i + length]
            i += length
        else:
            values[name] = flat[i]
            i += 1
    if lay.kind is InputTrajectory:
        count = values.pop("count")
        codes = values["codes"]
        if 3 * count > len(codes):
            raise InvalidContent("count", f"{count} samples do not fit the frame")
        if any(codes[3 * count :]):
            raise InvalidContent("codes", f"non-zero codes past count = {count}")
        values["codes"] = codes[: 3 * count]
    try:
        return lay.kind(**values)  # type: ignore[no-any-return]
    except InvalidMessage as exc:
        raise InvalidContent(exc.field, exc.detail) from None


def crc16(data: bytes, crc_extra: int) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` followed by the CRC_EXTRA byte."""
    crc = dialect.x25crc(data)
    crc.accumulate(bytes((crc_extra,)))
    return int(crc.crc)


def signature(key: bytes, signed_part: bytes) -> bytes:
    """The 6-byte MAVLink 2 signature of a frame whose bytes up to the signature are given."""
    return hashlib.sha256(key + signed_part).digest()[:6]


def wire_size(message: Message, signed: bool) -> int:
    """Bytes of the one frame that carries ``message``: header, payload, CRC, signature."""
    _, payload = pack_payload(message)
    return HEADER_LEN + len(payload) + CRC_LEN + (SIGNATURE_LEN if signed else 0)
