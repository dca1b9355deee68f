"""Fault recovery: the front ends and the three estimators under every fault of the corpus.

Dives: ``dynamic`` (20 s: 5 s hold at 0.87 m, then 0.1 m/s towards the beacon; faults at
t = 8 s, on the move at ~0.6 m) and ``docking`` (25 s from the 1.4 m handshake; faults at
t = 12 s, at the end of the hover at 1.4 m) for the loss-of-signal subset; seeds 1 and 2; handshake
= truth plus a draw from its 1 cm / 2 deg covariance; no camera. Faults from
:mod:`emfusion.simulation.faults`.

Front end (per fault, both chains fed the same faulted dive): *reacq* is the time from the
signal's return (the fault's end) until the first output that is valid for every coil and
has every strong component's sign right against the model (|b| > 5 sigma and > 20 % of the
coil's largest component; for the lock-in the model at the stamp minus its low-pass group
delay), measured at the time the output is *available* (a window at its
end, the lock-in at its sample stamp). Windowed = :func:`smoother_measurements` (0.5 s LS
windows); lock-in = :func:`baseline_measurements` (the paper's chain, LPF 0.4 Hz, settles to
1 % in ~2.7 s after a restart). *valid %* / *signs %* are over the whole run after the
handshake (signs: of the strong valid components).

"jitter 0.5 ms, regularised" runs the windowed front end with ``regularise_stamps=True``
(stamps taken as arrival times, see :class:`WindowedDemodulator`); everything else uses the
defaults.

Estimators (EKF :func:`filter_dive`, online iSAM2 :class:`OnlineSmoother` via
:func:`replay`, batch :func:`smooth`): error = |r_D estimate - truth|; *pre* = median error
in the 3 s before the fault; *max* = max error from the fault's start to 3 s after its end;
*reacq* = seconds after the fault's end until the error stays below max(3 pre, 2 cm)
(judged over 6 s; "never" if not); *std x* = reported position std (sqrt trace) at the
fault's end / 0.5 s before its start; an exception is reported with its text. Faults
without an interval (jitter, duplicates, out-of-order, spikes) report the run's RMSE
after 5 s instead (column *rmse*), next to the clean run's.

Run: ``python benchmarks/faults.py`` -> benchmarks/faults.md (one dive per worker process,
2 workers: ~5 min on 2 cores). The hand-written findings (from "## Findings" on) are kept.
"""

from __future__ import annotations

import sys
import time
import traceback
from pathlib import Path

import numpy as np
from findings import write_keeping_findings
from runners import estimator_runs, handshake

from emfusion.baseline.dive import lockin_delay_s
from emfusion.config import load_config
from emfusion.frontend.pipeline import baseline_measurements, config_R_BM, smoother_measurements
from emfusion.physics.beacon import coil_fields
from emfusion.simulation import faults as F
from emfusion.simulation.simulate import SimOptions, simulate

CFG = load_config()
SEEDS = (1, 2)
SCEN = {"dynamic": (20.0, 8.0), "docking": (25.0, 12.0)}  # duration, fault time [s]


def fault_list(T: float) -> dict:
    return {
        "clean": None,
        "mag dropout 0.1 s": lambda d, t: F.dropout(d, t, T, 0.1),
        "mag dropout 1 s": lambda d, t: F.dropout(d, t, T, 1.0),
        "mag dropout 3 s": lambda d, t: F.dropout(d, t, T, 3.0),
        "NaN burst 0.5 s": lambda d, t: F.nan_burst(d, t, T, 0.5),
        "inf burst 0.5 s": lambda d, t: F.inf_values(d, t, T, 0.5),
        "spikes 2/s 100 uT": lambda d, t: F.spikes(d, t, rate_hz=2.0, amplitude_t=1e-4),
        "stuck 1 s": lambda d, t: F.stuck(d, t, T, 1.0),
        "interference 2 s": lambda d, t: F.interference_burst(d, t, T, 2.0, 2e-6, 19.0),
        "leave range 4 s": lambda d, t: F.leave_range(d, t, T, 4.0, cfg=CFG),
        "coil 2 failure 3 s": lambda d, t: F.coil_failure(d, t, 1, T, CFG, dur_s=3.0),
        "IMU dropout 1 s": lambda d, t: F.dropout(d, t, T, 1.0, stream="imu"),
        "jitter 0.5 ms": lambda d, t: F.jitter(d, t, 5e-4),
        "jitter 0.5 ms, regularised": lambda d, t: F.jitter(d, t, 5e-4),
        "jitter 2 ms": lambda d, t: F.jitter(d, t, 2e-3),
        "duplicates 2 %": lambda d, t: F.duplicate_stamps(d, t),
        "out-of-order 2 %": lambda d, t: F.out_of_order(d, t),
        "clock jump +0.5 s": lambda d, t: F.clock_jump(d, t, T, 0.5),
        "clock jump -0.5 s": lambda d, t: F.clock_jump(d, t, T, -0.5),
    }


