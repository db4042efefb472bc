"""Wire sizes of every stmpc message: ``python -m protocol.sizes [--markdown | --json]``.

Sizes are whole MAVLink 2 frames (10-byte header, payload, 2-byte CRC, and 13 bytes of
signature block when signed), for messages whose every payload byte is used
(:mod:`protocol.samples`): upper bounds, since trailing zero bytes are cut from the payload.
"""

from __future__ import annotations

import argparse
import json
import sys

from .messages import Message
from .samples import typical_state, typical_status, typical_trajectory
from .wire import wire_size

__all__ = ["TRAJECTORY_COUNTS", "main", "size_table"]

TRAJECTORY_COUNTS = (1, 2, 3, 4, 5, 6, 8, 10, 30)


def _rows() -> list[tuple[str, Message]]:
    rows: list[tuple[str, Message]] = [("STMPC_VEHICLE_STATE", typical_state()),
                                       ("STMPC_VEHICLE_STATUS", typical_status())]
    for n in TRAJECTORY_COUNTS:
        rows.append((f"STMPC_INPUT_TRAJECTORY, {n} sample{'s' if n > 1 else ''}",
                     typical_trajectory(n)))
    return rows


def size_table() -> list[dict[str, object]]:
    """[{"message": str, "unsigned": bytes, "signed": bytes}, ...] in table order."""
    return [{"message": name, "unsigned": wire_size(m, signed=False),
             "signed": wire_size(m, signed=True)} for name, m in _rows()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m protocol.sizes", description=__doc__)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    table = size_table()
    if args.json:
        print(json.dumps(table))
        return 0
    print("| message | unsigned (bytes) | signed (bytes) |")
    print("|---|---:|---:|")
    for row in table:
        print(f"| {row['message']} | {row['unsigned']} | {row['signed']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
