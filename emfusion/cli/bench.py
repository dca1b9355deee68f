"""``emfusion bench``: the whole process and every stage: CPU time, peak memory, x real time.

Simulates one dive (default: the sample dive's docking settings), times ``emfusion run``
and ``emfusion smooth`` on its file as fresh processes (median of 3), then runs the
simulator, the reader, both front ends, the baseline, the EKF, the online and the batch
smoother and the output, each in a fresh process, and writes the tables to
benchmarks/results.md (``-o``).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.bench import STAGES

    p.add_argument("-o", "--output", default="benchmarks/results.md", metavar="FILE",
                   help="Markdown table (default benchmarks/results.md)")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("--scenario", default="docking", help="simulated scenario (default docking)")
    p.add_argument("--seed", type=int, default=1, help="simulation seed (default 1)")
    p.add_argument("--duration", type=float, metavar="S", help="dive length, s (default: natural)")
    p.add_argument("--stages", default=",".join(STAGES), metavar="LIST",
                   help=f"comma-separated subset of {','.join(STAGES)}")


def run(args: argparse.Namespace) -> int:
    from emfusion.bench import STAGES, BenchSpec, bench
    from emfusion.errors import ConfigError

    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ConfigError(f"--stages: unknown stage(s) {bad}; use {', '.join(STAGES)}")
    spec = BenchSpec(scenario=args.scenario, seed=args.seed, duration_s=args.duration,
                     config=args.config)
    res = bench(args.output, spec, stages)
    for r in res:
        if not hasattr(r, "stage"):  # whole process
            print(f"emfusion {r.command:9s} wall {r.wall_s:6.2f} s  CPU {r.cpu_s:6.2f} s  "
                  f"x{r.x_real_time:7.1f} real time  peak {r.peak_rss_mb:6.0f} MB")
            continue
        print(f"{r.stage:18s} CPU {r.cpu_s:7.2f} s  x{r.x_real_time:7.1f} real time  "
              f"peak {r.peak_rss_mb:6.0f} MB (+{r.stage_rss_mb:.0f})  {r.note}")
    print(f"-> {args.output}")
    return 0
