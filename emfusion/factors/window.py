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
factors (tested to round-off, tests/test_window_factor.py). Jacobians in GTSAM's Pose3
tangent order (rotation, translation) with A the magnetometer frame M:

    b_A = s R_AD B(r),  R_AD = R_MB R_BW R_WD,  r = R_WD^T (t_WB - t_WD)
    d b_A/dX = [[b_A]x R_MB, J_A R_DB],  d b_A/dD = [J_A [r]x - [b_A]x R_AD, -J_A]
    d b_A/ds = R_AD B(r),  d b_A/dQ = [b_A]x   (J_A = s R_AD dB/dr; Q right-perturbed)
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from emfusion.errors import EstimationError
from emfusion.factors.dipole import ROBUST_DEFAULT_K, gaussian_noise, informative_rows

_SKEW_IDX = (np.array([0, 0, 1, 1, 2, 2]), np.array([1, 2, 0, 2, 0, 1]))
_SKEW_SRC = np.array([2, 1, 2, 0, 1, 0])
_SKEW_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class CoilTerm:
    """One coil of a window factor: its field function (:func:`~emfusion.factors.dipole.
    coil_model`), measurement z (3,) [T, frame M] (a slope: span times the slope), its
    covariance (3, 3) [T^2] and the key of its moment scale (None: the configured moment)."""

    field: object
    z: np.ndarray
    cov: np.ndarray
    key_scale: int | None = None


def _estimator(robust: str | None, k: float | None):
    if robust is None:
        return None
    if robust not in ROBUST_DEFAULT_K:
        raise EstimationError(f"unknown robust loss {robust!r}; use 'huber', 'cauchy' or None")
    k = ROBUST_DEFAULT_K[robust] if k is None else float(k)
    if not k > 0:
        raise EstimationError(f"robust loss constant k must be > 0, got {k}")
    est = gtsam.noiseModel.mEstimator.Huber if robust == "huber" else gtsam.noiseModel.mEstimator.Cauchy
    return est.Create(k)


def _skew_stack(v: np.ndarray) -> np.ndarray:
    """[v_i]x for the rows of v (n, 3): (n, 3, 3)."""
    out = np.zeros((v.shape[0], 3, 3))
    out[:, _SKEW_IDX[0], _SKEW_IDX[1]] = v[:, _SKEW_SRC] * _SKEW_SIGN
    return out


class _Window:
    """Per-window constants shared by the callbacks: whitening, rows, keys, columns."""

    def __init__(self, terms: list[CoilTerm], robust, k, what: str) -> None:
        if not terms:
            raise EstimationError(f"{what}: no coil to make a window factor of")
        self.fields = [t.field for t in terms]
        n = len(terms)
        z = np.zeros(3 * n)
        keep, blocks = [], []
        for i, t in enumerate(terms):
            zi = np.asarray(t.z, dtype=float).reshape(-1)
            if zi.shape != (3,) or not np.isfinite(zi).all():
                raise EstimationError(f"{what}: coil term {i}: measurement must be 3 finite numbers, got {t.z!r}")
            rows, c = informative_rows(t.cov, f"{what}: coil term {i}: every axis")
            z[3 * i:3 * i + 3] = zi
            r = np.arange(3) if rows is None else np.asarray(rows)
            keep.append(3 * i + r)
            blocks.append(np.asarray(gaussian_noise(c, f"{what}: coil term {i}").R()))
        self.z = z
        self.keep = np.concatenate(keep)
        self.all_rows = len(self.keep) == 3 * n
        m = len(self.keep)
        W = np.zeros((m, m))  # block-diagonal square-root information of the kept rows
        self.starts = np.zeros(n, dtype=np.intp)
        o = 0
        for i, R in enumerate(blocks):
            W[o:o + len(R), o:o + len(R)] = R
            self.starts[i] = o
            o += len(R)
        self.W = W
        self.sizes = np.array([len(R) for R in blocks], dtype=np.intp)
        self.est = _estimator(robust, k)
        self.scale_keys = [t.key_scale for t in terms]
        self.dim = m

    def finish(self, e: np.ndarray, H: np.ndarray | None) -> np.ndarray:
        """Whitened, robustly weighted error (and system, filled into H's place) of the
        stacked raw error e (3n,) and Jacobian H (3n, cols)."""
        if not self.all_rows:
            e = e[self.keep]
            if H is not None:
                H = H[self.keep]
        ew = self.W @ e
        if self.est is None:
            if H is not None:
                return ew, self.W @ H
            return ew, None
        d = np.sqrt(np.add.reduceat(ew * ew, self.starts))
        est = self.est
        if H is not None:
            f = np.sqrt([est.weight(di) for di in d.tolist()])
        else:
            f = np.array([(2.0 * est.loss(di)) ** 0.5 / di if di > 0 else 1.0 for di in d.tolist()])
        f = np.repeat(f, self.sizes)
        ew = ew * f
        if H is None:
            return ew, None
        return ew, (self.W @ H) * f[:, None]


