"""Signing keys: 32 random bytes in a file only its owner can read.

``generate_key`` creates the file with mode 0600 atomically (``O_CREAT | O_EXCL``), so there is
no moment at which another user could open it, and it never overwrites a key by accident.
``load_key`` refuses a file of the wrong length or one that its group or others can read or
write: a key anyone can read signs nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
from pathlib import Path

from .codec import KEY_LEN
from .errors import LocalProtocolError

__all__ = ["derive_key", "generate_key", "load_key"]


def generate_key(path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a new 32-byte key from ``os.urandom`` to ``path`` (mode 0600); return the path.

    Refuses an existing file unless ``overwrite=True`` (then the old file is replaced, and the
    new one is still created 0600 rather than inheriting the old mode).
    """
    target = Path(path)
    if overwrite:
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
            f"{target}: file exists; refusing to overwrite a key (pass overwrite=True)"
        ) from None
    except OSError as exc:
        raise LocalProtocolError(f"{target}: cannot create the key file: {exc}") from None
    try:
        os.fchmod(fd, 0o600)  # the umask may have cleared bits, never added them; be explicit
        data = os.urandom(KEY_LEN)
        written = os.write(fd, data)
        if written != KEY_LEN:
            raise LocalProtocolError(f"{target}: short write ({written} of {KEY_LEN} bytes)")
    finally:
        os.close(fd)
    return target


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path``.

    Raises LocalProtocolError naming the path if the file is missing, is not a regular file,
    can be read or written by its group or others, or does not hold exactly 32 bytes.
    """
    source = Path(path)
    try:
        # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer, for ever
        # and deaf to signals (the open is retried after each handler); here it returns at
        # once and the fstat below refuses it. On a regular file the flag changes nothing.
        fd = os.open(source, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise LocalProtocolError(
            f"{source}: cannot open the key file: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)  # the file we opened, not whatever the path points at later
        if not stat.S_ISREG(info.st_mode):
            kind = ("a directory" if stat.S_ISDIR(info.st_mode) else
                    "a FIFO" if stat.S_ISFIFO(info.st_mode) else "a special file")
            raise LocalProtocolError(f"{source}: not a regular file ({kind}), not a key file")
        if info.st_mode & 0o077:
            raise LocalProtocolError(
                f"{source}: mode {stat.S_IMODE(info.st_mode):04o} lets group or others access "
                "the key; run chmod 600 on it"
            )
        data = os.read(fd, KEY_LEN + 1)
    finally:
        os.close(fd)
    if len(data) != KEY_LEN:
        raise LocalProtocolError(
            f"{source}: holds {len(data)}{'+' if len(data) > KEY_LEN else ''} bytes, "
            f"a key is exactly {KEY_LEN}"
        )
    return data


def derive_key(fleet_key: bytes, vehicle_id: str) -> bytes:
    """The vehicle's own 32-byte signing key, derived from the fleet key (HMAC-SHA256).

    Both ends derive it from the one fleet key file and the vehicle id, so no per-vehicle file
    is needed, and a frame signed for one vehicle fails the signature check of every other.
    """
    if len(fleet_key) != KEY_LEN:
        raise LocalProtocolError(f"fleet key: expected {KEY_LEN} bytes, got {len(fleet_key)}")
    if not vehicle_id:
        raise LocalProtocolError("derive_key: empty vehicle id")
    return hmac.new(fleet_key, b"stmpc-vehicle-key:" + vehicle_id.encode(), hashlib.sha256).digest()
