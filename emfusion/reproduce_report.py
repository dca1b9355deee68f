"""Report of :func:`emfusion.reproduce.run_reproduction`: the CSV, and the Markdown table with
analysis; :func:`reproduce` runs and writes it.

The analysis paragraphs are generated from the run's numbers (so the quick run's report is
consistent with itself), plus sensitivity figures computed here: the noise-free LM error of
every sign pattern of the 10 % moment error and of the 5 deg misalignment on the static
grid (level vehicle facing the grid centre), and the grid scale at which the noise bound
equals the paper's static RMSE (bound ~ r^4).
"""

from __future__ import annotations

import csv
import itertools
from pathlib import Path

import numpy as np

from emfusion.reproduce import CASES, RANGE_LIMITS, ROWS, ReproductionResult, run_reproduction


def _cm(x: float | None, nd: int = 2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100.0 * x:.{nd}f}"


def write_csv(result: ReproductionResult, path: Path) -> Path:
    """One line per (case, row) and per (range point, row); lengths in metres."""
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["case", "estimator", "distance_m", "rmse_m", "mean_m", "median_m", "max_m",
                    "systematic_m", "bound_m", "reported_m", "n", "paper_rmse_m", "ratio"])
        for r in result.rows:
            paper = r.paper_rmse_m is not None
            w.writerow([r.case, r.estimator, "", f"{r.rmse_m:.6g}", "", f"{r.median_m:.6g}",
                        f"{r.max_m:.6g}", f"{r.systematic_m:.6g}", f"{r.bound_m:.6g}",
                        f"{r.reported_m:.6g}", r.n, r.paper_rmse_m if paper else "",
                        f"{r.ratio:.4g}" if paper else ""])
        for r in result.range_rows:
            w.writerow(["range_point", r.estimator, f"{r.distance_m:.3f}", f"{r.rmse_m:.6g}",
                        f"{r.mean_m:.6g}", "", "", f"{r.systematic_m:.6g}", f"{r.bound_m:.6g}",
                        f"{r.reported_m:.6g}", r.n, "", ""])
    return path


def range_check(result: ReproductionResult, estimator: str = "printed") -> list[tuple[float, float, bool]]:
    """(range limit m, worst per-point RMSE m up to it, passes) for the paper's claims."""
    out = []
    for lim_r, lim_e in RANGE_LIMITS:
        e = [r.rmse_m for r in result.range_rows
             if r.estimator == estimator and r.distance_m <= lim_r + 1e-6]
        worst = max(e) if e else float("nan")
        out.append((lim_r, worst, bool(e) and worst < lim_e))
    return out


def sensitivity(cfg=None) -> dict:
    """Noise-free static-grid RMSE [m] per sign pattern of the impairments, and the grid
    scale whose noise bound is the paper's 3.1 mm."""
    from emfusion.config import load_config
    from emfusion.geometry import rpy_to_matrix
    from emfusion.reproduce import MISALIGNMENT_DEG, MOMENT_ERROR, noise_bounds, systematic_errors
    from emfusion.simulation.trajectory import STATIC_CENTRE

    cfg = cfg or load_config()
    c = np.asarray(STATIC_CENTRE)
    pts = np.array([c + [0.1 * (ix - 1.5), 0.1 * (iy - 1.5), 0.0] for ix in range(4) for iy in range(4)])
    R = np.repeat(rpy_to_matrix(0.0, 0.0, np.arctan2(-c[1], -c[0]))[None], len(pts), axis=0)

    def rms(scale, rpy):
        e = systematic_errors(cfg, pts, R, {"moment_scale": list(scale),
                                            "R_BM": rpy_to_matrix(*np.radians(rpy)).tolist()})
        return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))

    signs = list(itertools.product((-1.0, 1.0), repeat=3))
    m = abs(MOMENT_ERROR[0])
    a = abs(MISALIGNMENT_DEG[0])
    moment = {s: rms(1.0 + m * np.array(s), (0, 0, 0)) for s in signs}
    mis = {s: rms(np.ones(3), a * np.array(s)) for s in signs}
    b = noise_bounds(cfg, pts)
    bound = float(np.sqrt(np.mean(b**2)))
    scale = (0.0031 / bound) ** 0.25
    return {"moment": moment, "misalignment": mis, "bound_m": bound, "scale_for_paper": scale,
            "median_range_m": float(np.median(np.linalg.norm(pts, axis=1)))}


