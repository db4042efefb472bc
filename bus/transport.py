"""Zenoh at the edge: session configuration, key names, and the flags every node shares.

Defaults (what `make demo` needs, no router, no config file): peer mode, the vehicle listens
on an explicit loopback endpoint and the others connect to it, multicast scouting off.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "CONTROLLER_SYSID",
    "DEFAULT_ENDPOINT",
    "VEHICLE_SYSID",
    "Keys",
    "TransportOptions",
    "add_transport_flags",
    "close_quietly",
    "config_source",
    "controllers_alive",
    "options_from_args",
    "quiet_session",
    "stream_age_window_s",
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
    def attest(self) -> str:
        """Where a controller publishes its attestations (protocol.attest), shore-side."""
        return f"stmpc/{self.vehicle_id}/attest"

    @property
    def vehicle_alive(self) -> str:
        return f"stmpc/{self.vehicle_id}/alive/vehicle"

    @property
    def controller_alive(self) -> str:
        return f"stmpc/{self.vehicle_id}/alive/controller"

    @property
    def vehicle_ended(self) -> str:
        """A liveliness token the vehicle declares when its run is over, just before its
        ``vehicle_alive`` token goes: liveliness is not subject to the link emulator's loss
        (the END status is), so the others can tell a finished run from a frozen vehicle."""
        return f"stmpc/{self.vehicle_id}/ended"


@dataclass(frozen=True)
class TransportOptions:
    """``mode`` None: the config file's mode (else peer). ``use_env``: with no config file,
    read the one ``$ZENOH_CONFIG`` names, as Zenoh's own ``Config.from_env`` does."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    use_env: bool = True
    open_timeout_ms: int = 2000  # Zenoh's session open (bus.timeouts: from the link)


# Rule: every listener on loopback unless an endpoint is given. A peer's Zenoh default is
# tcp/[::]:0 (all interfaces) even when it only connects, and a router's tcp/[::]:7447.
LOOPBACK_LISTEN = {"peer": "tcp/127.0.0.1:0", "router": "tcp/127.0.0.1:7447"}


# Rule: no peer can make a node hold a huge message. Zenoh reassembles a fragmented message
# up to transport/link/rx/max_message_size (default 1 GiB) before anyone sees it: six 100 MB
# puts cost a subscriber 100s of MB although every frame of ours is <= 280 bytes. Past this
# size a message is dropped by Zenoh's receiver, and the link stays up.
RX_MAX_MESSAGE_BYTES = 1024 * 1024


def bound_messages(conf, text: str = "") -> None:
    """Cap what one message may cost this node (above), unless a config file chose."""
    if "max_message_size" not in text:
        conf.insert_json5("transport/link/rx/max_message_size", str(RX_MAX_MESSAGE_BYTES))


def config_source(opts: TransportOptions) -> str | None:
    """The config file in force: --zenoh-config, else $ZENOH_CONFIG (if use_env), else None."""
    if opts.config_file:
        return opts.config_file
    env = os.environ.get("ZENOH_CONFIG") if opts.use_env else None
    return env or None


def zenoh_config(opts: TransportOptions):
    """A zenoh.Config: the JSON5 file if given (or named by $ZENOH_CONFIG), then the flags on
    top of it. The file's mode is kept unless ``opts.mode`` is set; a peer or router that
    would listen on Zenoh's all-interfaces default listens on loopback instead."""
    import zenoh

    source = config_source(opts)
    if source:
        conf = zenoh.Config.from_file(str(Path(source)))
        # Rule: multicast scouting (a UDP listener on every interface, which announces the
        # node and joins any peer on the LAN) stays off unless the file itself configures it
        text = Path(source).read_text(errors="replace")
        if "multicast" not in text:
            conf.insert_json5("scouting/multicast/enabled", "false")
        bound_messages(conf, text)
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        bound_messages(conf)
        # a frozen peer's reconnect attempt does not hold close() for 10 s (docs/zenoh)
        conf.insert_json5("transport/unicast/open_timeout", str(int(opts.open_timeout_ms)))
        # a peer whose link broke (its peer was frozen, restarted) is back within ~1 s, not
        # Zenoh's 1..4 s backoff: the vehicle drifts in failsafe meanwhile
        conf.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 1000, "
                                           "period_increase_factor: 2}")
    if opts.mode is not None or not source:
        conf.insert_json5("mode", json.dumps(opts.mode or "peer"))
    mode = json.loads(conf.get_json("mode") or '"peer"') or "peer"
    if opts.mode == "client" and not source:
        # Routers: a client waits for its router at open, and after an outage comes
        # back within ~0.5 s of the router (default backoff: 1 s .. 4 s)
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 500, "
                                           "period_increase_factor: 1.5}")
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    elif mode in LOOPBACK_LISTEN and _listen_unset(conf):
        conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_LISTEN[mode]]))
    return conf


