"""``emfusion baseline DIVE.mcap -o OUT``: the paper's LM positioning (Algorithm 2).

Writes OUT/estimates.mcap (PoseWithCovarianceStamped on /emfusion/baseline/pose and
/emfusion/baseline_lagcomp/pose), OUT/baseline.tum, OUT/baseline_lagcomp.tum and
OUT/summary.json (with RMSE against --truth when given).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.frontend.handshake import add_init_arguments

    p.add_argument("dive", help="dive MCAP file")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--truth", help="simulated truth (truth.npz) for an error summary")
    p.add_argument("--paper-threshold", action="store_true",
                   help="activate on the printed 0.03 G threshold instead of signal-to-noise")
    p.add_argument("--window", type=int, default=50, help="moving-average length (paper: 50)")
    add_init_arguments(p)


def run(args: argparse.Namespace) -> int:
    from emfusion.baseline.dive import run_baseline_dive
    from emfusion.baseline.positioning import BaselineOptions
    from emfusion.config import load_config
    from emfusion.errors import EstimationError
    from emfusion.frontend.handshake import handshake_from_args
    from emfusion.io.dive_mcap import read_dive
    from emfusion.io.estimates import write_estimates
    from emfusion.io.tum import write_tum

    if args.window < 1:
        raise EstimationError(f"--window must be >= 1, got {args.window}")
    cfg = load_config(args.config)
    dive = read_dive(args.dive, cfg.topics, progress=True)
    hs = handshake_from_args(args, dive, cfg)
    opt = BaselineOptions(window=args.window, paper_threshold=args.paper_threshold)
    printed, lagcomp, res = run_baseline_dive(dive, cfg, hs, opt, progress=True)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    write_estimates(out / "estimates.mcap", [printed, lagcomp])
    for est in (printed, lagcomp):
        write_tum(out / f"{est.label}.tum", est.t_ns, est.position, est.quat_DB)
    summary = {"dive": str(args.dive), "handshake": hs.to_dict(dive.t0_ns),
               "solutions": len(res.t_ns), "rejected": res.n_rejected, "inactive": res.n_inactive,
               "skipped_messages": len(dive.skipped)}
    if args.truth:
        from emfusion.evaluation import error_stats, position_errors
        from emfusion.simulation.truth import Truth

        truth = Truth.load(args.truth)
        for est in (printed, lagcomp):
            summary[f"{est.label}_error"] = error_stats(position_errors(est, truth)).as_dict()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"baseline: {len(res.t_ns)} solutions ({res.n_rejected} rejected, "
          f"{res.n_inactive} inactive) -> {out}")
    for k in ("baseline_error", "baseline_lagcomp_error"):
        if k in summary:
            e = summary[k]
            print(f"  {k.removesuffix('_error'):17s} RMSE {e['rmse_m'] * 100:6.2f} cm, "
                  f"median {e['median_m'] * 100:6.2f} cm, max {e['max_m'] * 100:6.2f} cm")
    return 0
