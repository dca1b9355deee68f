"""Window factors: every coil of one field window in one factor (centre values or slopes).

The same measurement model as one :mod:`emfusion.factors.dipole` factor per coil (centre
value, frame M) and one :mod:`emfusion.factors.field_slope` factor per coil (window
slope), with the misalignment Q = R_BM a variable as in
:mod:`emfusion.calibration.factors` or fixed, and an optional moment scale S_i per coil.
What changes is the number of Python callbacks GTSAM makes: one per window instead of one
per coil, with the poses read and the rotations multiplied once.

Each coil keeps its own noise model and robust loss, applied inside the factor (whose own
noise model is the unit one): coil i's error e_i (its informative rows) is whitened by the
square-root information R_i of its covariance (GTSAM's ``noiseModel.Gaussian.R()``), and
with d_i = |R_i e_i| the factor returns

* when linearised: sqrt(w(d_i)) R_i e_i and sqrt(w(d_i)) R_i H_i, the system GTSAM's
  ``noiseModel.Robust`` whitens a per-coil factor to (w the M-estimator's weight);
* for the error alone: R_i e_i sqrt(2 rho(d_i)) / d_i, so 0.5 |.|^2 = sum_i rho(d_i), the
  per-coil factors' summed robust error (rho the M-estimator's loss).

The Gauss-Newton system and the nonlinear error are therefore those of the per-coil
factors (tested to round-off, tests/test_window_factor.py). With a robust loss the factor's
``whitenedError`` / ``unwhitenedError`` are that error-only vector, neither the residual in
T nor GTSAM's robust whitened error: diagnostics should evaluate the per-coil model. Jacobians in GTSAM's Pose3
tangent order (rotation, translation) with A the magnetometer frame M:

    b_A = s R_AD B(r),  R_AD = R_MB R_BW R_WD,  r = R_WD^T (t_WB - t_WD)
    d b_A/dX = [[b_A]x R_MB, J_A R_DB],  d b_A/dD = [J_A [r]x - [b_A]x R_AD, -J_A]
    d b_A/ds = R_AD B(r),  d b_A/dQ = [b_A]x   (J_A = s R_AD dB/dr; Q right-perturbed)
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.linalg import block_diag

from emfusion.errors import EstimationError
from emfusion.factors.dipole import (
    gaussian_noise,
    informative_rows,
    m_estimator,
    magnetometer_from_body,
)
from emfusion.geometry import skew

# [v]x = v @ _GEN reshaped: the three generators of so(3) side by side (3, 9)
_GEN = np.array([[0, 0, 0, 0, 0, -1, 0, 1, 0],
                 [0, 0, 1, 0, 0, 0, -1, 0, 0],
                 [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=float)


@dataclass(frozen=True)
class CoilTerm:
    """One coil of a window factor: its field function (:func:`~emfusion.factors.dipole.
    coil_model`), measurement z (3,) [T, frame M] and covariance (3, 3) [T^2] (an axis at
    ``CLIPPED_VAR`` is left out), the key of its moment scale (None: the configured moment),
    ``span``: the factor takes span * z with covariance span^2 cov (a slope over ``span``
    half windows, :func:`~emfusion.factors.field_slope.slope_measurement`; 1 for a centre
    value), and the beacon's coil index (for messages)."""

    field: object
    z: np.ndarray
    cov: np.ndarray
    key_scale: int | None = None
    span: float = 1.0
    coil: int | None = None


def _skew_stack(v: np.ndarray) -> np.ndarray:
    """[v_i]x for the rows of v (n, 3): (n, 3, 3)."""
    return (v @ _GEN).reshape(-1, 3, 3)


