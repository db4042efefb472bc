"""`stmpc foxglove` and `stmpc gcs` (registered by stmpc.cli).

Both print, with ``--print-ready``, ``{"listening": ...}`` once bound and ``{"ready": true}``
once following the bus (with ``--until-vehicle-leaves``: once the vehicle is seen; with
``foxglove --wait-client``: once a client subscribed to its pose), then their summary as the
last stdout line when they end (SIGINT, SIGTERM, or the vehicle left).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import sys
from typing import Any

from stmpc.bus.args import CliError, vehicle_id
from stmpc.bus.cli import check_zenoh_config, scenario_name, stop_on_signals
from stmpc.bus.transport import Keys, add_transport_flags, options_from_args

__all__ = ["add_bridge_parsers", "mavlink_endpoint", "server_port", "sysid_entry"]


def _emit(obj: dict[str, Any]) -> None:
    try:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()
    except OSError:  # nobody reads any more (the demo was stopped)
        pass


def server_port(text: str) -> int:
    """``type=`` for a TCP port to listen on: 0 (any free port) to 65535."""
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0..65535 (0: any), got {value}")
    return value


def mavlink_endpoint(text: str) -> str:
    """``type=`` for a MAVLink UDP endpoint: ``udpout:HOST:PORT`` or ``udpin:HOST:PORT``,
    HOST an IPv4 address (pymavlink's syntax)."""
    kind, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if kind not in ("udpout", "udpin") or not host or not port:
        raise argparse.ArgumentTypeError(f"expected udpout:HOST:PORT or udpin:HOST:PORT, "
                                         f"got {text!r}")
    try:
        ipaddress.IPv4Address(host)
        number = int(port, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: HOST must be an IPv4 address and PORT "
                                         "an integer") from None
    if not 1 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a UDP port is 1..65535")
    return text


def sysid_entry(text: str) -> tuple[str, int]:
    """``type=`` for ``--sysid VID=N``: a vehicle id and a MAVLink system id 1..254."""
    vid, sep, n = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected VEHICLE_ID=SYSID, got {text!r}")
    try:
        value = int(n, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: SYSID must be an integer") from None
    if not 1 <= value <= 254:
        raise argparse.ArgumentTypeError(f"{text!r}: a MAVLink system id is 1..254")
    return vehicle_id(vid), value


def _gate(a: argparse.Namespace) -> Any:
    """The frame gate of ``--key`` (stmpc.bridges.verify), or one that shows every frame
    with ``--unverified``."""
    from stmpc.bridges.verify import FrameGate, attestation_gate

    if a.key is None and not a.unverified:
        raise CliError("--key FILE is required: a bridge shows only frames a controller "
                       "attested (a verify key: stmpc keygen --verify-key; --unverified shows "
                       "every frame, as received)")
    if a.key is None:
        print(f"stmpc {a.command}: warning: --unverified: frames are shown as received, "
              "forged ones included", file=sys.stderr, flush=True)
        return FrameGate(None)
    return attestation_gate(a.key)


def _scenario(name: str | None) -> Any | None:
    if not name:
        return None
    from stmpc.bus.cli import scenario_arg

    return scenario_arg(name)


def cmd_foxglove(a: argparse.Namespace) -> int:
    from stmpc.bridges.foxglove import run_foxglove_bridge

    from stmpc.bus.args import refuse_remote

    check_zenoh_config(a.zenoh_config)
    refuse_remote("--host", [a.host], a.allow_remote)
    gate = _gate(a)
    scenario = _scenario(a.scenario)
    stop = stop_on_signals()

    def listening(bridge: Any) -> None:
        print(f"foxglove: serving stmpc/** on {bridge.url()} (open {bridge.app_url()})",
              file=sys.stderr, flush=True)
        if a.print_ready:
            _emit({"listening": True, "port": bridge.port, "url": bridge.url(),
                   "app_url": bridge.app_url()})

    try:
        summary = run_foxglove_bridge(
            options_from_args(a), Keys(a.vehicle_id), scenario=scenario, host=a.host,
            port=a.port, until_vehicle_leaves=a.until_vehicle_leaves, wait_client=a.wait_client,
            stop=stop, on_listening=listening,
            on_ready=(lambda: _emit({"ready": True})) if a.print_ready else None, gate=gate)
    except RuntimeError as exc:  # the SDK: "Failed to bind port: Address already in use"
        raise CliError(f"--host {a.host} --port {a.port}: {exc}") from None
    _emit(summary)
    return 0


def cmd_gcs(a: argparse.Namespace) -> int:
    from stmpc.bridges.gcs import DEFAULT_OUT, run_gcs_bridge

    check_zenoh_config(a.zenoh_config)
    scenario = _scenario(a.scenario)
    sysids = dict(a.sysid or ())
    if len(set(sysids.values())) != len(sysids):
        raise CliError("--sysid: two vehicles given the same system id")
    gate = _gate(a)
    outs = a.out or [DEFAULT_OUT]
    stop = stop_on_signals()
    print(f"gcs: stmpc/** -> MAVLink common on {', '.join(outs)}", file=sys.stderr, flush=True)
    if a.print_ready:
        _emit({"listening": True, "outs": outs})
    summary = run_gcs_bridge(options_from_args(a), Keys(a.vehicle_id), outs=outs,
                             scenario=scenario, sysids=sysids,
                             until_vehicle_leaves=a.until_vehicle_leaves, stop=stop,
                             on_ready=(lambda: _emit({"ready": True})) if a.print_ready else None,
                             gate=gate)
    _emit(summary)
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    from stmpc.bus.cli import verify_key_file

    add_transport_flags(p, listens=False)
    trust = p.add_mutually_exclusive_group()
    trust.add_argument("--key", default=None, metavar="VERIFY_KEY", type=verify_key_file,
                       help="a controller's public verify key (stmpc keygen --verify-key; a "
                            "signing key is refused): show only frames a controller attested; "
                            "refused ones are counted and told to the operator")
    trust.add_argument("--unverified", action="store_true",
                       help="no key: show every frame as received (forged ones included)")
    p.add_argument("--scenario", default="seed", type=scenario_name,
                   help="for the plan, xi_f, the target and the commanded velocity")
    p.add_argument("--until-vehicle-leaves", action="store_true",
                   help="end when --vehicle-id's token goes away (as `stmpc record` does)")
    p.add_argument("--print-ready", action="store_true",
                   help='print {"listening": ...} and {"ready": true} on stdout')


def add_bridge_parsers(sub: Any) -> None:
    f = sub.add_parser("foxglove", help="serve the bus live to Foxglove (WebSocket, loopback)")
    _common(f)
    f.add_argument("--host", default="127.0.0.1", help="address to listen on (default loopback)")
    f.add_argument("--port", default=8765, type=server_port, help="0: any free port")
    f.add_argument("--wait-client", action="store_true",
                   help="hold the ready line until a client subscribes to the vehicle's pose")
    f.set_defaults(func=cmd_foxglove)

    g = sub.add_parser("gcs", help="serve the bus as MAVLink common to ground stations (UDP)")
    _common(g)
    g.add_argument("--out", action="append", default=None, type=mavlink_endpoint,
                   metavar="ENDPOINT", help="udpout:HOST:PORT (default udpout:127.0.0.1:14550); "
                                            "repeat for more")
    g.add_argument("--sysid", action="append", default=None, type=sysid_entry,
                   metavar="VID=N", help="the MAVLink system id of a vehicle")
    g.set_defaults(func=cmd_gcs)