DOCKING_SUBSET = ("clean", "mag dropout 1 s", "mag dropout 3 s", "leave range 4 s",
                  "coil 2 failure 3 s", "IMU dropout 1 s")


def _R(truth, t_ns, q):
    from scipy.spatial.transform import Rotation

    i = np.clip(np.searchsorted(truth.t_ns, t_ns), 0, len(truth.t_ns) - 1)
    return Rotation.from_quat(q[i]).as_matrix()


def frontend_stats(fm, truth, t_avail, frame, t_back, t_hs):
    """(reacq s or None, valid fraction, sign-right fraction) of one front-end product."""
    t_model = fm.t_ns - (0 if frame == "M" else round(lockin_delay_s(CFG) * 1e9))
    b_D = coil_fields(truth.interp_r(t_model), CFG.beacon)  # (N, n, 3) in D
    if frame == "M":
        R_DM = _R(truth, t_model, truth.q_DB) @ config_R_BM(CFG)
        model = np.einsum("wji,wnj->wni", R_DM, b_D)
    else:  # H = D at the handshake (the dock's attitude hardly changes)
        model = b_D
    sig = np.sqrt(np.einsum("wnii->wni", fm.cov))
    big = np.abs(model).max(axis=2, keepdims=True)
    strong = (np.abs(model) > 5 * sig) & (np.abs(model) > 0.2 * big)
    wrong = (np.sign(model) != np.sign(fm.b)) & strong
    after = fm.t_ns >= t_hs
    good = fm.valid.all(axis=1) & ~wrong.any(axis=(1, 2))
    use = strong & fm.valid[:, :, None] & after[:, None, None]
    signs = float(1 - wrong[use].mean()) if use.any() else float("nan")
    valid = float(fm.valid[after].all(axis=1).mean())
    if t_back is None:
        return None, valid, signs
    i = np.flatnonzero(good & (t_avail >= t_back))
    return (float((t_avail[i[0]] - t_back) * 1e-9) if len(i) else np.inf), valid, signs


def run_estimators(dive, hs, fm):
    runs = estimator_runs(dive, CFG, hs, fm)
    runs = {"EKF": runs["filter"], "online": runs["online"], "batch": runs["batch"]}
    out = {}
    for name, fn in runs.items():
        try:
            out[name] = fn()
        except Exception as exc:  # noqa: BLE001 - a benchmark reports failures
            last = traceback.extract_tb(exc.__traceback__)[-1]
            out[name] = (f"{type(exc).__name__}: {exc} ({Path(last.filename).name}:"
                         f"{last.lineno})")[:160]
    return out


def est_stats(est, truth, a, b, t0):
    e = np.linalg.norm(est.position - truth.interp_r(est.t_ns), axis=1)
    t = (est.t_ns - t0) * 1e-9
    std = np.sqrt(np.einsum("nii->n", est.cov[:, :3, :3]))
    res = {"rmse": float(np.sqrt(np.mean(e[t > 5.0] ** 2))),
           "finite": bool(np.isfinite(est.position).all() and np.isfinite(est.cov).all())}
    if a is None:
        return res
    pre = float(np.median(e[(t >= a - 3.0) & (t < a)]))
    thr = max(3 * pre, 0.02)
    res["pre"] = pre
    res["max"] = float(np.max(e[(t >= a) & (t <= b + 3.0)]))
    win = (t >= b) & (t <= b + 6.0)
    bad = np.flatnonzero(win & (e > thr))
    if len(bad) == 0:
        res["reacq"] = 0.0
    elif bad[-1] + 1 >= len(t) or t[bad[-1] + 1] > b + 6.0:
        res["reacq"] = np.inf
    else:
        res["reacq"] = float(t[bad[-1] + 1] - b)
    i0 = np.searchsorted(t, a - 0.5)
    i1 = min(np.searchsorted(t, b), len(t) - 1)
    res["std_x"] = float(std[i1] / std[i0])
    return res


def fmt(x, unit=1.0, nd=1):
    if x is None:
        return "-"
    if not np.isfinite(x):
        return "never"
    return f"{x * unit:.{nd}f}"


