"""Run every estimator on one dive and compare them: ``compare_dive(dive, cfg, hs, truth)``.

Estimators (labels): ``baseline`` (the paper's Algorithm 2 as printed, stamped at the
lock-in output), ``baseline_lagcomp`` (the same solutions shifted back by the lock-in
group delay), ``baseline_tracked`` (the same LM on lock-in outputs signed by the smoothers'
carrier-phase tracker, lag-compensated), ``filter`` (the conventional error-state EKF peer), ``online`` (the iSAM2
fixed-lag smoother in arrival order) and ``batch`` (the whole-dive smoother). The front
end runs once: the windowed measurements feed the filter and both smoothers, the lock-in
chain feeds the baseline (and the lock-in plot).

With truth: errors of r (magnetometer position in D, m) at each estimator's valid stamps
against the interpolated truth (:mod:`emfusion.evaluation`), per manoeuvre phase. Without
truth: each estimator against the reference (``batch``, else ``online``, ``filter``) and its reported position
std. :func:`write_outputs` writes estimates.mcap (+ ``/emfusion/truth/pose``), one TUM
file per estimator and truth.tum (evo-ready), PNG plots and report.md / report.html.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emfusion.config import Config
from emfusion.dive import Dive
from emfusion.errors import EstimationError
from emfusion.evaluation import (
    ErrorStats,
    error_stats,
    interp_positions,
    phase_stats,
    range_bin_stats,
)
from emfusion.io.estimates import PoseEstimates

log = logging.getLogger(__name__)

ESTIMATORS = ("baseline", "baseline_lagcomp", "baseline_tracked", "filter", "online", "batch")


@dataclass
class LockInTrace:
    """The baseline front end's signed lock-in outputs (frame H) and detected sign flips."""

    t_s: np.ndarray  # (N,) dive-relative s
    signed: np.ndarray  # (N, n_coils, 3) T
    valid: np.ndarray  # (N, n_coils)
    flips: list[list[np.ndarray]]  # [coil][component] -> flip times, s

    @property
    def amplitude(self) -> np.ndarray:
        return np.linalg.norm(self.signed, axis=2)

    def flip_counts(self) -> list[int]:
        return [int(sum(len(f) for f in coil)) for coil in self.flips]


@dataclass
class CompareResult:
    estimates: dict[str, PoseEstimates]
    stats: dict[str, dict[str, ErrorStats]]  # label -> "all"/phase -> stats (with truth)
    mutual: dict[str, ErrorStats]  # label -> stats of the difference to ``reference``
    reference: str | None
    sigma_m: dict[str, float]  # label -> RMS of the reported position std sqrt(trace)
    heave_rmse_m: dict[str, float]
    timings_s: dict[str, float]
    dive_s: float
    source: str
    handshake: dict = field(default_factory=dict)
    lockin: LockInTrace | None = None
    truth: object | None = None
    files: list[Path] = field(default_factory=list)
    input_notes: list[str] = field(default_factory=list)  # what the reader found (stamps, skips)
    input_stamps: dict = field(default_factory=dict)  # kind -> StampReport.as_dict()
    range_bins: dict = field(default_factory=dict)  # label -> {(lo, hi) m: stats}, after the hold
    range_bounds: dict = field(default_factory=dict)  # (lo, hi) -> (causal, smoothing) bound, m
    range_bounds_priors: dict = field(default_factory=dict)  # the same, hardware within priors


def online_estimates(dive, cfg, hs, fm, params, use_images: bool) -> PoseEstimates:
    """The online smoother's estimates of ``dive`` replayed with the windows ``fm``."""
    from emfusion.smoother.batch import replay
    from emfusion.smoother.online import OnlineSmoother

    grid = (int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns)))) if len(fm) > 1 else None
    sm = OnlineSmoother(cfg, hs, params, measurement_grid=grid, camera_info=dive.camera_info)
    replay(sm, dive, fm, use_images=use_images)
    return sm.estimates("online")


