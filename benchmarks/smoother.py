"""Smoother benchmark -> benchmarks/smoother.md (accuracy per scenario, speed, latency, NEES).

Simulated dives with the paper's hardware; handshake from truth plus noise drawn from its
covariance (1 cm, 2 deg). "synthetic" field windows come from the truth at the
demodulator's noise level (isolates the smoother); "frontend" runs the real streaming
front end (emfusion.frontend.pipeline) on the simulated magnetometer.
Run: python benchmarks/smoother.py [--quick]  (replaces the table at the top of smoother.md;
the sections from the first "## " on are kept: Speed comes from benchmarks/speed.py)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from emfusion.config import load_config
from emfusion.frontend.handshake import truth_handshake
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.synthetic import synthetic_measurements


def _handshake(truth, seed=0):
    """Handshake at t0 from truth plus a draw from its own covariance (1 cm, 2 deg)."""
    return truth_handshake(truth, 0.0, np.random.default_rng(seed))


CFG = load_config()
WIN = 500_000_000


def rmse(e):
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")


def run_case(scenario, dur, seed, source, mask_fn):
    dive, truth = simulate(scenario, CFG, seed=seed, options=SimOptions(duration_s=dur, camera=False))
    hs = _handshake(truth, seed)
    fm = (synthetic_measurements(truth, CFG, seed=seed + 100) if source == "synthetic"
          else smoother_measurements(dive, CFG, hs))
    t, c = time.perf_counter(), time.process_time()
    sm = OnlineSmoother(CFG, hs, measurement_grid=(int(fm.t_ns[0]), WIN))
    replay(sm, dive, fm)
    t_on, c_on = time.perf_counter() - t, time.process_time() - c
    on = sm.estimates()
    t = time.perf_counter()
    res = smooth(dive, CFG, hs, fm)
    t_b = time.perf_counter() - t
    ba = res.estimates()
    out = {"scenario": scenario, "source": source, "duration_s": dur, "seed": seed,
           "online_rtf": dur / t_on, "p99_ms": float(np.percentile(sm.latency_s, 99) * 1e3),
           "online_rtf_cpu": dur / c_on, "p99_cpu_ms": float(np.percentile(sm.cpu_s, 99) * 1e3),
           "batch_s": t_b}
    for name, est in (("online", on), ("batch", ba)):
        m = mask_fn(truth, est.t_ns)
        e = est.position[m] - truth.interp_r(est.t_ns[m])
        out[f"{name}_rmse_mm"] = 1e3 * rmse(e)
        zt = np.interp(est.t_ns[m].astype(float), truth.t_ns.astype(float), truth.p_WD[:, 2])
        out[f"{name}_heave_mm"] = 1e3 * float(np.sqrt(np.mean((est.dock_z[m] - zt) ** 2)))
    return out, res, truth


def moving(truth, t_ns):
    i = np.searchsorted(truth.t_ns, t_ns).clip(0, len(truth.t_ns) - 1)
    return np.linalg.norm(truth.v_WB[i], axis=1) > 0.05


def within(dist):
    def f(truth, t_ns):
        return np.linalg.norm(truth.interp_r(t_ns), axis=1) < dist
    return f


def after(s):
    def f(truth, t_ns):
        return (t_ns - truth.t_ns[0]) * 1e-9 > s
    return f


def _nees(est, truth):
    e = est.position - truth.interp_r(est.t_ns)
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(est.cov[:, :3, :3]), e)


def nees_mc(seeds, dur):
    """Position NEES of the batch and online smoothers over Monte Carlo seeds (dynamic dive):
    {name: (time-mean of the seed-averaged NEES, its median, 95 % bounds lo, hi, fraction inside)}."""
    per = {"batch": [], "online": []}
    for s in seeds:
        dive, truth = simulate("dynamic", CFG, seed=s, options=SimOptions(duration_s=dur, camera=False))
        hs = _handshake(truth, s)
        fm = synthetic_measurements(truth, CFG, seed=s + 100)
        per["batch"].append(_nees(smooth(dive, CFG, hs, fm).estimates(), truth))
        sm = OnlineSmoother(CFG, hs, measurement_grid=(int(fm.t_ns[0]), WIN))
        per["online"].append(_nees(replay(sm, dive, fm).estimates(), truth))
    N = len(seeds)
    lo, hi = chi2.ppf(0.025, 3 * N) / N, chi2.ppf(0.975, 3 * N) / N
    out = {}
    for name, xs in per.items():
        n = min(len(x) for x in xs)
        avg = np.array([x[:n] for x in xs]).mean(axis=0)
        out[name] = (float(avg.mean()), float(np.median(avg)), lo, hi, float(np.mean((avg >= lo) & (avg <= hi))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    q = args.quick
    rows = []
    rows.append(run_case("dynamic", 40.0 if q else 60.0, 1, "synthetic", moving)[0])
    rows.append(run_case("dynamic", 40.0 if q else 60.0, 1, "frontend", moving)[0])
    rows.append(run_case("static", 40.0 if q else 130.0, 2, "synthetic", after(3.0))[0])
    rows.append(run_case("docking", 60.0 if q else 90.0, 3, "synthetic", within(1.5))[0])
    rows.append(run_case("docking", 60.0 if q else 90.0, 3, "frontend", within(1.5))[0])
    long_s = 120.0 if q else 600.0
    lr, lres, _ = run_case("docking", long_s, 5, "synthetic", within(1.5))
    rows.append(lr)
    n_seeds = 6 if q else 10
    nees = nees_mc(range(n_seeds), 25.0)
    lines = ["# Smoother benchmark", "", (f"Generated by `python benchmarks/smoother.py{' --quick' if q else ''}` "
             "on a 2-core VM (shared; timings vary +-30 %)."), "",
             ("| scenario | field source | dur s | online RMSE mm | batch RMSE mm | online heave mm | "
             "batch heave mm | online x real time (wall / CPU) | update p99 ms (wall / CPU) | batch s |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['source']} | {r['duration_s']:.0f} | {r['online_rmse_mm']:.1f} | "
                     f"{r['batch_rmse_mm']:.1f} | {r['online_heave_mm']:.1f} | {r['batch_heave_mm']:.1f} | "
                     f"{r['online_rtf']:.1f} / {r['online_rtf_cpu']:.1f} | {r['p99_ms']:.1f} / "
                     f"{r['p99_cpu_ms']:.1f} | {r['batch_s']:.1f} |")
    lines += ["", ("RMSE masks: dynamic = while moving (> 0.05 m/s); static = after 3 s; docking = "
              "within 1.5 m of the beacon. Heave = dock z_WD RMSE (depth sensor on)."), "",
              (f"Long dive ({long_s:.0f} s docking, synthetic windows): batch phases (s) {({k: round(v, 1) for k, v in lres.time_s.items()})}, "
              f"GN iterations {lres.iterations}."), "",
              (f"NEES (position, dynamic 25 s, synthetic windows, {n_seeds} seeds; expected 3): "
               + "; ".join(f"{k}: time-mean of the seed-averaged NEES {v[0]:.2f} (median {v[1]:.2f}), "
                           f"95 % bounds [{v[2]:.2f}, {v[3]:.2f}], fraction of keyframes inside {v[4]:.2f}"
                           for k, v in nees.items()) + ".")]
    md = Path(__file__).with_suffix(".md")
    old = md.read_text(encoding="utf-8") if md.exists() else ""
    keep = old[old.index("\n## ") + 1:] if "\n## " in old else ""  # the hand-written sections
    md.write_text("\n".join(lines) + "\n\n" + keep, encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
