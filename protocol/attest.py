"""Attestations: a verifier checks a frame without holding any key that can sign one.

MAVLink 2 signing is an HMAC: whoever can check a signature can make one. So the frames on
the control path keep their 13-byte MAVLink signature (per vehicle and direction, see
:mod:`protocol.keys`), and a controller adds, on the shore side only, an *attestation* for
every frame it signed (a trajectory) and every frame it verified (a state, a status): an
Ed25519 signature over the frame's digest. A recorder or a bridge holds only the controller's
public key: it can tell an attested frame from anything else, and it can attest nothing.

Attestation, 97 bytes: ``version (1) | digest (32) | Ed25519 signature (64)``, where
``digest = SHA-256("stmpc-frame\\0" | key expression | "\\0" | frame)`` binds the frame to the
key it was published on, and the signature covers ``"stmpc-attest-v1\\0" | digest``. Version 2
carries the frame itself after the signature (the controller does so for the vehicle's
statuses, two or so a run): a recorder that missed the vehicle's END status still has it.

The Ed25519 key is derived from the fleet key and a controller id (:func:`attest_seed`;
one id, ``""``, today), so nothing new is stored; ``stmpc keygen --verify-key`` writes the
public half to a text file (:func:`write_verify_key`), which is not a secret.

Sans-IO: bytes in, bytes out; ``cryptography`` is imported when a key is first used.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
from collections.abc import Iterable
from pathlib import Path

from .codec import KEY_LEN
from .errors import LocalProtocolError, RemoteProtocolError

__all__ = [
    "ATTESTATION_LEN",
    "Attester",
    "BadAttestation",
    "Verifier",
    "attest_seed",
    "carried",
    "frame_digest",
    "load_verify_keys",
    "write_verify_key",
]

VERSION = 1
CARRYING = 2  # an attestation with the frame after it
DIGEST_LEN = 32
SIG_LEN = 64
ATTESTATION_LEN = 1 + DIGEST_LEN + SIG_LEN  # 97
_CONTEXT = b"stmpc-attest-v1\x00"
_FILE_TAG = "stmpc-verify-key v1"
_LINE = re.compile(r"^stmpc-verify-key v1 (\S+) ([0-9a-f]{64})$")


class BadAttestation(RemoteProtocolError):
    """An attestation that is malformed or whose signature no known public key verifies."""

    reason = "bad_attestation"


def frame_digest(key_expr: str, frame: bytes) -> bytes:
    """What an attestation names: the frame, bound to the key it was published on."""
    return hashlib.sha256(b"stmpc-frame\x00" + key_expr.encode() + b"\x00" + frame).digest()


def attest_seed(fleet_key: bytes, controller_id: str = "") -> bytes:
    """The 32-byte Ed25519 private seed of a controller's attestations (HMAC-SHA256 of the
    fleet key). ``controller_id`` names the controller ("" while one id serves the fleet)."""
    if len(fleet_key) != KEY_LEN:
        raise LocalProtocolError(f"fleet key: expected {KEY_LEN} bytes, got {len(fleet_key)}")
    if any(c.isspace() for c in controller_id):
        raise LocalProtocolError("controller id: no whitespace")
    return hmac.new(fleet_key, b"stmpc-attest-key:v1:" + controller_id.encode(),
                    hashlib.sha256).digest()


def _private(seed: bytes):  # type: ignore[no-untyped-def]
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    return Ed25519PrivateKey.from_private_bytes(seed)


def _public_bytes(seed: bytes) -> bytes:
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    return _private(seed).public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)


class Attester:
    """Signs attestations with a controller's Ed25519 key (about 50 us each)."""

    def __init__(self, fleet_key: bytes | None, controller_id: str = "", *,
                 seed: bytes | None = None) -> None:
        """From the fleet key, or (``fleet_key`` None) from the controller's own ``seed``
        (its member key file, protocol.keyring)."""
        if seed is None:
            if fleet_key is None:
                raise LocalProtocolError("an attester needs the fleet key or its seed")
            seed = attest_seed(fleet_key, controller_id)
        self._key = _private(seed)
        self.public_key = _public_bytes(seed)
        self.controller_id = controller_id

    def attest(self, key_expr: str, frame: bytes, carry: bool = False) -> bytes:
        """The attestation of ``frame`` on ``key_expr``; ``carry``: with the frame (v2)."""
        digest = frame_digest(key_expr, frame)
        head = bytes((CARRYING if carry else VERSION,)) + digest
        return head + self._key.sign(_CONTEXT + digest) + (frame if carry else b"")


