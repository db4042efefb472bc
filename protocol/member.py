"""Fleet membership: a controller's signed announcement, and which controller serves a vehicle.

Sans-IO. A controller that serves part of a fleet announces itself every heartbeat with an
*announcement*: who it is, which incarnation of it (random at its start), a sequence number
and its wall clock, signed with its Ed25519 key (:func:`protocol.attest.attest_seed`, derived
from the fleet key and the controller id). A liveliness token proves nothing (any peer
declares one, with no key); an announcement does: nothing without the controller's key makes
one that verifies.

Announcement, 1 + 1 + n + 8 + 8 + 8 + 1 + 64 bytes::

    version (1) | id length n (1) | controller id (n, ASCII) | incarnation (8) | seq (8)
    | wall_ms (8) | flags (1: bit 0 standby, bit 1 joining) | Ed25519 signature over
    "stmpc-member-v1\\0" | everything before it

A *joining* announcement (bit 1) says the controller is there but serves nobody yet: no view
counts it a member. It lets a controller that starts under an id already in use hear the
other, and the other hear it, before either serves (bus.membership: duplicate ids).

Rules (every member computes the same): a vehicle is assigned to the live, proven member of
highest rendezvous score ``SHA-256("stmpc-hrw\\0" | controller id | "\\0" | vehicle id)``
(the first 8 bytes, big-endian; ties to the smaller id). Standby members are counted only
when no other member is live. A member's leaving moves only its
own vehicles; a member's joining takes only the vehicles it now scores highest on.
"""

from __future__ import annotations

import hashlib
import re
import struct
from collections.abc import Iterable
from dataclasses import dataclass

from .errors import LocalProtocolError, RemoteProtocolError

__all__ = ["Announcement", "BadAnnouncement", "MemberKeys", "assign", "controller_link_id",
           "decode_announcement", "encode_announcement", "rendezvous_score",
           "validate_controller_id"]

VERSION = 1
_CONTEXT = b"stmpc-member-v1\x00"
_ID = re.compile(r"^[A-Za-z0-9_-]{0,32}$")
SIG_LEN = 64
MIN_LEN = 2 + 25 + SIG_LEN
STANDBY = 0x01
JOINING = 0x02
MAX_LEN = MIN_LEN + 32


class BadAnnouncement(RemoteProtocolError):
    """Malformed, or signed by no key of the controller it names."""

    reason = "bad_announcement"


def validate_controller_id(cid: str) -> str:
    """0..32 characters of ``[A-Za-z0-9_-]`` ("" is the default id of a lone controller), and
    not ``-`` alone: keys and key files write "" as ``-``."""
    if not _ID.match(cid) or cid == "-":
        raise LocalProtocolError(f"controller id {cid!r}: 0..32 characters of [A-Za-z0-9_-], "
                                 "and not '-' alone (it stands for the default id '')")
    return cid


def controller_link_id(cid: str) -> int:
    """The MAVLink link id a controller signs its trajectories with (0 for the default id):
    a stream of its own at the vehicle, next to its own downlink key."""
    return 0 if not cid else hashlib.sha256(cid.encode()).digest()[0] % 254 + 1


@dataclass(frozen=True)
class Announcement:
    controller_id: str
    incarnation: int
    seq: int
    wall_ms: int
    standby: bool = False
    joining: bool = False


