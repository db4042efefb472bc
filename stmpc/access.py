"""Zenoh access control for stmpc: who may publish what, enforced by Zenoh itself.

Two layers, both in the Zenoh 1.x session configuration (JSON5), written here for each role:

* **Authentication** (``transport/auth/usrpwd``): every session presents a user and password;
  the vehicle and the controller accept a transport only from a user in the dictionary file
  (``user:password`` per line). A session without credentials, or with a wrong password, gets
  no transport at all ("UsrPwd extension - Recv InitSyn. Expected extension." /
  "... Invalid password." in the acceptor's log).
* **Access control list** (``access_control``): ``default_permission: "deny"``; every
  authenticated subject may use the vehicle's keys ``stmpc/<vehicle>/**`` (subscribe,
  liveliness, queries), but a key that one identity owns may be written (``put``, ``delete``,
  ``liveliness_token``, ingress) only by that identity:

  =============================== ============ ==================
  key                             owner        enforced by
  =============================== ============ ==================
  ``stmpc/<v>/trajectory``        controller   the vehicle
  ``stmpc/<v>/alive/controller``  controller   the vehicle
  ``stmpc/<v>/state``, ``status`` vehicle      the controller
  ``stmpc/<v>/alive/vehicle``     vehicle      the controller
  =============================== ============ ==================

Where it is enforced: an ACL acts in the Zenoh node that has it configured, on the messages
crossing that node's own transports. There is no router here (the eclipse-zenoh Python package
ships no ``zenohd``): peers talk directly, the vehicle listens and the others connect to it,
so the rule that guards the vehicle lives in the vehicle's session (its ingress), and the rule
that guards the controller in the controller's. Peers in ``peer_to_peer`` routing do not forward
each other's samples, so a sample reaches the vehicle only over a transport the vehicle's own
ACL filters.

ACL semantics relied on (Zenoh 1.x, ``zenoh/src/net/routing/interceptor``): within one subject
a matching ``deny`` beats ``allow``; across the subjects a transport matches, one ``allow``
wins; a message no rule allows gets ``default_permission``. The wildcard subject ``anyone``
(no properties) matches every transport, the owner's subject only its username, so the owner
is allowed by its own policy while everyone else hits the deny of ``anyone``'s policy.

Run ``python -m stmpc.access DIR --endpoint tcp/127.0.0.1:7447`` to write the files; pass each
to its node with ``--zenoh-config FILE`` (docs/access_control.md).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stmpc.transport import DEFAULT_ENDPOINT, Keys

__all__ = [
    "ACL_MESSAGES",
    "ROLES",
    "Identity",
    "owned_keys",
    "acl_config",
    "session_config",
    "write_access_configs",
]

# Every message kind the Zenoh 1.x ACL filters (zenoh-config ``AclMessage``).
ACL_MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
)
# What writing a key means: a sample, its deletion, or a liveliness token on it.
_WRITES = ("put", "delete", "liveliness_token")

# vehicle and controller guard their inputs; recorder observes; intruder is an authenticated
# identity that is not the controller (for tests and demonstrations of the ACL).
ROLES = ("vehicle", "controller", "recorder", "intruder")
_GUARDS = ("vehicle", "controller")  # the roles whose session carries a dictionary and an ACL


@dataclass(frozen=True)
class Identity:
    """A Zenoh user/password pair (``transport/auth/usrpwd``)."""

    user: str
    password: str

    def __post_init__(self) -> None:
        for name, value in (("user", self.user), ("password", self.password)):
            # The dictionary file is "user:password" per line, trimmed: keep both parseable.
            if not value or value != value.strip() or any(c in value for c in ":\n\r"):
                raise ValueError(f"{name} must be non-empty, untrimmed, without ':' or newlines")


def owned_keys(keys: Keys, guard: str) -> dict[str, list[str]]:
    """The keys the ``guard`` role accepts writes on, by owner: {owner user: [key, ...]}."""
    if guard == "vehicle":
        return {"controller": [keys.trajectory, keys.controller_alive]}
    if guard == "controller":
        return {"vehicle": [keys.state, keys.status, keys.vehicle_alive]}
    raise ValueError(f"no ACL for role {guard!r} (guards: {', '.join(_GUARDS)})")


def acl_config(keys: Keys, owners: dict[str, list[str]], *,
               interfaces: Sequence[str] = ()) -> dict[str, Any]:
    """The ``access_control`` section: anyone may use ``stmpc/<vehicle>/**``; each owned key
    is written (ingress) only by its owner. ``interfaces``: the owners must also arrive on one
    of these network interfaces (e.g. the modem's); empty = any interface."""
    bus = f"stmpc/{keys.vehicle_id}/**"
    rules: list[dict[str, Any]] = [
        {"id": "bus", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": list(ACL_MESSAGES), "key_exprs": [bus]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]  # no property: matches every transport
    policies: list[dict[str, Any]] = []
    anyone_rules = ["bus"]
    for owner, owned in owners.items():
        rules.append({"id": f"only-{owner}-writes", "permission": "deny", "flows": ["ingress"],
                      "messages": list(_WRITES), "key_exprs": list(owned)})
        rules.append({"id": f"{owner}-writes", "permission": "allow", "flows": ["ingress"],
                      "messages": list(_WRITES), "key_exprs": list(owned)})
        subject: dict[str, Any] = {"id": owner, "usernames": [owner]}
        if interfaces:
            subject["interfaces"] = list(interfaces)
        subjects.append(subject)
        policies.append({"id": f"{owner}-policy", "rules": [f"{owner}-writes"],
                         "subjects": [owner]})
        anyone_rules.append(f"only-{owner}-writes")
    policies.append({"id": "anyone-policy", "rules": anyone_rules, "subjects": ["anyone"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def session_config(*, listen: Iterable[str] = (), connect: Iterable[str] = (),
                   identity: Identity | None = None, dictionary_file: str | Path | None = None,
                   access_control: dict[str, Any] | None = None) -> dict[str, Any]:
    """One session's configuration as a dict (what is written, as JSON, to a .json5 file).

    Multicast scouting is off (as in :func:`stmpc.transport.zenoh_config`); gossip stays on,
    which is how a recorder connected to the vehicle reaches the controller.
    """
    conf: dict[str, Any] = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}
    if listen := list(listen):
        conf["listen"] = {"endpoints": listen}
    if connect := list(connect):
        conf["connect"] = {"endpoints": connect}
    usrpwd: dict[str, Any] = {}
    if identity is not None:
        usrpwd.update(user=identity.user, password=identity.password)
    if dictionary_file is not None:
        usrpwd["dictionary_file"] = str(dictionary_file)
    if usrpwd:
        conf["transport"] = {"auth": {"usrpwd": usrpwd}}
    if access_control is not None:
        conf["access_control"] = access_control
    return conf


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to a new file readable by its owner only (it holds passwords)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def _any_port(endpoint: str) -> str:
    """``tcp/HOST:PORT`` -> ``tcp/HOST:0``: listen on the same host, any free port."""
    head, sep, _port = endpoint.rpartition(":")
    if not sep or "/" not in head:
        raise ValueError(f"endpoint must look like proto/host:port, got {endpoint!r}")
    return f"{head}:0"


def write_access_configs(directory: str | Path, endpoint: str = DEFAULT_ENDPOINT,
                         vehicle_id: str = "auv1", *, access_control: bool = True,
                         interfaces: Sequence[str] = (),
                         identities: dict[str, Identity] | None = None) -> dict[str, Path]:
    """Write one Zenoh JSON5 config per role, and the dictionary, into ``directory``.

    Returns {role: path} for :data:`ROLES`, plus ``"dictionary"``. The vehicle listens on
    ``endpoint``; the others connect to it (and listen on the same host, any port, so gossip
    can join them). Passwords are random unless ``identities`` gives them. Every file is mode
    0600. ``access_control=False`` keeps authentication and drops the ACLs (a control case:
    then any authenticated identity may publish trajectories).
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    keys = Keys(vehicle_id)
    ids = {role: Identity(role, secrets.token_urlsafe(18)) for role in ROLES}
    ids.update(identities or {})
    dictionary = out / "credentials.txt"
    _write_private(dictionary, "".join(f"{i.user}:{i.password}\n" for i in ids.values()))
    paths: dict[str, Path] = {"dictionary": dictionary}
    for role in ROLES:
        guard = role in _GUARDS
        acl = (acl_config(keys, owned_keys(keys, role), interfaces=interfaces)
               if guard and access_control else None)
        conf = session_config(
            listen=[endpoint] if role == "vehicle" else [_any_port(endpoint)],
            connect=[] if role == "vehicle" else [endpoint],
            identity=ids[role], dictionary_file=dictionary.resolve() if guard else None,
            access_control=acl)
        path = out / f"{role}.json5"
        _write_private(path, f"// stmpc.access: Zenoh session config for the {role} "
                             f"(vehicle {vehicle_id!r})\n" + json.dumps(conf, indent=2) + "\n")
        paths[role] = path
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m stmpc.access", description=__doc__.split("\n")[0])
    p.add_argument("directory")
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help="where the vehicle listens")
    p.add_argument("--vehicle-id", default="auv1")
    p.add_argument("--interface", action="append", default=[], metavar="NAME",
                   help="owners must arrive on this network interface (repeatable)")
    p.add_argument("--no-acl", action="store_true", help="authentication only, no ACL")
    a = p.parse_args(argv)
    paths = write_access_configs(a.directory, a.endpoint, a.vehicle_id,
                                 access_control=not a.no_acl, interfaces=a.interface)
    print(json.dumps({role: str(path) for role, path in paths.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
