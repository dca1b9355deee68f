"""``emfusion smooth DIVE.mcap -o OUT``: batch smoothing of a whole recorded dive.

The front end's windowed field measurements over the dive, a fixed-lag pass for the
linearisation point, then Gauss-Newton over the full graph and marginals at every
keyframe. Outputs as ``emfusion run`` (estimates.mcap, estimates.tum, summary.json).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.cli.run import add_common

    add_common(p)
    p.add_argument("--iterations", type=int, default=10, metavar="N",
                   help="maximum Gauss-Newton iterations (default 10)")


def run(args: argparse.Namespace) -> int:
    import json
    import time

    from emfusion.cli.run import params_from_args, summarise, write_outputs
    from emfusion.config import load_config
    from emfusion.frontend.handshake import handshake_from_args
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.io.dive_mcap import read_dive
    from emfusion.smoother.batch import smooth

    cfg = load_config(args.config)
    params = params_from_args(args)
    dive = read_dive(args.dive, cfg.topics, progress=True)
    hs = handshake_from_args(args, dive, cfg)
    wall = time.perf_counter()
    fm = smoother_measurements(dive, cfg, hs)
    t_fe = time.perf_counter() - wall
    res = smooth(dive, cfg, hs, fm, params, max_iter=args.iterations,
                 use_images=not args.no_camera, progress=True)
    wall = time.perf_counter() - wall
    est = res.estimates("batch")
    extra = {"mode": "batch", "dive": str(args.dive), "config": cfg.source,
             "handshake": hs.to_dict(), "wall_s": wall, "frontend_s": t_fe,
             "times_s": res.time_s, "iterations": res.iterations,
             "error_initial": res.error_initial, "error_final": res.error_final,
             "counts": dict(res.online.counts)}
    summary = summarise(est, args.truth, extra)
    write_outputs(args.output, est, summary)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("handshake", "counts")}, indent=2))
    return 0
