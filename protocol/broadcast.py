"""One downlink transmission carrying several vehicles' signed frames under one header.

Acoustics is a broadcast medium: every vehicle hears the shore's transmission, so the
answers due together go in one container and share what their MAVLink 2 frames repeat.
Each vehicle's part stays its own signed frame: the container keeps the part's payload, its
sequence number, message id and 6-byte signature; the receiver rebuilds the exact MAVLink 2
frame (header, payload, CRC recomputed, link id, timestamp, signature) and decodes it with
its own codec, so the signature is checked with that vehicle's downlink key, and the replay,
age and content rules apply unchanged. A part rebuilt with any byte changed (in the part or
in the shared header) fails its signature.

Layout (little endian)::

    container: magic 0xB5 | count | sysid | compid | link id | timestamp (6) | parts... | CRC-16
    part:      tag | len | seq | msgid (3) | grant (2) | payload (len) | signature (6)

- shared: 11 B of header and a CRC-16/MCRF4XX over the whole container (2 B): 13 B once;
- per part: 14 B (tag: the vehicle's system id, which part is whose; grant: the start of
  the vehicle's next uplink slot, in 10 ms units before the next trigger time its signed plan
  names, rounded up, 0xFFFF for none: the vehicle asks ceil(grant x 10 ms / T) samples
  before that trigger and sends in the slot);
- against one signed frame each (25 B of header, CRC and signature): k answers cost
  13 + 14 k B of overhead instead of 25 k (k = 4: 69 B against 100 B).

What the signature does not cover: the tag and the grant (a forged grant moves when a
vehicle speaks, never what it does; the CRC catches noise, not an attacker). Parts share one
signing timestamp, so the shore stamps every part of a container at the same instant.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .errors import MalformedFrame
from .wire import CRC_LEN, HEADER, HEADER_LEN, IFLAG_SIGNED, LAYOUTS, MAGIC_V2, SIGNATURE_LEN, crc16

__all__ = ["CONTAINER_BYTES", "MAGIC", "NO_GRANT", "PART_BYTES", "Part", "pack_broadcast",
           "part_bytes", "unpack_broadcast"]

MAGIC = 0xB5
NO_GRANT = 0xFFFF
_HEAD = struct.Struct("<BBBBB6s")  # magic, count, sysid, compid, link id, timestamp
_PART = struct.Struct("<BBB3sH")  # tag, len, seq, msgid, grant
CONTAINER_BYTES = _HEAD.size + CRC_LEN  # 13
PART_BYTES = _PART.size + 6  # 14: the part's header and its signature
_CRC_EXTRA = 0  # the container's CRC is over its own bytes only


@dataclass(frozen=True)
class Part:
    tag: int  # the destination vehicle's system id
    frame: bytes  # the full signed MAVLink 2 frame (as the receiver rebuilds it)
    grant: int = NO_GRANT  # 10 ms units before the plan's next trigger


def part_bytes(frame: bytes) -> int:
    """What a signed frame costs inside a container."""
    return len(frame) - HEADER_LEN - CRC_LEN - SIGNATURE_LEN + PART_BYTES


def pack_broadcast(parts: list[Part]) -> bytes:
    """One container of signed frames from one sender stamped at one instant.

    Raises ValueError for an unsigned frame or frames that differ in sender, link or stamp."""
    if not 1 <= len(parts) <= 255:
        raise ValueError("a container carries 1..255 parts")
    shared = None
    body = b""
    for p in parts:
        f = p.frame
        if len(f) < HEADER_LEN + CRC_LEN + SIGNATURE_LEN or f[0] != MAGIC_V2 or \
                f[2] != IFLAG_SIGNED or f[3] != 0:
            raise ValueError("only signed MAVLink 2 frames without compat flags go in a container")
        length = f[1]
        if len(f) != HEADER_LEN + length + CRC_LEN + SIGNATURE_LEN:
            raise ValueError("frame length does not match its header")
        sig_at = HEADER_LEN + length + CRC_LEN
        key = (f[5], f[6], f[sig_at], f[sig_at + 1:sig_at + 7])
        if shared is None:
            shared = key
        elif key != shared:
            raise ValueError("a container's frames share sender, link id and timestamp")
        if not 0 <= p.tag <= 255 or not 0 <= p.grant <= NO_GRANT:
            raise ValueError("tag is a byte and grant 16 bits")
        body += _PART.pack(p.tag, length, f[4], f[7:10], p.grant) + \
            f[HEADER_LEN:HEADER_LEN + length] + f[-6:]
    assert shared is not None
    head = _HEAD.pack(MAGIC, len(parts), shared[0], shared[1], shared[2], shared[3])
    data = head + body
    return data + crc16(data, _CRC_EXTRA).to_bytes(CRC_LEN, "little")


def unpack_broadcast(data: bytes) -> list[Part]:
    """Every part of a container, each rebuilt into the signed MAVLink 2 frame it was.

    Raises MalformedFrame for a container that is cut, padded or fails its CRC. A part of an
    unknown message id is rebuilt with a zero CRC: the receiver's codec refuses it."""
    if len(data) < CONTAINER_BYTES or data[0] != MAGIC:
        raise MalformedFrame("not a broadcast container")
    if crc16(bytes(data[:-CRC_LEN]), _CRC_EXTRA) != int.from_bytes(data[-CRC_LEN:], "little"):
        raise MalformedFrame("broadcast container CRC mismatch")
    _, count, sysid, compid, link, stamp = _HEAD.unpack_from(data)
    pos, end = _HEAD.size, len(data) - CRC_LEN
    out = []
    for _ in range(count):
        if pos + _PART.size > end:
            raise MalformedFrame("broadcast container cut inside a part header")
        tag, length, seq, msgid, grant = _PART.unpack_from(data, pos)
        pos += _PART.size
        if pos + length + 6 > end:
            raise MalformedFrame("broadcast container cut inside a part")
        payload, sig = data[pos:pos + length], data[pos + length:pos + length + 6]
        pos += length + 6
        mid = int.from_bytes(msgid, "little")
        header = HEADER.pack(MAGIC_V2, length, IFLAG_SIGNED, 0, seq, sysid, compid,
                             mid & 0xFFFF, mid >> 16)
        lay = LAYOUTS.get(mid)
        crc = crc16(header[1:] + payload, lay.crc_extra) if lay is not None else 0
        frame = header + payload + crc.to_bytes(CRC_LEN, "little") + bytes((link,)) + \
            stamp + sig
        out.append(Part(tag, bytes(frame), grant))
    if pos != end:
        raise MalformedFrame("broadcast container has bytes past its last part")
    return out
