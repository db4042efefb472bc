"""Signing keys: 32 random bytes in a file only its owner can read.

``generate_key`` creates the file with mode 0600 atomically (``O_CREAT | O_EXCL``), so there is
no moment at which another user could open it, and it never overwrites a key by accident.
``load_key`` refuses a file of the wrong length or one that its group or others can read or
write: a key anyone can read signs nothing.

Rule for paths (``stmpc keygen`` and every flag that names a file to read): only a regular file
is read or replaced. :func:`open_regular` is the one check that reads use (the key, the
scenario, a recording, a Zenoh config): a FIFO, a device or a directory is refused at once,
never opened for reading or waited on. ``generate_key(overwrite=True)`` replaces an existing
regular file and nothing else: a device node, a FIFO, a socket or a directory is refused, and
so is a symbolic link (the link is left alone, and so is what it points at: name the file
itself to replace it).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import stat
from pathlib import Path

from .codec import KEY_LEN
from .errors import LocalProtocolError

__all__ = ["DIRECTIONS", "DOWNLINK", "UPLINK", "VEHICLE_KEY_TAG", "derive_key", "generate_key",
           "load_key", "load_vehicle_keys", "open_regular", "read_key_file",
           "write_vehicle_key"]

VEHICLE_KEY_TAG = "stmpc-vehicle-key v1"
_MEMBER_ID = re.compile(r"(?!-$)[A-Za-z0-9_-]{0,32}")  # protocol.member.validate_controller_id
MEMBER_KEY_TAG = "stmpc-member-key v1"  # protocol.keyring


def _kind(mode: int) -> str:
    """What a file that is not regular is, for the one-line refusal."""
    return ("a directory" if stat.S_ISDIR(mode) else
            "a FIFO" if stat.S_ISFIFO(mode) else
            "a character device" if stat.S_ISCHR(mode) else
            "a block device" if stat.S_ISBLK(mode) else
            "a socket" if stat.S_ISSOCK(mode) else
            "a symbolic link" if stat.S_ISLNK(mode) else "a special file")


def open_regular(path: str | os.PathLike[str], what: str = "file") -> int:
    """A read-only descriptor on ``path`` if it names a regular file (a symbolic link to one
    is followed); else LocalProtocolError naming the path and what it is. The caller closes it.

    Rule: a device is never opened (stat first: opening one can have effects, and reading
    /dev/zero never ends), and the open is non-blocking: a FIFO with no writer would otherwise
    block it for ever, deaf to signals (the open is retried after each handler). The fstat
    after the open checks the file opened, not whatever the path names by then. On a regular
    file the flags change nothing.
    """
    try:
        if not stat.S_ISREG(mode := os.stat(path).st_mode):
            raise LocalProtocolError(f"{path}: not a regular file ({_kind(mode)}), so not a {what}")
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise LocalProtocolError(
            f"{path}: cannot open the {what}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode := os.fstat(fd).st_mode):  # swapped since the stat
        os.close(fd)
        raise LocalProtocolError(f"{path}: not a regular file ({_kind(mode)}), so not a {what}")
    return fd


def generate_key(path: str | os.PathLike[str], *, overwrite: bool = False,
                 key: bytes | None = None) -> Path:
    """Write a new 32-byte key from ``os.urandom`` (or ``key``, 32 given bytes: a derived
    key) to ``path`` (mode 0600); return the path.

    Refuses an existing file unless ``overwrite=True``; then an existing regular file is
    replaced (the new one still created 0600 rather than inheriting the old mode), and
    anything else (a symbolic link, a directory, a FIFO, a device, a socket) is refused,
    left as it was. An empty path names no file and is refused.
    """
    if key is not None and len(key) != KEY_LEN:
        raise LocalProtocolError(f"a key is exactly {KEY_LEN} bytes, got {len(key)}")
    return _write_secret(path, os.urandom(KEY_LEN) if key is None else bytes(key), overwrite)


def _write_secret(path: str | os.PathLike[str], data: bytes, overwrite: bool) -> Path:
    """``data`` to a new file at ``path``, mode 0600 (the rules of :func:`generate_key`)."""
    if not os.fspath(path):
        raise LocalProtocolError("the key file's path is empty; name the file to write")
    target = Path(path)
    try:
        mode: int | None = os.lstat(target).st_mode
    except FileNotFoundError:
        mode = None
    except OSError as exc:
        raise LocalProtocolError(f"{target}: cannot create the key file: {exc.strerror}"
                                 ) from None
    if mode is not None and not stat.S_ISREG(mode):
        raise LocalProtocolError(
            f"{target}: not a regular file ({_kind(mode)}); refusing to replace it with a key"
            + (" (name the file it points to)" if stat.S_ISLNK(mode) else ""))
    if overwrite and mode is not None:
        try:
            target.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise LocalProtocolError(f"{target}: cannot replace the key file: {exc}") from None
    try:
        fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise LocalProtocolError(
            f"{target}: file exists; refusing to overwrite a key"
        ) from None
    except OSError as exc:
        raise LocalProtocolError(f"{target}: cannot create the key file: {exc}") from None
    try:
        os.fchmod(fd, 0o600)  # the umask may have cleared bits, never added them; be explicit
        written = os.write(fd, data)
        if written != len(data):
            raise LocalProtocolError(f"{target}: short write ({written} of {len(data)} bytes)")
    finally:
        os.close(fd)
    return target


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path``.

    Raises LocalProtocolError naming the path if the file is missing, is not a regular file,
    can be read or written by its group or others, or does not hold exactly 32 bytes.
    """
    source = Path(path)
    data = _read_secret(source, KEY_LEN + 1)
    if data.startswith(VEHICLE_KEY_TAG.encode()):
        raise LocalProtocolError(
            f"{source}: one vehicle's key file (stmpc keygen --derive), not the fleet key: "
            "only `stmpc vehicle` takes it")
    if data.startswith(MEMBER_KEY_TAG.encode()):
        raise LocalProtocolError(
            f"{source}: one fleet member's key file (stmpc keygen --member), not the fleet "
            "key: only `stmpc controller` takes it")
    if len(data) != KEY_LEN:
        raise LocalProtocolError(
            f"{source}: holds {len(data)}{'+' if len(data) > KEY_LEN else ''} bytes, "
            f"a key is exactly {KEY_LEN}"
        )
    return data