def carried(attestation: bytes) -> bytes | None:
    """The frame a version-2 attestation carries (check the attestation first)."""
    return attestation[ATTESTATION_LEN:] if attestation[:1] == bytes((CARRYING,)) else None


class Verifier:
    """Checks attestations against a set of public keys; holds nothing that signs."""

    def __init__(self, public_keys: Iterable[bytes]) -> None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        self._keys = [Ed25519PublicKey.from_public_bytes(k) for k in public_keys]
        if not self._keys:
            raise LocalProtocolError("a verifier needs at least one public key")

    def check(self, attestation: bytes) -> bytes:
        """The digest an attestation vouches for; BadAttestation if it does not verify."""
        from cryptography.exceptions import InvalidSignature

        n = len(attestation)
        if not (n == ATTESTATION_LEN and attestation[0] == VERSION or
                ATTESTATION_LEN < n <= ATTESTATION_LEN + 280 and attestation[0] == CARRYING):
            raise BadAttestation(f"{n} bytes, not an attestation")
        digest = attestation[1:1 + DIGEST_LEN]
        sig = attestation[1 + DIGEST_LEN:ATTESTATION_LEN]
        for key in self._keys:
            try:
                key.verify(sig, _CONTEXT + digest)
            except InvalidSignature:
                continue
            return digest
        raise BadAttestation("no known controller's public key verifies it")


def write_verify_key(path: str | os.PathLike[str], fleet_key: bytes,
                     controller_ids: Iterable[str] = ("",)) -> Path:
    """Write the public keys of ``controller_ids`` to a new text file (not a secret: 0644).

    One line per controller: ``stmpc-verify-key v1 <id or -> <64 hex digits>``."""
    target = Path(path)
    lines = [f"{_FILE_TAG} {cid or '-'} {_public_bytes(attest_seed(fleet_key, cid)).hex()}\n"
             for cid in controller_ids]
    try:
        fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise LocalProtocolError(f"{target}: file exists; refusing to overwrite it") from None
    except OSError as exc:
        raise LocalProtocolError(f"{target}: cannot create the verify key: {exc}") from None
    with os.fdopen(fd, "w") as f:
        f.write("".join(lines))
    return target


def load_verify_keys(path: str | os.PathLike[str]) -> list[bytes]:
    """The public keys in a verify-key file; LocalProtocolError naming the path otherwise.

    A 32-byte binary file (a fleet key, or one derived key) or a vehicle's key file can sign:
    refused, with the command that makes the verify key."""
    from .keys import MEMBER_KEY_TAG, VEHICLE_KEY_TAG, open_regular

    fd = open_regular(path, "verify key")
    try:
        data = os.read(fd, 64 * 1024)
    finally:
        os.close(fd)
    kind = ("a vehicle" if data.startswith(VEHICLE_KEY_TAG.encode()) else
            "a fleet member's" if data.startswith(MEMBER_KEY_TAG.encode()) else
            "a 32-byte" if len(data) == KEY_LEN and not data.startswith(_FILE_TAG.encode())
            else None)
    if kind is not None:
        raise LocalProtocolError(
            f"{path}: {kind} signing key, not a verify key; "
            f"a verifier holds no key that signs: run `stmpc keygen --verify-key "
            f"{path if kind == 'a 32-byte' else 'FLEET_KEY'} OUT` and pass OUT")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise LocalProtocolError(f"{path}: not a verify-key file") from None
    keys = []
    for n, line in enumerate(text.splitlines(), 1):
        m = _LINE.match(line.strip())
        if m is None:
            raise LocalProtocolError(f"{path}:{n}: not a line `{_FILE_TAG} ID HEX64`")
        keys.append(bytes.fromhex(m.group(2)))
    if not keys:
        raise LocalProtocolError(f"{path}: no verify key in it")
    return keys
