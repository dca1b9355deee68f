"""The near field: a docking dive that rises into 0.1 m of the beacon, per range bin.

Dives: ``docking`` with finite-coil truth (``--model loop``), the rise ending 0.1 m below
the beacon at 0.05 m horizontal offset (``contact_below_m``, ``contact_offset_m``), so
the last ~0.1 m lies inside the magnetometer's saturation radius (some axis at +-2.5 G
inside ~0.15-0.2 m); the dock heaves 5 + 3 cm at 7 / 5 s; no camera (handshake = truth
plus a draw from its covariance, :func:`runners.handshake`); seeds 1-4. The estimators run
with the config's defaults (``--model`` overrides the field model) on the windowed front
end's measurements.

Variants: *clean*; *spikes k sigma*: one single-sample spike per second (random sample
of each second, random axis and sign) of k times the magnetometer's noise std
(:func:`emfusion.simulation.faults.isolated_spikes`), k = 10, 100, 1000.

Reported: RMSE of r per range bin (true |r| in 0-0.3, 0.3-0.6, 0.6-1.0, 1.0-1.5 m) over
the valid estimates after the handshake hold, per estimator (EKF, online, batch), the
median over seeds and the worst seed; for the spike variants the change of the online
RMSE within 1.5 m against the clean dive of the same seed.

Run: ``python benchmarks/nearfield.py [--seeds 1,2,3,4] [--out benchmarks/nearfield.md]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
from findings import write_keeping_findings
from runners import estimator_runs, handshake

from emfusion.config import load_config
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.simulation import faults as F
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.simulation.trajectory import ScenarioOptions

BINS = ((0.0, 0.3), (0.3, 0.6), (0.6, 1.0), (1.0, 1.5))
FINE = ((0.0, 0.15), (0.15, 0.2), (0.2, 0.3))  # inside the first bin
EST = ("filter", "online", "batch")
SPIKES = (10.0, 100.0, 1000.0)
HOLD_S = 10.0  # the handshake hold (ScenarioOptions.handshake_s)


def dive(seed: int, cfg):
    opts = SimOptions(model="loop", camera=False,
                      scenario=ScenarioOptions(contact_below_m=0.1, contact_offset_m=0.05))
    return simulate("docking", cfg, seed=seed, options=opts)


def rmse_bins(est, truth) -> dict:
    """{bin label | "all": RMSE [mm]} over the valid estimates after the hold."""
    r = truth.interp_r(est.t_ns)
    rng = np.linalg.norm(r, axis=1)
    after = (est.t_ns - truth.t_ns[0]) * 1e-9 >= HOLD_S
    e2 = np.sum((est.position - r) ** 2, axis=1)
    out = {}
    for lo, hi in BINS + ((0.0, 1.5),) + FINE:
        m = est.valid & after & (rng >= lo) & (rng < hi)
        out[f"{lo:g}-{hi:g}"] = 1e3 * float(np.sqrt(e2[m].mean())) if m.any() else float("nan")
    return out


def run(seed: int, cfg, variant: str, k: float | None = None) -> dict:
    d, truth = dive(seed, cfg)
    if k is not None:
        d, _ = F.isolated_spikes(d, truth, amplitude_t=k * cfg.magnetometer.noise_std_tesla,
                                 seed=seed)
    hs = handshake(truth, seed)
    fm = smoother_measurements(d, cfg, hs)
    row = {"seed": seed, "variant": variant}
    for name, fn in estimator_runs(d, cfg, hs, fm).items():
        c = time.process_time()
        try:
            row[name] = rmse_bins(fn(), truth)
        except Exception as exc:  # noqa: BLE001 a failing estimator is a result
            row[name] = {"error": f"{type(exc).__name__}: {exc}"}
        row[name]["cpu_s"] = time.process_time() - c
    return row


def model_cost(cfg) -> list[str]:
    """CPU per field factor (linearize, the iSAM2 cost) and the dipole's model error against
    the finite loop, by range, side by side in one run."""
    import gtsam

    from emfusion.factors.dipole import make_dipole_factor
    from emfusion.physics.beacon import coil_fields

    beacon = dataclasses.replace(cfg.beacon, model="loop")
    u = np.array([0.6, 0.48, -0.64])
    lines = [("| range m | dipole us / linearize | loop us / linearize | ratio | "
             "max_i abs(B_loop - B_dipole) / abs(B_loop) |"), "|---|---|---|---|---|"]
    for rr in (0.1, 0.15, 0.2, 0.3, 0.45, 0.6):
        r = rr * u
        v = gtsam.Values()
        v.insert(1, gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.1, -0.05), r))
        v.insert(2, gtsam.Pose3())
        us = {}
        for model in ("dipole", "loop"):
            f = make_dipole_factor(1, 2, 0, np.zeros(3), np.eye(3) * 1e-14, beacon, model=model)
            n = 2000
            c = time.process_time()
            for _ in range(n):
                f.linearize(v)
            us[model] = 1e6 * (time.process_time() - c) / n
        Bl = coil_fields(r[None], beacon, "loop")[0]
        Bd = coil_fields(r[None], beacon, "dipole")[0]
        err = float(np.max(np.linalg.norm(Bl - Bd, axis=1) / np.linalg.norm(Bl, axis=1)))
        lines.append(f"| {rr:g} | {us['dipole']:.0f} | {us['loop']:.0f} | "
                     f"{us['loop'] / us['dipole']:.1f} | {100 * err:.1f} % |")
    return lines


def _cell(rows: list[dict], est: str, key: str) -> str:
    v = [r[est].get(key, float("nan")) for r in rows if est in r]
    v = [x for x in v if np.isfinite(x)]
    if not v:
        return "-"
    return f"{np.median(v):.1f} ({max(v):.1f})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1,2,3,4")
    ap.add_argument("--out", default=str(Path(__file__).with_suffix(".md")))
    ap.add_argument("--no-spikes", action="store_true")
    ap.add_argument("--model", choices=("dipole", "loop"), help="the estimators' field model "
                    "(default: the config's)")
    ap.add_argument("--window", type=float, help="[frontend] window_s (default: the config's)")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    cfg = load_config()
    if a.model:
        cfg = cfg.replace(beacon=dataclasses.replace(cfg.beacon, model=a.model))
    if a.window:
        cfg = cfg.replace(frontend=dataclasses.replace(cfg.frontend, window_s=a.window))
    wall = time.perf_counter()
    rows = []
    variants = [("clean", None)] + ([] if a.no_spikes else [(f"spikes {k:g} sigma", k) for k in SPIKES])
    for seed in seeds:
        for name, k in variants:
            rows.append(run(seed, cfg, name, k))
            print(rows[-1], file=sys.stderr, flush=True)
    keys = [f"{lo:g}-{hi:g}" for lo, hi in BINS + ((0.0, 1.5),) + FINE]
    lines = ["# The near field: per range bin", "",
             ("Generated by `python benchmarks/nearfield.py` (definitions in its docstring); "
             f"seeds {', '.join(map(str, seeds))}; estimators' field model "
             f"`{cfg.beacon.model}`, window {cfg.frontend.window_s:g} s."), "",
             "RMSE [mm] after the handshake hold, median over seeds (worst seed).", "",
             "| variant | estimator | " + " | ".join(f"{k} m" for k in keys) + " |",
             "|---|---|" + "---|" * len(keys)]
    for name, _ in variants:
        vr = [r for r in rows if r["variant"] == name]
        for est in EST:
            lines.append(f"| {name} | {est} | " + " | ".join(_cell(vr, est, k) for k in keys) + " |")
    errs = [(r["seed"], r["variant"], e, r[e]["error"]) for r in rows for e in EST
            if "error" in r.get(e, {})]
    if errs:
        lines += ["", "Errors:", ""] + [f"- seed {s}, {v}, {e}: {m}" for s, v, e, m in errs]
    if not a.no_spikes:
        lines += ["", "Spikes: online RMSE within 1.5 m against the clean dive of the same seed.",
                  "", "| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | worst |",
                  "|---|" + "---|" * (len(seeds) + 1)]
        clean = {r["seed"]: r["online"].get("0-1.5", np.nan) for r in rows if r["variant"] == "clean"}
        for name, k in variants[1:]:
            ch = [100.0 * (r["online"].get("0-1.5", np.nan) / clean[r["seed"]] - 1.0)
                  for r in rows if r["variant"] == name]
            lines.append(f"| {name} | " + " | ".join(f"{c:+.1f} %" for c in ch)
                         + f" | {max(ch, key=abs):+.1f} % |")
    lines += ["", "CPU s per dive (median over seeds, clean): " + ", ".join(
        f"{est} {np.median([r[est]['cpu_s'] for r in rows if r['variant'] == 'clean']):.1f}"
        for est in EST)]
    lines += ["", "Field model cost (one factor, coil 1):", ""] + model_cost(cfg)
    lines += ["", f"Total wall time {time.perf_counter() - wall:.0f} s (one process).", ""]
    write_keeping_findings(Path(a.out), lines)


if __name__ == "__main__":
    main()
