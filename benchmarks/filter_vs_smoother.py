"""Error-state EKF (emfusion.filter) vs online iSAM2 smoother vs batch smoother.

Same inputs for all three: the front end's windowed measurements
(:func:`emfusion.frontend.pipeline.smoother_measurements`), the simulator's noisy IMU and
depth, and the same handshake (truth plus a draw from its 1 cm / 2 deg covariance; the
camera is not rendered, so no later marker sightings either). Cases: dynamic (25 s, 0.1
m/s line at 0.43-0.87 m), docking (the full manoeuvre from the 1.4 m handshake), range
(the first three dwell points: 1.5, 1.4, 1.3 m), a dynamic dive with a 3 s magnetometer
dropout during the cruise (samples removed from the Dive), a dynamic dive with 10 %
coil-moment errors (truth only; the estimators keep nominal moments), a dynamic dive that
leaves the detection range for 4 s during the cruise (``faults.leave_range``: the beacon
signal fades to its 3 m level) and one with a 1 s IMU outage (``faults.dropout``, stream
imu). 2 seeds each. An estimator that raises is reported as failed.
CPU time (process time) excludes the front end, which all three share.

Run: ``python benchmarks/filter_vs_smoother.py`` -> benchmarks/filter.md (~2.5 min). The
hand-written findings after the tables are kept (everything from "## Findings" on).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
from findings import write_keeping_findings
from runners import estimator_runs, handshake

from emfusion.config import load_config
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.simulation import faults
from emfusion.simulation.impairments import Impairments
from emfusion.simulation.simulate import SimOptions, simulate

CFG = load_config()
SEEDS = (1, 2)
DROP = (12.0, 15.0)  # dropout interval, s after the dive start (cruise)
LEAVE = (12.0, 16.0)  # out of range (signal back at the end), s
IMU_DROP = (12.0, 13.0)  # IMU outage, s


def make_case(name, seed):
    opt = SimOptions(camera=False)
    imp = None
    if name in ("dynamic", "dropout", "moment10", "leave_range", "imu_dropout"):
        opt = dataclasses.replace(opt, duration_s=25.0)
        scen = "dynamic"
        if name == "moment10":
            imp = Impairments(moment_error=0.1, seed=seed)
    elif name == "range":
        scen, opt = "range", dataclasses.replace(opt, duration_s=30.0)
    else:
        scen = "docking"
    dive, truth = simulate(scen, CFG, seed=seed, impairments=imp, options=opt)
    if name == "leave_range":
        dive, _ = faults.leave_range(dive, truth, LEAVE[0], LEAVE[1] - LEAVE[0], cfg=CFG)
    elif name == "imu_dropout":
        dive, _ = faults.dropout(dive, truth, IMU_DROP[0], IMU_DROP[1] - IMU_DROP[0], stream="imu")
    elif name == "dropout":
        t = (dive.mag.t_ns - dive.t0_ns) * 1e-9
        keep = (t < DROP[0]) | (t >= DROP[1])
        dive = dataclasses.replace(dive, mag=dataclasses.replace(
            dive.mag, t_ns=dive.mag.t_ns[keep], field=dive.mag.field[keep]))
    return dive, truth


def metrics(est, truth, name):
    e = np.linalg.norm(est.position - truth.interp_r(est.t_ns), axis=1)
    t = (est.t_ns - truth.t_ns[0]) * 1e-9
    out = {"rmse": float(np.sqrt(np.mean(e[t > 5.0] ** 2))), "max": float(np.max(e[t > 5.0]))}
    if name in ("dropout", "leave_range", "imu_dropout"):
        a, b = {"dropout": DROP, "leave_range": LEAVE, "imu_dropout": IMU_DROP}[name]
        m = (t >= a) & (t < b + 3.0)
        out["window"] = float(np.sqrt(np.mean(e[m] ** 2)))
        if name == "leave_range":  # after the signal is back
            m = (t >= b) & (t < b + 3.0)
            out["window"] = float(np.sqrt(np.mean(e[m] ** 2)))
    elif name == "range":
        seg = truth.segment[np.clip(np.searchsorted(truth.t_ns, est.t_ns), 0, len(truth.t_ns) - 1)]
        m = seg == 0  # the 1.5 m dwell
        out["window"] = float(np.sqrt(np.mean(e[m & (t > 3.0)] ** 2)))
    elif name == "docking":
        d = np.linalg.norm(truth.interp_r(est.t_ns), axis=1)
        m = d < 0.6
        out["window"] = float(np.sqrt(np.mean(e[m] ** 2))) if m.any() else float("nan")
    # NEES of the position (3 dof): consistency of the reported covariance
    err = est.position - truth.interp_r(est.t_ns)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(est.cov[:, :3, :3]), err)
    out["nees"] = float(np.mean(nees[t > 5.0]))
    return out


def run_all(dive, truth, seed):
    hs = handshake(truth, seed)
    fm = smoother_measurements(dive, CFG, hs)
    res = {}

    runs = estimator_runs(dive, CFG, hs, fm)
    for name, fn in runs.items():
        c = time.process_time()
        try:
            res[name] = (fn(), time.process_time() - c)
        except Exception as exc:  # noqa: BLE001 - a benchmark reports failures, it does not stop
            res[name] = (f"failed: {type(exc).__name__}: {exc}"[:120], time.process_time() - c)
    return res


WINDOW_LABEL = {"dropout": "dropout + 3 s", "range": "at 1.5 m", "docking": "inside 0.6 m",
                "leave_range": "3 s after return", "imu_dropout": "outage + 3 s"}


def main() -> int:
    cases = ("dynamic", "docking", "range", "dropout", "moment10", "leave_range", "imu_dropout")
    rows = []
    wall = time.perf_counter()
    for name in cases:
        for seed in SEEDS:
            dive, truth = make_case(name, seed)
            dur = (int(dive.imu.t_ns[-1]) - int(dive.imu.t_ns[0])) * 1e-9
            for est_name, (est, cpu) in run_all(dive, truth, seed).items():
                if isinstance(est, str):
                    rows.append((name, seed, est_name, dur, cpu, {"failed": est}))
                    print(name, seed, est_name, est, file=sys.stderr)
                    continue
                m = metrics(est, truth, name)
                rows.append((name, seed, est_name, dur, cpu, m))
                print(name, seed, est_name, f"{m['rmse'] * 100:.2f} cm", f"{cpu:.2f} s", file=sys.stderr)
    wall = time.perf_counter() - wall
    lines = ["# Filter vs smoother", "",
             "Generated by `benchmarks/filter_vs_smoother.py` (see its docstring for the set-up).",
             "Errors of r_D (magnetometer position in D) against truth at the 10 Hz keyframe stamps",
             "(the filter emits on the smoother's schedule), after the first 5 s; *window* is the",
             "case-specific interval; NEES is the mean position NEES (3 for a consistent covariance).",
             "CPU is process time per dive, front end excluded.", "",
             "| case | seed | estimator | RMSE cm | max cm | window | window RMSE cm | NEES | CPU s | CPU / dive s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, seed, est_name, dur, cpu, m in rows:
        if "failed" in m:
            lines.append(f"| {name} | {seed} | {est_name} | {m['failed']} | | | | | {cpu:.2f} | |")
            continue
        w = f"{m['window'] * 100:.2f}" if "window" in m else "-"
        lines.append(f"| {name} | {seed} | {est_name} | {m['rmse'] * 100:.2f} | {m['max'] * 100:.2f} | "
                     f"{WINDOW_LABEL.get(name, '-')} | {w} | {m['nees']:.1f} | {cpu:.2f} | {cpu / dur:.3f} |")
    lines += ["", "## Means over seeds", "",
              "| case | filter RMSE cm | online RMSE cm | batch RMSE cm | filter window | online window | batch window | filter CPU s | online CPU s | batch CPU s |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name in cases:
        sel = {e: [r for r in rows if r[0] == name and r[2] == e] for e in ("filter", "online", "batch")}

        def mean(e, key, sel=sel):
            v = [r[5].get(key, np.nan) for r in sel[e]]  # a failed run makes the mean nan
            return float(np.mean(v)) * 100

        def cpu(e, sel=sel):
            return float(np.mean([r[4] for r in sel[e]]))

        lines.append(f"| {name} | {mean('filter', 'rmse'):.2f} | {mean('online', 'rmse'):.2f} | "
                     f"{mean('batch', 'rmse'):.2f} | {mean('filter', 'window'):.2f} | "
                     f"{mean('online', 'window'):.2f} | {mean('batch', 'window'):.2f} | "
                     f"{cpu('filter'):.2f} | {cpu('online'):.2f} | {cpu('batch'):.2f} |")
    lines += ["", f"Total wall time {wall:.0f} s on this machine (2 cores, shared).", ""]
    write_keeping_findings(Path(__file__).with_name("filter.md"), lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
