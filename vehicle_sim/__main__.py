"""`python -m vehicle_sim`: the same process and flags as `stmpc vehicle`."""

import argparse
import signal
import sys

from vehicle_sim.cli import add_vehicle_parser


def main() -> int:
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    parser = argparse.ArgumentParser(prog="python -m vehicle_sim")
    add_vehicle_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["vehicle", *sys.argv[1:]])
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


sys.exit(main())
