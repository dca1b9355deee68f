"""Command-line interface: ``emfusion COMMAND ...``.

Each command lives in its own module ``emfusion.cli.<command>`` exposing
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported lazily so that
``emfusion --help`` is instant. Known errors (EmfusionError) become one line on stderr
and exit status 1, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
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
}


def _module(name: str):
    return importlib.import_module(COMMANDS[name][0])


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="emfusion",
        description="Terminal-phase AUV docking navigation from an electromagnetic beacon: "
                    "simulate, process, estimate and compare dives (see README.md).")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Import only the module of the command being run (plus none for --help).
    wanted = next((a for a in argv if a in COMMANDS), None)
    for name, (_, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            _module(name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    from emfusion.errors import EmfusionError

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if not args.command:
        parser.print_help()
        return 2
    try:
        return int(_module(args.command).run(args) or 0)
    except EmfusionError as e:
        print(f"emfusion {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"emfusion {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
