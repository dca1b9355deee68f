"""Self-calibration on simulated dives with the paper's impairments (10 % moment error per
coil, 5 deg magnetometer misalignment per axis): recovered parameters, position RMSE with
and without calibration, against the paper's Table of simulation results.

Writes benchmarks/calibration.md. Run: python benchmarks/calibration.py [--seeds N]
(``--online-only`` / ``--frequency-only`` / ``--mc-only``: only re-run that section, in place).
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
from emfusion.frontend.handshake import manual_handshake, truth_handshake
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.geometry import quat_to_matrix
from emfusion.simulation.impairments import Impairments
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import smooth
from emfusion.smoother.params import SmootherParams

HANDSHAKE_S = 4.0  # inside the first hold; the front end's 6 s pre-buffer has settled by then
PARAMS = SmootherParams(velocity_prior_sigma=0.02)  # the vehicle hovers at the handshake
CFG_ = load_config()

CASES = (  # name, scenario, moment error, misalignment deg, paper RMSE m, fixed dock
    ("static, 10 % moments", "static", 0.10, None, 0.0252, True),
    ("static, 10 % moments, dock model", "static", 0.10, None, 0.0252, False),
    ("static, 5 deg misalignment", "static", None, 5.0, 0.052, True),
    ("dynamic, 10 % moments", "dynamic", 0.10, None, 0.148, False),
    ("dynamic, 5 deg misalignment", "dynamic", None, 5.0, 0.144, False),
    ("static, both", "static", 0.10, 5.0, float("nan"), True),
)
MC_CASES = (  # name, scenario, moment error, misalignment, duration s, fixed dock, continuous phase
    ("static 40 s, 10 % moments", "static", 0.10, None, 40.0, True, True),
    ("dynamic, 10 % moments", "dynamic", 0.10, None, None, False, True),
    ("dynamic, 10 % moments, the smoother's front end (phase step left in)", "dynamic", 0.10, None, None,
     False, False),
)


def run_case(scenario, me, mis, seed, cfg, duration=None, fixed_dock=False, continuous=True):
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
    fm_cal = fm
    if continuous:  # the front end of `emfusion calibrate` (carrier phase without its start step)
        from emfusion.calibration.calibrate import tracked_measurements

        fm_cal = tracked_measurements(dive, cfg, hs)[0]
    cal = calibrate(dive, cfg, hs, fm_cal, PARAMS, fixed_dock=fixed_dock)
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


# --------------------------------------------------------------- online calibration
ONLINE_CASES = (  # scenario, duration s, seed (the smoother benchmark's dives), mask
    ("dynamic", 40.0, 1, "moving"), ("docking", 60.0, 3, "within 1.5 m"))
IMPAIRMENTS = (("clean", None, None), ("10 % moments", 0.10, None), ("5 deg misalignment", None, 5.0))


def _mask(kind, truth, t_ns):
    if kind == "all":
        return np.ones(len(t_ns), bool)
    if kind == "moving":
        i = np.searchsorted(truth.t_ns, t_ns).clip(0, len(truth.t_ns) - 1)
        return np.linalg.norm(truth.v_WB[i], axis=1) > 0.05
    return np.linalg.norm(truth.interp_r(t_ns), axis=1) < 1.5


def _per_keyframe_nees(est, truth, m):
    e = est.position[m] - truth.interp_r(est.t_ns[m])
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(est.cov[m][:, :3, :3]), e), e


def _cal_cols(cal, truth, cfg):
    """(common est / true (std), max rel err % (std %), misalignment err deg (std)); scales
    relative to the moments of ``cfg`` (the true ones are relative to the nominal config)."""
    res = cal.result(cfg)
    s = np.asarray(truth.meta["moment_scale"]) * np.array(
        [a.moment / b.moment for a, b in zip(CFG_.beacon.coils, cfg.beacon.coils, strict=True)])
    g_true = float(np.exp(np.mean(np.log(s))))
    g, gs = res.common_scale()
    rel, rs = res.relative_scales()
    from emfusion.geometry import matrix_to_rpy

    me = np.degrees(matrix_to_rpy(res.R_BM.T @ np.asarray(truth.meta["R_BM"])))
    return (f"{g:.4f} / {g_true:.4f} ({gs:.4f})",
            f"{np.abs(rel / (s / g_true) - 1).max() * 100:.2f} ({rs.max() * 100:.2f})",
            ", ".join(f"{e:+.2f}" for e in me) + " (" + ", ".join(f"{x:.2f}" for x in res.misalignment_std_deg) + ")",
            (g - g_true) / gs)


def run_online(scenario, dur, seed, mask, me, mis, synthetic=False, cfg=None, hw_seed=None):
    """Online and batch smoother, config ``cfg`` (default nominal) held and calibrating, on
    one dive with impairments drawn with ``hw_seed`` (default: the dive's seed)."""
    from emfusion.smoother.batch import replay
    from emfusion.smoother.calibration import batch_estimate, online_estimate
    from emfusion.smoother.online import OnlineSmoother
    from emfusion.smoother.synthetic import synthetic_measurements

    c = cfg or CFG_
    imp = Impairments(moment_error=me, misalignment_deg=mis, seed=seed if hw_seed is None else hw_seed)
    dive, truth = simulate(scenario, CFG_, seed, imp, SimOptions(camera=False, duration_s=dur))
    hs = truth_handshake(truth, 0.0, np.random.default_rng(seed))
    fm = (synthetic_measurements(truth, CFG_, seed=seed + 100) if synthetic
          else smoother_measurements(dive, c, hs))
    out = {}
    for cal in (False, True):
        p = SmootherParams(calibrate=cal)
        t = time.process_time()
        sm = replay(OnlineSmoother(c, hs, p, measurement_grid=(int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns))))),
                    dive, fm)
        t_on = time.process_time() - t
        t = time.process_time()
        res = smooth(dive, c, hs, fm, p)
        t_b = time.process_time() - t
        for name, est in (("online", sm.estimates()), ("batch", res.estimates())):
            m = _mask(mask, truth, est.t_ns) & (est.valid | (mask == "all"))  # MC: aligned keyframes
            nees, e = _per_keyframe_nees(est, truth, m)
            out[(cal, name)] = {"rmse": float(np.sqrt(np.mean(np.sum(e**2, 1)))), "nees": float(nees.mean()),
                                "nees_k": nees, "t_k": est.t_ns[m] - est.t_ns[0]}
        out[(cal, "cpu")] = (t_on, t_b)
        if cal:
            out["cal_online"] = _cal_cols(online_estimate(sm), truth, c)
            be = batch_estimate(res)
            out["cal_batch"] = _cal_cols(be, truth, c) if be is not None else None
    return out