def with_data(fm):
    """Drop windows without data (no valid coil and a zero covariance, e.g. the partial
    window after the last sample): they carry no information, and the smoothers' factor
    builder rejects a zero covariance."""
    tr = np.trace(fm.cov, axis1=2, axis2=3)
    keep = fm.valid.any(axis=1) | np.all(tr > 0, axis=1)
    return fm if keep.all() else fm.select(np.flatnonzero(keep))


def run_estimators(dive: Dive, cfg: Config, hs, estimators=ESTIMATORS, params=None,
                   iterations: int = 10, use_images: bool = False, progress: bool = False,
                   ) -> tuple[dict[str, PoseEstimates], dict[str, float], object]:
    """Run the chosen estimators with a shared front end.

    Returns (label -> estimates, stage -> CPU seconds, baseline FieldMeasurements or None).
    """
    from emfusion.frontend.pipeline import baseline_measurements, smoother_measurements
    from emfusion.smoother.params import SmootherParams

    unknown = [e for e in estimators if e not in ESTIMATORS]
    if unknown:
        raise EstimationError(f"unknown estimator(s) {unknown}; use {', '.join(ESTIMATORS)}")
    params = params or SmootherParams()
    want = set(estimators)
    steps = []
    if want & {"baseline", "baseline_lagcomp"}:
        steps += ["frontend_lockin", "baseline"]
    if "baseline_tracked" in want:
        steps.append("baseline_tracked")
    if want & {"filter", "online", "batch"}:
        steps.append("frontend_windowed")
    steps += [e for e in ("filter", "online", "batch") if e in want]
    out: dict[str, PoseEstimates] = {}
    cpu: dict[str, float] = {}
    bm = fm = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(steps), desc="compare", unit="stage")
    for step in steps:
        if bar is not None:
            bar.set_postfix_str(step)
        c = time.process_time()
        if step == "frontend_lockin":
            bm = baseline_measurements(dive, cfg, hs)
        elif step == "baseline":
            from emfusion.baseline.dive import run_baseline_dive

            printed, lagcomp, _ = run_baseline_dive(dive, cfg, hs, measurements=bm)
            out.update({k: v for k, v in (("baseline", printed), ("baseline_lagcomp", lagcomp))
                        if k in want})
        elif step == "baseline_tracked":
            from emfusion.baseline.dive import run_tracked_baseline

            out["baseline_tracked"] = run_tracked_baseline(dive, cfg, hs)[0]
        elif step == "frontend_windowed":
            fm = with_data(smoother_measurements(dive, cfg, hs))
        elif step == "filter":
            from emfusion.filter.dive import run_filter

            out["filter"] = run_filter(dive, cfg, hs, measurements=fm)
        elif step == "online":
            out["online"] = online_estimates(dive, cfg, hs, fm, params, use_images)
        elif step == "batch":
            from emfusion.smoother.batch import smooth

            out["batch"] = smooth(dive, cfg, hs, fm, params, max_iter=iterations,
                                  use_images=use_images).estimates("batch")
        cpu[step] = time.process_time() - c
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return {k: out[k] for k in ESTIMATORS if k in out}, cpu, bm


def lockin_trace(bm, t0_ns: int) -> LockInTrace:
    """Signed outputs and sign flips (a component's sign changing between consecutive valid
    samples with both above 3 sigma) of the baseline's FieldMeasurements."""
    t_s = (bm.t_ns - t0_ns) * 1e-9
    b, sig = bm.b, bm.sigma
    flips = []
    for i in range(b.shape[1]):
        ok = np.flatnonzero(bm.valid[:, i])
        coil = []
        for j in range(3):
            v, s = b[ok, i, j], sig[ok, i, j]
            strong = np.abs(v) > 3.0 * s
            k = np.flatnonzero(strong)
            change = np.flatnonzero(np.sign(v[k][1:]) != np.sign(v[k][:-1])) + 1
            coil.append(t_s[ok[k[change]]])
        flips.append(coil)
    return LockInTrace(t_s, b, bm.valid, flips)