class _Window:
    """Per-window constants shared by the callbacks: whitening, rows, keys, columns."""

    def __init__(self, terms: list[CoilTerm], robust, k, what: str, pose_keys: list[int],
                 key_misalignment: int | None) -> None:
        if not terms:
            raise EstimationError(f"{what}: no coil to make a window factor of")
        self.fields = [t.field for t in terms]
        n = len(terms)
        z = np.zeros(3 * n)
        keep, blocks = [], []
        for i, t in enumerate(terms):
            name = f"{what}: coil {i if t.coil is None else t.coil}"
            zi = np.asarray(t.z, dtype=float).reshape(-1)
            if zi.shape != (3,) or not np.isfinite(zi).all():
                raise EstimationError(f"{name}: measurement must be 3 finite numbers, got {t.z!r}")
            if not t.span > 0:
                raise EstimationError(f"{name}: span must be > 0, got {t.span}")
            rows, c = informative_rows(t.cov, f"{name}: every axis")
            z[3 * i:3 * i + 3] = t.span * zi
            r = np.arange(3) if rows is None else np.asarray(rows)
            keep.append(3 * i + r)
            blocks.append(np.asarray(gaussian_noise(t.span * t.span * c, name).R()))
        self.z = z
        self.keep = np.concatenate(keep)
        self.all_rows = len(self.keep) == 3 * n
        self.W = block_diag(*blocks)  # square-root information of the kept rows
        self.dim = len(self.W)
        self.sizes = np.array([len(R) for R in blocks], dtype=np.intp)
        self.starts = np.concatenate(([0], np.cumsum(self.sizes)[:-1]))
        self.est = m_estimator(robust, k)
        self.scale_keys = [t.key_scale for t in terms]
        # the factor's keys and its Jacobian's columns: the poses (6 each), one per distinct
        # scale key (coil i's rows), then Q's three
        scale = list(dict.fromkeys(kk for kk in self.scale_keys if kk is not None))
        has_q = key_misalignment is not None
        self.keys = list(pose_keys) + scale + ([key_misalignment] if has_q else [])
        base = 6 * len(pose_keys)
        self.scale_cols = [(3 * i, base + scale.index(kk)) for i, kk in enumerate(self.scale_keys)
                           if kk is not None]
        self.q_col = base + len(scale) if has_q else None
        self.widths = [6] * len(pose_keys) + [1] * len(scale) + ([3] if has_q else [])
        self.cols = sum(self.widths)

    def finish(self, e: np.ndarray, H: np.ndarray | None, jacobians) -> np.ndarray:
        """The whitened, robustly weighted error of the stacked raw error e (3n,); with H
        (3n, cols) the Jacobian, its whitened, weighted blocks into ``jacobians``."""
        if not self.all_rows:
            e = e[self.keep]
            if H is not None:
                H = H[self.keep]
        ew = self.W @ e
        est = self.est
        f = None
        if est is not None:
            d = np.sqrt(np.add.reduceat(ew * ew, self.starts)).tolist()
            if H is not None:
                f = np.sqrt([est.weight(di) for di in d])
            else:
                f = np.array([(2.0 * est.loss(di)) ** 0.5 / di if di > 0 else 1.0 for di in d])
            f = np.repeat(f, self.sizes)
            ew = ew * f
        if H is not None:
            A = self.W @ H
            if f is not None:
                A *= f[:, None]
            o = 0
            for j, wd in enumerate(self.widths):  # (GTSAM copies any strides into its matrices)
                jacobians[j] = A[:, o:o + wd]
                o += wd
        return ew


def _prediction(fields, values, kx, kd, QT, R_MB, scales, H, c0: int):
    """Unit-scale fields U (n, 3), scaled predictions b (n, 3) in M and, with H (3n, cols),
    their skew matrices [b_i]x (n, 3, 3), the X and D blocks written into columns c0..c0+12."""
    TX = values.atPose3(kx).matrix()
    TD = values.atPose3(kd).matrix()
    R_WB = TX[:3, :3]
    R_WD = TD[:3, :3]
    r = (TX[:3, 3] - TD[:3, 3]) @ R_WD
    R_BD = R_WB.T @ R_WD
    R_MA = QT if QT is not None else R_MB  # M from B (None: M = B)
    R_AD = R_BD if R_MA is None else R_MA @ R_BD
    out = [f(r, H is not None) for f in fields]
    U = np.array([o[0] for o in out]) @ R_AD.T
    b = U * scales[:, None]
    if H is None:
        return U, b, None
    JA = (R_AD @ np.array([o[1] for o in out])) * scales[:, None, None]
    Sb = _skew_stack(b)
    Hv = H.reshape(len(fields), 3, -1)  # a view: coil, axis, column
    Hv[:, :, c0:c0 + 3] = Sb if R_MA is None else Sb @ R_MA
    Hv[:, :, c0 + 3:c0 + 6] = JA @ R_BD.T
    Hv[:, :, c0 + 6:c0 + 9] = JA @ skew(r) - Sb @ R_AD
    Hv[:, :, c0 + 9:c0 + 12] = -JA
    return U, b, Sb