class MemberKeys:
    """Signs (with one controller's seed) and checks (public keys) announcements.

    From the fleet key (``MemberKeys(fleet_key)``: every member's key, derived per id on first
    use and cached), or from what a member's or a vehicle's key file holds
    (:meth:`from_parts`: the public keys of the members it names, and at most one seed, its
    own): then an announcement of a member not named fails :meth:`verify`, and :meth:`sign`
    signs for the own id only."""

    def __init__(self, fleet_key: bytes | None) -> None:
        self._fleet_key = fleet_key
        self._public: dict[str, object] = {}
        self._private: dict[str, object] = {}
        self.named: frozenset[str] | None = None  # the members it knows (None: every id)

    @classmethod
    def from_parts(cls, publics: dict[str, bytes], own: tuple[str, bytes] | None = None
                   ) -> MemberKeys:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import (
            Ed25519PrivateKey,
            Ed25519PublicKey,
        )

        keys = cls(None)
        keys._public = {cid: Ed25519PublicKey.from_public_bytes(pk)
                        for cid, pk in publics.items()}
        if own is not None:
            keys._private[own[0]] = Ed25519PrivateKey.from_private_bytes(own[1])
        keys.named = frozenset(publics)
        return keys

    def _priv(self, cid: str):  # type: ignore[no-untyped-def]
        key = self._private.get(cid)
        if key is None:
            if self._fleet_key is None:
                raise LocalProtocolError(f"no announcement key for member {cid!r} here")
            from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

            from .attest import attest_seed

            key = Ed25519PrivateKey.from_private_bytes(attest_seed(self._fleet_key, cid))
            self._private[cid] = key
        return key

    def public(self, cid: str):  # type: ignore[no-untyped-def]
        key = self._public.get(cid)
        if key is None:
            if self._fleet_key is None:
                return None  # a member its file does not name
            key = self._priv(cid).public_key()  # type: ignore[attr-defined]
            self._public[cid] = key
            self._private.pop(cid, None)  # a verifier keeps the public half only
        return key

    def sign(self, body: bytes, cid: str) -> bytes:
        return self._priv(cid).sign(_CONTEXT + body)  # type: ignore[attr-defined,no-any-return]

    def verify(self, body: bytes, sig: bytes, cid: str) -> bool:
        from cryptography.exceptions import InvalidSignature

        key = self.public(cid)
        if key is None:
            return False
        try:
            key.verify(sig, _CONTEXT + body)  # type: ignore[attr-defined]
        except InvalidSignature:
            return False
        return True


def encode_announcement(a: Announcement, keys: MemberKeys) -> bytes:
    cid = validate_controller_id(a.controller_id).encode()
    body = bytes((VERSION, len(cid))) + cid + struct.pack(">QQQB", a.incarnation, a.seq,
                                                            a.wall_ms,
                                                            (STANDBY if a.standby else 0)
                                                            | (JOINING if a.joining else 0))
    return body + keys.sign(body, a.controller_id)


def parse_announcement(data: bytes) -> tuple[Announcement, bytes, bytes]:
    """(announcement, signed body, signature) of a well-formed one, unchecked;
    BadAnnouncement otherwise. Costs no signature check (flood bound: checked by the caller
    at a bounded rate)."""
    if not MIN_LEN <= len(data) <= MAX_LEN or data[0] != VERSION:
        raise BadAnnouncement(f"{len(data)} bytes, not an announcement")
    n = data[1]
    if len(data) != MIN_LEN + n:
        raise BadAnnouncement("length does not match the id's")
    try:
        cid = data[2:2 + n].decode("ascii")
        validate_controller_id(cid)
    except (UnicodeDecodeError, LocalProtocolError):
        raise BadAnnouncement("not a controller id") from None
    inc, seq, wall_ms, flags = struct.unpack(">QQQB", data[2 + n:27 + n])
    return (Announcement(cid, inc, seq, wall_ms, bool(flags & STANDBY), bool(flags & JOINING)),
            data[:27 + n],
            data[27 + n:])


def decode_announcement(data: bytes, keys: MemberKeys) -> Announcement:
    """The announcement in ``data`` if it verifies with its controller's key, else
    BadAnnouncement. Freshness and order are the receiver's (bus.membership)."""
    a, body, sig = parse_announcement(data)
    if not keys.verify(body, sig, a.controller_id):
        raise BadAnnouncement(f"not signed by controller {a.controller_id!r}")
    return a


def rendezvous_score(cid: str, vehicle_id: str) -> int:
    d = hashlib.sha256(b"stmpc-hrw\x00" + cid.encode() + b"\x00" + vehicle_id.encode()).digest()
    return int.from_bytes(d[:8], "big")


def assign(vehicle_id: str, members: Iterable[str]) -> str | None:
    """The member that serves ``vehicle_id`` (None: no member)."""
    best: tuple[int, str] | None = None
    for cid in members:
        key = (rendezvous_score(cid, vehicle_id), cid)
        if best is None or key[0] > best[0] or (key[0] == best[0] and cid < best[1]):
            best = key
    return None if best is None else best[1]