def online_lines(mc: int) -> list[str]:
    from scipy.stats import chi2

    lines = ["## Online self-calibration (`python benchmarks/calibration.py --online-only`)", "",
             ("The online smoother (5 s lag) and the batch smoother with `SmootherParams(calibrate=True)` "
              "(`emfusion run/smooth --calibrate`): per-coil moment scales and R_BM as global variables "
              "(priors 10 % and 5 deg per axis from the config). The smoother benchmark's dives and "
              "handshake (truth + a draw from its 1 cm / 2 deg covariance, at the dive start), the "
              "streaming front end's windows, the benchmark's masks (dynamic: moving; docking: within "
              "1.5 m). Clean-hardware references (benchmarks/smoother.md, same dives): dynamic 8.4 / "
              "2.5 mm, docking 42.9 / 17.7 mm (online / batch). NEES: 3-dof position, mean over the "
              "masked keyframes (expected 3)."), "",
             ("| dive | hardware | nominal RMSE mm online / batch | calibrating RMSE mm online / batch | "
              "NEES nominal online / batch | NEES calibrating online / batch | common scale est / true (std) "
              "online; batch | max rel. scale err % (std) online; batch | misalignment err deg (std) online; "
              "batch | CPU s online / batch (cal.) |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for sc, dur, seed, mask in ONLINE_CASES:
        for name, me, mis in IMPAIRMENTS:
            r = run_online(sc, dur, seed, mask, me, mis)
            co, cb = r["cal_online"], r["cal_batch"] or ("-",) * 4
            lines.append(
                f"| {sc} {dur:.0f} s seed {seed} | {name} | {r[(False, 'online')]['rmse'] * 1e3:.1f} / "
                f"{r[(False, 'batch')]['rmse'] * 1e3:.1f} | {r[(True, 'online')]['rmse'] * 1e3:.1f} / "
                f"{r[(True, 'batch')]['rmse'] * 1e3:.1f} | {r[(False, 'online')]['nees']:.2f} / "
                f"{r[(False, 'batch')]['nees']:.2f} | {r[(True, 'online')]['nees']:.2f} / {r[(True, 'batch')]['nees']:.2f} | "
                f"{co[0]}; {cb[0]} | {co[1]}; {cb[1]} | {co[2]}; {cb[2]} | "
                f"{r[(True, 'cpu')][0]:.0f} / {r[(True, 'cpu')][1]:.0f} |")
            print(lines[-1], flush=True)
    # calibrate once (batch, on a calibration dive with the same hardware), then fly
    from emfusion.calibration.result import calibrated_config

    d2, t2 = simulate("dynamic", CFG_, 2, Impairments(moment_error=0.10, seed=3), SimOptions(camera=False))
    k = int(np.searchsorted(t2.t_ns, t2.t_ns[0] + round(HANDSHAKE_S * 1e9)))
    hs2 = manual_handshake(t2.r_D[k], int(t2.t_ns[k]), R_DB=quat_to_matrix(t2.q_DB[k]), position_std_m=0.002)
    cal_res = calibrate(d2, CFG_, hs2, params=PARAMS, rows=False)
    cal_cfg = calibrated_config(CFG_, cal_res)
    r = run_online("docking", 60.0, 3, "within 1.5 m", 0.10, None, cfg=cal_cfg, hw_seed=3)
    co, cb = r["cal_online"], r["cal_batch"] or ("-",) * 4
    lines.append(
        f"| docking 60 s seed 3 | 10 % moments; config from `emfusion calibrate` of dynamic seed 2 (same "
        f"hardware; moment_sigma {min(c.moment_sigma for c in cal_cfg.beacon.coils) * 100:.1f}-"
        f"{max(c.moment_sigma for c in cal_cfg.beacon.coils) * 100:.1f} %) | "
        f"{r[(False, 'online')]['rmse'] * 1e3:.1f} / {r[(False, 'batch')]['rmse'] * 1e3:.1f} | "
        f"{r[(True, 'online')]['rmse'] * 1e3:.1f} / {r[(True, 'batch')]['rmse'] * 1e3:.1f} | "
        f"{r[(False, 'online')]['nees']:.2f} / {r[(False, 'batch')]['nees']:.2f} | "
        f"{r[(True, 'online')]['nees']:.2f} / {r[(True, 'batch')]['nees']:.2f} | {co[0]}; {cb[0]} | "
        f"{co[1]}; {cb[1]} | {co[2]}; {cb[2]} | {r[(True, 'cpu')][0]:.0f} / {r[(True, 'cpu')][1]:.0f} |")
    print(lines[-1], flush=True)
    # Monte Carlo: seed-averaged NEES per keyframe against the chi2 95 % band of N seeds
    lo, hi = chi2.ppf(0.025, 3 * mc) / mc, chi2.ppf(0.975, 3 * mc) / mc
    lines += ["", (f"Monte Carlo, dynamic 25 s, seeds 1-{mc}, synthetic windows (the smoother alone, as "
                   "smoother.md's NEES), all keyframes: time-mean of the seed-averaged position NEES, "
                   f"fraction of keyframes whose seed average lies in the {mc}-seed 95 % band "
                   f"[{lo:.2f}, {hi:.2f}], and the common-scale NEES (1 dof, mean over seeds; band "
                   f"[{chi2.ppf(0.025, mc) / mc:.2f}, {chi2.ppf(0.975, mc) / mc:.2f}])."), "",
              ("| hardware | smoother | NEES nominal (inside) | NEES calibrating (inside) | RMSE mm nominal / "
               "calibrating (mean) | common-scale NEES |"), "|---|---|---|---|---|---|"]
    for name, me, mis in (("clean", None, None), ("10 % moments + 5 deg", 0.10, 5.0)):
        runs = [run_online("dynamic", 25.0, s, "all", me, mis, synthetic=True) for s in range(1, mc + 1)]
        for sm in ("online", "batch"):
            cells = []
            for cal in (False, True):
                n = min(len(r[(cal, sm)]["nees_k"]) for r in runs)
                avg = np.mean([r[(cal, sm)]["nees_k"][:n] for r in runs], axis=0)
                cells.append(f"{avg.mean():.2f} ({np.mean((avg >= lo) & (avg <= hi)):.2f})")
            rm = [np.mean([r[(cal, sm)]["rmse"] for r in runs]) * 1e3 for cal in (False, True)]
            key = "cal_online" if sm == "online" else "cal_batch"
            zs = [r[key][3] for r in runs if r[key] is not None]
            lines.append(f"| {name} | {sm} | {cells[0]} | {cells[1]} | {rm[0]:.1f} / {rm[1]:.1f} | "
                         f"{np.mean(np.square(zs)):.2f} (z: " + ", ".join(f"{z:+.1f}" for z in zs) + ") |")
            print(lines[-1], flush=True)
    return lines


# --------------------------------------------------------------- frequency errors
FREQ_CASES = (  # scenario, duration s, seed, frequency error, handshake s after the start, mask
    ("dynamic", 40.0, 1, 0.001, 0.0, "moving"), ("dynamic", 40.0, 1, 0.003, 0.0, "moving"),
    ("dynamic", 40.0, 1, 0.006, 0.0, "moving"), ("static", 40.0, 1, 0.006, 0.0, "all"),
    ("static", 40.0, 1, 0.006, 4.0, "all"))


def run_frequency(scenario, dur, seed, fe, t_hs, mask):
    """Tracked frequencies vs truth; online/batch RMSE flying the nominal references and
    the tracked ones (what `emfusion calibrate` writes)."""
    from emfusion.calibration.calibrate import (
        tracked_frequencies,
        tracked_measurements,
        with_frequencies,
    )
    from emfusion.smoother.batch import replay
    from emfusion.smoother.online import OnlineSmoother

    dive, truth = simulate(scenario, CFG_, seed, Impairments(frequency_error=fe, seed=seed),
                           SimOptions(camera=False, duration_s=dur))
    hs = truth_handshake(truth, t_hs, np.random.default_rng(seed))
    f_true = np.asarray(truth.meta["true_frequencies_hz"])
    _, lo = tracked_measurements(dive, CFG_, hs)
    f, fs = tracked_frequencies(lo, CFG_)
    out = {"off": f_true - CFG_.beacon.frequencies_hz, "err": f - f_true, "std": fs}
    for name, c in (("nominal", CFG_), ("tracked", with_frequencies(CFG_, f))):
        fm = smoother_measurements(dive, c, hs)
        sm = replay(OnlineSmoother(c, hs, measurement_grid=(int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns))))),
                    dive, fm)
        for kind, est in (("online", sm.estimates()), ("batch", smooth(dive, c, hs, fm).estimates())):
            m = _mask(mask, truth, est.t_ns) & est.valid
            e = est.position[m] - truth.interp_r(est.t_ns[m])
            out[(name, kind)] = float(np.sqrt(np.mean(np.sum(e**2, 1))))
    return out


