"""Wire sizes of every stmpc message, and the generated parts of docs/protocol.md.

``python -m stmpc.protocol.sizes [--json]`` prints the size table; ``--doc`` prints every generated
section; ``--check-doc PATH`` exits 1 if PATH's generated sections differ from what the dialect
gives now, ``--write-doc PATH`` rewrites them in place.

Sizes are whole MAVLink 2 frames (10-byte header, payload, 2-byte CRC, and 13 bytes of
signature block when signed), for messages whose every payload byte is used
(:mod:`protocol.samples`): upper bounds, since trailing zero bytes are cut from the payload.

Rule: no size, field order or sample limit in docs/protocol.md is typed by hand. Each one sits
in a section between ``<!-- generated: NAME -->`` and ``<!-- end generated -->`` that this
module writes from the generated dialect (field order, types, CRC_EXTRA), the XML
(descriptions) and :func:`protocol.wire.wire_size`; tests/test_protocol_sizes.py fails when the
doc and the dialect disagree.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace
from importlib import resources
from pathlib import Path

from ._dialect import stmpc as dialect
from .messages import MAX_SAMPLES_PER_FRAME, Message
from .samples import typical_state, typical_status, typical_trajectory
from .wire import CRC_LEN, HEADER_LEN, MAX_PAYLOAD_LEN, SIGNATURE_LEN, wire_size

__all__ = [
    "MESSAGES",
    "TRAJECTORY_COUNTS",
    "doc_sections",
    "main",
    "render_doc",
    "size_table",
]

TRAJECTORY_COUNTS = (1, 2, 3, 4, 5, 6, 8, 10, 30)
MESSAGES = ("STMPC_VEHICLE_STATE", "STMPC_INPUT_TRAJECTORY", "STMPC_VEHICLE_STATUS")

_BEGIN = re.compile(r"<!-- generated: ([\w:.-]+) -->\n")
_END = "<!-- end generated -->"
_TYPE_SIZE = {"uint8_t": 1, "int8_t": 1, "char": 1, "uint16_t": 2, "int16_t": 2,
              "uint32_t": 4, "int32_t": 4, "float": 4, "uint64_t": 8, "int64_t": 8, "double": 8}


def _still_water_state() -> Message:
    return replace(typical_state(), current_x_cmps=0, current_y_cmps=0,
                   current_heading_cradps=0, current_error_bound_c=0)


def _rows() -> list[tuple[str, Message]]:
    rows: list[tuple[str, Message]] = [
        ("STMPC_VEHICLE_STATE", typical_state()),  # with a current estimate: every byte used
        ("STMPC_VEHICLE_STATE, still water (no current estimate)", _still_water_state()),
        ("STMPC_VEHICLE_STATUS, END (with the vehicle's audit)", typical_status()),
        ("STMPC_VEHICLE_STATUS, other reasons", typical_status(audit=False)),
    ]
    for n in TRAJECTORY_COUNTS:
        rows.append((f"STMPC_INPUT_TRAJECTORY, {n} sample{'s' if n > 1 else ''}",
                     typical_trajectory(n)))
    return rows


def size_table() -> list[dict[str, object]]:
    """[{"message": str, "unsigned": bytes, "signed": bytes}, ...] in table order."""
    return [{"message": name, "unsigned": wire_size(m, signed=False),
             "signed": wire_size(m, signed=True)} for name, m in _rows()]


def _class(name: str) -> type:
    return getattr(dialect, f"MAVLink_{name.lower()}_message")


def _xml_fields(name: str) -> dict[str, ET.Element]:
    root = ET.fromstring(resources.files("stmpc.protocol").joinpath("stmpc.xml").read_bytes())
    msg = next(m for m in root.iter("message") if m.get("name") == name)
    return {f.get("name", ""): f for f in msg.iter("field")}


def _field_type(cls: type, field: str) -> tuple[str, int]:
    """(type as the XML writes it, bytes on the wire) of one field."""
    i = cls.fieldnames.index(field)
    base = cls.fieldtypes[i]
    n = cls.array_lengths[i]
    return (f"{base.removesuffix('_t')}[{n}]" if n else base.removesuffix("_t"),
            _TYPE_SIZE[base] * max(n, 1))


def _fields_section(name: str) -> str:
    cls = _class(name)
    xml = _xml_fields(name)
    lines = ["| field | type | bytes | units | meaning |", "|---|---|---:|---|---|"]
    for field in cls.ordered_fieldnames:
        type_, size = _field_type(cls, field)
        el = xml[field]
        enum = el.get("enum")
        units = el.get("units") or (f"`{enum}`" if enum else "")
        if el.get("multiplier"):  # MAVLink's scaled unit: value in units = stated x multiplier
            units += f" x {el.get('multiplier')}"
        text = " ".join((el.text or "").split())
        lines.append(f"| `{field}` | {type_} | {size} | {units} | {text} |")
    payload = cls.unpacker.size
    lines.append("")
    lines.append(f"Message id {cls.id}, CRC_EXTRA {cls.crc_extra}. Payload at most {payload} "
                 f"bytes (MAVLink 2 cuts trailing zero bytes); a frame is at most "
                 f"{HEADER_LEN + payload + CRC_LEN} bytes unsigned, "
                 f"{HEADER_LEN + payload + CRC_LEN + SIGNATURE_LEN} signed.")
    return "\n".join(lines)


def _limits_section() -> str:
    cls = _class("STMPC_INPUT_TRAJECTORY")
    fixed = sum(_field_type(cls, f)[1] for f in cls.ordered_fieldnames if f != "codes")
    codes = _field_type(cls, "codes")
    return (f"**At most {MAX_SAMPLES_PER_FRAME} samples per frame** (`MAX_SAMPLES_PER_FRAME`): "
            f"the fixed fields take {fixed} bytes, {MAX_PAYLOAD_LEN} − {fixed} = "
            f"{MAX_PAYLOAD_LEN - fixed} bytes hold {(MAX_PAYLOAD_LEN - fixed) // 3} samples of "
            f"3 int8 codes, and `codes` is `{codes[0]}` = 3 × {MAX_SAMPLES_PER_FRAME}. A "
            f"trajectory of n samples costs {fixed} + 3n payload bytes.")


def _sizes_section() -> str:
    lines = ["| message | unsigned (bytes) | signed (bytes) |", "|---|---:|---:|"]
    for row in size_table():
        lines.append(f"| {row['message']} | {row['unsigned']} | {row['signed']} |")
    one = wire_size(typical_trajectory(1), signed=False) - 3
    longest = typical_trajectory(MAX_SAMPLES_PER_FRAME)
    state = wire_size(typical_state(), signed=True)
    five = wire_size(typical_trajectory(5), signed=True)
    lines += ["", (f"A trajectory of n samples is {one} + 3n bytes unsigned, "
                   f"{one + SIGNATURE_LEN} + 3n signed; the longest ({MAX_SAMPLES_PER_FRAME} "
                   f"samples) is {wire_size(longest, signed=False)} / "
                   f"{wire_size(longest, signed=True)}. At 100 bit/s a signed state takes "
                   f"{state * 8 / 100:.1f} s and a signed 5-sample trajectory "
                   f"{five * 8 / 100:.1f} s.")]
    return "\n".join(lines)


def _readme_section() -> str:
    def both(m: Message) -> tuple[int, int]:
        return wire_size(m, signed=False), wire_size(m, signed=True)

    counts = (1, 3, 5, 10, 30)
    traj = [both(typical_trajectory(n)) for n in counts]
    one = wire_size(typical_trajectory(1), signed=True) - 3
    rows = [
        ("state, still water / with a current estimate",
         f"{both(_still_water_state())[0]} / {both(typical_state())[0]}",
         f"{both(_still_water_state())[1]} / {both(typical_state())[1]}"),
        ("status: END (with the audit) / others",
         f"{both(typical_status())[0]} / {both(typical_status(audit=False))[0]}",
         f"{both(typical_status())[1]} / {both(typical_status(audit=False))[1]}"),
        (f"trajectory, {' / '.join(map(str, counts))} samples",
         " / ".join(str(u) for u, _ in traj), " / ".join(str(g) for _, g in traj)),
    ]
    lines = [(f"Signed frame sizes (`python -m stmpc.protocol.sizes`; a trajectory is {one} + 3n bytes "
              f"signed, at most {MAX_SAMPLES_PER_FRAME} samples a frame):"), "",
             "| message | unsigned | signed |", "|---|---:|---:|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines)


def doc_sections() -> dict[str, str]:
    """Every generated section of docs/protocol.md and README.md, by name."""
    out = {f"fields:{name}": _fields_section(name) for name in MESSAGES}
    out["limits:trajectory"] = _limits_section()
    out["sizes"] = _sizes_section()
    out["sizes:readme"] = _readme_section()
    return out


def render_doc(text: str) -> str:
    """``text`` with every generated section rewritten. Raises ValueError for a section name
    this module does not know or a section without its end marker."""
    sections = doc_sections()
    out: list[str] = []
    pos = 0
    for m in _BEGIN.finditer(text):
        if m.start() < pos:
            continue
        name = m.group(1)
        if name not in sections:
            raise ValueError(f"unknown generated section {name!r}")
        end = text.find(_END, m.end())
        if end < 0:
            raise ValueError(f"generated section {name!r} has no {_END!r}")
        out.append(text[pos:m.end()])
        out.append(sections[name] + "\n")
        pos = end
    out.append(text[pos:])
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stmpc.protocol.sizes", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true",
                        help="print the size table as one JSON object")
    parser.add_argument("--doc", action="store_true", help="print every generated doc section")
    parser.add_argument("--check-doc", metavar="PATH",
                        help="exit 1 if PATH's generated sections differ from what they would be")
    parser.add_argument("--write-doc", metavar="PATH", help="rewrite PATH's generated sections")
    args = parser.parse_args(argv)
    if args.check_doc or args.write_doc:
        path = Path(args.check_doc or args.write_doc)
        try:
            text = path.read_text()
            new = render_doc(text)
        except (OSError, ValueError) as exc:
            print(f"protocol.sizes: {path}: {exc}", file=sys.stderr)
            return 2
        if args.write_doc:
            path.write_text(new)
            return 0
        if new != text:
            print(f"protocol.sizes: {path}: generated sections are out of date "
                  f"(run python -m stmpc.protocol.sizes --write-doc {path})", file=sys.stderr)
            return 1
        return 0
    if args.doc:
        for name, body in doc_sections().items():
            print(f"<!-- generated: {name} -->\n{body}\n{_END}\n")
        return 0
    table = size_table()
    if args.json:
        print(json.dumps(table))
        return 0
    print(doc_sections()["sizes"])
    return 0


if __name__ == "__main__":
    from .entry import run_entry

    sys.exit(run_entry(main))
