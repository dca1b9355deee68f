"""``emfusion config [-o FILE]``: the packaged default hardware TOML, to copy and edit.

Without ``-o`` the text goes to stdout. ``--foxglove-layout`` gives the Foxglove Studio
layout for a dive and its estimates instead (``emfusion compare`` also writes it into its
output directory).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", metavar="FILE", help="write to FILE (default: stdout)")
    p.add_argument("--foxglove-layout", action="store_true",
                   help="the Foxglove layout (JSON) instead of the hardware TOML")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from emfusion.config import DEFAULT_CONFIG, FOXGLOVE_LAYOUT

    text = (FOXGLOVE_LAYOUT if args.foxglove_layout else DEFAULT_CONFIG).read_text(
        encoding="utf-8")
    if args.output:
        Path(args.output).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0