def frequency_lines() -> list[str]:
    lines = ["## Coil frequency errors (`python benchmarks/calibration.py --frequency-only`)", "",
             ("Coil i truly runs at f_i (1 + e_i) (signs random per coil; the lab measured 0.56-0.7 %). The "
              "front end's carrier tracker (emfusion/frontend/frequency.py) runs in every pass; `emfusion "
              "calibrate` reports f_ref + the slope of a line fitted to its phase (std from residuals "
              "decorrelated every tracker_time / 3) and writes them into the calibrated TOML. RMSE with the "
              "nominal references and with the tracked frequencies as references; handshake = truth + a "
              "draw from its covariance (1 cm, 2 deg), at the given time after the dive start (before it, "
              "the front end sees that much of the signal: its pre-buffer is 6 s). Masks: dynamic moving, static all."), "",
             ("| dive | error % | handshake at s | true offsets Hz | tracked - true Hz (std) | nominal references RMSE "
              "mm online / batch | tracked references RMSE mm online / batch |"), "|---|---|---|---|---|---|---|"]
    for sc, dur, seed, fe, t_hs, mask in FREQ_CASES:
        r = run_frequency(sc, dur, seed, fe, t_hs, mask)
        lines.append(
            f"| {sc} {dur:.0f} s seed {seed} | {fe * 100:.1f} | {t_hs:.0f} | " + ", ".join(f"{x:+.4f}" for x in r["off"])
            + " | " + ", ".join(f"{e:+.1e} ({s:.0e})" for e, s in zip(r["err"], r["std"]))
            + f" | {r[('nominal', 'online')] * 1e3:.1f} / {r[('nominal', 'batch')] * 1e3:.1f} | "
            f"{r[('tracked', 'online')] * 1e3:.1f} / {r[('tracked', 'batch')] * 1e3:.1f} |")
        print(lines[-1], flush=True)
    return lines


