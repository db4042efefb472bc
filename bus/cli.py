"""Flags and start-up that every node process shares: scenario, key, link, signals.

Each node package (``vehicle_sim.cli``, ``controller.cli``, ``logs.cli``) builds its own
subcommand from these; the application (``stmpc.cli``) only registers them.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
from typing import Any

from model.link import LinkProfile, parse_link
from model.scenario import Scenario, ScenarioError, load_scenario

__all__ = ["add_node_flags", "link_from_args", "scenario_arg", "stop_on_signals"]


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


def add_node_flags(p: argparse.ArgumentParser) -> None:
    """Scenario, signing and link flags of the vehicle and the controller."""
    p.add_argument("--scenario", default="seed")
    p.add_argument("--key", default=None, metavar="FILE", help="32-byte signing key file")
    p.add_argument("--unsigned", action="store_true", help="no signing (tests of refusal only)")
    p.add_argument("--link", default=None, help="link preset for frames this node sends")
    p.add_argument("--loss", type=float, default=0.0, help="loss rate for frames it sends")


def scenario_arg(name: str) -> Scenario:
    """A scenario by preset name or path, or one line on stderr and exit 2."""
    try:
        return load_scenario(name)
    except ScenarioError as exc:
        raise SystemExit(f"stmpc: scenario error: {exc}") from exc


def link_from_args(a: argparse.Namespace, scenario: Scenario) -> LinkProfile:
    """--link/--loss, else the scenario file's [link] table."""
    return parse_link(a.link or scenario.link.preset, a.loss or scenario.link.loss)
