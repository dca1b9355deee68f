"""``emfusion campaign SCENARIO --runs N -o OUT``: Monte Carlo campaign on Dask.

Simulates N seeded dives of SCENARIO (static, dynamic, range, docking), with ``--vary``
drawing per run the dock heave scale, vehicle speed and impairments (moment, misalignment,
frequency errors, jitter), runs the estimators on each and writes OUT/campaign.md (per
estimator: median / mean / p95 / max of the per-run RMSE, per phase) and campaign.json.
Runs on a LocalCluster of ``--workers`` processes, or on the cluster at ``--scheduler``.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.campaign import DEFAULT_ESTIMATORS

    p.add_argument("scenario", choices=("static", "dynamic", "range", "docking"))
    p.add_argument("--runs", type=int, default=10, metavar="N", help="number of dives (default 10)")
    p.add_argument("-o", "--output", default="campaign", metavar="OUT", help="output directory")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    p.add_argument("--vary", action="store_true",
                   help="draw heave, speed and impairments per run (else nominal)")
    p.add_argument("--duration", type=float, metavar="S", help="dive length, s (default: natural)")
    p.add_argument("--estimators", default=",".join(DEFAULT_ESTIMATORS), metavar="LIST",
                   help="comma-separated estimators (default: all)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: CPU count)")


def run(args: argparse.Namespace) -> int:
    from emfusion.campaign import campaign
    from emfusion.compare import ESTIMATORS
    from emfusion.config import load_config
    from emfusion.errors import ConfigError

    names = tuple(s.strip() for s in args.estimators.split(",") if s.strip())
    bad = [s for s in names if s not in ESTIMATORS]
    if bad or args.runs < 1:
        raise ConfigError(f"--estimators: unknown {bad}; use {', '.join(ESTIMATORS)}" if bad
                          else f"--runs must be >= 1, got {args.runs}")
    res = campaign(args.scenario, args.runs, load_config(args.config), args.seed, args.vary,
                   names, args.duration, args.scheduler, args.workers, args.output)
    print(res.files[0].read_text(encoding="utf-8"))
    return 0 if res.failed < len(res.rows) else 1