def _scales(values, keys) -> np.ndarray:
    return np.array([1.0 if k is None else values.atVector(k)[0] for k in keys])


def _extras(w: _Window, H: np.ndarray, U: np.ndarray, Sb: np.ndarray) -> None:
    """The scale columns (coil i's rows: U_i) and Q's ([b_i]x) into H."""
    for row, col in w.scale_cols:
        H[row:row + 3, col] = U[row // 3]
    if w.q_col is not None:
        H[:, w.q_col:w.q_col + 3] = Sb.reshape(-1, 3)


def _centre_error(w: _Window, kx, kd, kq, R_MB, this, values, jacobians):
    QT = values.atRot3(kq).matrix().T if kq is not None else None
    s = _scales(values, w.scale_keys)
    H = None if jacobians is None else np.zeros((3 * len(w.fields), w.cols))
    U, b, Sb = _prediction(w.fields, values, kx, kd, QT, R_MB, s, H, 0)
    e = b.reshape(-1) - w.z
    if H is not None:
        _extras(w, H, U, Sb)
    return w.finish(e, H, jacobians)


def _slope_error(w: _Window, keys, R_MB, this, values, jacobians):
    xa, da, xb, db, kq = keys
    QT = values.atRot3(kq).matrix().T if kq is not None else None
    s = _scales(values, w.scale_keys)
    H = None if jacobians is None else np.zeros((3 * len(w.fields), w.cols))
    Ua, ba, Sa = _prediction(w.fields, values, xa, da, QT, R_MB, s, H, 0)
    if H is not None:
        H[:, :12] *= -1.0  # the window's start: d(b_b - b_a) = -d b_a
    Ub, bb, Sbb = _prediction(w.fields, values, xb, db, QT, R_MB, s, H, 12)
    e = (bb - ba).reshape(-1) - w.z
    if H is not None:
        _extras(w, H, Ub - Ua, Sbb - Sa)  # ([.]x is linear)
    return w.finish(e, H, jacobians)


def make_window_factor(key_pose: int, key_dock: int, terms: list[CoilTerm],
                       robust: str | None = "huber", k: float | None = None,
                       R_BM: gtsam.Rot3 | None = None,
                       key_misalignment: int | None = None) -> gtsam.CustomFactor:
    """Centre-value factor of one window's coils ``terms`` on (X, D[, S...][, Q]), frame M.

    robust, k : each coil's loss ("huber", "cauchy" or None; k in sigmas, defaults as
    :func:`~emfusion.factors.dipole.robustify`); R_BM : a fixed misalignment (None:
    identity), ignored when ``key_misalignment`` (Q = R_BM, Rot3) makes it a variable.
    Keys: X, D, the distinct scale keys in coil order, then Q.
    """
    w = _Window(terms, robust, k, "window field factor", [key_pose, key_dock], key_misalignment)
    R_MB = None if key_misalignment is not None else magnetometer_from_body(R_BM)

    def error(this, values, jacobians):
        return _centre_error(w, key_pose, key_dock, key_misalignment, R_MB, this, values, jacobians)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(w.dim), w.keys, error)


def make_window_slope_factor(key_pose_a: int, key_dock_a: int, key_pose_b: int, key_dock_b: int,
                             terms: list[CoilTerm], robust: str | None = "huber",
                             k: float | None = None, R_BM: gtsam.Rot3 | None = None,
                             key_misalignment: int | None = None) -> gtsam.CustomFactor:
    """Window-slope factor of one window's coils on (X_a, D_a, X_b, D_b[, S...][, Q]):
    each term's z is its slope [T, M per half window] and cov the slope's covariance, with
    its ``span`` (:func:`~emfusion.factors.field_slope.slope_measurement`); the rest as
    :func:`make_window_factor`."""
    w = _Window(terms, robust, k, "window slope factor",
                [key_pose_a, key_dock_a, key_pose_b, key_dock_b], key_misalignment)
    R_MB = None if key_misalignment is not None else magnetometer_from_body(R_BM)
    keys = (key_pose_a, key_dock_a, key_pose_b, key_dock_b, key_misalignment)

    def error(this, values, jacobians):
        return _slope_error(w, keys, R_MB, this, values, jacobians)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(w.dim), w.keys, error)
