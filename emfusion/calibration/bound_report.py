"""Reading the error-state bounds of :mod:`emfusion.calibration.errorstate` along a path:
the std of r per step, the RMS bound per segment and per range bin, and the spread of one
dive's RMSE for an estimator that attains the causal bound. r is the magnetometer position
in the dock frame D [m]; ``res`` is :func:`~emfusion.calibration.errorstate.run`'s result.
"""

from __future__ import annotations

import math

import numpy as np

from emfusion.calibration.errorstate import SEGMENTS, Sensors, TruthPath, rel_maps


def rmse_spread(path: TruthPath, res: dict, s: Sensors, mask: np.ndarray, stride: int = 5,
                q: tuple[float, ...] = (0.05, 0.5, 0.95)) -> tuple[float, tuple[float, ...], tuple]:
    """Spread of ONE dive's causal RMSE of r over the steps ``mask`` (every ``stride``-th) for an
    estimator attaining the bound: the filter errors are Gaussian with cross-covariances
    Cov(e_j, e_k) = A_j .. A_{k+1} P_k; the time-mean squared error is a quadratic form, mean
    m = tr(S) / K and variance 2 |S|_F^2 / K^2 (S: their (3K, 3K) covariance), matched to a
    scaled chi-square (the quantiles are that approximation; m and the variance are exact).
    Returns (sqrt(m) [m], RMSE quantiles q [m], (m, variance) of the mean squared error)."""
    from scipy.stats import chi2

    idx = np.flatnonzero(mask)[::stride]
    K = len(idx)
    Ar = [rel_maps(s, path.p[k])[0] for k in idx]
    X = np.zeros((res["Pf"].shape[-1], 3 * K))  # columns: Cov(e_j, r-error at step idx[c])
    S = np.zeros((3 * K, 3 * K))
    c = 0
    for j in range(idx[0], idx[-1] + 1):
        X[:, :3 * c] = res["A"][j] @ X[:, :3 * c]
        if c < K and j == idx[c]:
            X[:, 3 * c:3 * c + 3] = res["Pf"][j] @ Ar[c].T
            S[3 * c:3 * c + 3, :3 * c + 3] = Ar[c] @ X[:, :3 * c + 3]
            c += 1
    S = np.tril(S) + np.tril(S, -1).T
    m, v = np.trace(S) / K, 2.0 * np.sum(S * S) / K**2
    nu, scale = 2.0 * m * m / v, v / (2.0 * m)
    return math.sqrt(m), tuple(math.sqrt(scale * chi2.ppf(p, nu)) for p in q), (m, v)


def pos_std(path: TruthPath, cov: np.ndarray, s: Sensors) -> np.ndarray:
    """std (N, 3) of r in D per axis [m] from state covariances (N, n, n) along the path."""
    out = np.empty((len(cov), 3))
    for k in range(len(cov)):
        Ar = rel_maps(s, path.p[k])[0]
        out[k] = np.sqrt(np.diag(Ar @ cov[k] @ Ar.T))
    return out


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def summary(path: TruthPath, res: dict, s: Sensors, key: str = "Pf") -> dict:
    """RMS of sqrt(trace P_r) [m] within 1.5 m, per segment, and per axis at 1.3-1.5 m."""
    sd = pos_std(path, res[key], s)
    tr = np.linalg.norm(sd, axis=1)
    rng = np.linalg.norm(path.p, axis=1)
    m = rng < 1.5
    out = {"within 1.5 m": rms(tr[m])}
    for name, a, b in SEGMENTS:
        sel = m & (path.t >= a) & (path.t < b)
        out[name] = rms(tr[sel])
    band = m & (rng > 1.3) & (path.t >= 10.0)
    out["axes 1.3-1.5 m (moving)"] = [rms(sd[band, i]) for i in range(3)]
    return out


def range_bin_bounds(path: TruthPath, res: dict, s: Sensors, bins, mask: np.ndarray | None = None,
                     ) -> dict[tuple[float, float], tuple[float, float]]:
    """{(lo, hi): (causal, smoothing)}: RMS over the path's steps with lo <= |r| < hi (and
    ``mask``) of sqrt(trace P_r) [m] from the filter and the RTS covariances (nan if empty)."""
    rng = np.linalg.norm(path.p, axis=1)
    m = np.ones(len(rng), bool) if mask is None else np.asarray(mask, bool)
    sf = np.linalg.norm(pos_std(path, res["Pf"], s), axis=1)
    ss = np.linalg.norm(pos_std(path, res["Ps"], s), axis=1) if res["Ps"] is not None else sf * np.nan
    out = {}
    for lo, hi in bins:
        sel = m & (rng >= lo) & (rng < hi)
        out[(lo, hi)] = (rms(sf[sel]), rms(ss[sel]))
    return out
