"""What a process holds: a keyring, from the fleet key or from a member's own key file.

Whoever keeps the fleet key issues each fleet member (a ``controller --fleet`` process) its own
key file, and each vehicle its own (:mod:`protocol.keys`), so that no member or vehicle holds
the fleet key. A *group* is a set of members and the vehicles they may serve; every file of a
group names the same members.

A member's key file (``stmpc keygen --member ID FLEET_KEY OUT``), text, mode 0600::

    stmpc-member-key v1 <its id, or - for "">
    seed <its Ed25519 seed, 64 hex>                       (announcements and attestations)
    member <id or -> <public key, 64 hex>                 (one per member of the group)
    vehicle <id> <uplink key, 64 hex> <downlink key, 64 hex>  (one per vehicle it may serve)

The downlink key is the vehicle's for this member (``derive_key(fleet, vehicle, "downlink",
id)``): it signs plans that only that vehicle accepts, and only while this member holds its
lease. The uplink key checks the vehicle's states (MAVLink signing is an HMAC: it could sign
them too, as the fleet key could; docs/access_control.md says what that leaves an insider).

Rules that follow:
- A member's view verifies the announcements of the members its file names only (the others
  fail, counted ``bad``), so with consistent files every view is over the same group and
  computes the same holder; a vehicle's file names the same members (``keygen --derive V
  FLEET_KEY OUT --controller-id ...``).
- A member serves only the vehicles its file names: a vehicle not in it cannot prove itself
  to it (no uplink key), so it is never admitted there.
- A :class:`FleetKeyring` (the fleet key file) holds every key of every id: the issuer's, and
  what ``stmpc fleet-sim`` (many vehicles in one process) and a lone default controller use.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path

from .attest import _public_bytes, attest_seed
from .errors import LocalProtocolError
from .keys import (
    read_key_file,
    DOWNLINK,
    MEMBER_KEY_TAG,
    UPLINK,
    _read_secret,
    _write_secret,
    derive_key,
    load_key,
    write_vehicle_key,
)
from .member import MemberKeys, validate_controller_id

__all__ = ["MEMBER_KEY_TAG", "FleetKeyring", "Keyring", "load_controller_keyring",
           "load_vehicle_lease", "write_group_vehicle_key", "write_member_key"]

MAX_FILE = 8 << 20  # a member of 50 000 vehicles: ~7 MB
_HEX = re.compile(r"^[0-9a-f]{64}$")
_VEHICLE_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")  # bus.args.validate_vehicle_id


def _chunk(cid: str) -> str:
    return cid or "-"


def _cid(chunk: str) -> str:
    return validate_controller_id("" if chunk == "-" else chunk)


class Keyring:
    """The keys one member holds (from its own key file): its id, its seed, the group's
    public keys, and per vehicle it may serve the uplink key and its own downlink key."""

    member_id: str | None

    def __init__(self, member_id: str, seed: bytes, publics: dict[str, bytes],
                 vehicles: dict[str, tuple[bytes, bytes]]) -> None:
        self.member_id = member_id
        self._seed = seed
        self._vehicles = vehicles
        self.member_keys = MemberKeys.from_parts(publics, (member_id, seed))

    def uplink(self, vehicle_id: str) -> bytes | None:
        """The key ``vehicle_id``'s states verify with (None: not a vehicle of this file)."""
        held = self._vehicles.get(vehicle_id)
        return None if held is None else held[0]

    def downlink(self, vehicle_id: str, controller_id: str) -> bytes | None:
        held = self._vehicles.get(vehicle_id)
        return None if held is None or controller_id != self.member_id else held[1]

    def attest_seed(self, controller_id: str) -> bytes:
        if controller_id != self.member_id:
            raise LocalProtocolError(f"the key file of member {_chunk(self.member_id)}, not of "
                                     f"{_chunk(controller_id)} (--controller-id)")
        return self._seed

    @property
    def vehicles(self) -> frozenset[str] | None:  # type: ignore[override]
        """The ids it may serve (None: a fleet keyring, every id)."""
        return frozenset(self._vehicles)


class FleetKeyring(Keyring):
    """Every key of every id, derived from the fleet key."""

    member_id = None  # (no one member's)
    vehicles = None  # (every id's)

    def __init__(self, fleet_key: bytes) -> None:  # noqa: D107 - no super(): derives on use
        self._fleet = fleet_key
        self.member_keys = MemberKeys(fleet_key)

    def uplink(self, vehicle_id: str) -> bytes | None:
        return derive_key(self._fleet, vehicle_id, UPLINK)

    def downlink(self, vehicle_id: str, controller_id: str) -> bytes | None:
        return derive_key(self._fleet, vehicle_id, DOWNLINK, controller_id)

    def attest_seed(self, controller_id: str) -> bytes:
        return attest_seed(self._fleet, controller_id)


