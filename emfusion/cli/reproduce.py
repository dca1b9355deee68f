"""``emfusion reproduce -o OUT``: the paper's simulation table and range test with the baseline.

Writes OUT/reproduction.md, OUT/reproduction.csv, OUT/static.png, OUT/dynamic.png and
OUT/range.png; prints our RMSE beside the paper's.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", default="reproduction", help="output directory")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("--quick", action="store_true", help="short dives (for tests; not the paper's figures)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--jobs", type=int, default=1, help="cases run in parallel processes (default 1)")


def run(args: argparse.Namespace) -> int:
    from emfusion.config import load_config
    from emfusion.errors import ConfigError
    from emfusion.reproduce_report import reproduce

    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    res = reproduce(load_config(args.config), args.output, quick=args.quick, seed=args.seed,
                    progress=True, jobs=args.jobs)
    print(f"{'case':38s} {'paper':>8s} {'printed':>8s} {'lagcomp':>8s}   (RMSE, cm)")
    for case in {r.case: r for r in res.rows}.values():
        p, c = res.row(case.case, "printed"), res.row(case.case, "lagcomp")
        paper = "-" if p.paper_rmse_m is None else f"{100 * p.paper_rmse_m:.2f}"
        print(f"{p.title:38s} {paper:>8s} {100 * p.rmse_m:8.2f} {100 * c.rmse_m:8.2f}")
    print(f"{len(res.rows)} rows, {len(res.range_rows)} range rows in {res.seconds:.0f} s -> {args.output}")
    return 0
