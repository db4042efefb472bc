"""Flags and start-up that every node process shares: scenario, key, link, signals.

Each node package (``vehicle_sim.cli``, ``controller.cli``, ``logs.cli``) builds its own
subcommand from these; the application (``stmpc.cli``) only registers them. Every flag is
checked by range when it is parsed (``bus.args``), the scenario and the key file included, so
a bad one is one line and exit 2 before any session opens.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
from typing import TYPE_CHECKING, Any

from stmpc.bus.args import (
    CliError,
    Parser,
    nonneg_int,
    one_line,
    open_regular,
    probability,
    run_main,
    seed_int,
    validate_vehicle_id,
)

if TYPE_CHECKING:
    from stmpc.model.link import LinkProfile
    from stmpc.model.scenario import Scenario

__all__ = [
    "CliError",
    "Parser",
    "add_node_flags",
    "check_lead",
    "check_zenoh_config",
    "fleet_key_file",
    "key_file",
    "vehicle_key_file",
    "link_from_args",
    "link_preset",
    "node_seed",
    "recording_file",
    "refuse_link",
    "run_main",
    "scenario_arg",
    "scenario_name",
    "stop_on_signals",
    "validate_vehicle_id",
]

node_seed = seed_int  # a seed of numpy's and random's generators: 0..2**32 - 1


def stop_on_signals() -> threading.Event:
    """SIGINT and SIGTERM set the returned event, and the command ends cleanly (the session
    closed, the file finished).

    Rule: the handler raises nothing and takes no lock: it writes one byte to a pipe, and a
    thread turns that into the event. An exception raised wherever the main thread happens to
    be (say, inside the writer's finish) could tear the file; a lock could deadlock against
    the very code it interrupted.
    """
    stop = threading.Event()
    read_fd, write_fd = os.pipe()

    def handler(signum: int, frame: Any) -> None:
        os.write(write_fd, b"\0")

    def relay() -> None:
        os.read(read_fd, 1)
        stop.set()

    threading.Thread(target=relay, name="signals", daemon=True).start()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def add_node_flags(p: argparse.ArgumentParser, *, vehicle: bool = False,
                   member: bool = False) -> None:
    """Scenario, signing and link flags of the vehicle, the controller and fleet-sim.
    ``vehicle``: its ``--key`` also takes the vehicle's own key file (``stmpc keygen
    --derive``); ``member``: a fleet member's own key file (``stmpc keygen --member``)."""
    p.add_argument("--scenario", default="seed", type=scenario_name,
                   help="scenario: a preset name (seed, current, ...) or a TOML file "
                        "(model/scenarios)")
    if vehicle:
        p.add_argument("--key", default=None, metavar="FILE", type=vehicle_key_file,
                       help="this vehicle's own key file (stmpc keygen --derive VEHICLE "
                            "FLEET_KEY OUT; no fleet key needed), or the 32-byte fleet key "
                            "file (mode 0600)")
    elif member:
        p.add_argument("--key", default=None, metavar="FILE", type=key_file,
                       help="this member's own key file (stmpc keygen --member ID FLEET_KEY "
                            "OUT; no fleet key needed), or the 32-byte fleet key file (mode "
                            "0600)")
    else:
        p.add_argument("--key", default=None, metavar="FILE", type=fleet_key_file,
                       help="32-byte fleet key file (mode 0600)")
    p.add_argument("--unsigned", action="store_true", help="no signing (tests of refusal only)")
    p.add_argument("--link", default=None, type=link_preset,
                   help="link preset for frames this node sends")
    p.add_argument("--loss", type=probability, default=0.0,
                   help="loss rate for frames it sends, in [0, 1)")


def scenario_arg(name: str) -> Scenario:
    """A scenario by preset name or path, or CliError (one line, exit 2)."""
    from stmpc.model.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(name)
    except ScenarioError as exc:
        raise CliError(f"scenario {name}: {exc}") from None
    except UnicodeDecodeError as exc:
        raise CliError(f"scenario {name}: not UTF-8 text (byte {exc.start})") from None
    why = _out_of_range(scenario)
    if why:
        raise CliError(f"scenario {name}: {why}")
    return scenario


def _out_of_range(s: Scenario) -> str | None:
    """Values the scenario parser lets through that no run can carry out (caught here, at the
    one door every command's scenario passes; model.scenario is the better home for them)."""
    end_ms = s.run.samples * s.run.period_ms
    if end_ms > 0xFFFFFFFF:
        return (f"run.samples: {s.run.samples} samples of {s.run.period_ms} ms end at "
                f"{end_ms} ms, past the wire's uint32 time_ms ({0xFFFFFFFF} ms, 49.7 days)")
    if not s.disturbance.bound < s.limits.input_norm_max:
        return (f"disturbance.bound: {s.disturbance.bound:g} must be below "
                f"limits.input_norm_max ({s.limits.input_norm_max:g}): against a disturbance "
                "as fast as the vehicle's fastest input no set is robustly invariant")
    return None


def scenario_name(text: str) -> str:
    """``type=`` for --scenario: the name, once the file has loaded and passed every check."""
    try:
        scenario_arg(text)
    except CliError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("scenario ")) from None
    return text


def link_preset(text: str) -> str:
    from stmpc.model.link import PRESETS

    if text not in PRESETS:
        raise argparse.ArgumentTypeError(
            f"unknown link preset {text!r} (known: {', '.join(PRESETS)})")
    return text