def write_markdown(result: ReproductionResult, path: Path) -> Path:
    """The results table (ours beside the paper's), the range test, geometry and analysis."""
    g = result.geometry
    head = "Reproduction of the paper's simulation table with the LM baseline"
    lines = [f"# {head}{' (quick run: shortened dives)' if result.quick else ''}", "",
             (f"Seed {result.seed}; run time {result.seconds:.0f} s with {result.jobs} process(es). "
              "RMSE of the position error norm |r_est - r_true| in cm."), "",
             ("| case | paper | printed | lag-comp. | printed / paper | median printed | "
              "systematic | noise bound | reported |"), "|---|---|---|---|---|---|---|---|---|"]
    for case in CASES:
        rows = {r.estimator: r for r in result.rows if r.case == case.name}
        if not rows:
            continue
        p, c = rows["printed"], rows["lagcomp"]
        ratio = "-" if p.paper_rmse_m is None else f"{p.ratio:.2f}"
        if p.paper_rmse_m is not None and abs(p.ratio - 1.0) > 0.3:
            ratio += " **>30 %**"
        lines.append(f"| {case.title} | {_cm(case.paper_rmse_m)} | {_cm(p.rmse_m)} | {_cm(c.rmse_m)} | "
                     f"{ratio} | {_cm(p.median_m)} | {_cm(p.systematic_m)} | {_cm(p.bound_m)} | "
                     f"{_cm(p.reported_m)} |")
    lines += ["", "Range test, per point (the 600 solutions after settling), cm:", "",
              ("| range [m] | mean printed | RMSE printed | RMSE lag-comp. | systematic | "
               "noise bound |"), "|---|---|---|---|---|---|"]
    lag = {round(r.distance_m, 3): r for r in result.range_rows if r.estimator == "lagcomp"}
    for r in sorted((r for r in result.range_rows if r.estimator == "printed"),
                    key=lambda r: r.distance_m):
        c = lag.get(round(r.distance_m, 3))
        lines.append(f"| {r.distance_m:.2f} | {_cm(r.mean_m)} | {_cm(r.rmse_m)} | "
                     f"{_cm(c.rmse_m if c else None)} | {_cm(r.systematic_m)} | {_cm(r.bound_m)} |")
    lines.append("")
    for name in ROWS:
        checks = ", ".join(f"up to {lr:.1f} m worst {_cm(w)} cm ({'pass' if ok else 'FAIL'})"
                           for lr, w, ok in range_check(result, name))
        lines.append(f"- paper's claim (< 4 cm to 0.9 m, < 10 cm to 1.5 m), {name}: {checks}")
    lines += ["", (f"Geometry (the paper gives none; ours, from `emfusion/simulation/trajectory.py`): "
                   f"static 4 x 4 grid at 10 cm spacing in the plane z = {g['static_centre_m'][2]} m, "
                   f"centre {g['static_centre_m']} m, ranges {g['static_range_m'][0]:.2f}-"
                   f"{g['static_range_m'][2]:.2f} m (median {g['static_range_m'][1]:.2f} m); dynamic: "
                   f"straight line {g['dynamic_line_m'][0]} -> {g['dynamic_line_m'][1]} m at 0.1 m/s "
                   f"after a 5 s hold, ranges {g['dynamic_range_m'][0]:.2f}-"
                   f"{g['dynamic_range_m'][1]:.2f} m; range test: 1.5 m to 0.3 m in 0.1 m steps "
                   f"along azimuth/elevation {g['range_azimuth_elevation_deg']} deg."), ""]
    lines += _analysis(result, sensitivity())
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _analysis(res: ReproductionResult, sens: dict) -> list[str]:
    from emfusion.baseline.dive import lockin_delay_s
    from emfusion.config import load_config

    def row(case, est="printed"):
        return res.row(case, est)

    delay = lockin_delay_s(load_config())
    lag_m = 0.1 * (delay + 0.125)
    st, gy = row("static"), row("static_gyro")
    mom, mis = sens["moment"], sens["misalignment"]
    d, dl = row("dynamic"), row("dynamic", "lagcomp")
    return [
        "## Definitions", "",
        ("- *printed*: the baseline as the paper prints it, stamped at the lock-in output; "
         f"*lag-comp.*: the same solutions stamped {delay:.2f} s earlier (the lock-in low-pass "
         "group delay at DC)."),
        ("- Static RMSE: per dwell point the 600 solutions (3 s at 200 Hz) from 4.5 s after the "
         "dwell starts (the 0.4 Hz lock-in needs 2.7 s to settle to 5 %), pooled over the 16 "
         "points. Dynamic RMSE: all solutions stamped while the truth moves (> 1 mm/s). Range: "
         "the same 600-solution windows, per point."),
        ("- Handshake: manual, 4.5 s into the dive (first dwell / initial hold) at the true r and "
         "R_DB, as the paper's lab test was initialised from its first point; the lock-in runs "
         "from t = 0, so its filters and phase references have settled."),
        ("- Impairments (truth only; the estimator keeps the nominal config): moment error: every "
         "coil's true moment 10 % below the modelled one (one common error: the three coils share "
         "core, turns and winding model); misalignment: R_BM = rpy(+5, +5, +5) deg (\"5 deg in "
         "roll, pitch and yaw\"). The paper's cases use an IMU without gyro bias (the paper's "
         "simulation gave the orientation R_B directly); the extra row keeps the VN-100 bias."),
        ("- *systematic*: LM error on the noise-free impaired field at the true positions; "
         "*noise bound*: RMS of one LM solution's position std sqrt(tr (J^T J)^-1) with the "
         "theoretical lock-in output noise (white 2 mG + quantisation through the 0.4 Hz "
         "4th-order low-pass): a Cramer-Rao-like bound; *reported*: the same from the "
         "covariance the baseline outputs."), "",
        "## Analysis (differences over 30 % and what explains them)", "",
        (f"- **Static** ({_cm(st.rmse_m)} cm vs 0.31 cm, ratio {st.ratio:.2f}). Our RMSE equals "
         f"the noise bound ({_cm(st.bound_m)} cm) of our grid: no bias, the noise is what the "
         "lock-in passes. The paper does not give the grid's range and the noise grows as r^4 "
         f"(field ~ r^-3): scaling our grid by {sens['scale_for_paper']:.2f} (median range "
         f"{sens['median_range_m'] * sens['scale_for_paper']:.2f} m instead of "
         f"{sens['median_range_m']:.2f} m) gives 0.31 cm. A per-axis RMSE reading "
         f"(norm / sqrt 3 = {_cm(st.rmse_m / np.sqrt(3))} cm) would also land near the paper. "
         "We keep the grid (its far corner at 0.83 m is inside the docking envelope) and report "
         "the difference as a reading of the paper, not a defect."),
        (f"- **Moment error** ({_cm(row('static_moment').rmse_m)} cm vs 2.52 cm): the error is "
         f"the model error (systematic {_cm(row('static_moment').systematic_m)} cm). It depends "
         "on the sign pattern the paper does not state: noise-free over our grid, all -10 % "
         f"gives {_cm(mom[(-1.0, -1.0, -1.0)])} cm, all +10 % {_cm(mom[(1.0, 1.0, 1.0)])} cm, "
         f"any of the 8 sign patterns {_cm(min(mom.values()))}-{_cm(max(mom.values()))} cm."),
        (f"- **Misalignment** ({_cm(row('static_misalign').rmse_m)} cm vs 5.2 cm, ratio "
         f"{row('static_misalign').ratio:.2f}): again the model error; over the 8 sign patterns "
         f"of 5 deg per axis {_cm(min(mis.values()))}-{_cm(max(mis.values()))} cm. The LM's "
         "dock-yaw unknown absorbs the part of the rotation about the vertical."),
        (f"- **Dynamic** (printed {_cm(d.rmse_m, 1)} cm vs 13 cm): the printed row is dominated "
         f"by lag, {delay:.2f} s lock-in group delay + 0.125 s (half the 50-solution average) at "
         f"0.1 m/s = {_cm(lag_m, 1)} cm (our median {_cm(d.median_m, 1)} cm); the paper's 13-15 cm "
         "is this lag, which is why moment and misalignment errors barely change it. "
         f"Lag-compensated: median {_cm(dl.median_m, 1)} cm, but RMSE {_cm(dl.rmse_m, 1)} cm: "
         "the path crosses the plane x_D = 0 (t ~ 13.5 s), where four off-axis components "
         "(coil 1 y, z; coils 2 and 3 x) change sign. The paper's sign logic confirms a flip only "
         "after the phase has sat at 180 deg for 100 samples, so for ~0.9 s the LM solves with "
         "stale signs and lands on the mirror image (x -> -x); once the signs are right the "
         "correct solution is ~0.19 m from the last accepted one and the outlier gate "
         "(v_max dt + 4 sigma_d, v_max = 0.15 m/s) rejects it; the gap grows at 0.1 m/s and the "
         "allowance at 0.15 m/s, so it takes ~4 s to re-accept, longer than the rest of the "
         "path: the last ~1.5 s of both rows are 20-29 cm off (the max column). A filter "
         "setting of the paper's algorithm, not a bug of ours. The lag-compensated row has no "
         "counterpart in the paper (differences > 30 % there are by design)."),
        (f"- **Gyro bias (extra row)**: {_cm(gy.rmse_m)} cm vs {_cm(st.rmse_m)} cm with a known "
         "attitude. The baseline rotates into the handshake frame with gyro integration only; "
         "the VN-100 bias (1e-4 rad/s, random walk 1e-5) accumulates up to ~1-2 deg of roll/pitch "
         "over the 3 min grid (seed-dependent), i.e. up to ~1 cm at 0.65 m on the last points. The paper's "
         "navigation filter (gravity-aided roll/pitch) would not drift so."),
        ("- **Range test**: the error follows the noise bound (~ r^4) point by point. The "
         "paper's < 4 cm to 0.9 m holds; < 10 cm to 1.5 m is at the edge (bound "
         f"{_cm(max((r.bound_m for r in res.range_rows), default=float('nan')))} cm at the far "
         "end with the simulation's 2 mG noise). The paper's range test was a pool experiment "
         "with a VN-300 (140 uG/sqrt(Hz), i.e. 1.4 mG over the 100 Hz band), whose lower "
         "noise scales the bound by 0.7 and meets the claim."),
        (f"- **Reported covariance** ({_cm(st.reported_m)} cm against the bound "
         f"{_cm(st.bound_m)} cm): the paper sign tracker's quadrature noise estimate is low "
         "(its reference phase follows the signal faster than the lock-in noise decorrelates: "
         "6.3 nT against 18.5 nT), so its variance is floored at the theoretical lock-in noise; "
         "the reported covariance then matches the bound and the 4-sigma gate is 4 sigma."),
    ]


def reproduce(cfg=None, out_dir: str | Path = "reproduction", quick: bool = False,
              seed: int = 0, progress: bool = True, jobs: int = 1) -> ReproductionResult:
    """Run every case (:func:`~emfusion.reproduce.run_reproduction`), write the table, CSV
    and plots to out_dir."""
    import logging

    from emfusion import plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = run_reproduction(cfg, quick, seed, progress, jobs)
    runs = result.runs
    result.files = [write_csv(result, out / "reproduction.csv"),
                    plots.static_figure(runs, out / "static.png"),
                    plots.dynamic_figure(runs, out / "dynamic.png"),
                    plots.range_figure(result.range_rows, RANGE_LIMITS, out / "range.png")]
    result.files.insert(0, write_markdown(result, out / "reproduction.md"))
    logging.getLogger(__name__).info("reproduction: %d rows in %.1f s -> %s", len(result.rows),
                                     result.seconds, out)
    return result
