"""Sea-state fit: the dock's heave oscillators from a series of dock depths.

The dock model (:mod:`emfusion.factors.heave`) is a sum of K damped oscillators driven by
white noise. Their periods, dampings and stds are site- and day-specific; this module fits
them to a dock-depth series z(t) [m, in W] (e.g. the dock z of a first smoothing pass):

1. periods: K sinusoids plus a constant fitted by variable projection (for given
   frequencies the amplitudes, phases and mean are linear least squares; the K
   frequencies are refined by Nelder-Mead from periodogram peaks), K = 1..``max_components``;
2. stds from the fitted amplitudes (A / sqrt 2), the series' white noise from the fit's
   residual; then the dampings and one common scale of the stds (within 1/3..3) by maximum
   likelihood (Kalman filter of the oscillator sum plus an unknown constant), dampings
   within [``min_damping``, ``max_damping``] (a 60 s dive cannot tell a pure line from a
   slowly decaying one);
3. K by the BIC of step 2 (a component that does not pay for its 3 parameters is dropped);
   with a ``reference`` (the configured model), the fit is only accepted if its BIC beats
   the reference's (a broadband sea that a few lines do not describe keeps the configured
   model).

The fit is blind to the simulator: nothing but the series is used. Units: s, m.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from emfusion.errors import EstimationError
from emfusion.factors.heave import oscillator_transition

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SeaFit:
    """Fitted heave oscillators ((period_s, damping, std_m), ...) strongest first."""

    components: tuple[tuple[float, float, float], ...]
    noise_std_m: float  # white noise of the series about the model
    bic: dict  # K -> BIC of the maximum-likelihood fit
    n: int  # samples used
    reference_bic: float = math.nan  # BIC of the reference (configured) model, if given
    accepted: bool = True  # False: the reference explains the series as well (BIC)


def resample(t_s: np.ndarray, z: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """z on a uniform grid of ``dt_s`` over [t_0, t_end] by linear interpolation (finite samples)."""
    t_s, z = np.asarray(t_s, float), np.asarray(z, float)
    ok = np.isfinite(t_s) & np.isfinite(z)
    t_s, z = t_s[ok], z[ok]
    o = np.argsort(t_s, kind="stable")
    t_s, z = t_s[o], z[o]
    if len(t_s) < 2:
        raise EstimationError("sea fit: need at least 2 finite samples")
    g = np.arange(t_s[0], t_s[-1] + 1e-9, dt_s)
    return g, np.interp(g, t_s, z)


def _design(t: np.ndarray, f: np.ndarray) -> np.ndarray:
    a = 2 * np.pi * t[:, None] * f[None, :]
    return np.hstack([np.ones((len(t), 1)), np.cos(a), np.sin(a)])


def _sinusoid_rss(f: np.ndarray, t: np.ndarray, z: np.ndarray) -> float:
    A = _design(t, f)
    c, *_ = np.linalg.lstsq(A, z, rcond=None)
    r = z - A @ c
    return float(r @ r)


def fit_frequencies(t: np.ndarray, z: np.ndarray, K: int, f_lo: float, f_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies Hz (K,), amplitudes m (K,)) of the K-sinusoid least-squares fit, started
    greedily from periodogram peaks in [f_lo, f_hi] (zero-padded 8x)."""
    T = t[-1] - t[0]
    dt = float(np.median(np.diff(t)))
    nfft = 8 * int(2 ** math.ceil(math.log2(len(t))))
    fr = np.fft.rfftfreq(nfft, dt)
    band = (fr >= f_lo) & (fr <= f_hi)
    if not band.any():
        raise EstimationError(f"sea fit: no frequency in [{f_lo:.3f}, {f_hi:.3f}] Hz for this record")
    f = np.zeros(0)
    for _ in range(K):  # greedy: the largest periodogram peak of the current residual
        A = _design(t, f)
        c, *_ = np.linalg.lstsq(A, z, rcond=None)
        P = np.abs(np.fft.rfft((z - A @ c) * np.hanning(len(z)), nfft)) ** 2
        P[~band] = 0.0
        for fk in f:  # keep new starts a resolution away from the found ones
            P[np.abs(fr - fk) < 0.7 / T] = 0.0
        f = np.r_[f, fr[int(np.argmax(P))]]
    res = minimize(_sinusoid_rss, f, args=(t, z), method="Nelder-Mead",
                   options={"xatol": 1e-5, "fatol": 1e-12, "maxiter": 400 * K})
    f = np.clip(np.sort(np.abs(res.x)), f_lo, f_hi)
    A = _design(t, f)
    c, *_ = np.linalg.lstsq(A, z, rcond=None)
    amp = np.hypot(c[1:K + 1], c[K + 1:])
    return f, amp