def _key_path(text: str, load: Any) -> str:
    """``text`` once ``load(text)`` has read it as a key file; a symbolic link (it can be
    re-pointed under us, and hides where it goes) or what ``load`` refuses is a usage error."""
    from stmpc.protocol.errors import LocalProtocolError

    if os.path.islink(text):
        raise argparse.ArgumentTypeError(
            f"{text}: is a symbolic link (to {os.path.realpath(text)}); give the key file "
            "itself")
    try:
        load(text)
    except LocalProtocolError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def fleet_key_file(text: str) -> str:
    """``type=`` for a --key that must be the fleet key (a regular file of 32 bytes that only
    its owner can read). A FIFO or a device is refused, never waited on."""
    from stmpc.protocol import load_key

    return _key_path(text, load_key)


def key_file(text: str) -> str:
    """``type=`` for a controller's --key: the fleet key or a member's key file
    (protocol.keyring)."""
    from stmpc.protocol.keyring import load_controller_keyring

    return _key_path(text, lambda t: load_controller_keyring(t, None))


def vehicle_key_file(text: str) -> str:
    """``type=`` for the vehicle's --key: a vehicle's own key file or a fleet key file
    (protocol.keys.read_key_file)."""
    from stmpc.protocol.keys import read_key_file

    return _key_path(text, read_key_file)


def verify_key_file(text: str) -> str:
    """``type=`` for record --key: a verify-key file (public keys; protocol.attest). A fleet
    key (it can sign) is refused, with the command that makes the verify key from it."""
    from stmpc.protocol.attest import load_verify_keys
    from stmpc.protocol.errors import LocalProtocolError

    if os.path.islink(text):  # as for --key: a link can be re-pointed under us
        raise argparse.ArgumentTypeError(
            f"{text}: is a symbolic link (to {os.path.realpath(text)}); give the key file "
            "itself")
    try:
        load_verify_keys(text)
    except LocalProtocolError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def recording_file(text: str) -> str:
    """``type=`` for RUN.mcap: a regular file that begins with the MCAP magic."""
    magic = b"\x89MCAP0\r\n"  # the MCAP spec's; spelled here so parsing imports no mcap
    try:
        fd = open_regular(text, "recording")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    try:
        head = os.read(fd, len(magic))
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text}: cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)
    if not head:
        raise argparse.ArgumentTypeError(f"{text}: empty file, not an MCAP recording")
    if head != magic:
        raise argparse.ArgumentTypeError(f"{text}: not an MCAP recording (no MCAP magic)")
    return text


def check_zenoh_config(path: str | None) -> None:
    """CliError unless ``path`` (if given) is a Zenoh JSON5 config that Zenoh accepts."""
    if path is None:
        return
    try:
        os.close(open_regular(path, "Zenoh config"))
    except ValueError as exc:
        raise CliError(f"--zenoh-config {exc}") from None
    import zenoh

    try:
        zenoh.Config.from_file(path)
    except zenoh.ZError as exc:  # its message carries the Rust source location: dropped
        raise CliError(f"--zenoh-config {path}: {_zenoh_reason(exc)}") from None


def _zenoh_reason(exc: Exception) -> str:
    import re

    text = re.sub(r"\s+at /\S+:\d+\.?", "", one_line(str(exc), 2000))
    return one_line(text, 300)


def check_lead(lead_ms: int, scenario: Scenario, source: str | None = None) -> None:
    """The lead is a whole number of the plant's substeps (the vehicle asks on that grid) and
    at most model.link.MAX_LEAD_PERIODS periods (a controller refuses a state with a longer
    one: the vehicle would never get a plan). ``source`` names where a lead not given with
    --lead-ms came from (the link's round trip)."""
    from stmpc.model.link import MAX_LEAD_PERIODS

    what = source or f"--lead-ms {lead_ms}"
    substep = scenario.run.period_ms // scenario.disturbance.substeps
    if lead_ms % substep:
        raise CliError(f"{what}: not a whole number of substeps "
                       f"({substep} ms in scenario {scenario.name})")
    period = scenario.run.period_ms
    if lead_ms > MAX_LEAD_PERIODS * period:
        raise CliError(f"{what}{', ' if source else ': '}over the {MAX_LEAD_PERIODS * period} "
                       f"ms a controller plans from ({MAX_LEAD_PERIODS} periods of {period} ms "
                       f"in scenario {scenario.name}); use a faster link or a scenario with a "
                       "longer period")


def link_from_args(a: argparse.Namespace, scenario: Scenario) -> LinkProfile:
    """--link/--loss, else the scenario file's [link] table."""
    from stmpc.model.link import parse_link

    try:
        return parse_link(a.link or scenario.link.preset, a.loss or scenario.link.loss)
    except ValueError as exc:
        raise CliError(f"link: {exc}") from None


def refuse_link(a: argparse.Namespace, scenario: Scenario, command: str) -> None:
    """A fleet process has no link emulator: a link other than ``ideal`` (--link, --loss, or
    the scenario's [link]) is refused (CliError), never silently run as ideal."""
    link = link_from_args(a, scenario)
    if link.name != "ideal" or link.loss:
        given = [f for f, v in (("--link", a.link), ("--loss", a.loss)) if v] or ["--scenario"]
        raise CliError(f"{', '.join(given)}: {command} has no link emulator, so link "
                       f"{link.name} with loss {link.loss:g} would not be applied (the "
                       "one-vehicle nodes, `stmpc vehicle` and `stmpc controller`, have one)")
