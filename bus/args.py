"""Command-line arguments checked by range, and the one-line error every command ends with.

Rule: a bad argument or file is ONE line on stderr, ``stmpc: <command>: <what>: <why>``, and
exit status 2, before any process, session or file is started. argparse's own usage errors go
the same way (:class:`Parser` overrides ``error`` for every subparser); a check that needs more
than one flag (or the scenario) raises :class:`CliError` from the command, which
:func:`run_main` turns into that line. Anything else that escapes a command is a bug, reported
as ``stmpc: <command>: internal error: ...`` with status 1 and no traceback (``STMPC_DEBUG=1``
shows it). A stdout nobody reads any more (``stmpc report RUN.mcap | head -3``) ends the command
quietly with status 141 (128 + SIGPIPE, as ``cat`` killed by the pipe); Ctrl-C is 130.

The ``type=`` functions below raise ``argparse.ArgumentTypeError`` with the reason, so argparse
names the flag: ``stmpc: vehicle: argument --loss: must lie in [0, 1), got 1.5``.
Only the standard library is imported here: ``stmpc --help`` stays quick.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import os
import re
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

__all__ = [
    "CliError",
    "Parser",
    "connect_endpoint",
    "listen_endpoint",
    "nonneg_float",
    "nonneg_int",
    "output_dir",
    "output_file",
    "port",
    "positive_float",
    "positive_int",
    "probability",
    "regular_file",
    "run_main",
    "uint16_ms",
    "validate_vehicle_id",
    "vehicle_id",
]

Type = argparse.ArgumentTypeError


class CliError(Exception):
    """Bad input found after parsing (a file's content, flags that disagree): exit 2."""


def one_line(text: str, limit: int = 600) -> str:
    """``text`` on one line (whitespace runs collapsed), at most ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def _say(command: str, message: str) -> None:
    head = f"stmpc: {command}: " if command else "stmpc: "
    sys.stderr.write(one_line(head + message) + "\n")
    sys.stderr.flush()


def _command_of(prog: str) -> str:
    """'stmpc bench solver' -> 'bench solver' (the prog argparse gives each subparser)."""
    words = prog.split()
    return " ".join(words[1:]) if words and words[0] == "stmpc" else " ".join(words)


class Parser(argparse.ArgumentParser):
    """argparse with the one-line error. Subparsers inherit the class (argparse's default)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # the deepest subparser's default wins in the namespace: the command that ran
        self.set_defaults(_command=_command_of(self.prog))

    def error(self, message: str) -> NoReturn:
        _say(_command_of(self.prog), message)
        sys.exit(2)

    def parse_args(self, args: Any = None, namespace: Any = None) -> Any:  # type: ignore[override]
        """As argparse's, but an argument no parser knows is named with the command that
        was given (``stmpc: bench loss: unrecognized arguments: --loss 2``): argparse leaves
        the extras to the top parser, which names only ``stmpc``."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            _say(getattr(ns, "_command", "") or _command_of(self.prog),
                 f"unrecognized arguments: {' '.join(extras)}")
            sys.exit(2)
        return ns


PARENT_PID_ENV = "STMPC_PARENT_PID"  # set by stmpc.demo.spawn_node for the nodes it starts


def _die_with_parent() -> None:
    """A node started by a demo or a bench gets SIGTERM when that parent dies, however it dies
    (Linux PR_SET_PDEATHSIG), so no node outlives the process that owns it. The variable is
    consumed, so processes this node starts in turn do not inherit it."""
    pid = os.environ.pop(PARENT_PID_ENV, "")
    if not pid.isdigit():
        return
    try:
        import ctypes

        if ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM)) != 0:  # 1: SET_PDEATHSIG
            return
    except (OSError, AttributeError):
        return
    if os.getppid() != int(pid):  # the parent was gone before prctl took hold
        os.kill(os.getpid(), signal.SIGTERM)  # delivered once the signals are unblocked


STDOUT_CLOSED_STATUS = 141  # protocol.entry's (imported only when a pipe breaks)


def run_main(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse ``argv``, run the command; the exit status. See the module docstring.

    Rule: a closed stdout (the reader of a pipe gone: ``stmpc report RUN.mcap | head -3``)
    ends the command quietly, status 141 as a process killed by SIGPIPE has, nothing on
    stderr; a BrokenPipeError from anything else is a bug like any other exception. Ctrl-C
    (SIGINT) is status 130, while the arguments are parsed too (a scenario loads then).
    """
    _die_with_parent()
    # A parent (stmpc.demo.spawn_node) may start us with SIGINT/SIGTERM blocked, so that a
    # Ctrl-C cannot fall between fork and its bookkeeping; pending signals arrive here.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    command = ""
    try:
        try:
            args = parser.parse_args(argv)
        finally:  # --help (and a usage error) end in SystemExit: what they wrote goes out now
            sys.stdout.flush()
        command = getattr(args, "_command", "")
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
        return status
    except KeyboardInterrupt:
        return 130
    except CliError as exc:
        _say(command, str(exc))
        return 2
    except Exception as exc:  # the safety net: a bug, not bad input
        if isinstance(exc, BrokenPipeError):
            from stmpc.protocol.entry import quiet_stdout, stdout_closed

            if stdout_closed():
                quiet_stdout()
                return STDOUT_CLOSED_STATUS
        if os.environ.get("STMPC_DEBUG") == "1":
            raise
        _say(command, f"internal error: {type(exc).__name__}: {exc} (STMPC_DEBUG=1 shows where)")
        return 1


# -- numbers ---------------------------------------------------------------------------------

def _int(text: str) -> int:
    try:
        return int(text, 10)
    except (TypeError, ValueError):
        raise Type(f"expected an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise Type(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise Type(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    value = _int(text)
    if value <= 0:
        raise Type(f"must be > 0, got {value}")
    return value


def nonneg_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise Type(f"must be >= 0, got {value}")
    return value


SEED_MAX = 2**32 - 1  # numpy's legacy generators and every seed we pass on take a uint32


def seed_int(text: str) -> int:
    """``type=`` for a random seed: 0..2**32 - 1."""
    value = _int(text)
    if not 0 <= value <= SEED_MAX:
        raise Type(f"a seed is 0..{SEED_MAX}, got {value}")
    return value


def uint16_ms(text: str) -> int:
    """Milliseconds that travel in a uint16 field (the state's lead_ms): 0..65535."""
    value = _int(text)
    if not 0 <= value <= 0xFFFF:
        raise Type(f"must lie in 0..65535 ms (a uint16 on the wire), got {value}")
    return value


def positive_float(text: str) -> float:
    value = _float(text)
    if value <= 0:
        raise Type(f"must be > 0, got {value:g}")
    return value


def nonneg_float(text: str) -> float:
    value = _float(text)
    if value < 0:
        raise Type(f"must be >= 0, got {value:g}")
    return value


def controller_id(text: str) -> str:
    """A fleet controller's id (protocol.member): 0..32 of [A-Za-z0-9_-]."""
    from stmpc.protocol.errors import LocalProtocolError
    from stmpc.protocol.member import validate_controller_id

    try:
        return validate_controller_id(text)
    except LocalProtocolError as exc:
        raise Type(str(exc)) from None


def probability(text: str) -> float:
    """A loss rate: [0, 1). 1 would drop every frame, and nothing could be measured."""
    value = _float(text)
    if not 0.0 <= value < 1.0:
        raise Type(f"must lie in [0, 1), got {value:g}")
    return value


def port(text: str) -> int:
    value = _int(text)
    if not 1 <= value <= 65535:
        raise Type(f"a TCP port is 1..65535, got {value}")
    return value


# -- names and endpoints ---------------------------------------------------------------------

_VEHICLE_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


def validate_vehicle_id(vehicle_id: str) -> str:
    """``vehicle_id`` if it may stand in a Zenoh key (``stmpc/<id>/state``); else ValueError.

    Rule: 1..64 characters of [A-Za-z0-9_-]. No '/', so an id is one chunk of the key and
    cannot reach into another vehicle's keys; no '*', '$', '?', '#', so it is never a wildcard
    or a selector; never empty, so ``stmpc//state`` cannot arise.
    """
    if not isinstance(vehicle_id, str) or not _VEHICLE_ID.fullmatch(vehicle_id):
        raise ValueError(f"a vehicle id is 1 to 64 characters of A-Z a-z 0-9 _ -, "
                         f"got {vehicle_id!r}")
    return vehicle_id


def vehicle_id(text: str) -> str:
    try:
        return validate_vehicle_id(text)
    except ValueError as exc:
        raise Type(str(exc)) from None


_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_PATH_PROTOCOLS = ("unixsock-stream",)
_HOSTNAME = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*")


def _endpoint(text: str, min_port: int) -> str:
    """A Zenoh locator, ``<protocol>/<address>[?<metadata>][#<config>]``; returned unchanged."""
    form = "expected <protocol>/<host>:<port> (e.g. tcp/127.0.0.1:7447)"
    proto, slash, rest = text.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not slash or not address:
        raise Type(f"{form}, got {text!r}")
    if proto in _PATH_PROTOCOLS:
        return text
    if proto not in _IP_PROTOCOLS:
        raise Type(f"unknown protocol {proto!r} in {text!r} "
                   f"(known: {', '.join(_IP_PROTOCOLS + _PATH_PROTOCOLS)})")
    host, colon, port_text = address.rpartition(":")
    if not colon or not host:
        raise Type(f"{form}, got {text!r}")
    if not port_text.isdigit() or not min_port <= int(port_text) <= 65535:
        raise Type(f"port must be {min_port}..65535 in {text!r}")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise Type(f"not an IPv6 address: {host!r} in {text!r}") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise Type(f"not an IPv4 address: {host!r} in {text!r}") from None
    elif not _HOSTNAME.fullmatch(host):
        raise Type(f"not a host name or address: {host!r} in {text!r} "
                   "(an IPv6 address goes in brackets: tcp/[::1]:7447)")
    return text


def on_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/127.0.0.1:7447``, ``unixsock-stream/PATH``) or a bare
    host listens where only this machine reaches it. A host name other than ``localhost``
    is not taken on trust (it may resolve anywhere)."""
    proto, _, address = endpoint.partition("/")
    if proto in _PATH_PROTOCOLS:
        return True
    host = address.rpartition(":")[0] if "/" in endpoint else endpoint
    host = host.split("#", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def refuse_remote(flag: str, values: list[str] | tuple[str, ...], allow_remote: bool) -> None:
    """CliError for a listener that is not on loopback, unless ``--allow-remote``: secure by
    default, every listener of the project opts in the same way (nodes, router, bridges)."""
    for v in values:
        if not allow_remote and not on_loopback(v):
            raise CliError(f"{flag} {v}: not on loopback, so other hosts could connect; "
                           "pass --allow-remote to mean it")


def connect_endpoint(text: str) -> str:
    return _endpoint(text, 1)


def listen_endpoint(text: str) -> str:
    """As connect_endpoint, and port 0 (any free port) is allowed."""
    return _endpoint(text, 0)


# -- files -----------------------------------------------------------------------------------

def open_regular(path: str, what: str = "file") -> int:
    """A read-only descriptor on ``path`` if it is a regular file; OSError-free: raises
    ValueError naming the path. The check is protocol.keys.open_regular's, the one every file
    read goes through (keys, scenarios, recordings, Zenoh configs): a FIFO or a device is
    refused at once, never waited on (the caller closes the descriptor)."""
    from stmpc.protocol.errors import LocalProtocolError
    from stmpc.protocol.keys import open_regular as check

    try:
        return check(path, what)
    except LocalProtocolError as exc:
        raise ValueError(str(exc)) from None


def regular_file(what: str) -> Callable[[str], str]:
    """A ``type=`` for a path that must name a readable regular file (not a FIFO)."""
    def check(text: str) -> str:
        try:
            os.close(open_regular(text, what))
        except ValueError as exc:
            raise Type(str(exc)) from None
        return text
    check.__name__ = what.replace(" ", "_")
    return check


def _writable_ancestor(path: Path, text: str) -> None:
    ancestor = path
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise Type(f"{text}: {ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise Type(f"{text}: cannot write in {ancestor}")


# names that say "a file", never a directory to make (demo --out x.mcap made x.mcap/)
_FILE_SUFFIXES = (".mcap", ".json", ".png", ".toml", ".key")


def output_dir(text: str) -> str:
    """``type=`` for a directory to write into: existing, or creatable (nothing made yet).

    Rule: nothing is made at a place the user did not mean. A name ending in a file's suffix
    (``x.mcap``) is refused, and so is an absolute path whose parent does not exist
    (``/nonexistent/x``); a relative path (the defaults, ``runs/bench``) may be made under
    the current directory."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise Type(f"{text}: exists and is not a directory")
    if not path.exists():
        if path.suffix.lower() in _FILE_SUFFIXES:
            raise Type(f"{text}: names a file; this option takes a directory (the files are "
                       "named in it)")
        if path.parent.exists() and not path.parent.is_dir():
            raise Type(f"{text}: {path.parent} is not a directory")
        if path.is_absolute() and not path.parent.is_dir():
            raise Type(f"{text}: no directory {path.parent}")
    _writable_ancestor(path, text)
    return text


def output_file(text: str) -> str:
    """``type=`` for a file to write: not a directory, its directory existing or creatable."""
    path = Path(text)
    if path.is_dir():
        raise Type(f"{text}: is a directory, not a file to write")
    _writable_ancestor(path.parent, text)
    return text
