"""`python -m controller`: the same process and flags as `stmpc controller`."""

import argparse
import signal
import sys

from controller.cli import add_controller_parser


def main() -> int:
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    parser = argparse.ArgumentParser(prog="python -m controller")
    add_controller_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["controller", *sys.argv[1:]])
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


sys.exit(main())
