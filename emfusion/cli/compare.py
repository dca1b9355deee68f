"""``emfusion compare DIVE.mcap -o REPORT_DIR``: every estimator on one dive, side by side.

Runs the baseline (as printed and lag-compensated), the EKF peer, the online and the batch
smoother on the same dive with one shared front end and writes REPORT_DIR/report.md and
report.html (error table per manoeuvre phase with --truth, else differences to the batch
smoother and reported covariances), PNG plots, estimates.mcap (all estimators, plus
/emfusion/truth/pose with --truth), one TUM file per estimator, truth.tum, summary.json and
foxglove_layout.json (the Foxglove Studio layout for the dive and these estimates).
"""

from __future__ import annotations

import argparse

from emfusion.compare import ESTIMATORS


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.cli.run import add_common

    add_common(p)
    p.add_argument("--estimators", default=",".join(ESTIMATORS), metavar="LIST",
                   help=f"comma-separated subset of {','.join(ESTIMATORS)} (default: all)")
    p.add_argument("--iterations", type=int, default=10, metavar="N",
                   help="batch smoother: maximum Gauss-Newton iterations (default 10)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def run(args: argparse.Namespace) -> int:
    from emfusion.cli.run import params_from_args
    from emfusion.compare import compare_dive, write_outputs
    from emfusion.config import load_config
    from emfusion.frontend.handshake import handshake_from_args
    from emfusion.io.dive_mcap import read_dive
    from emfusion.report import tables

    cfg = load_config(args.config)
    params = params_from_args(args)
    names = tuple(s.strip() for s in args.estimators.split(",") if s.strip())
    truth = None
    if args.truth:
        from emfusion.simulation.truth import Truth

        truth = Truth.load(args.truth)
    dive = read_dive(args.dive, cfg.topics, progress=True)
    hs = handshake_from_args(args, dive, cfg)
    res = compare_dive(dive, cfg, hs, truth, names, params, args.iterations,
                       use_images=not args.no_camera, progress=True)
    write_outputs(res, args.output, dive.t0_ns, plots=not args.no_plots)
    from pathlib import Path

    from emfusion.config import FOXGLOVE_LAYOUT

    (Path(args.output) / "foxglove_layout.json").write_text(
        FOXGLOVE_LAYOUT.read_text(encoding="utf-8"), encoding="utf-8")
    title, head, rows = tables(res)[0]
    print(title)
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(r))
    print(f"report: {args.output}/report.md")
    return 0