def _replace_section(text: str, header: str, lines: list[str]) -> str:
    """``text`` with its section starting like ``header`` (up to the next '## ') replaced in
    place, or appended."""
    key = header.split(" (")[0]
    parts = text.rstrip("\n").split("\n\n## ")
    body = "\n".join(lines)
    idx = [i for i, p in enumerate(parts) if ("## " + p if i else p).startswith(key)]
    if idx:
        parts[idx[0]] = body[3:] if idx[0] else body
    else:
        parts.append(body[3:])
    return "\n\n## ".join(parts) + "\n"


def mc_lines(mc: int, cfg) -> list[str]:
    lines = [f"## Monte Carlo over {mc} seeds (short dives)", "",
              ("Per seed: position NEES (3-dof mean over valid keyframes) of the nominal smoother and "
               "of the calibration; common-scale NEES (g - g_true)^2 / std^2 (1 dof). Expected: 3 and 1; "
               f"the {mc}-seed mean of a 1-dof NEES has a 95 % band of about "
               f"[{_chi2_band(mc)[0]:.2f}, {_chi2_band(mc)[1]:.2f}]."), "",
              ("| case | seeds | nominal RMSE mm (mean) | calibrated RMSE mm (mean, max) | position NEES "
               "nominal (mean) | position NEES calibrated (mean, per seed) | common-scale NEES (mean) | "
               "scale std / handshake bound | max rel. scale err % |"),
              "|---|---|---|---|---|---|---|---|---|"]
    for name, sc, me, mis, dur, fixed, cont in MC_CASES:
        rs = [run_case(sc, me, mis, seed + 1, cfg, duration=dur, fixed_dock=fixed, continuous=cont)
              for seed in range(mc)]
        rn = np.array([r["rmse_nom"] for r in rs]) * 1e3
        rc = np.array([r["rmse_cal"] for r in rs]) * 1e3
        nn = np.array([r["nees_nom"] for r in rs])
        nc = np.array([r["nees_cal"] for r in rs])
        ng = np.array([((r["g"] - r["g_true"]) / r["gs"]) ** 2 for r in rs])
        ratio = np.mean([r["gs"] / r["hs_bound"] for r in rs])
        rel = max(r["rel_err"].max() for r in rs) * 100
        lines.append(f"| {name} | {mc} | {rn.mean():.1f} | {rc.mean():.1f}, {rc.max():.1f} | {nn.mean():.1f} | "
                     f"{nc.mean():.2f} (" + ", ".join(f"{x:.1f}" for x in nc) + f") | {ng.mean():.2f} | "
                     f"{ratio:.2f} | {rel:.2f} |")
        print(lines[-1], flush=True)
    lines += ["", ("NEES: mean over keyframes of e^T C^-1 e for the 3-D position (expected 3; the "
              "95 % band of one mean over ~N correlated keyframes is wide, see the report).")]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--mc", type=int, default=5, help="Monte Carlo seeds of the short dives (NEES)")
    ap.add_argument("--out", default=str(Path(__file__).with_suffix(".md")))
    ap.add_argument("--online-only", action="store_true", help="only the online-calibration section")
    ap.add_argument("--frequency-only", action="store_true", help="only the frequency-error section")
    ap.add_argument("--mc-only", action="store_true", help="only the Monte Carlo section")
    a = ap.parse_args()
    cfg = load_config()
    out = Path(a.out)
    if a.online_only or a.frequency_only or a.mc_only:
        text = out.read_text(encoding="utf-8") if out.exists() else ""
        sec = (online_lines(a.mc) if a.online_only else frequency_lines() if a.frequency_only
               else mc_lines(a.mc, cfg))
        out.write_text(_replace_section(text, sec[0], sec), encoding="utf-8")
        return
    lines = ["# Self-calibration on simulated dives (benchmarks/calibration.py)", "",
             ("Paper hardware, 2 mG noise; impairments per coil/axis with random signs. Handshake "
             "at the true position (2 mm std) and attitude (2 deg std), 4 s into the first hold, velocity prior 0.02 m/s (hovering). RMSE over all valid "
             "keyframes of the batch smoother (nominal config) and of the calibration graph (windows from `emfusion calibrate`'s front end: the carrier phase without the tracker's start step). Zero-velocity priors "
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
    lines += [""] + mc_lines(a.mc, cfg)
    lines += [""] + online_lines(a.mc) + [""] + frequency_lines()
    Path(a.out).write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
