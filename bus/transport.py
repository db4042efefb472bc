"""Zenoh at the edge: session configuration, key names, and the flags every node shares.

Defaults (what `make demo` needs, no router, no config file): peer mode, the vehicle listens
on an explicit loopback endpoint and the others connect to it, multicast scouting off.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "CONTROLLER_SYSID",
    "DEFAULT_ENDPOINT",
    "VEHICLE_SYSID",
    "Keys",
    "TransportOptions",
    "add_transport_flags",
    "options_from_args",
    "zenoh_config",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

# MAVLink system ids of the two roles (the vehicle id is in the key names)
VEHICLE_SYSID = 1
CONTROLLER_SYSID = 255


@dataclass(frozen=True)
class Keys:
    """Every key carries the vehicle id: a fleet is more vehicles on the same bus."""

    vehicle_id: str = "auv1"

    @property
    def state(self) -> str:
        return f"stmpc/{self.vehicle_id}/state"

    @property
    def status(self) -> str:
        return f"stmpc/{self.vehicle_id}/status"

    @property
    def trajectory(self) -> str:
        return f"stmpc/{self.vehicle_id}/trajectory"

    @property
    def vehicle_alive(self) -> str:
        return f"stmpc/{self.vehicle_id}/alive/vehicle"

    @property
    def controller_alive(self) -> str:
        return f"stmpc/{self.vehicle_id}/alive/controller"


@dataclass(frozen=True)
class TransportOptions:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None


def zenoh_config(opts: TransportOptions):
    """A zenoh.Config: the JSON5 file if given, then the flags on top of it."""
    import zenoh

    if opts.config_file:
        conf = zenoh.Config.from_file(str(Path(opts.config_file)))
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.mode == "client" and not opts.config_file:
        # #11 (routers): a client waits for its router at open, and after an outage comes
        # back within ~0.5 s of the router (default backoff: 1 s .. 4 s)
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 500, "
                                           "period_increase_factor: 1.5}")
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    return conf


def add_transport_flags(p: argparse.ArgumentParser, *, listens: bool) -> None:
    """The Zenoh examples' flags. ``listens``: the default role (vehicle listens)."""
    p.add_argument("--mode", choices=["peer", "client", "router"], default="peer")
    # every value checked when parsed (bus.args): one line and exit 2, never a traceback
    from bus.args import connect_endpoint, listen_endpoint, regular_file, vehicle_id

    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   type=connect_endpoint)
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   type=listen_endpoint)
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config",
                   type=regular_file("Zenoh config"))
    p.add_argument("--vehicle-id", default="auv1", type=vehicle_id)
    p.set_defaults(_listens=listens)


def options_from_args(a: argparse.Namespace) -> TransportOptions:
    connect = tuple(a.connect or ())
    listen = tuple(a.listen or ())
    if not connect and not listen and not a.zenoh_config:
        if a._listens:
            listen = (DEFAULT_ENDPOINT,)
        else:
            connect = (DEFAULT_ENDPOINT,)
    return TransportOptions(a.mode, connect, listen, a.zenoh_config)
