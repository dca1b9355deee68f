"""Writing a benchmark's markdown while keeping its hand-written findings."""

from __future__ import annotations

import sys
from pathlib import Path


def write_keeping_findings(out: Path, lines: list[str]) -> None:
    """Write ``lines`` to ``out``, followed by the old file's "## Findings" section, if any
    (hand-written after a run and kept when the script runs again)."""
    old = out.read_text(encoding="utf-8") if out.exists() else ""
    keep = old[old.index("## Findings"):] if "## Findings" in old else ""
    text = "\n".join(lines)
    out.write_text(text + ("\n" if keep and not text.endswith("\n") else "") + keep, encoding="utf-8")
    print(f"wrote {out}", file=sys.stderr)