def mutual_stats(estimates: dict[str, PoseEstimates], reference: str) -> dict[str, ErrorStats]:
    """Stats of each estimator's position minus the reference's (interpolated), inside the
    reference's valid span."""
    ref = estimates[reference]
    rt = ref.t_ns[ref.valid]
    out = {}
    for k, e in estimates.items():
        if k == reference or len(rt) < 2:
            continue
        m = e.valid & (e.t_ns >= rt[0]) & (e.t_ns <= rt[-1])
        out[k] = error_stats(e.position[m] - interp_positions(ref, e.t_ns[m]))
    return out


def reported_sigma(e: PoseEstimates) -> float:
    """RMS over valid estimates of sqrt(trace) of the reported position covariance [m]."""
    c = e.cov[e.valid, :3, :3]
    tr = np.trace(c, axis1=1, axis2=2)
    tr = tr[np.isfinite(tr)]
    return float(np.sqrt(np.mean(tr))) if len(tr) else float("nan")


def heave_rmse(e: PoseEstimates, truth) -> float:
    """RMSE [m] of the dock heave estimate z_WD against the truth's dock z, both in the
    estimator's W: the dock frame at the handshake, the estimates' first stamp (the truth's
    W is the dock at dive start; the dock heaves in between, up to 8 cm/s in the docking sea)."""
    if e.dock_z is None or truth is None:
        return float("nan")
    m = e.valid & np.isfinite(e.dock_z) & (e.t_ns >= truth.t_ns[0]) & (e.t_ns <= truth.t_ns[-1])
    if not m.any():
        return float("nan")
    from emfusion.geometry import quat_to_matrix

    tt = (truth.t_ns - truth.t_ns[0]).astype(float)
    te = (e.t_ns[m] - truth.t_ns[0]).astype(float)
    t_ref = float(max(int(e.t_ns[0]) - int(truth.t_ns[0]), 0))
    p = np.column_stack([np.interp(te, tt, truth.p_WD[:, i]) for i in range(3)])
    p0 = np.array([np.interp(t_ref, tt, truth.p_WD[:, i]) for i in range(3)])
    R0 = quat_to_matrix(truth.q_WD[int(np.argmin(np.abs(tt - t_ref)))])
    zt = ((p - p0) @ R0)[:, 2]  # R0^T (p - p0), z
    return float(np.sqrt(np.mean((e.dock_z[m] - zt) ** 2)))


def cfg_hardware_uncertain(cfg: Config) -> bool:
    """Whether the config gives the beacon hardware a calibration prior (a coil's
    ``moment_sigma`` or a ``misalignment_sigma_deg`` axis > 0)."""
    return (any(c.moment_sigma > 0 for c in cfg.beacon.coils)
            or any(x > 0 for x in cfg.magnetometer.misalignment_sigma_deg))


def compare_dive(dive: Dive, cfg: Config, hs, truth=None, estimators=ESTIMATORS, params=None,
                 iterations: int = 10, use_images: bool = False,
                 progress: bool = False) -> CompareResult:
    """Run and evaluate the estimators on ``dive`` (``truth``: a Truth or None). With a truth,
    the range bins' bounds (:func:`emfusion.calibration.dive_bound.dive_bounds`) with the
    config's hardware known and, when the config has calibration priors, within them (about
    0.6 s CPU more on a 40 s dive)."""
    wall = time.perf_counter()
    est, cpu, bm = run_estimators(dive, cfg, hs, estimators, params, iterations, use_images,
                                  progress)
    stats = {k: phase_stats(e, truth) for k, e in est.items()} if truth is not None else {}
    bins, bounds, bounds_p = {}, {}, {}
    if truth is not None:  # range-resolved errors beside the Cramér-Rao bounds of each bin
        from emfusion.calibration.dive_bound import dive_bounds

        bins = {k: range_bin_stats(e, truth, exclude_phases=("handshake",)) for k, e in est.items()}
        if cfg_hardware_uncertain(cfg):  # also with the hardware within its calibration priors
            bounds, bounds_p = dive_bounds(dive, truth, cfg, hardware="both")
        else:
            bounds = dive_bounds(dive, truth, cfg)
    reference = next((k for k in ("batch", "online", "filter") if k in est),
                     next(iter(est), None))
    mutual = mutual_stats(est, reference) if reference else {}
    span = (int(dive.imu.t_ns[-1]) - int(hs.t_ns)) * 1e-9 if len(dive.imu.t_ns) else 0.0
    cpu["total_wall"] = time.perf_counter() - wall
    return CompareResult(
        estimates=est, stats=stats, mutual=mutual, reference=reference,
        sigma_m={k: reported_sigma(e) for k, e in est.items()},
        heave_rmse_m={k: heave_rmse(e, truth) for k, e in est.items() if e.dock_z is not None},
        timings_s=cpu, dive_s=span, source=str(dive.source), handshake=hs.to_dict(dive.t0_ns),
        lockin=lockin_trace(bm, dive.t0_ns) if bm is not None and len(bm) else None,
        truth=truth, input_notes=input_notes(dive),
        input_stamps={k: r.as_dict() for k, r in dive.stamps.items()},
        range_bins=bins, range_bounds=bounds, range_bounds_priors=bounds_p)


