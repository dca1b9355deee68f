"""``emfusion filter DIVE.mcap -o OUT``: the error-state EKF on a dive (the conventional peer).

Same inputs as ``emfusion run``/``smooth`` (the front end's windowed field measurements, IMU,
depth, the ArUco or manual handshake). Writes OUT/estimates.mcap (/emfusion/filter/pose,
dock heave, velocity), OUT/filter.tum and OUT/summary.json (counts, including
re-acquisitions, rejected windows and the median window variance factor, CPU time, and RMSE
when --truth is given).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.frontend.handshake import add_init_arguments

    p.add_argument("dive", help="dive MCAP file")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output directory")
    p.add_argument("--truth", metavar="TRUTH", help="truth.npz (or its directory) of a simulated dive")
    p.add_argument("--gate", type=float, default=0.9999, metavar="P",
                   help="reject a window whose NIS exceeds the chi-square quantile P (default 0.9999)")
    p.add_argument("--no-speed-limit", action="store_true", help="no |v| <= v_max pseudo-measurement")
    p.add_argument("--iterations", type=int, default=3, metavar="N",
                   help="iterated-EKF iterations per field window (1: plain EKF; default 3)")
    p.add_argument("--model-floor", type=float, default=0.01, metavar="REL",
                   help="relative field model-error floor: cov += (REL |b|)^2 per coil (default 0.01)")
    add_init_arguments(p)


def run(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    from emfusion.cli.run import summarise
    from emfusion.config import load_config
    from emfusion.filter.dive import filter_dive
    from emfusion.filter.ekf import FilterParams
    from emfusion.frontend.handshake import handshake_from_args
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.io.dive_mcap import read_dive
    from emfusion.io.estimates import write_estimates
    from emfusion.io.tum import write_tum

    cfg = load_config(args.config)
    params = FilterParams(gate_prob=args.gate, speed_limit=not args.no_speed_limit,
                          iterations=args.iterations, field_rel_floor=args.model_floor)
    dive = read_dive(args.dive, cfg.topics, progress=True)
    hs = handshake_from_args(args, dive, cfg)
    wall = time.perf_counter()
    fm = smoother_measurements(dive, cfg, hs)
    t_fe = time.perf_counter() - wall
    res = filter_dive(dive, cfg, hs, fm, params, progress=True)
    wall = time.perf_counter() - wall
    est = res.estimates
    extra = {"mode": "filter", "dive": str(args.dive), "config": cfg.source,
             "handshake": hs.to_dict(), "wall_s": wall, "frontend_s": t_fe,
             "filter_cpu_s": res.cpu_s, "counts": res.counts}
    summary = summarise(est, args.truth, extra)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    write_estimates(out / "estimates.mcap", est)
    ok = est.valid
    write_tum(out / "filter.tum", est.t_ns[ok], est.position[ok], est.quat_DB[ok])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print(json.dumps({k: v for k, v in summary.items() if k not in ("handshake", "counts")}, indent=2))
    return 0
