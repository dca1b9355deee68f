"""``emfusion smooth DIVE.mcap [DIVE2.mcap ...] -o OUT``: batch smoothing of recorded dives.

The front end's windowed field measurements over the dive, a fixed-lag pass for the
linearisation point, then Gauss-Newton over the full graph and marginals at every
keyframe. Outputs as ``emfusion run`` (estimates.mcap, estimates.tum, summary.json) in
OUT for one dive; for several dives (or with ``--scheduler``) in OUT/<name>/ per dive
(name: the file's stem, or its directory's name when stems repeat), smoothed in parallel
on Dask (a LocalCluster of ``--workers`` processes, or the cluster at ``--scheduler``),
with OUT/summary.json listing every dive's summary or error.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.cli.run import add_common

    add_common(p)
    for a in p._actions:  # several dives: emfusion smooth dives/*.mcap
        if a.dest == "dive":
            a.nargs = "+"
            a.help = "dive MCAP file(s)"
    p.add_argument("--iterations", type=int, default=10, metavar="N",
                   help="maximum Gauss-Newton iterations (default 10)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler address (default: a LocalCluster on this machine)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: CPU count)")


def smooth_one(dive_path: str, out_dir: str, args: argparse.Namespace,
               progress: bool = True) -> dict:
    """Smooth one dive file into ``out_dir``; returns its summary."""
    import time

    from emfusion.cli.run import params_from_args, summarise, write_calibrated, write_outputs
    from emfusion.config import load_config
    from emfusion.frontend.handshake import handshake_from_args
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.io.dive_mcap import read_dive
    from emfusion.smoother.batch import smooth
    from emfusion.smoother.params import resolve

    cfg = load_config(args.config)
    params = resolve(params_from_args(args), cfg)
    dive = read_dive(dive_path, cfg.topics, progress=progress)
    hs = handshake_from_args(args, dive, cfg)
    wall = time.perf_counter()
    fm = smoother_measurements(dive, cfg, hs)
    t_fe = time.perf_counter() - wall
    res = smooth(dive, cfg, hs, fm, params, max_iter=args.iterations,
                 use_images=not args.no_camera, progress=progress)
    wall = time.perf_counter() - wall
    est = res.estimates("batch")
    extra = {"mode": "batch", "dive": str(dive_path), "config": cfg.source,
             "handshake": hs.to_dict(), "wall_s": wall, "frontend_s": t_fe,
             "times_s": res.time_s, "iterations": res.iterations,
             "error_initial": res.error_initial, "error_final": res.error_final,
             "counts": dict(res.online.counts), "fallback": res.fallback}
    if params.calibrate:
        from emfusion.smoother.calibration import batch_estimate

        cal = batch_estimate(res)  # None when the batch fell back
        extra["calibration"] = cal.summary(cfg) if cal is not None else None
        write_calibrated(args, cfg, cal)
    from emfusion.compare import input_summary

    extra["input"] = input_summary(dive)
    summary = summarise(est, args.truth, extra)
    write_outputs(out_dir, est, summary)
    return summary


def _job(item: tuple[str, str], args: argparse.Namespace) -> dict:
    from emfusion.errors import EmfusionError

    path, out = item
    try:
        return smooth_one(path, out, args, progress=False)
    except EmfusionError as e:
        return {"dive": path, "error": str(e)}


def output_dirs(paths: list[str], out_root: str) -> list[str]:
    """OUT/<stem> per dive; the parent directory's name instead when stems repeat."""
    from pathlib import Path

    stems = [Path(p).stem for p in paths]
    names = [Path(p).parent.name or Path(p).stem if stems.count(s) > 1 else s
             for p, s in zip(paths, stems, strict=True)]
    if len(set(names)) != len(names):
        names = [f"{k:04d}_{n}" for k, n in enumerate(names)]
    return [str(Path(out_root) / n) for n in names]


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    dives = [args.dive] if isinstance(args.dive, str) else list(args.dive)
    if len(dives) == 1 and not args.scheduler:
        summary = smooth_one(dives[0], args.output, args)
        print(json.dumps({k: v for k, v in summary.items() if k not in ("handshake", "counts")},
                         indent=2))
        return 0
    from emfusion.campaign import run_tasks

    if (args.truth or args.calibrated_config) and len(dives) > 1:
        from emfusion.errors import ConfigError

        raise ConfigError("--truth and --calibrated-config apply to one dive; give them with a single DIVE")
    items = list(zip(dives, output_dirs(dives, args.output), strict=True))
    rows = run_tasks(_job, items, args, scheduler=args.scheduler, workers=args.workers,
                     desc="smooth")
    Path(args.output).mkdir(parents=True, exist_ok=True)
    brief = [{k: v for k, v in r.items() if k not in ("handshake", "counts")} for r in rows]
    (Path(args.output) / "summary.json").write_text(json.dumps(brief, indent=2) + "\n",
                                                    encoding="utf-8")
    failed = [r for r in rows if "error" in r and r.get("mode") != "batch"]
    for r in failed:
        print(f"{r['dive']}: error: {r['error']}")
    print(f"{len(rows) - len(failed)}/{len(rows)} dives smoothed -> {args.output}")
    return 1 if failed else 0
