"""Self-calibration on simulated dives with the paper's impairments (10 % moment error per
coil, 5 deg magnetometer misalignment per axis): recovered parameters, position RMSE with
and without calibration, against the paper's Table of simulation results.

Writes benchmarks/calibration.md. Run: python benchmarks/calibration.py [--seeds N]
Handshake: manual at the true position (std 2 mm, "given the initial position") with the
true attitude (std 2 deg), at the dive start. Errors over all valid keyframes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from emfusion.calibration.calibrate import calibrate
from emfusion.config import load_config
from emfusion.evaluation import error_stats, position_errors
from emfusion.frontend.handshake import manual_handshake
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.geometry import quat_to_matrix
from emfusion.simulation.impairments import Impairments
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import smooth
from emfusion.smoother.graph import SmootherParams

HANDSHAKE_S = 4.0  # inside the first hold; the front end's 6 s pre-buffer has settled by then
PARAMS = SmootherParams(velocity_prior_sigma=0.02)  # the vehicle hovers at the handshake

CASES = (  # name, scenario, moment error, misalignment deg, paper RMSE m, fixed dock
    ("static, 10 % moments", "static", 0.10, None, 0.0252, True),
    ("static, 10 % moments, dock model", "static", 0.10, None, 0.0252, False),
    ("static, 5 deg misalignment", "static", None, 5.0, 0.052, True),
    ("dynamic, 10 % moments", "dynamic", 0.10, None, 0.148, False),
    ("dynamic, 5 deg misalignment", "dynamic", None, 5.0, 0.144, False),
    ("static, both", "static", 0.10, 5.0, float("nan"), True),
)
MC_CASES = (  # name, scenario, moment error, misalignment, duration s, fixed dock
    ("static 40 s, 10 % moments", "static", 0.10, None, 40.0, True),
    ("dynamic, 10 % moments", "dynamic", 0.10, None, None, False),
)


def run_case(scenario, me, mis, seed, cfg, duration=None, fixed_dock=False):
    imp = Impairments(moment_error=me, misalignment_deg=mis, seed=seed)
    dive, truth = simulate(scenario, cfg, seed, imp, SimOptions(camera=False, duration_s=duration))
    k = int(np.searchsorted(truth.t_ns, truth.t_ns[0] + round(HANDSHAKE_S * 1e9)))
    hs = manual_handshake(truth.r_D[k], int(truth.t_ns[k]), R_DB=quat_to_matrix(truth.q_DB[k]),
                          position_std_m=0.002)
    fm = smoother_measurements(dive, cfg, hs)
    t = time.perf_counter()
    nom = smooth(dive, cfg, hs, fm, PARAMS)
    t_nom = time.perf_counter() - t
    t = time.perf_counter()
    cal = calibrate(dive, cfg, hs, fm, PARAMS, fixed_dock=fixed_dock)
    t_cal = time.perf_counter() - t
    e_nom = error_stats(position_errors(nom.estimates(), truth))
    e_cal = error_stats(position_errors(cal.estimates(), truth))
    s_true = np.asarray(truth.meta["moment_scale"])
    g_true = float(np.exp(np.mean(np.log(s_true))))
    rel, rel_std = cal.relative_scales()
    g, gs = cal.common_scale()
    R_err = cal.R_BM.T @ np.asarray(truth.meta["R_BM"])
    from emfusion.geometry import matrix_to_rpy

    mis_err = np.degrees(matrix_to_rpy(R_err))
    # NEES of the final position over valid keyframes (3 dof), calibrated and nominal
    def nees(res):
        est = res.estimates()
        m = est.valid & (est.t_ns <= truth.t_ns[-1])
        err = est.position[m] - truth.interp_r(est.t_ns[m])
        C = est.cov[m][:, :3, :3]
        return float(np.mean(np.einsum("ni,nij,nj->n", err, np.linalg.inv(C), err)))
    return {"rmse_nom": e_nom.rmse_m, "rmse_cal": e_cal.rmse_m, "rel_err": np.abs(rel / (s_true / g_true) - 1),
                "rel_std": rel_std, "g": g, "g_true": g_true, "gs": gs, "mis_err": mis_err,
                "mis_std": cal.misalignment_std_deg, "nees_cal": nees(cal), "nees_nom": nees(nom),
                "t_nom": t_nom, "t_cal": t_cal, "iters": cal.iterations,
                "hs_bound": 3 * 0.002 / float(np.linalg.norm(truth.r_D[k]))}


def _chi2_band(n: int, dof: int = 1) -> tuple[float, float]:
    from scipy.stats import chi2

    return chi2.ppf(0.025, n * dof) / n, chi2.ppf(0.975, n * dof) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--mc", type=int, default=5, help="Monte Carlo seeds of the short dives (NEES)")
    ap.add_argument("--out", default=str(Path(__file__).with_suffix(".md")))
    a = ap.parse_args()
    cfg = load_config()
    lines = ["# Self-calibration on simulated dives (benchmarks/calibration.py)", "",
             ("Paper hardware, 2 mG noise; impairments per coil/axis with random signs. Handshake "
             "at the true position (2 mm std) and attitude (2 deg std), 4 s into the first hold, velocity prior 0.02 m/s (hovering). RMSE over all valid "
             "keyframes of the batch smoother (nominal config) and of the calibration graph. Zero-velocity priors "
             "at detected dwells. Static cases: the beacon is rigidly mounted (the scenario has no waves), "
             "calibrated with ``fixed_dock=True`` unless marked 'dock model' (the smoother's hanging-dock "
             "model: 1 cm x/y, 5 cm heave). Handshake bound of the common scale: 3 sigma_p / |r0| = 1.24 % "
             "static, 0.69 % dynamic."), "",
             ("| case | seed | paper RMSE mm | nominal RMSE mm | calibrated RMSE mm | max rel. scale err % "
             "(reported std %) | common scale est / true (std) | misalignment err deg (std) | "
             "NEES nominal / calibrated | time s |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, sc, me, mis, paper, fixed in CASES:
        for seed in range(a.seeds):
            r = run_case(sc, me, mis, seed + 1, cfg, fixed_dock=fixed)
            lines.append(
                f"| {name} | {seed + 1} | {paper * 1e3:.0f} | {r['rmse_nom'] * 1e3:.1f} | "
                f"{r['rmse_cal'] * 1e3:.1f} | {r['rel_err'].max() * 100:.2f} ({r['rel_std'].max() * 100:.2f}) | "
                f"{r['g']:.4f} / {r['g_true']:.4f} ({r['gs']:.4f}) | "
                + ", ".join(f"{e:+.2f}" for e in r["mis_err"]) + " ("
                + ", ".join(f"{s:.2f}" for s in r["mis_std"]) + f") | {r['nees_nom']:.1f} / "
                f"{r['nees_cal']:.1f} | {r['t_nom']:.0f} + {r['t_cal']:.0f} |")
            print(lines[-1], flush=True)
    lines += ["", f"## Monte Carlo over {a.mc} seeds (short dives)", "",
              ("Per seed: position NEES (3-dof mean over valid keyframes) of the nominal smoother and "
               "of the calibration; common-scale NEES (g - g_true)^2 / std^2 (1 dof). Expected: 3 and 1; "
               f"the {a.mc}-seed mean of a 1-dof NEES has a 95 % band of about "
               f"[{_chi2_band(a.mc)[0]:.2f}, {_chi2_band(a.mc)[1]:.2f}]."), "",
              ("| case | seeds | nominal RMSE mm (mean) | calibrated RMSE mm (mean, max) | position NEES "
               "nominal (mean) | position NEES calibrated (mean, per seed) | common-scale NEES (mean) | "
               "scale std / handshake bound | max rel. scale err % |"),
              "|---|---|---|---|---|---|---|---|---|"]
    for name, sc, me, mis, dur, fixed in MC_CASES:
        rs = [run_case(sc, me, mis, seed + 1, cfg, duration=dur, fixed_dock=fixed) for seed in range(a.mc)]
        rn = np.array([r["rmse_nom"] for r in rs]) * 1e3
        rc = np.array([r["rmse_cal"] for r in rs]) * 1e3
        nn = np.array([r["nees_nom"] for r in rs])
        nc = np.array([r["nees_cal"] for r in rs])
        ng = np.array([((r["g"] - r["g_true"]) / r["gs"]) ** 2 for r in rs])
        ratio = np.mean([r["gs"] / r["hs_bound"] for r in rs])
        rel = max(r["rel_err"].max() for r in rs) * 100
        lines.append(f"| {name} | {a.mc} | {rn.mean():.1f} | {rc.mean():.1f}, {rc.max():.1f} | {nn.mean():.1f} | "
                     f"{nc.mean():.2f} (" + ", ".join(f"{x:.1f}" for x in nc) + f") | {ng.mean():.2f} | "
                     f"{ratio:.2f} | {rel:.2f} |")
        print(lines[-1], flush=True)
    lines += ["", ("NEES: mean over keyframes of e^T C^-1 e for the 3-D position (expected 3; the "
              "95 % band of one mean over ~N correlated keyframes is wide, see the report).")]
    Path(a.out).write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