def input_summary(dive: Dive) -> dict:
    """JSON-able reader findings: {"notes": input_notes, "stamps": kind -> StampReport dict}."""
    return reader_summary(str(dive.source), dive.stamps, dive.skipped)


def reader_summary(source: str, stamps: dict, skipped: list[str]) -> dict:
    """:func:`input_summary` from the reader's stamp reports and skipped-message lines."""
    return {"notes": reader_notes(source, stamps, skipped),
            "stamps": {k: r.as_dict() for k, r in stamps.items()}}


def input_notes(dive: Dive) -> list[str]:
    """The reader's findings on ``dive``: stamp anomalies and skipped messages (first 10)."""
    return reader_notes(str(dive.source), dive.stamps, dive.skipped)


def reader_notes(source: str, stamps: dict, skipped: list[str]) -> list[str]:
    notes = [m for r in stamps.values() for m in r.messages(source)]
    if skipped:
        notes.append(f"{len(skipped)} message(s) skipped: " + "; ".join(skipped[:10])
                     + (" ..." if len(skipped) > 10 else ""))
    return notes


def truth_estimates(truth) -> PoseEstimates:
    """The truth's relative pose (r_D, q_DB) and heave as an estimate set labelled ``truth``."""
    n = len(truth.t_ns)
    return PoseEstimates(truth.t_ns, truth.r_D, truth.q_DB, np.zeros((n, 6, 6)),
                         dock_z=truth.p_WD[:, 2], label="truth")


def write_outputs(result: CompareResult, out_dir: str | Path, t0_ns: int,
                  plots: bool = True) -> list[Path]:
    """estimates.mcap, <label>.tum, truth.tum, PNG plots, report.md, report.html, summary.json."""
    import json

    from emfusion.io.estimates import write_estimates
    from emfusion.io.tum import write_tum
    from emfusion.report import summary_dict, write_html, write_markdown

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    sets = list(result.estimates.values())
    if result.truth is not None:
        sets.append(truth_estimates(result.truth))
    files = [d / "estimates.mcap"]
    write_estimates(files[0], sets)
    for e in sets:
        ok = e.valid & np.all(np.isfinite(e.position), 1) & np.all(np.isfinite(e.quat_DB), 1)
        write_tum(d / f"{e.label}.tum", e.t_ns[ok], e.position[ok], e.quat_DB[ok])
        files.append(d / f"{e.label}.tum")
    if plots:
        from emfusion.plots import compare_figures

        files += compare_figures(result, d, t0_ns)
    result.files = files
    files.append(write_markdown(result, d / "report.md"))
    files.append(write_html(result, d / "report.html"))
    (d / "summary.json").write_text(json.dumps(summary_dict(result), indent=2) + "\n",
                                    encoding="utf-8")
    files.append(d / "summary.json")
    result.files = files
    log.info("compare: %d files -> %s", len(files), d)
    return files