def _prediction(fields, values, kx, kd, QT, R_MB, scales, jac: bool):
    """Unit-scale fields U (n, 3), scaled predictions b (n, 3) in M and, if ``jac``, the
    Jacobian blocks w.r.t. X and D (n, 3, 6) each."""
    TX = values.atPose3(kx).matrix()
    TD = values.atPose3(kd).matrix()
    R_WB = TX[:3, :3]
    R_WD = TD[:3, :3]
    r = (TX[:3, 3] - TD[:3, 3]) @ R_WD
    R_BD = R_WB.T @ R_WD
    R_MA = QT if QT is not None else R_MB  # M from B (None: M = B)
    R_AD = R_BD if R_MA is None else R_MA @ R_BD
    out = [f(r, jac) for f in fields]
    B = np.array([o[0] for o in out])
    U = B @ R_AD.T
    b = U * scales[:, None]
    if not jac:
        return U, b, None, None
    JA = (R_AD @ np.array([o[1] for o in out])) * scales[:, None, None]
    n = len(fields)
    Sb = _skew_stack(b)
    HX = np.empty((n, 3, 6))
    HX[:, :, :3] = Sb if R_MA is None else Sb @ R_MA
    HX[:, :, 3:] = JA @ R_AD.T if R_MA is None else JA @ R_BD.T
    HD = np.empty((n, 3, 6))
    rx = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    HD[:, :, :3] = JA @ rx - Sb @ R_AD
    HD[:, :, 3:] = -JA
    return U, b, HX, HD


def _scales(values, keys) -> np.ndarray:
    return np.array([1.0 if k is None else values.atVector(k)[0] for k in keys])


def _extra_columns(w: _Window, U: np.ndarray, b: np.ndarray, has_q: bool) -> list[np.ndarray]:
    """Jacobian columns of the distinct scale keys (each (3n, 1)) and of Q ((3n, 3))."""
    n = len(w.fields)
    cols = []
    for key in dict.fromkeys(kk for kk in w.scale_keys if kk is not None):
        c = np.zeros((n, 3))
        for i, kk in enumerate(w.scale_keys):
            if kk == key:
                c[i] = U[i]
        cols.append(c.reshape(-1, 1))
    if has_q:
        cols.append(_skew_stack(b).reshape(-1, 3))
    return cols


def _split(A: np.ndarray, widths: list[int], jacobians) -> None:
    o = 0
    for j, wd in enumerate(widths):
        jacobians[j] = np.ascontiguousarray(A[:, o:o + wd])
        o += wd


def _centre_error(w: _Window, kx, kd, kq, R_MB, this, values, jacobians):
    QT = values.atRot3(kq).matrix().T if kq is not None else None
    s = _scales(values, w.scale_keys)
    jac = jacobians is not None
    U, b, HX, HD = _prediction(w.fields, values, kx, kd, QT, R_MB, s, jac)
    e = b.reshape(-1) - w.z
    if not jac:
        return w.finish(e, None)[0]
    extra = _extra_columns(w, U, b, kq is not None)
    H = np.hstack([HX.reshape(-1, 6), HD.reshape(-1, 6)] + extra)
    ew, A = w.finish(e, H)
    _split(A, [6, 6] + [c.shape[1] for c in extra], jacobians)
    return ew


def _slope_error(w: _Window, keys, R_MB, this, values, jacobians):
    xa, da, xb, db, kq = keys
    QT = values.atRot3(kq).matrix().T if kq is not None else None
    s = _scales(values, w.scale_keys)
    jac = jacobians is not None
    Ua, ba, HXa, HDa = _prediction(w.fields, values, xa, da, QT, R_MB, s, jac)
    Ub, bb, HXb, HDb = _prediction(w.fields, values, xb, db, QT, R_MB, s, jac)
    e = (bb - ba).reshape(-1) - w.z
    if not jac:
        return w.finish(e, None)[0]
    extra = _extra_columns(w, Ub - Ua, bb - ba, kq is not None)
    H = np.hstack([-HXa.reshape(-1, 6), -HDa.reshape(-1, 6), HXb.reshape(-1, 6),
                   HDb.reshape(-1, 6)] + extra)
    ew, A = w.finish(e, H)
    _split(A, [6, 6, 6, 6] + [c.shape[1] for c in extra], jacobians)
    return ew


def _keys(base: list[int], terms: list[CoilTerm], key_misalignment: int | None) -> list[int]:
    scale = list(dict.fromkeys(t.key_scale for t in terms if t.key_scale is not None))
    return base + scale + ([] if key_misalignment is None else [key_misalignment])


def _fixed_R_MB(R_BM: gtsam.Rot3 | None, key_misalignment) -> np.ndarray | None:
    if key_misalignment is not None or R_BM is None:
        return None
    R = R_BM.matrix()
    return None if np.allclose(R, np.eye(3), rtol=0.0, atol=1e-15) else np.ascontiguousarray(R.T)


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
    w = _Window(terms, robust, k, "window field factor")
    R_MB = _fixed_R_MB(R_BM, key_misalignment)

    def error(this, values, jacobians):
        return _centre_error(w, key_pose, key_dock, key_misalignment, R_MB, this, values, jacobians)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(w.dim),
                              _keys([key_pose, key_dock], terms, key_misalignment), error)


def make_window_slope_factor(key_pose_a: int, key_dock_a: int, key_pose_b: int, key_dock_b: int,
                             terms: list[CoilTerm], robust: str | None = "huber",
                             k: float | None = None, R_BM: gtsam.Rot3 | None = None,
                             key_misalignment: int | None = None) -> gtsam.CustomFactor:
    """Window-slope factor of one window's coils on (X_a, D_a, X_b, D_b[, S...][, Q]):
    each term's z is span times its slope [T, M] and cov span^2 times the slope's
    covariance (:func:`~emfusion.factors.field_slope.slope_measurement`); the rest as
    :func:`make_window_factor`."""
    w = _Window(terms, robust, k, "window slope factor")
    R_MB = _fixed_R_MB(R_BM, key_misalignment)
    keys = (key_pose_a, key_dock_a, key_pose_b, key_dock_b, key_misalignment)

    def error(this, values, jacobians):
        return _slope_error(w, keys, R_MB, this, values, jacobians)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(w.dim),
                              _keys([key_pose_a, key_dock_a, key_pose_b, key_dock_b], terms,
                                    key_misalignment), error)
