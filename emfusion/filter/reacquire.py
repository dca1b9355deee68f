"""Re-acquisition for the error-state EKF: reset the position to one window's own solution.

After the gate has rejected ``max_rejections`` windows in a row (the IMU-only state has
drifted off and every window now looks like an outlier), or when the position std has
grown past ``reacquire_std_m`` (a linearisation at the prediction may fall into another
basin of the dipole field), the window is solved alone for r (m, dock frame D) with the
attitude held at its prediction, by the smoother's
:func:`emfusion.smoother.reacquire.window_position` (LM). The fix is accepted if its
whitened RMS residual (front-end covariance plus the model-error floor) is at most
``reacquire_max_rms``; its covariance is the Gauss-Newton one, (J^T W J)^-1, scaled by
the window's a-posteriori variance factor s = max(1, SSR / (m - 3)) so that a model error
shows up in the reported std instead of being hidden. The same fit gives every window of
two or more coils its variance factor (:mod:`emfusion.filter.field` scales R by the median
s of the last windows, and rejects a window that no position fits, rms >
``reacquire_max_rms``: a gross error).
The reset forgets the position and velocity (their IMU-only values are wrong together) and
applies the (confirmed, see :func:`try_reacquire`) fix as a measurement of
r_D = R_DW (p_WB - p_WD): correlations with the dock
state and the dock yaw are kept.
"""

from __future__ import annotations

import logging

import numpy as np

from emfusion.filter.state import DIM, DP, DY, EZ, P_, V_
from emfusion.frontend.measurements import axis_mask

log = logging.getLogger(__name__)


def window_fix(ekf, b: np.ndarray, cov: np.ndarray, valid: np.ndarray):
    """(r (3,) [m, D], cov_r (3, 3) [m^2], rms, s) of the window alone, from the prediction.

    rms: whitened RMS residual at r; s = max(1, SSR / (m - 3)), the a-posteriori variance
    factor of the window's own fit (m = 3 x valid coils; its expectation is 1 when the
    model and the covariance are right), which scales cov_r.

    b (n, 3) [T] in M, cov (n, 3, 3) [T^2] (already including the model-error floor).
    None if the solution is not finite, the window has fewer than two valid coils or fewer
    than ``MIN_FIX_COMPONENTS`` informative components (axes lost to saturation).
    """
    from emfusion.smoother.reacquire import MIN_FIX_COMPONENTS, fix_cov, window_position

    idx = np.flatnonzero(np.asarray(valid) & np.all(np.isfinite(b), axis=1))
    if len(idx) < 2:  # 3 unknowns need two coil vectors (one coil: a 1-D family of r)
        return None
    m = int(axis_mask(np.asarray(cov, dtype=float)[idx]).sum())  # informative components
    if m < MIN_FIX_COMPONENTS:
        return None
    x = ekf.x
    R_MD = ekf.R_MB @ x.R.T @ x.R_WD
    r, rms, _rms0 = window_position(b, cov, valid, R_MD, x.r_D, ekf.beacon)
    if not (np.all(np.isfinite(r)) and np.isfinite(rms)):
        return None
    cov_r = fix_cov(b, cov, valid, R_MD, r, rms, ekf.beacon)
    if cov_r is None:
        return None
    return r, cov_r, rms, max(1.0, rms**2 * m / (m - 3))


def reset_position(ekf, r: np.ndarray, cov_r: np.ndarray) -> None:
    """Forget position and velocity of ``ekf`` and take the fix r (3,) [m, D], cov_r [m^2]."""
    ekf.flush()
    P = ekf.ekf.P
    for sl in (P_, V_):
        P[sl, :] = 0.0
        P[:, sl] = 0.0
    P[P_, P_] = np.eye(3) * 100.0  # (10 m)^2: no information
    P[V_, V_] = np.eye(3) * ekf.vmax**2  # the speed-limit prior
    x = ekf.x
    s = float(np.linalg.norm(x.v))
    if s > ekf.vmax:
        x.v = x.v * (ekf.vmax / s)
    x.p = x.pD + x.R_WD @ np.asarray(r, float)  # nominal at the fix: the update is linear
    R_DW = x.R_WD.T
    H = np.zeros((3, DIM))
    H[:, P_] = R_DW
    H[:, DP] = -R_DW
    H[:, DY] = np.cross(x.r_D, EZ)
    ekf.update(np.asarray(r, float), x.r_D, H, np.asarray(cov_r, float))


def try_reacquire(ekf, fix, forced: bool) -> bool:
    """Re-acquire from the window's fix (:func:`window_fix`); True if the position was reset.

    The reset needs two consecutive fixes that agree (after the IMU's displacement between
    them) within 3 sigma + ``reacquire_confirm_m``.

    forced: the gate has rejected a run of windows (the prediction is not trusted, any good
    fix is taken); otherwise (large position std) the fix is taken only if its std is at
    most half the prediction's.
    """
    if fix is None or not fix[2] <= ekf.p.reacquire_max_rms:
        ekf.counts["reacquire_failed"] += 1
        return False
    r, cov_r, rms, _s = fix
    x = ekf.x
    if not forced:
        std_fix = float(np.sqrt(np.max(np.linalg.eigvalsh(cov_r))))
        std_pred = float(np.sqrt(np.max(np.linalg.eigvalsh(ekf.ekf.P[0:3, 0:3]))))
        if std_fix > 0.5 * std_pred:
            return False
    # confirmation: the previous window's fix, moved by the IMU's displacement since then
    # (accurate over 0.5 s even when the absolute position has drifted), must agree; one
    # window alone may be a partly faded or disturbed one that still fits some position
    p_fix = x.pD + x.R_WD @ r
    c_fix = x.R_WD @ cov_r @ x.R_WD.T
    pend, ekf.pending_fix = ekf.pending_fix, (p_fix, x.p.copy(), c_fix)
    if pend is None:
        return False
    d = float(np.linalg.norm(p_fix - (pend[0] + x.p - pend[1])))
    tol = 3.0 * float(np.sqrt(np.trace(c_fix + pend[2]))) + ekf.p.reacquire_confirm_m
    if d > tol:
        ekf.counts["reacquire_unconfirmed"] += 1
        return False
    ekf.pending_fix = None
    r_pred = ekf.x.r_D
    reset_position(ekf, r, cov_r)
    ekf.counts["reacquired"] += 1
    log.info("filter re-acquired (%s): moved %.1f cm, window RMS %.1f sigma, std %.1f cm",
             "gate" if forced else "covariance", 100 * float(np.linalg.norm(r - r_pred)), rms,
             100 * float(np.sqrt(np.trace(cov_r))))
    return True
