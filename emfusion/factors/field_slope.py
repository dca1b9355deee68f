"""Window-slope factor: one coil's field change across a window against the field model.

The windowed demodulator fits each tone's amplitude as X + X' u over its window,
u = (t - t_c) / (T / 2) in [-1, 1]; the slope X', projected onto the carrier phase as the
centre value is, is the change of the signed field from the window centre to its end
under that linear model [T]. With Legendre P0 and P1 (nearly orthogonal also when
multiplied by the carrier) the slope is nearly uncorrelated with the centre value, so it
is independent information: a factor on the keyframes at two stamps of the window,

    e = [b_M(X_b, D_b) - b_M(X_a, D_a)] - span X'   [T, frame M]

with b_M the dipole factor's prediction (:func:`emfusion.factors.dipole.field_error`: same
field model, same Jacobians). (a, b) = (centre, end) has ``span`` 1; (start, end) ``span`` 2
(the LS slope is the central difference of the field to third order in the window's
change, while centre to end carries the field's curvature: at 0.45 m with 2 cm of range
change per half window ~9 % of the slope against ~0.3 %). Either way the window's newest
keyframe gets a field constraint when the window completes, without counting the centre
value twice. Under online calibration a coil-moment scale s multiplies both predictions
(``key_scale``), and :func:`emfusion.calibration.factors.make_calibration_slope_factor`
takes the misalignment R_BM as a variable too. The smoothers put all coils of a window in
one factor (:func:`emfusion.factors.window.make_window_slope_factor`, the same model).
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
    magnetometer_from_body,
    robustify,
)

_ZERO = np.zeros(3)


def _slope_error(field, dz, R_MB, keys, rows, this, values, jacobians):
    """CustomFactor callback: b(X_b, D_b) - b(X_a, D_a) - dz (3,), Jacobians w.r.t.
    (X_a, D_a, X_b, D_b[, s]); ``keys`` (X_a, D_a, X_b, D_b, s or None); ``rows``: the
    informative axes (None: all three)."""
    xa, da, xb, db, ks = keys
    n = 2 if ks is None else 3
    ja = None if jacobians is None else [None] * n
    jb = None if jacobians is None else [None] * n
    ea = field_error(field, _ZERO, R_MB, "M", xa, da, ks, rows, this, values, ja)
    eb = field_error(field, _ZERO, R_MB, "M", xb, db, ks, rows, this, values, jb)
    if jacobians is not None:
        jacobians[0] = -ja[0]
        jacobians[1] = -ja[1]
        jacobians[2] = jb[0]
        jacobians[3] = jb[1]
        if ks is not None:
            jacobians[4] = jb[2] - ja[2]
    return eb - ea - (dz if rows is None else dz[rows])


def slope_measurement(coil_index: int, slope, cov, span: float, robust: str | None,
                      k: float | None) -> tuple[np.ndarray, np.ndarray | None, gtsam.noiseModel.Base]:
    """(span * slope (3,) [T], informative rows or None, noise model of span^2 cov on those
    rows) of a window slope; raises EstimationError on bad input."""
    dz = np.asarray(slope, dtype=float).reshape(-1)
    if dz.shape != (3,) or not np.isfinite(dz).all():
        raise EstimationError(f"coil {coil_index}: field slope must be 3 finite numbers, got {slope!r}")
    if not span > 0:
        raise EstimationError(f"coil {coil_index}: slope span must be > 0, got {span}")
    rows, c = informative_rows(cov, f"coil {coil_index}: every axis of the field slope")
    noise = robustify(gaussian_noise(span * span * c, f"coil {coil_index} field slope"), robust, k)
    return span * dz, rows, noise


def make_slope_factor(
    key_pose_a: int,
    key_dock_a: int,
    key_pose_b: int,
    key_dock_b: int,
    coil_index: int,
    slope: np.ndarray,
    cov: np.ndarray,
    beacon: Beacon,
    span: float = 1.0,
    model: str | None = None,
    robust: str | None = "huber",
    k: float | None = None,
    R_BM: gtsam.Rot3 | None = None,
    key_scale: int | None = None,
) -> gtsam.CustomFactor:
    """Window-slope factor of coil ``coil_index`` on (X_a, D_a, X_b, D_b[, s]), frame M.

    Parameters
    ----------
    slope : (3,) the coil's signed field change from the window centre to its end [T, M].
    cov : (3, 3) its covariance [T^2] (fit covariance plus any model-error floor); an axis
        at ``CLIPPED_VAR`` (lost to saturation) is left out, as in the dipole factor.
    span : b - a in half windows (1: centre to end, 2: start to end); the measurement is
        span * slope with covariance span^2 cov.
    model, robust, k, R_BM : as :func:`emfusion.factors.dipole.make_dipole_factor`.
    key_scale : optional Vector1 key of the coil-moment scale s multiplying both fields.
    """
    dz, rows, noise = slope_measurement(coil_index, slope, cov, span, robust, k)
    R_MB = magnetometer_from_body(R_BM)
    field = coil_model(beacon, coil_index, model)
    keys = (key_pose_a, key_dock_a, key_pose_b, key_dock_b, key_scale)
    return gtsam.CustomFactor(noise, [kk for kk in keys if kk is not None],
                              partial(_slope_error, field, dz, R_MB, keys, rows))