def run_dive(job):
    """All faults on one (scenario, seed) dive -> table rows (a worker process)."""
    scen, seed, names = job
    dur, T = SCEN[scen]
    faults = {k: v for k, v in fault_list(T).items() if k in names}
    rows = []
    dive0, truth = simulate(scen, CFG, seed=seed, options=SimOptions(duration_s=dur, camera=False))
    hs = handshake(truth, seed)
    win = round(CFG.frontend.window_s * 1e9)
    for name, make in faults.items():
        c = time.perf_counter()
        dive, fault = (dive0, None) if make is None else make(dive0, truth)
        t0 = dive0.t0_ns
        if fault is None or fault.t_start_ns is None or name.startswith("spikes"):
            a = b = t_back = None
        else:
            a, b = (fault.t_start_ns - t0) * 1e-9, (fault.t_end_ns - t0) * 1e-9
            t_back = fault.t_end_ns
        row = {"scen": scen, "seed": seed, "fault": name}
        fm_win = None
        reg = name.endswith("regularised")  # the windowed front end's regularise_stamps
        for fe, fn in (("win", lambda d=dive, r=reg: smoother_measurements(d, CFG, hs, regularise_stamps=r)),
                       ("lockin", lambda d=dive: baseline_measurements(d, CFG, hs))):
            try:
                fm = fn()
                avail = fm.t_ns + (win // 2 if fe == "win" else 0)
                row[fe] = frontend_stats(fm, truth, avail, fm.frame, t_back, hs.t_ns)
                if fe == "win":
                    fm_win = fm
            except Exception as exc:  # noqa: BLE001
                row[fe] = f"{type(exc).__name__}: {exc}"[:160]
        if fm_win is not None:
            for en, est in run_estimators(dive, hs, fm_win).items():
                row[en] = est if isinstance(est, str) else est_stats(est, truth, a, b, t0)
        rows.append(row)
        print(scen, seed, name, f"{time.perf_counter() - c:.1f} s", file=sys.stderr)
    return rows


def main(workers: int = 2) -> int:
    from multiprocessing import Pool

    wall = time.perf_counter()
    jobs = []
    for scen in SCEN:
        names = [k for k in fault_list(0.0) if scen != "docking" or k in DOCKING_SUBSET]
        jobs += [(scen, seed, names) for seed in SEEDS]
    with Pool(workers) as pool:
        rows = [r for part in pool.map(run_dive, jobs) for r in part]
    wall = time.perf_counter() - wall
    write(rows, wall)
    return 0


def write(rows, wall):
    L = ["# Faults and bad input: recovery", "",
         "Generated by `benchmarks/faults.py` (set-up and definitions in its docstring).", "",
         "## Front end", "",
         "Reacquisition [s] after the signal's return, to the first output valid for all coils",
         "with the strong components' signs right (at the time the output is available);",
         "valid % / signs % over the whole run.", "",
         ("| dive | seed | fault | windowed reacq s | windowed valid % | windowed signs % | "
          "lock-in reacq s | lock-in valid % | lock-in signs % |"),
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = []
        for fe in ("win", "lockin"):
            v = r.get(fe)
            if isinstance(v, str):
                cells += ["failed: " + " ".join(v.split()).replace("|", "/"), "", ""]
            else:
                cells += [fmt(v[0], 1, 2), fmt(v[1], 100), fmt(v[2], 100, 2)]
        L.append(f"| {r['scen']} | {r['seed']} | {r['fault']} | " + " | ".join(cells) + " |")
    L += ["", "## Estimators", "",
          "Errors in cm; *reacq* s after the fault's end until the error stays below",
          "max(3 pre, 2 cm); *std x*: reported std at the fault's end / before it.",
          "Faults without an interval: RMSE after 5 s only.", ""]
    for en in ("EKF", "online", "batch"):
        L += [f"### {en}", "", "| dive | seed | fault | pre cm | max cm | reacq s | std x | RMSE cm | exception |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            v = r.get(en)
            if v is None:
                continue
            head = f"| {r['scen']} | {r['seed']} | {r['fault']} | "
            if isinstance(v, str):
                L.append(head + " | | | | | " + " ".join(v.split()).replace("|", "/") + " |")
                continue
            note = "" if v["finite"] else "non-finite output"
            L.append(head + f"{fmt(v.get('pre'), 100, 2)} | {fmt(v.get('max'), 100)} | "
                     f"{fmt(v.get('reacq'), 1, 1)} | {fmt(v.get('std_x'), 1, 1)} | "
                     f"{fmt(v['rmse'], 100, 2)} | {note or 'none'} |")
        L.append("")
    L += [f"Total wall time {wall:.0f} s on this machine (2 cores, shared).", ""]
    write_keeping_findings(Path(__file__).with_name("faults.md"), L)


if __name__ == "__main__":
    sys.exit(main())
