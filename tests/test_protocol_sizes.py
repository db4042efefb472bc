"""docs/protocol.md's sizes, field tables and sample limit are generated from the dialect."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from stmpc.protocol import MAX_SAMPLES_PER_FRAME, Codec
from stmpc.protocol.samples import typical_status, typical_trajectory
from stmpc.protocol.sizes import doc_sections, render_doc

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "protocol.md"


README = ROOT / "README.md"


def test_the_docs_are_what_the_dialect_gives() -> None:
    texts = {path: path.read_text() for path in (DOC, README)}
    for path, text in texts.items():
        assert render_doc(text) == text, f"run: python -m stmpc.protocol.sizes --write-doc {path}"
    for name in doc_sections():
        assert any(f"<!-- generated: {name} -->" in t for t in texts.values()), name


def test_a_typed_size_is_caught() -> None:
    """The check can fail: the issue's '24 bytes' for the status payload is rewritten."""
    text = DOC.read_text()
    good = doc_sections()["fields:STMPC_VEHICLE_STATUS"]
    assert "Payload at most 46 bytes" in good
    bad = text.replace(good, good.replace("Payload at most 46 bytes", "Payload at most 24 bytes"))
    assert bad != text and render_doc(bad) == text
    out = subprocess.run([sys.executable, "-m", "stmpc.protocol.sizes", "--check-doc", str(DOC)],
                         cwd=ROOT, capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr


def test_the_generated_figures_are_the_encoded_frames() -> None:
    tx = Codec(system_id=1, key=bytes(32), clock=lambda: 1.7e9)
    sizes = doc_sections()["sizes"]
    assert (f"| STMPC_VEHICLE_STATUS, END (with the vehicle's audit) | 58 | "
            f"{len(tx.encode(typical_status()))} |") in sizes
    n = MAX_SAMPLES_PER_FRAME
    assert f"longest ({n} samples) is {len(tx.encode(typical_trajectory(n))) - 13} / " \
           f"{len(tx.encode(typical_trajectory(n)))}" in sizes


def test_an_unknown_section_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown generated section"):
        render_doc("<!-- generated: nope -->\nx\n<!-- end generated -->\n")