def write_member_key(path: str | os.PathLike[str], fleet_key: bytes, member_id: str,
                     members: Iterable[str], vehicles: Iterable[str], *,
                     overwrite: bool = False) -> Path:
    """Member ``member_id``'s key file (the format above); ``members``: its group (it is
    added if missing), ``vehicles``: the ids it may serve."""
    member_id = validate_controller_id(member_id)
    group = list(dict.fromkeys([*(validate_controller_id(c) for c in members), member_id]))
    ids = list(dict.fromkeys(vehicles))
    if not all(_VEHICLE_ID.fullmatch(v) for v in ids):
        raise LocalProtocolError("a vehicle id is 1 to 64 characters of A-Z a-z 0-9 _ -")
    seed = attest_seed(fleet_key, member_id)
    lines = [f"{MEMBER_KEY_TAG} {_chunk(member_id)}", f"seed {seed.hex()}"]
    lines += [f"member {_chunk(c)} {_public_bytes(attest_seed(fleet_key, c)).hex()}"
              for c in group]
    lines += [f"vehicle {v} {derive_key(fleet_key, v, UPLINK).hex()} "
              f"{derive_key(fleet_key, v, DOWNLINK, member_id).hex()}" for v in ids]
    data = ("\n".join(lines) + "\n").encode()
    if len(data) > MAX_FILE:
        raise LocalProtocolError(f"a member key file of {len(ids)} vehicles is over "
                                 f"{MAX_FILE >> 20} MB; split the group")
    return _write_secret(path, data, overwrite)


def write_group_vehicle_key(path: str | os.PathLike[str], fleet_key: bytes, vehicle_id: str,
                            members: Iterable[str], *, overwrite: bool = False) -> Path:
    """``vehicle_id``'s own key file (protocol.keys.write_vehicle_key) with a ``member`` line
    for each of ``members``: the vehicle then runs under their leases."""
    more = "".join(
        f"member {_chunk(c)} {derive_key(fleet_key, vehicle_id, DOWNLINK, c).hex()} "
        f"{_public_bytes(attest_seed(fleet_key, c)).hex()}\n"
        for c in dict.fromkeys(validate_controller_id(c) for c in members))
    return write_vehicle_key(path, fleet_key, vehicle_id, overwrite=overwrite, more=more)


def _parse_member(source: Path, data: bytes) -> Keyring:
    try:
        lines = data.decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise LocalProtocolError(f"{source}: not a member key file (not ASCII)") from None
    head = lines[0].split() if lines else []
    if len(head) != 3 or f"{head[0]} {head[1]}" != MEMBER_KEY_TAG:
        raise LocalProtocolError(f"{source}:1: not `{MEMBER_KEY_TAG} ID`")
    seed: bytes | None = None
    publics: dict[str, bytes] = {}
    vehicles: dict[str, tuple[bytes, bytes]] = {}
    try:
        member_id = _cid(head[2])
        for n, line in enumerate(lines[1:], 2):
            f = line.split()
            ok = bool(f) and all(_HEX.match(x) for x in f[2 if f[0] != "seed" else 1:])
            if ok and f[0] == "seed" and len(f) == 2 and seed is None:
                seed = bytes.fromhex(f[1])
            elif ok and f[0] == "member" and len(f) == 3 and _cid(f[1]) not in publics:
                publics[_cid(f[1])] = bytes.fromhex(f[2])
            elif (ok and f[0] == "vehicle" and len(f) == 4 and f[1] not in vehicles
                  and _VEHICLE_ID.fullmatch(f[1])):
                vehicles[f[1]] = bytes.fromhex(f[2]), bytes.fromhex(f[3])
            else:
                raise LocalProtocolError(
                    f"{source}:{n}: not `seed HEX64`, `member ID HEX64` or "
                    "`vehicle ID HEX64 HEX64` (or a second seed, a member or a vehicle twice, "
                    "a vehicle id outside [A-Za-z0-9_-]{1,64})")
    except LocalProtocolError as exc:
        if str(exc).startswith(str(source)):
            raise
        raise LocalProtocolError(f"{source}: {exc}") from None
    if seed is None:
        raise LocalProtocolError(f"{source}: no `seed` line")
    if publics.get(member_id, _public_bytes(seed)) != _public_bytes(seed):
        raise LocalProtocolError(f"{source}: its own member line is not its seed's public key")
    publics[member_id] = _public_bytes(seed)
    return Keyring(member_id, seed, publics, vehicles)


def load_controller_keyring(path: str | os.PathLike[str], controller_id: str | None
                            ) -> Keyring:
    """A controller's keys: from a member's key file (which must be ``controller_id``'s; None:
    any member's), or derived from the fleet key file; LocalProtocolError naming the path
    otherwise."""
    source = Path(path)
    data = _read_secret(source, MAX_FILE + 1)
    if data.startswith(MEMBER_KEY_TAG.encode()):
        if len(data) > MAX_FILE:
            raise LocalProtocolError(f"{source}: larger than {MAX_FILE >> 20} MB")
        ring = _parse_member(source, data)
        if controller_id is not None:
            ring.attest_seed(controller_id)  # its own id, or a one-line refusal
        return ring
    return FleetKeyring(load_key(source))  # (or its one-line refusal: a vehicle's file, ...)


def load_vehicle_lease(path: str | os.PathLike[str], vehicle_id: str
                       ) -> tuple[Callable[[str], bytes | None], MemberKeys] | None:
    """What a vehicle needs to run under the fleet's leases (vehicle_sim.lease): its downlink
    key for each member, and the members' announcement keys. From the fleet key file (every
    member), or from its own key file's ``member`` lines (those members only; "" keeps the
    first line's key, the lone default controller's). None: its key file names no member, so
    it takes plans from the lone default controller only, as before leases."""
    held = read_key_file(path)
    if isinstance(held, bytes):
        fleet = held
        return (lambda cid: derive_key(fleet, vehicle_id, DOWNLINK, cid)), MemberKeys(fleet)
    _, _, down, members = held
    if not members:
        return None
    keys = {cid: dk for cid, (dk, _) in members.items()}
    keys.setdefault("", down)
    return keys.get, MemberKeys.from_parts({cid: pk for cid, (_, pk) in members.items()})