def _listen_unset(conf) -> bool:
    """True if ``conf`` listens where Zenoh's defaults would (nobody chose an endpoint)."""
    import zenoh

    return conf.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints")


def close_quietly(session, log=None) -> None:
    """Close a Zenoh session; never raise. Zenoh's close has a hard-coded 10 s timeout and
    raises ``ZError: close operation timed out!`` (e.g. a peer frozen with full buffers); the
    session is closed anyway, and a node must still write its report."""
    import sys

    try:
        session.close()
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError, or anything else at teardown
        print(f"stmpc: zenoh close: {exc}", file=log or sys.stderr)


def stream_age_window_s(link, time_scale: float = 1.0, skew_s: float = 1.0) -> float:
    """How old (wall s) the first signed frame of a new stream may be (Codec's
    ``new_stream_max_age_s``): the link's round trip (a ``model.link.LinkProfile``) three
    times over, plus ``skew_s`` for the two hosts' clocks. Not 60 s: a frame recorded a
    minute ago, replayed to a freshly started node, must not open a stream."""
    return skew_s + 3 * link.round_trip_s() * time_scale


@contextlib.contextmanager
def quiet_session(conf):
    """``with quiet_session(conf) as session``: zenoh.open, and a close that never raises."""
    import zenoh

    session = zenoh.open(conf)
    try:
        yield session
    finally:
        close_quietly(session)


def controllers_alive(session, keys: Keys, timeout_s: float = 0.5) -> bool:
    """Whether any controller liveliness token for this vehicle is still on the bus."""
    try:
        replies = session.liveliness().get(keys.controller_alive, timeout=timeout_s)
        return any(r.ok is not None for r in replies)
    except Exception:  # noqa: BLE001 - a session closing under us: nobody is proven alive
        return False


def add_transport_flags(p: argparse.ArgumentParser, *, listens: bool) -> None:
    """The Zenoh examples' flags. ``listens``: the default role (vehicle listens)."""
    p.add_argument("--mode", choices=["peer", "client", "router"], default=None,
                   help="default: the config file's mode, else peer")
    # every value checked when parsed (bus.args): one line and exit 2, never a traceback
    from stmpc.bus.args import connect_endpoint, listen_endpoint, regular_file, vehicle_id

    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   type=connect_endpoint,
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447; repeatable")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   type=listen_endpoint,
                   help="Zenoh endpoint to listen on (port 0: any free port); repeatable")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config",
                   type=regular_file("Zenoh config"))
    p.add_argument("--vehicle-id", default="auv1", type=vehicle_id,
                   help="the vehicle's id, the <id> in the keys stmpc/<id>/... (default auv1)")
    from stmpc.bus.args import nonneg_float
    p.add_argument("--link-rtt-ms", type=nonneg_float, default=0.0, metavar="MS",
                   help="the link's round trip (ms; default 0, loopback): the session open, "
                        "whois and lease timeouts grow with it (docs/fleet.md)")
    p.add_argument("--allow-remote", action="store_true",
                   help="let --listen (or a bridge's --host) be an address other hosts can "
                        "reach; without it only loopback is accepted")
    p.set_defaults(_listens=listens)


def options_from_args(a: argparse.Namespace) -> TransportOptions:
    """The transport flags; CliError for a --listen off loopback without --allow-remote."""
    from stmpc.bus.args import refuse_remote

    connect = tuple(a.connect or ())
    listen = tuple(a.listen or ())
    refuse_remote("--listen", listen, getattr(a, "allow_remote", False))
    if not connect and not listen and not a.zenoh_config and not os.environ.get("ZENOH_CONFIG"):
        if a._listens:
            listen = (DEFAULT_ENDPOINT,)
        else:
            connect = (DEFAULT_ENDPOINT,)
    from stmpc.bus.timeouts import LinkTimeouts
    rtt_ms = getattr(a, "link_rtt_ms", 0.0) or 0.0
    return TransportOptions(a.mode, connect, listen, a.zenoh_config,
                            open_timeout_ms=LinkTimeouts(rtt_ms / 1000).open_timeout_ms)