def kalman_nll(z: np.ndarray, dt: float, osc: tuple, noise_std: float) -> float:
    """Negative log-likelihood of z (uniform dt) under m + sum of oscillators ((omega,
    damping, std), ...) + white noise; m has a diffuse prior about z's mean."""
    K = len(osc)
    n = 2 * K + 1
    F = np.eye(n)
    Q = np.zeros((n, n))
    P = np.zeros((n, n))
    for i, (w, zeta, s) in enumerate(osc):
        Phi, Qi = oscillator_transition(w, zeta, s, dt)
        F[2 * i:2 * i + 2, 2 * i:2 * i + 2] = Phi
        Q[2 * i:2 * i + 2, 2 * i:2 * i + 2] = Qi
        P[2 * i, 2 * i], P[2 * i + 1, 2 * i + 1] = s * s, (w * s) ** 2
    h = np.zeros(n)
    h[0:2 * K:2] = 1.0
    h[-1] = 1.0
    x = np.zeros(n)
    x[-1] = float(np.mean(z))
    P[-1, -1] = 1.0
    r = noise_std**2
    FT = F.T.copy()
    acc_log, acc_e = 0.0, 0.0
    for zk in z.tolist():
        Ph = P @ h
        S = float(h @ Ph) + r
        e = zk - float(h @ x)
        acc_log += math.log(S)
        acc_e += e * e / S
        g = Ph / S
        x = F @ (x + g * e)
        P = F @ (P - np.outer(g, Ph)) @ FT + Q
    return 0.5 * (acc_log + acc_e + len(z) * math.log(2 * math.pi))


