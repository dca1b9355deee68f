"""Output paths checked before a command runs: a clear one-line error, not a late traceback.

A directory output (``-o DIR``) must not be an existing file and must be creatable below an
existing directory; a file output (``-o FILE``) must not be an existing directory, and its
missing parent directories are created.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from emfusion.errors import OutputError

# command -> {argument dest: "dir" | "file"}
OUTPUTS: dict[str, dict[str, str]] = {
    "simulate": {"output": "dir"},
    "handshake": {"output": "file"},
    "run": {"output": "dir", "calibrated_config": "file"},
    "smooth": {"output": "dir", "calibrated_config": "file"},
    "lockin": {"output": "file"},
    "baseline": {"output": "dir"},
    "filter": {"output": "dir"},
    "reproduce": {"output": "dir"},
    "calibrate": {"output": "file", "json": "file"},
    "crlb": {"plot": "file"},
    "compare": {"output": "dir", "calibrated_config": "file"},
    "bench": {"output": "file"},
    "campaign": {"output": "dir"},
    "config": {"output": "file"},
}


def _option(parser: argparse.ArgumentParser, dest: str) -> str:
    for a in parser._actions:
        if a.dest == dest and a.option_strings:
            return "/".join(a.option_strings)
    return dest


def _existing_ancestor(p: Path) -> Path:
    for q in (p, *p.parents):
        if q.exists():
            return q
    return Path(".")


def check_dir(path: str | os.PathLike, option: str) -> None:
    """An output directory: an existing directory, or creatable (parents included)."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputError(f"{option} {p}: exists and is not a directory "
                              "(give a directory for the outputs)")
        return
    base = _existing_ancestor(p)
    if not base.is_dir():
        raise OutputError(f"{option} {p}: cannot create the directory, {base} is a file")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {p}: cannot create the directory, {base} is not writable")


def check_file(path: str | os.PathLike, option: str) -> None:
    """An output file: not a directory; its missing parent directories are created."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{option} {p}: is a directory (give a file name)")
    parent = p.parent
    if not parent.exists():
        check_dir(parent, option)
        parent.mkdir(parents=True, exist_ok=True)
    elif not parent.is_dir():
        raise OutputError(f"{option} {p}: {parent} is not a directory")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputError(f"{option} {p}: exists and is not writable")
    if not p.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {p}: {parent} is not writable")


def check_outputs(command: str, args: argparse.Namespace,
                  parser: argparse.ArgumentParser) -> None:
    """Check every output path of ``command`` given in ``args`` (OutputError if unusable)."""
    for dest, kind in OUTPUTS.get(command, {}).items():
        value = getattr(args, dest, None)
        if value:
            (check_dir if kind == "dir" else check_file)(value, _option(parser, dest))
