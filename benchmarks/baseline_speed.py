"""Baseline LM speed: solutions per second of Algorithm 2 on a simulated dynamic dive.

Writes benchmarks/baseline.md. Front-end time is measured separately from the solver.
Run: python benchmarks/baseline_speed.py
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from emfusion.baseline.positioning import BaselineOptions, run_baseline
from emfusion.config import load_config
from emfusion.frontend.handshake import manual_handshake
from emfusion.frontend.pipeline import baseline_measurements
from emfusion.geometry import quat_to_matrix
from emfusion.simulation.simulate import simulate


def main() -> None:
    cfg = load_config()
    dive, truth = simulate("dynamic", cfg, seed=3)
    k = 0
    hs = manual_handshake(truth.r_D[k], int(truth.t_ns[k]), R_DB=quat_to_matrix(truth.q_DB[k]))
    t0 = time.process_time()
    fm = baseline_measurements(dive, cfg, hs)
    t_fe = time.process_time() - t0
    b = np.where(fm.valid[:, :, None], fm.b, np.nan)
    runs = []
    for _ in range(3):
        t0 = time.process_time()
        res = run_baseline(cfg, fm.t_ns, b, fm.sigma, hs.r_D, BaselineOptions())
        runs.append(time.process_time() - t0)
    n = len(res.t_ns)
    best = min(runs)
    lines = [
        "# Baseline speed (Algorithm 2, one core, CPU time)",
        "",
        f"Dive: simulated `dynamic`, {dive.duration_s:.0f} s at 200 Hz, seed 3.",
        "",
        "| stage | CPU s | rate |",
        "|---|---|---|",
        f"| paper front end (lock-in + phase signs) | {t_fe:.2f} | {dive.duration_s / t_fe:.0f}x real time |",
        f"| LM solve + gate + average, best of 3 | {best:.2f} | {n / best:.0f} solutions/s |",
        "",
        f"{n} solutions, {res.n_rejected} rejected, {res.n_inactive} inactive.",
        "Command: `python benchmarks/baseline_speed.py`.",
    ]
    out = Path(__file__).with_name("baseline.md")
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