def _read_secret(source: Path, limit: int) -> bytes:
    """At most ``limit`` bytes of a key file that only its owner can access."""
    fd = open_regular(source, "key file")
    try:
        info = os.fstat(fd)  # the file we opened, not whatever the path points at later
        if info.st_mode & 0o077:
            raise LocalProtocolError(
                f"{source}: mode {stat.S_IMODE(info.st_mode):04o} lets group or others access "
                "the key; run chmod 600 on it"
            )
        return os.read(fd, limit)
    finally:
        os.close(fd)


UPLINK = "uplink"  # what a vehicle signs: its states, statuses and whois answers
DOWNLINK = "downlink"  # what a controller signs: trajectories
DIRECTIONS = (UPLINK, DOWNLINK)


def derive_key(fleet_key: bytes, vehicle_id: str, direction: str,
               controller_id: str = "") -> bytes:
    """The 32-byte MAVLink signing key of one vehicle and one direction (HMAC-SHA256 of the
    fleet key)::

        key = HMAC-SHA256(fleet_key, "stmpc-link-key:v2:" | direction | ":" | vehicle_id
                          | ":" | controller_id)

    ``direction`` is :data:`UPLINK` (the vehicle signs its states and statuses with it) or
    :data:`DOWNLINK` (a controller signs the vehicle's trajectories). ``controller_id`` names
    the controller of a downlink key; "" (the only id today) for the uplink and for a fleet
    served by one controller identity.

    So a key that signs trajectories makes no valid state and the reverse, a frame signed for
    one vehicle fails every other vehicle's check, and each process holds only the keys of
    its own role (docs/access_control.md).
    """
    if len(fleet_key) != KEY_LEN:
        raise LocalProtocolError(f"fleet key: expected {KEY_LEN} bytes, got {len(fleet_key)}")
    if not vehicle_id:
        raise LocalProtocolError("derive_key: empty vehicle id")
    if direction not in DIRECTIONS:
        raise LocalProtocolError(f"derive_key: direction {direction!r} is not one of "
                                 f"{', '.join(DIRECTIONS)}")
    if direction == UPLINK and controller_id:
        raise LocalProtocolError("derive_key: an uplink key names no controller")
    if ":" in controller_id:
        raise LocalProtocolError("derive_key: a controller id has no ':'")
    info = f"stmpc-link-key:v2:{direction}:{vehicle_id}:{controller_id}".encode()
    return hmac.new(fleet_key, info, hashlib.sha256).digest()


