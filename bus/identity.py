"""Who a vehicle is on the bus: its id (in every key name), its MAVLink system id, and the
start-up check that no other live session holds the same id.

Rules (stated once, here):
- A vehicle id is 1..64 characters of ``[A-Za-z0-9_-]``: no ``*``, ``$``, ``/`` or ``?``, so it
  is one chunk of a Zenoh key expression that matches itself only (``--vehicle-id '*'``
  would subscribe to every vehicle and mix their signing streams).
- MAVLink system ids: the controller signs as 255 (``CONTROLLER_SYSID``); a vehicle takes
  the one configured, else the digits its id ends with (``auv7`` -> 7, in 1..250), else one
  derived from the id (CRC-32 mod 250 + 1). A fleet simulator numbers its vehicles 1..250 in
  order. Past 250 vehicles system ids repeat: MAVLink 2 has one byte for it. What keeps the
  streams apart is then the per-vehicle signing key (``protocol.derive_key``) and the key
  names, never the system id: a frame signed for one vehicle fails the signature check of
  every other, whatever its system id says.
- A duplicate id is refused at start-up: before declaring its own liveliness token, a node
  asks the bus (``liveliness().get``) whether a token for the id is already alive. The check
  cannot see a node that starts at the same instant, nor one on a network it cannot reach.
"""

from __future__ import annotations

import re
import zlib
from typing import Any

# The one definition of a valid id (1..64 of [A-Za-z0-9_-]) lives with the other argument
# checks; it is re-exported here, where identity is decided.
from bus.args import validate_vehicle_id

__all__ = [
    "MAX_VEHICLE_SYSID",
    "IdentityError",
    "alive_elsewhere",
    "refuse_duplicate",
    "validate_vehicle_id",
    "vehicle_sysid",
]

MAX_VEHICLE_SYSID = 250  # 251..254 left free (ground tools), 255 the controller


class IdentityError(ValueError):
    """An id that cannot name a vehicle, or one already on the bus."""


def vehicle_sysid(vehicle_id: str, configured: int | None = None) -> int:
    """The MAVLink system id a vehicle signs with (see the module rules)."""
    if configured is not None:
        if not 1 <= configured <= MAX_VEHICLE_SYSID:
            raise IdentityError(f"system id {configured} is outside 1..{MAX_VEHICLE_SYSID}")
        return configured
    validate_vehicle_id(vehicle_id)
    digits = re.search(r"(\d+)$", vehicle_id)
    if digits and 1 <= int(digits.group(1)) <= MAX_VEHICLE_SYSID:
        return int(digits.group(1))
    return zlib.crc32(vehicle_id.encode()) % MAX_VEHICLE_SYSID + 1


def alive_elsewhere(session: Any, key: str, timeout_s: float = 1.0) -> list[str]:
    """Keys of live liveliness tokens matching ``key`` (ask BEFORE declaring your own: the
    session's own token is reported too)."""
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s)
            if r.ok is not None]


def refuse_duplicate(session: Any, key: str, vehicle_id: str, timeout_s: float = 1.0) -> None:
    """IdentityError if another live session already holds ``key`` (a vehicle's token)."""
    if alive_elsewhere(session, key, timeout_s):
        raise IdentityError(f"vehicle id {vehicle_id!r} is already on the bus ({key} is "
                            "alive); refusing to start a second vehicle with it")
