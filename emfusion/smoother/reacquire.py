"""Re-acquisition after an IMU-only stretch: the relative position from one field window.

Next to the beacon the fields are ~1000x the noise, so after seconds without fields (the
front end flags saturated windows) the drifted state is hundreds of sigma off, and one
Gauss-Newton step of iSAM2 from there can land in another basin of the dipole field
(measured: 1 m jumps at 0.2 m range). :func:`window_position` solves the window alone for
r (m, dock frame) with the attitude held at its prediction (gyro drift over seconds is
tiny); the online smoother uses it as the new keyframe's initial value.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from emfusion.config import Beacon
from emfusion.physics.beacon import coil_field_jacobians, coil_fields


def window_position(b: np.ndarray, cov: np.ndarray, valid: np.ndarray, R_AD: np.ndarray,
                    r0: np.ndarray, beacon: Beacon) -> tuple[np.ndarray, float, float]:
    """(r (3,) [m, D], whitened RMS residual at r, at r0) fitting the window's coil fields b (n, 3) in
    frame A (R_AD: D -> A) with covariance cov (n, 3, 3), from the start r0 (3,)."""
    idx = np.flatnonzero(np.asarray(valid) & np.all(np.isfinite(b), axis=1))
    L = np.array([np.linalg.inv(np.linalg.cholesky(cov[i])) for i in idx])  # whitening
    z = np.asarray(b, dtype=float)[idx]

    def res(r):
        B = coil_fields(r[None], beacon, "dipole")[0][idx] @ R_AD.T
        return np.einsum("nij,nj->ni", L, B - z).ravel()

    def jac(r):
        J = coil_field_jacobians(r[None], beacon, "dipole")[0][idx]  # (n, 3, 3)
        return np.einsum("nij,jk,nkl->nil", L, R_AD, J).reshape(-1, 3)

    r0 = np.asarray(r0, dtype=float)
    rms0 = float(np.sqrt(np.mean(res(r0) ** 2)))
    sol = least_squares(res, r0, jac=jac, method="lm", max_nfev=50)
    return sol.x, float(np.sqrt(np.mean(sol.fun**2))), rms0


def window_fix(x, d, b, cov, valid, r_pred: np.ndarray, beacon: Beacon, R_BM, params):
    """Window-only position r (3,) [m, D] at a keyframe with poses x = T_WB, d = T_WD
    (gtsam.Pose3, attitude held), or None when it should not be used: not finite, a poor
    fit (whitened RMS >= ``params.reacquire_max_rms``) or a prediction already consistent
    with the window (RMS at r_pred <= ``params.reacquire_min_rms``; far from the beacon one
    window is too coarse for a 1 cm prior). ``R_BM`` (gtsam.Rot3 or None) for frame M."""
    R_AD = x.rotation().matrix().T @ d.rotation().matrix()
    if R_BM is not None:
        R_AD = R_BM.matrix().T @ R_AD
    r, rms, rms0 = window_position(b, cov, valid, R_AD, r_pred, beacon)
    if not (np.all(np.isfinite(r)) and rms < params.reacquire_max_rms and rms0 > params.reacquire_min_rms):
        return None
    return r