def write_vehicle_key(path: str | os.PathLike[str], fleet_key: bytes, vehicle_id: str, *,
                      overwrite: bool = False, more: str = "") -> Path:
    """One vehicle's key file: everything ``stmpc vehicle --vehicle-id VEHICLE`` needs, and
    nothing another vehicle or a controller could sign with. Mode 0600; its first line::

        stmpc-vehicle-key v1 <vehicle id> <uplink key, 64 hex> <downlink key, 64 hex>

    The uplink key signs its states and statuses, the downlink key verifies its trajectories
    from the lone default controller (:func:`derive_key`, controller id ""). With it, the
    vehicle holds no fleet key: it can sign no other vehicle's frames, and no trajectory that
    passes a controller's or another vehicle's check. ``more``: the lines after it, ``member
    <id or -> <its downlink key for this vehicle, 64 hex> <its announcement public key, 64
    hex>``, one per fleet member that may serve it (protocol.keyring.write_group_vehicle_key).
    """
    if not vehicle_id or any(c.isspace() for c in vehicle_id):
        raise LocalProtocolError(f"vehicle id {vehicle_id!r}: empty or with whitespace")
    up = derive_key(fleet_key, vehicle_id, UPLINK)
    down = derive_key(fleet_key, vehicle_id, DOWNLINK)
    line = f"{VEHICLE_KEY_TAG} {vehicle_id} {up.hex()} {down.hex()}\n"
    return _write_secret(path, (line + more).encode(), overwrite)


VehicleKeyFile = tuple[str, bytes, bytes, dict[str, tuple[bytes, bytes]]]


def read_key_file(path: str | os.PathLike[str]) -> VehicleKeyFile | bytes:
    """What a key file holds: the fleet key (32 bytes), or one vehicle's key file as
    ``(vehicle id, uplink key, downlink key, {member id: (downlink key, public key)})``
    (:func:`write_vehicle_key`); LocalProtocolError naming the path for anything else."""
    source = Path(path)
    data = _read_secret(source, 1 << 20)
    if not data.startswith(VEHICLE_KEY_TAG.encode()):
        return load_key(source)
    bad = LocalProtocolError(f"{source}: not a line `{VEHICLE_KEY_TAG} VEHICLE HEX64 HEX64`"
                             " and lines `member ID HEX64 HEX64`")
    members: dict[str, tuple[bytes, bytes]] = {}
    try:
        first, *rest = data.decode("ascii").splitlines()
        tag_v, tag_n, vid, up, down = first.split()
        keys = bytes.fromhex(up), bytes.fromhex(down)
        for line in rest:
            word, chunk, dk, pk = line.split()
            cid = "" if chunk == "-" else chunk
            if word != "member" or cid in members or not _MEMBER_ID.fullmatch(cid):
                raise ValueError(line)
            members[cid] = bytes.fromhex(dk), bytes.fromhex(pk)
            if not cid and members[cid][0] != bytes.fromhex(down):
                raise ValueError(line)  # "-" is the first line's own key, or nothing
    except ValueError:
        raise bad from None
    if f"{tag_v} {tag_n}" != VEHICLE_KEY_TAG or any(
            len(k) != KEY_LEN for k in (*keys, *(x for m in members.values() for x in m))):
        raise bad
    return vid, keys[0], keys[1], members


def load_vehicle_keys(path: str | os.PathLike[str], vehicle_id: str) -> tuple[bytes, bytes]:
    """(uplink, downlink) keys of ``vehicle_id``: from its own key file
    (:func:`write_vehicle_key`), or derived from a fleet key file. A vehicle key file made for
    another vehicle is refused, naming both ids."""
    held = read_key_file(path)
    if isinstance(held, bytes):
        return derive_key(held, vehicle_id, UPLINK), derive_key(held, vehicle_id, DOWNLINK)
    vid, up, down, _ = held
    if vid != vehicle_id:
        raise LocalProtocolError(
            f"{path}: the key file of vehicle {vid}, not of {vehicle_id} (--vehicle-id)")
    return up, down
