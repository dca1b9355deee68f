"""Beacon-field factor with the magnetometer misalignment R_BM as a variable.

Variables: vehicle pose X = T_WB (Pose3), dock pose D = T_WD (Pose3), the coil-moment
scale s (Vector1, nominal 1) and the misalignment Q = R_BM (Rot3). The prediction is

    b_M = Q^T s R_BW R_WD B_i(r),   r = R_WD^T (t_WB - t_WD),

i.e. the body-frame prediction of :mod:`emfusion.factors.dipole` (whose callback and field
models are reused, not re-derived) rotated by Q^T. With right perturbations Q Exp(w):
d b_M / d w = [b_M]x, and the Jacobians w.r.t. X, D, s are Q^T times the body-frame ones.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from emfusion.config import Beacon
from emfusion.errors import EstimationError
from emfusion.factors.dipole import _error as _body_error
from emfusion.factors.dipole import _skew, coil_model, gaussian_noise, robustify

_ZERO3 = np.zeros(3)


def _error(field, z, kx, kd, ks, kq, this, values, jacobians):
    """prediction - z (3,) in M; Jacobians w.r.t. (X, D[, s], Q)."""
    Q = values.atRot3(kq).matrix()
    if jacobians is None:
        b_B = _body_error(field, _ZERO3, None, "M", kx, kd, ks, None, this, values, None)
        return Q.T @ b_B - z
    hb = [None, None, None]
    b_B = _body_error(field, _ZERO3, None, "M", kx, kd, ks, None, this, values, hb)
    QT = Q.T
    b_M = QT @ b_B
    jacobians[0] = QT @ hb[0]
    jacobians[1] = QT @ hb[1]
    if ks is None:
        jacobians[2] = _skew(b_M)
    else:
        jacobians[2] = QT @ hb[2]
        jacobians[3] = _skew(b_M)
    return b_M - z


def make_calibration_factor(
    key_pose: int,
    key_dock: int,
    key_scale: int | None,
    key_misalignment: int,
    coil_index: int,
    z: np.ndarray,
    cov: np.ndarray,
    beacon: Beacon,
    model: str | None = "dipole",
    robust: str | None = "huber",
    k: float | None = None,
) -> gtsam.CustomFactor:
    """Field factor of coil ``coil_index`` on (X = T_WB, D = T_WD, s, Q = R_BM); with
    ``key_scale`` None on (X, D, Q) with the configured moment (s = 1).

    z : (3,) signed peak field [T] in the magnetometer frame M; cov : (3, 3) [T^2].
    model, robust, k : as :func:`emfusion.factors.dipole.make_dipole_factor`.
    """
    zz = np.asarray(z, dtype=float).reshape(-1)
    if zz.shape != (3,) or not np.all(np.isfinite(zz)):
        raise EstimationError(f"coil {coil_index}: field measurement must be 3 finite numbers, got {z!r}")
    noise = robustify(gaussian_noise(cov, f"coil {coil_index} field"), robust, k)
    field = coil_model(beacon, coil_index, model)
    keys = [key_pose, key_dock] + ([] if key_scale is None else [key_scale]) + [key_misalignment]
    return gtsam.CustomFactor(noise, keys, partial(_error, field, zz, key_pose, key_dock,
                                                   key_scale, key_misalignment))
