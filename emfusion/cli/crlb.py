"""``emfusion crlb --config FILE``: Cramér-Rao bound of the position fix against range.

Prints one table per bearing (on-axis, off-axis, the docking handshake bearing, below):
the bound for one lock-in output, one windowed-LS window and one second of data, with
and without the dock's relative yaw as an unknown. ``--plot out.png`` draws it.
"""

from __future__ import annotations

import argparse


def parse_ranges(text: str):
    """'0.3:1.5:0.1' (start:stop:step, stop included) or '0.5,1.0,1.4' -> array [m]."""
    import numpy as np

    from emfusion.errors import ConfigError

    try:
        if ":" in text:
            a, b, s = (float(x) for x in text.split(":"))
            if not (a > 0 and b >= a and s > 0):
                raise ValueError
            return np.round(np.arange(a, b + 0.5 * s, s), 9)
        v = np.array([float(x) for x in text.split(",")])
        if not np.all(v > 0):
            raise ValueError
        return v
    except ValueError:
        raise ConfigError(f"--ranges: expected START:STOP:STEP or a comma list of positive "
                          f"metres, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("--ranges", default="0.3:1.5:0.1", help="ranges, m (default 0.3:1.5:0.1)")
    p.add_argument("--model", choices=("dipole", "loop"), help="field model (default: config's)")
    p.add_argument("--plot", metavar="PNG", help="write a plot of the bounds against range")


def run(args: argparse.Namespace) -> int:
    from emfusion.calibration.crlb import crlb_table, plot_table
    from emfusion.config import load_config

    cfg = load_config(args.config)
    table = crlb_table(cfg, parse_ranges(args.ranges), model=args.model)
    print(table.markdown())
    if args.plot:
        plot_table(table, args.plot)
    return 0
