"""Errors of position estimates against simulated truth: RMSE and friends, per segment.

Estimates are compared with the truth's magnetometer position r_D interpolated at the
estimate stamps (an estimate stamped t describes the state at t, docs/data-contract.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from emfusion.io.estimates import PoseEstimates
from emfusion.simulation.truth import Truth


@dataclass(frozen=True)
class ErrorStats:
    n: int
    rmse_m: float
    median_m: float
    p95_m: float
    max_m: float

    def as_dict(self) -> dict:
        return asdict(self)


def error_stats(err: np.ndarray) -> ErrorStats:
    """Statistics of error vectors (N, 3) [m] (or norms (N,))."""
    e = np.asarray(err, dtype=float)
    d = np.linalg.norm(e, axis=1) if e.ndim == 2 else np.abs(e)
    if len(d) == 0:
        nan = float("nan")
        return ErrorStats(0, nan, nan, nan, nan)
    return ErrorStats(len(d), float(np.sqrt(np.mean(d**2))), float(np.median(d)),
                      float(np.percentile(d, 95)), float(np.max(d)))


def position_errors(est: PoseEstimates, truth: Truth) -> np.ndarray:
    """Estimated minus true r_D (N, 3) [m] at the valid estimates' stamps (inside the truth)."""
    m = est.valid & (est.t_ns >= truth.t_ns[0]) & (est.t_ns <= truth.t_ns[-1])
    return est.position[m] - truth.interp_r(est.t_ns[m])


def truth_index(truth: Truth, t_ns: np.ndarray) -> np.ndarray:
    """Index of the truth sample nearest at or after each stamp."""
    return np.clip(np.searchsorted(truth.t_ns, t_ns), 0, len(truth.t_ns) - 1)


def segment_errors(est: PoseEstimates, truth: Truth, settle_s: float = 0.0,
                   ) -> dict[int, np.ndarray]:
    """Errors grouped by the truth's dwell segments (static / range scenarios).

    Only estimates more than ``settle_s`` after the segment's start are kept (the filters
    settle after each hop). Returns {segment id: errors (n, 3)}.
    """
    m = est.valid & (est.t_ns >= truth.t_ns[0]) & (est.t_ns <= truth.t_ns[-1])
    t = est.t_ns[m]
    seg = truth.segment[truth_index(truth, t)]
    err = est.position[m] - truth.interp_r(t)
    out = {}
    for s in np.unique(seg[seg >= 0]):
        sel = seg == s
        t_start = truth.t_ns[truth.segment == s][0]
        sel &= t >= t_start + int(settle_s * 1e9)
        out[int(s)] = err[sel]
    return out


def phase_errors(est: PoseEstimates, truth: Truth) -> dict[str, np.ndarray]:
    """Errors (n, 3) [m] grouped by the truth's manoeuvre phase (names from PHASES), in
    PHASES order; phases without estimates are left out. The phase of an estimate is the
    truth's at the nearest truth sample at or after its stamp."""
    from emfusion.simulation.truth import PHASES

    m = est.valid & (est.t_ns >= truth.t_ns[0]) & (est.t_ns <= truth.t_ns[-1])
    t = est.t_ns[m]
    ph = np.asarray(truth.phase)[truth_index(truth, t)]
    err = est.position[m] - truth.interp_r(t)
    return {name: err[ph == k] for k, name in enumerate(PHASES) if np.any(ph == k)}


def phase_stats(est: PoseEstimates, truth: Truth) -> dict[str, ErrorStats]:
    """{"all": stats over every valid estimate inside the truth, phase name: stats, ...}."""
    out = {"all": error_stats(position_errors(est, truth))}
    out.update({k: error_stats(e) for k, e in phase_errors(est, truth).items()})
    return out


RANGE_BINS_M = ((0.0, 0.3), (0.3, 0.6), (0.6, 1.0), (1.0, 1.5))
"""Range bins [m] of the range-resolved tables: lo <= |r_true| < hi."""


def _binned(est: PoseEstimates, truth: Truth, bins, exclude_phases: tuple[str, ...]):
    """(error (N, 3) [m], position covariance (N, 3, 3), bin index (N,), -1 outside) at the
    valid estimates inside the truth, leaving out the phases named in ``exclude_phases``."""
    from emfusion.simulation.truth import PHASES

    m = est.valid & (est.t_ns >= truth.t_ns[0]) & (est.t_ns <= truth.t_ns[-1])
    if exclude_phases:
        ph = np.asarray(truth.phase)[truth_index(truth, est.t_ns)]
        m &= ~np.isin(ph, [PHASES.index(p) for p in exclude_phases])
    r = truth.interp_r(est.t_ns[m])
    rng = np.linalg.norm(r, axis=1)
    idx = np.full(len(rng), -1)
    for k, (lo, hi) in enumerate(bins):
        idx[(rng >= lo) & (rng < hi)] = k
    return est.position[m] - r, est.cov[m, :3, :3], idx


def range_bin_stats(est: PoseEstimates, truth: Truth, bins=RANGE_BINS_M,
                    exclude_phases: tuple[str, ...] = ()) -> dict[tuple[float, float], ErrorStats]:
    """Error statistics per range bin (range = |r_true| at the estimate's stamp):
    {(lo, hi): stats}."""
    err, _, idx = _binned(est, truth, bins, exclude_phases)
    return {b: error_stats(err[idx == k]) for k, b in enumerate(bins)}


def range_bin_nees(est: PoseEstimates, truth: Truth, bins=RANGE_BINS_M,
                   exclude_phases: tuple[str, ...] = ()) -> dict[tuple[float, float], float]:
    """Mean position NEES e^T P^-1 e (3 for a consistent estimator) per range bin; nan where
    a bin is empty or the reported covariances are not positive definite."""
    err, cov, idx = _binned(est, truth, bins, exclude_phases)
    out = {}
    for k, b in enumerate(bins):
        sel = idx == k
        try:
            e = np.linalg.solve(cov[sel], err[sel][:, :, None])[:, :, 0] if sel.any() else None
        except np.linalg.LinAlgError:
            e = None
        out[b] = float(np.mean(np.sum(err[sel] * e, axis=1))) if e is not None else float("nan")
    return out


def interp_positions(ref: PoseEstimates, t_ns: np.ndarray) -> np.ndarray:
    """(N, 3) [m]: the valid positions of ``ref`` linearly interpolated at t_ns (N,) [ns]."""
    m = ref.valid
    tr = (ref.t_ns[m] - ref.t_ns[0]).astype(float)
    tq = (t_ns - ref.t_ns[0]).astype(float)
    return np.column_stack([np.interp(tq, tr, ref.position[m, k]) for k in range(3)])
