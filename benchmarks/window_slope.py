"""Window-slope factors ([frontend] slope_factors) off and on, side by side in one run.

The windowed demodulator fits each tone's amplitude as X + X' u across its 0.5 s window;
a window's factors can only enter the online graph when it ends, so every online estimate
is an IMU + dock-model prediction 0.25-0.75 s beyond the last window centre. The slope
factor (:mod:`emfusion.factors.field_slope`) ties the window's start and end keyframes
with b(end) - b(start) = 2 X', so the newest keyframe gets a field constraint when the
window completes.

Part 1 (range bins): 60 s ``docking`` dives without the camera, the handshake from the
truth plus a draw from its covariance (:func:`runners.handshake`), seeds 1-4 with the dock
heaving (default sea, ``[dock] mount = "hanging"``) and seeds 1-2 with a still dock
(``NO_WAVES``, ``mount = "fixed"``). Online: ``OnlineSmoother(frontend="auto")`` fed the raw
samples (what ``emfusion run`` does); batch: :func:`~emfusion.smoother.batch.smooth` on the
whole-dive windows, "on" with ``SmootherParams(batch_slope_factors=True)`` (the batch graph
leaves them out by default). RMSE of r per range bin after the 10 s hold (and the position NEES,
expected 3), and process CPU of each run (online: median of 3 replays). For the heaving
dives also the online RMSE at 0.3-0.6 m by the estimate's time since the last window end
(the latency the slope factor addresses; estimates every 0.1 s and at window centres).

Part 2 (whole dives, ``benchmarks/docking.py`` style): seeds 1-3 with rendered frames, the
ArUco handshake and camera sightings; RMSE within 1.5 m and NEES, online and batch (on:
both with slope factors).

Run: ``python benchmarks/window_slope.py`` -> benchmarks/window_slope.md (one process).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dataclasses
import datetime
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from findings import write_keeping_findings
from runners import handshake

from emfusion.compare import _with_data, run_estimators
from emfusion.config import load_config
from emfusion.frontend.handshake import find_handshake
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.simulation.trajectory import NO_WAVES, ScenarioOptions
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.graph import SmootherParams
from emfusion.smoother.online import OnlineSmoother

BINS = [(0.0, 0.3), (0.3, 0.6), (0.6, 1.0), (1.0, 1.5)]
DIVES = [(s, "heave") for s in (1, 2, 3, 4)] + [(s, "still") for s in (1, 2)]
WHOLE_SEEDS = (1, 2, 3)
REPEATS = 3
LATENCY_S = (0.05, 0.15, 0.25, 0.35, 0.45)  # since the last window end [s] (0.25: a centre)


def with_slopes(cfg, on: bool):
    return cfg.replace(frontend=dataclasses.replace(cfg.frontend, slope_factors=on))


def binned(e, truth, t_from_ns: int) -> list[tuple[float, float]]:
    """(RMSE [mm], mean position NEES) per range bin of estimates after t_from_ns."""
    r = truth.interp_r(e.t_ns)
    rng = np.linalg.norm(r, axis=1)
    d = e.position - r
    out = []
    for a, b in BINS:
        m = e.valid & (rng >= a) & (rng < b) & (e.t_ns > t_from_ns)
        if not m.any():
            out.append((float("nan"), float("nan")))
            continue
        nees = np.einsum("ni,nij,nj->n", d[m], np.linalg.inv(e.cov[m][:, :3, :3]), d[m])
        out.append((1e3 * float(np.sqrt(np.mean(np.sum(d[m] ** 2, axis=1)))), float(nees.mean())))
    return out


def by_latency(e, truth, t_from_ns: int, grid0_ns: int, win_ns: int) -> list[float]:
    """Online RMSE [mm] at 0.3-0.6 m per time since the last window end (LATENCY_S)."""
    r = truth.interp_r(e.t_ns)
    rng = np.linalg.norm(r, axis=1)
    err2 = np.sum((e.position - r) ** 2, axis=1)
    since = ((e.t_ns - grid0_ns) % win_ns) * 1e-9  # grid0: a window end
    m = e.valid & (rng >= 0.3) & (rng < 0.6) & (e.t_ns > t_from_ns)
    return [1e3 * float(np.sqrt(np.mean(err2[m & (np.abs(since - s) < 0.01)]))) for s in LATENCY_S]


def online_run(cfg, hs, dive):
    """Estimates and median process CPU [s] of REPEATS streaming replays."""
    cpus = []
    for _ in range(REPEATS):
        c = time.process_time()
        sm = OnlineSmoother(cfg, hs, frontend="auto", keep_history=True)
        replay(sm, dive)
        cpus.append(time.process_time() - c)
    return sm.estimates("online"), float(np.median(cpus)), sm.counts["slope_factors"]


def part1(cfg0) -> list[dict]:
    rows = []
    for seed, sea in DIVES:
        waves, mount = (None, "hanging") if sea == "heave" else (NO_WAVES, "fixed")
        cfg = cfg0.replace(dock=dataclasses.replace(cfg0.dock, mount=mount))
        dive, truth = simulate("docking", cfg, seed=seed,
                               options=SimOptions(camera=False, scenario=ScenarioOptions(waves=waves)))
        hs = handshake(truth, seed)
        fm = _with_data(smoother_measurements(dive, cfg, hs))
        t_from = int(hs.t_ns) + 10**10
        for on in (False, True):
            c = with_slopes(cfg, on)
            e, cpu, n = online_run(c, hs, dive)
            win = round(cfg.frontend.window_s * 1e9)
            rows.append({"seed": seed, "sea": sea, "slope": on, "est": "online", "cpu": cpu, "n": n,
                         "bins": binned(e, truth, t_from),
                         "latency": by_latency(e, truth, t_from, int(fm.t_ns[0]) + win // 2, win)})
            t = time.process_time()
            e = smooth(dive, c, hs, fm, SmootherParams(batch_slope_factors=on)).estimates("batch")
            rows.append({"seed": seed, "sea": sea, "slope": on, "est": "batch",
                         "cpu": time.process_time() - t, "n": n, "bins": binned(e, truth, t_from)})
            print(seed, sea, on, rows[-2]["bins"], rows[-1]["bins"], file=sys.stderr, flush=True)
    return rows


def part2(cfg) -> list[dict]:
    rows = []
    for seed in WHOLE_SEEDS:
        dive, truth = simulate("docking", cfg, seed=seed)
        hs = find_handshake(dive, cfg)
        for on in (False, True):
            c = time.process_time()
            est, _, _ = run_estimators(dive, with_slopes(cfg, on), hs, ("online", "batch"),
                                       SmootherParams(batch_slope_factors=on), use_images=True)
            row = {"seed": seed, "slope": on, "cpu": time.process_time() - c}
            for k, e in est.items():
                r = truth.interp_r(e.t_ns)
                m = e.valid & (np.linalg.norm(r, axis=1) < 1.5)
                d = e.position[m] - r[m]
                row[k] = 1e3 * float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
                nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(e.cov[m][:, :3, :3]), d)
                row[k + "_nees"] = float(nees.mean())
            rows.append(row)
            print(row, file=sys.stderr, flush=True)
    return rows


def _cell(b: tuple[float, float]) -> str:
    return "-" if not np.isfinite(b[0]) else f"{b[0]:.1f} ({b[1]:.1f})"


def main() -> int:
    t0 = time.perf_counter()
    cfg = load_config()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent, check=False).stdout.strip()
    r1 = part1(cfg)
    r2 = part2(cfg)
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")
    lines = ["# Window-slope factors", "",
             (f"Generated by `python benchmarks/window_slope.py` on {date}, commit {commit} "
              "(definitions in its docstring). Off = `[frontend] slope_factors = false`."), "",
             "## Range bins (truth handshake, no camera; after the 10 s hold)", "",
             ("RMSE mm (mean position NEES, expected 3) per range bin; CPU: process seconds per "
              "run (online: streaming front end + smoother, median of 3)."), "",
             ("| seed | dock | estimator | slope factors | 0-0.3 m | 0.3-0.6 m | 0.6-1.0 m "
              "| 1.0-1.5 m | slope factors added | CPU s |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in r1:
        lines.append(f"| {r['seed']} | {r['sea']} | {r['est']} | {'on' if r['slope'] else 'off'} | "
                     + " | ".join(_cell(b) for b in r["bins"]) + f" | {r['n']} | {r['cpu']:.2f} |")
    lines += ["", "Mean RMSE over the dives (heaving seeds 1-4; still seeds 1-2), mm:", "",
              "| dock | estimator | slope factors | 0-0.3 m | 0.3-0.6 m | 0.6-1.0 m | 1.0-1.5 m | CPU s |",
              "|---|---|---|---|---|---|---|---|"]
    for sea in ("heave", "still"):
        for est in ("online", "batch"):
            for on in (False, True):
                sel = [r for r in r1 if r["sea"] == sea and r["est"] == est and r["slope"] == on]
                mean = [float(np.mean([r["bins"][i][0] for r in sel])) for i in range(len(BINS))]
                cpu = float(np.mean([r["cpu"] for r in sel]))
                lines.append(f"| {sea} | {est} | {'on' if on else 'off'} | "
                             + " | ".join(f"{m:.1f}" for m in mean) + f" | {cpu:.2f} |")
    lines += ["", ("Online RMSE at 0.3-0.6 m by the time since the last window end, mean over "
                   "the heaving dives, mm:"), "",
              "| slope factors | " + " | ".join(f"{s:.2f} s" for s in LATENCY_S) + " |",
              "|---|" + "---|" * len(LATENCY_S)]
    for on in (False, True):
        sel = [r for r in r1 if r["sea"] == "heave" and r["est"] == "online" and r["slope"] == on]
        lat = np.mean([r["latency"] for r in sel], axis=0)
        lines.append(f"| {'on' if on else 'off'} | " + " | ".join(f"{x:.1f}" for x in lat) + " |")
    lines += ["", "## Whole docking dives (vision handshake, camera sightings)", "",
              "RMSE within 1.5 m of the beacon, mm (mean position NEES).", "",
              "| seed | slope factors | online | batch | CPU s (online + batch) |", "|---|---|---|---|---|"]
    for r in r2:
        lines.append(f"| {r['seed']} | {'on' if r['slope'] else 'off'} | {r['online']:.1f} "
                     f"({r['online_nees']:.2f}) | {r['batch']:.1f} ({r['batch_nees']:.2f}) | {r['cpu']:.1f} |")
    lines += ["", f"Total wall time {time.perf_counter() - t0:.0f} s (one process, shared 2-core machine).", ""]
    write_keeping_findings(Path(__file__).with_suffix(".md"), lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
