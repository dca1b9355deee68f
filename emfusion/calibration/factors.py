"""Beacon-field and window-slope factors with the magnetometer misalignment R_BM as a variable.

Variables: vehicle pose X = T_WB (Pose3), dock pose D = T_WD (Pose3), the coil-moment
scale s (Vector1, nominal 1) and the misalignment Q = R_BM (Rot3). The field prediction is

    b_M = Q^T s R_BW R_WD B_i(r),   r = R_WD^T (t_WB - t_WD),

i.e. the body-frame prediction of :mod:`emfusion.factors.dipole` (whose callback
:func:`~emfusion.factors.dipole.field_error` and field models are reused, not re-derived)
rotated by Q^T. With right perturbations Q Exp(w): d b_M / d w = [b_M]x, and the Jacobians
w.r.t. X, D, s are Q^T times the body-frame ones. The window-slope factor
(:mod:`emfusion.factors.field_slope`) is, likewise,

    e = Q^T s [b_B(X_b, D_b) - b_B(X_a, D_a)] - span X'   [T, frame M].

Axes lost to saturation (variance ``CLIPPED_VAR``) are axes of M: the body-frame
prediction is computed in full, rotated, and only the informative rows are kept. The
smoothers put all coils of a window in one factor (:mod:`emfusion.factors.window`).
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from emfusion.config import Beacon
from emfusion.errors import EstimationError
from emfusion.factors.dipole import (
    coil_model,
    field_error,
    gaussian_noise,
    informative_rows,
    robustify,
)
from emfusion.factors.field_slope import slope_measurement
from emfusion.geometry import skew

_ZERO3 = np.zeros(3)


def _pick(H: np.ndarray, rows) -> np.ndarray:
    return H if rows is None else np.ascontiguousarray(H[rows])


def _error(field, z, kx, kd, ks, kq, rows, this, values, jacobians):
    """prediction - z (3,) in M (``rows``: the informative axes, None: all); Jacobians
    w.r.t. (X, D[, s], Q)."""
    Q = values.atRot3(kq).matrix()
    if jacobians is None:
        b_B = field_error(field, _ZERO3, None, "M", kx, kd, ks, None, this, values, None)
        e = Q.T @ b_B - z
        return e if rows is None else e[rows]
    hb = [None, None, None]
    b_B = field_error(field, _ZERO3, None, "M", kx, kd, ks, None, this, values, hb)
    QT = Q.T
    b_M = QT @ b_B
    jacobians[0] = _pick(QT @ hb[0], rows)
    jacobians[1] = _pick(QT @ hb[1], rows)
    if ks is None:
        jacobians[2] = _pick(skew(b_M), rows)
    else:
        jacobians[2] = _pick(QT @ hb[2], rows)
        jacobians[3] = _pick(skew(b_M), rows)
    e = b_M - z
    return e if rows is None else e[rows]


def _slope_error(field, dz, keys, rows, this, values, jacobians):
    """Q^T (b_B(X_b, D_b) - b_B(X_a, D_a)) - dz (3,) in M (``rows`` as in :func:`_error`);
    ``keys`` (X_a, D_a, X_b, D_b, s or None, Q); Jacobians in that order."""
    xa, da, xb, db, ks, kq = keys
    QT = values.atRot3(kq).matrix().T
    if jacobians is None:
        ea = field_error(field, _ZERO3, None, "M", xa, da, ks, None, this, values, None)
        eb = field_error(field, _ZERO3, None, "M", xb, db, ks, None, this, values, None)
        e = QT @ (eb - ea) - dz
        return e if rows is None else e[rows]
    ha = [None, None, None]
    hb = [None, None, None]
    ea = field_error(field, _ZERO3, None, "M", xa, da, ks, None, this, values, ha)
    eb = field_error(field, _ZERO3, None, "M", xb, db, ks, None, this, values, hb)
    d_M = QT @ (eb - ea)
    jacobians[0] = _pick(-(QT @ ha[0]), rows)
    jacobians[1] = _pick(-(QT @ ha[1]), rows)
    jacobians[2] = _pick(QT @ hb[0], rows)
    jacobians[3] = _pick(QT @ hb[1], rows)
    j = 4
    if ks is not None:
        jacobians[4] = _pick(QT @ (hb[2] - ha[2]), rows)
        j = 5
    jacobians[j] = _pick(skew(d_M), rows)
    e = d_M - dz
    return e if rows is None else e[rows]


def make_calibration_factor(
    key_pose: int,
    key_dock: int,
    key_scale: int | None,
    key_misalignment: int,
    coil_index: int,
    z: np.ndarray,
    cov: np.ndarray,
    beacon: Beacon,
    model: str | None = None,
    robust: str | None = "huber",
    k: float | None = None,
) -> gtsam.CustomFactor:
    """Field factor of coil ``coil_index`` on (X = T_WB, D = T_WD, s, Q = R_BM); with
    ``key_scale`` None on (X, D, Q) with the configured moment (s = 1).

    z : (3,) signed peak field [T] in the magnetometer frame M; cov : (3, 3) [T^2] (an axis
    at ``CLIPPED_VAR``: left out, as in the dipole factor).
    model, robust, k : as :func:`emfusion.factors.dipole.make_dipole_factor`.
    """
    zz = np.asarray(z, dtype=float).reshape(-1)
    if zz.shape != (3,) or not np.all(np.isfinite(zz)):
        raise EstimationError(f"coil {coil_index}: field measurement must be 3 finite numbers, got {z!r}")
    rows, c = informative_rows(cov, f"coil {coil_index}: every axis of the field measurement")
    noise = robustify(gaussian_noise(c, f"coil {coil_index} field"), robust, k)
    field = coil_model(beacon, coil_index, model)
    keys = [key_pose, key_dock] + ([] if key_scale is None else [key_scale]) + [key_misalignment]
    return gtsam.CustomFactor(noise, keys, partial(_error, field, zz, key_pose, key_dock,
                                                   key_scale, key_misalignment, rows))


def make_calibration_slope_factor(
    key_pose_a: int,
    key_dock_a: int,
    key_pose_b: int,
    key_dock_b: int,
    key_scale: int | None,
    key_misalignment: int,
    coil_index: int,
    slope: np.ndarray,
    cov: np.ndarray,
    beacon: Beacon,
    span: float = 1.0,
    model: str | None = None,
    robust: str | None = "huber",
    k: float | None = None,
) -> gtsam.CustomFactor:
    """Window-slope factor of coil ``coil_index`` on (X_a, D_a, X_b, D_b, s, Q = R_BM); with
    ``key_scale`` None on (X_a, D_a, X_b, D_b, Q) with the configured moment (s = 1).

    slope, cov, span : as :func:`emfusion.factors.field_slope.make_slope_factor` (frame M
    [T], [T^2]; axes at ``CLIPPED_VAR`` left out); model, robust, k : as
    :func:`emfusion.factors.dipole.make_dipole_factor`. For a fixed misalignment use
    ``make_slope_factor`` with its ``R_BM`` and ``key_scale``.
    """
    dz, rows, noise = slope_measurement(coil_index, slope, cov, span, robust, k)
    field = coil_model(beacon, coil_index, model)
    keys = (key_pose_a, key_dock_a, key_pose_b, key_dock_b, key_scale, key_misalignment)
    return gtsam.CustomFactor(noise, [kk for kk in keys if kk is not None],
                              partial(_slope_error, field, dz, keys, rows))
