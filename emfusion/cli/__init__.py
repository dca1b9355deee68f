"""Command-line interface: ``emfusion COMMAND ...``.

Each command lives in its own module ``emfusion.cli.<command>`` exposing
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported lazily so that
``emfusion --help`` is instant. Known errors (EmfusionError) and unwritable paths become
one line on stderr and exit status 1, never a traceback. Option values that are negative
numbers or comma lists of numbers are taken in the space form too
(``--init-position -0.15,-0.15,-0.45``, ``--init-yaw -30``), not only with ``=``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import re
import sys

# One core per process (the online target; campaigns run one process per core): OpenBLAS's
# worker threads otherwise spin beside the estimators, whose matrices are small (docking
# 60 s online, CPU time: 41-46x real time with them, 49-72x without). Before NumPy loads;
# an explicit setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("emfusion.cli.simulate", "simulate a dive from the paper's scenarios"),
    "handshake": ("emfusion.cli.handshake", "ArUco (or manual) handshake of a dive as JSON"),
    "run": ("emfusion.cli.run", "online replay of a dive through the iSAM2 smoother"),
    "smooth": ("emfusion.cli.smooth", "batch smoothing of a whole recorded dive"),
    "lockin": ("emfusion.cli.lockin", "lock-in amplitudes, phases, signed fields to MCAP"),
    "baseline": ("emfusion.cli.baseline", "the paper's LM positioning (Algorithm 2) on a dive"),
    "filter": ("emfusion.cli.filter", "error-state EKF (conventional peer) on a dive"),
    "reproduce": ("emfusion.cli.reproduce", "the paper's simulation table and range test, baseline"),
    "calibrate": ("emfusion.cli.calibrate", "estimate coil moments, misalignment, frequencies -> config"),
    "crlb": ("emfusion.cli.crlb", "Cramér-Rao bound of the position fix against range"),
    "compare": ("emfusion.cli.compare", "all estimators on one dive: error table, plots, MCAP/TUM"),
    "bench": ("emfusion.cli.bench", "CPU time and peak memory of each stage, x real time"),
    "campaign": ("emfusion.cli.campaign", "Monte Carlo campaign of seeded dives on Dask"),
    "config": ("emfusion.cli.config", "write the default hardware TOML (or the Foxglove layout)"),
}

# A value that argparse would mistake for an option: a negative number or a number list.
_UNSIGNED = r"(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NUMBERS = re.compile(rf"^-{_UNSIGNED}(?:\s*,\s*[-+]?{_UNSIGNED})*$")


def _module(name: str):
    return importlib.import_module(COMMANDS[name][0])


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, dict]:
    """The top-level parser and its command parsers (only the wanted one has its options)."""
    from emfusion._version import __version__

    parser = argparse.ArgumentParser(
        prog="emfusion",
        description="Terminal-phase AUV docking navigation from an electromagnetic beacon: "
                    "simulate, process, estimate and compare dives (see README.md).")
    parser.add_argument("--version", action="version", version=f"emfusion {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Import only the module of the command being run (plus none for --help).
    wanted = next((a for a in argv if a in COMMANDS), None)
    for name, (_, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            _module(name).add_arguments(p)
    return parser, sub.choices


def join_negative_values(argv: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """``--opt -0.15,-0.1`` -> ``--opt=-0.15,-0.1`` for ``parser``'s one-value options.

    argparse takes a token starting with ``-`` for an option unless it is a plain negative
    number, so ``--init-position -0.15,-0.15,-0.45`` would fail; option abbreviations are
    resolved as argparse does (a unique prefix).
    """
    takes_value = {s for a in parser._actions if a.option_strings and a.nargs is None
                   for s in a.option_strings}
    all_options = [s for a in parser._actions for s in a.option_strings]
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        if (tok.startswith("--") and "=" not in tok and nxt is not None
                and _NUMBERS.match(nxt)):
            exact = tok in all_options
            matches = [tok] if exact else [s for s in all_options if s.startswith(tok)]
            if len(matches) == 1 and matches[0] in takes_value:
                out.append(f"{matches[0]}={nxt}")
                i += 2
                continue
        out.append(tok)
        i += 1
    return out


def parse_args(argv: list[str]) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    """Parse ``emfusion ...`` arguments; returns the command's parser (or the top one)."""
    parser, commands = build_parser(argv)
    wanted = next((k for k, a in enumerate(argv) if a in COMMANDS), None)
    if wanted is None:
        return parser, parser.parse_args(argv)
    sub = commands[argv[wanted]]
    argv = argv[:wanted + 1] + join_negative_values(argv[wanted + 1:], sub)
    return sub, parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from emfusion.cli.outputs import check_outputs
    from emfusion.errors import EmfusionError

    argv = list(sys.argv[1:] if argv is None else argv)
    sub, args = parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if not args.command:
        sub.print_help()
        return 2
    try:
        check_outputs(args.command, args, sub)
        return int(_module(args.command).run(args) or 0)
    except EmfusionError as e:
        print(f"emfusion {args.command}: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # a path that became unusable while the command ran
        where = f"{e.filename}: " if e.filename else ""
        print(f"emfusion {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"emfusion {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