def fit_sea(t_s: np.ndarray, z: np.ndarray, max_components: int = 3, dt_s: float = 0.5,
            period_range_s: tuple[float, float] = (2.5, 30.0), min_damping: float = 0.02,
            max_damping: float = 1.0, ml_dt_s: float = 1.0, ml_max_samples: int = 300,
            reference: tuple | None = None) -> SeaFit:
    """Fit the heave oscillators to dock depths z [m] at times t_s [s] (see module doc).

    ``reference``: the configured model's oscillators ((omega, damping, std), ...), not
    fitted to this series (no parameters in its BIC): if its BIC is not above the best
    fit's, the fit is returned with ``accepted=False`` (keep the configured model).

    Periods on a ``dt_s`` grid; the likelihood (step 2, a Python Kalman loop) on a
    ``ml_dt_s`` grid over the last ``ml_max_samples`` samples (cost: ~0.6 s)."""
    t, zz = resample(t_s, z, dt_s)
    zm = resample(t_s, z, ml_dt_s)[1][-ml_max_samples:]
    T = t[-1] - t[0]
    lo, hi = period_range_s
    if T < 2 * lo or len(t) < 20:
        raise EstimationError(f"sea fit: a {T:.0f} s record is too short (need >= {2 * lo:.0f} s)")
    f_lo, f_hi = max(1.0 / hi, 1.5 / T), min(1.0 / lo, 0.5 / dt_s)
    best, bic = None, {}
    lo3 = math.log(3.0)
    for K in range(1, max_components + 1):
        f, amp = fit_frequencies(t, zz, K, f_lo, f_hi)
        if K > 1 and np.min(np.abs(np.diff(f))) < 0.5 / T:
            break  # components closer than the record's resolution: not separable
        w = 2 * np.pi * f
        s0 = np.maximum(amp / math.sqrt(2), 1e-4)  # std of a sinusoid of amplitude A
        noise = max(math.sqrt(_sinusoid_rss(f, t, zz) / len(t)), 1e-4)
        # maximum likelihood over the K dampings and one common scale of the stds
        x0 = np.r_[np.full(K, math.log(max(0.05, min_damping))), 0.0]

        def unpack(x, K=K, s0=s0, w=w):
            lz = np.clip(x[:K], math.log(min_damping), math.log(max_damping))
            sc = float(np.clip(x[K], -lo3, lo3))
            osc = tuple((float(w[i]), float(math.exp(lz[i])), float(math.exp(sc) * s0[i])) for i in range(K))
            return osc, float(np.sum((x[:K] - lz) ** 2) + (x[K] - sc) ** 2)

        def nll(x, noise=noise):
            osc, pen = unpack(x)
            return kalman_nll(zm, ml_dt_s, osc, noise) + 1e3 * pen

        res = minimize(nll, x0, method="Nelder-Mead", options={"xatol": 0.05, "fatol": 0.1,
                                                               "maxiter": 30 * (K + 1)})
        osc, _ = unpack(res.x)
        comps = tuple((float(1 / f[i]), osc[i][1], osc[i][2]) for i in range(K))
        bic[K] = 2 * float(res.fun) + (3 * K + 1) * math.log(len(zm))
        log.info("sea fit K=%d: %s, noise %.4f m, BIC %.1f", K, comps, noise, bic[K])
        if best is not None and bic[K] >= best[0]:
            break  # K did not pay for its parameters: K + 1 will not either
        best = (bic[K], comps, noise)
    comps = tuple(sorted(best[1], key=lambda c: -c[2]))
    ref_bic, ok = math.nan, True
    if reference is not None:
        ref_bic = 2 * kalman_nll(zm, ml_dt_s, tuple(reference), best[2])
        ok = best[0] < ref_bic
        log.info("sea fit: BIC %.1f, reference (configured) %.1f: %s", best[0], ref_bic,
                 "fitted model used" if ok else "keeping the configured model")
    return SeaFit(components=comps, noise_std_m=best[2], bic=bic, n=len(t), reference_bic=ref_bic,
                  accepted=ok)


def with_sea(hp, fit: SeaFit):
    """HeaveParams ``hp`` with the fitted oscillators (one: the single-oscillator fields; a
    sum: those fields get the variance-weighted mean period and the total std, as
    :func:`emfusion.factors.heave.heave_from_config` does)."""
    import dataclasses

    c = fit.components
    if len(c) == 1:
        return dataclasses.replace(hp, wave_period_s=c[0][0], damping=c[0][1], amplitude_m=c[0][2],
                                   components=())
    w = np.array([x[2] ** 2 for x in c])
    period = float(w @ np.array([x[0] for x in c]) / w.sum())
    return dataclasses.replace(hp, wave_period_s=period, amplitude_m=float(math.sqrt(w.sum())),
                               components=c)


def sea_dock(dock, fit: SeaFit):
    """The config's ``[dock]`` (:class:`emfusion.config.Dock`) with the fitted oscillators
    (``wave_periods_s``, ``heave_stds_m``, ``heave_dampings``; one: the single-oscillator
    fields), rounded to 4 digits."""
    import dataclasses

    c = fit.components
    if len(c) == 1:
        return dataclasses.replace(dock, wave_period_s=round(c[0][0], 4), heave_damping=round(c[0][1], 4),
                                   heave_std_m=round(c[0][2], 4), wave_periods_s=(), heave_stds_m=(),
                                   heave_dampings=())
    return dataclasses.replace(dock, wave_periods_s=tuple(round(x[0], 4) for x in c),
                               heave_stds_m=tuple(round(x[2], 4) for x in c),
                               heave_dampings=tuple(round(x[1], 4) for x in c),
                               heave_std_m=round(math.sqrt(sum(x[2] ** 2 for x in c)), 4))
