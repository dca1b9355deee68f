"""Beacon-field factor: one coil's signed peak field vector against the field model.

Variables: vehicle pose X = T_WB (Pose3), dock pose D = T_WD (Pose3) and optionally a
coil-moment scale s (Vector1, nominal 1). With r = R_WD^T (t_WB - t_WD) the magnetometer
position in the dock frame D and B_i(r) the peak field of coil i in D
(:func:`emfusion.physics.beacon.coil_fields`, model "dipole" = paper Eq. 1 or "loop" =
finite coil), the prediction is

* frame "M" (default, what the smoother should use): b_M = s R_BM^T R_WB^T R_WD B_i(r),
  the field in the magnetometer frame; the graph estimates the attitude itself.
* frame "W": b_W = s R_WD B_i(r), for fields the front end already rotated into the
  handshake frame H = W with its own attitude (that attitude error is then unmodelled).

The error is prediction - z [T], whitened by the front end's 3x3 covariance; a Huber or
Cauchy loss on top replaces the baseline's outlier rejection. An axis lost to saturation
(variance ``CLIPPED_VAR``, :func:`emfusion.frontend.measurements.axis_mask`) is left out:
the error then has only the k < 3 informative components (k x 6 Jacobians, the k x k
covariance block). Jacobians are analytic in
GTSAM's Pose3 tangent order (rotation, translation; right perturbation T Exp(xi)):

    dr/dX = [0, R_DB],  dr/dD = [[r]x, -I]
    d b_B/dX = [[b_B]x, R_BD J R_DB],  d b_B/dD = [R_BD (J [r]x - [B]x), -R_BD J]

with J = dB_i/dr, b_B = R_BD B_i, and b_M = R_BM^T b_B. The smoothers put all coils of a
magnetometer-frame window in one factor (:mod:`emfusion.factors.window`, the same model).
"""

from __future__ import annotations

from functools import lru_cache, partial

import gtsam
import numpy as np
from scipy.linalg.lapack import dpotrf

from emfusion.config import Beacon
from emfusion.errors import EstimationError
from emfusion.frontend.measurements import axis_mask
from emfusion.geometry import skew
from emfusion.physics.beacon import MODELS, coil_fields, finite_coil, loop_fields
from emfusion.physics.point import dipole_point

ROBUST_DEFAULT_K = {"huber": 1.345, "cauchy": 2.3849}  # 95 % efficiency constants


def gaussian_noise(cov: np.ndarray, what: str) -> gtsam.noiseModel.Gaussian:
    """Full-covariance Gaussian noise model; raises EstimationError if cov is not SPD."""
    c = np.asarray(cov, dtype=float)
    n = c.shape[0] if c.ndim == 2 else -1
    if c.ndim != 2 or c.shape != (n, n) or not np.isfinite(c).all():
        raise EstimationError(f"{what}: covariance must be a finite square matrix, got shape {c.shape}")
    if not (np.abs(c - c.T) <= 1e-9 * np.abs(c.T)).all():  # np.allclose(rtol=1e-9, atol=0), faster
        raise EstimationError(f"{what}: covariance is not symmetric")
    if dpotrf(c)[1] != 0:  # Cholesky (LAPACK, as np.linalg.cholesky, without its wrapper)
        raise EstimationError(f"{what}: covariance is not positive definite")
    # smart=False: the default "smart" constructor tests diagonality with an absolute
    # tolerance and silently drops correlations of covariances in T^2 (~1e-14).
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (c + c.T), False)


def m_estimator(robust: str | None, k: float | None):
    """GTSAM's Huber or Cauchy M-estimator (k in whitened units; None: the 95 %-efficiency
    default), or None for ``robust`` None."""
    if robust is None:
        return None
    if robust not in ROBUST_DEFAULT_K:
        raise EstimationError(f"unknown robust loss {robust!r}; use 'huber', 'cauchy' or None")
    k = ROBUST_DEFAULT_K[robust] if k is None else float(k)
    if not k > 0:
        raise EstimationError(f"robust loss constant k must be > 0, got {k}")
    est = (gtsam.noiseModel.mEstimator.Huber if robust == "huber" else gtsam.noiseModel.mEstimator.Cauchy)
    return est.Create(k)


def robustify(noise: gtsam.noiseModel.Base, robust: str | None, k: float | None) -> gtsam.noiseModel.Base:
    """Wrap ``noise`` in a Huber or Cauchy M-estimator (k in whitened units), or return it."""
    est = m_estimator(robust, k)
    return noise if est is None else gtsam.noiseModel.Robust.Create(est, noise)


def coil_model(beacon: Beacon, coil_index: int, model: str | None = None):
    """Single-coil field function r (3,) -> (B (3,) [T], J (3, 3) [T/m] or None) in D.

    "dipole" uses the scalar fast path :func:`emfusion.physics.point.dipole_point`;
    other models call the vectorised :mod:`emfusion.physics.beacon` functions on r[None].
    The functions are stateless: one per (beacon, coil, model), cached.
    """
    try:
        return _coil_model(beacon, coil_index, model or beacon.model)
    except TypeError:  # an unhashable beacon (not a frozen config): build it uncached
        return _coil_model.__wrapped__(beacon, coil_index, model or beacon.model)


@lru_cache(maxsize=64)
def _coil_model(beacon: Beacon, coil_index: int, model: str):
    if not 0 <= coil_index < len(beacon.coils):
        raise EstimationError(f"coil_index {coil_index} out of range for {len(beacon.coils)} coils")
    if model not in MODELS:
        raise EstimationError(f"unknown field model {model!r}; use one of {MODELS}")
    coil = beacon.coils[coil_index]
    if model == "dipole":
        m = tuple(coil.moment * float(a) for a in coil.axis)
        mu_r = beacon.mu_r
        return lambda r, jac: dipole_point(r, m, mu_r, jac)
    return finite_coil(coil, beacon.mu_r)


def model_error(r_hint: np.ndarray, beacon: Beacon) -> float:
    """max over the coils of |B_loop - B_dipole| at r_hint (3,) [m, in D] [T]."""
    rr = np.asarray(r_hint, dtype=float).reshape(1, 3)
    diff = loop_fields(rr[0], beacon) - coil_fields(rr, beacon, "dipole")[0]
    return float(np.linalg.norm(diff, axis=1).max())


@lru_cache(maxsize=16)
def _error_envelope(beacon: Beacon) -> tuple[np.ndarray, np.ndarray]:
    """(radii [m], twice the largest :func:`model_error` over 256 directions at each)."""
    n = 256
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0**0.5) * k
    u = np.column_stack([np.sqrt(1.0 - z * z) * np.cos(phi), np.sqrt(1.0 - z * z) * np.sin(phi), z])
    radii = np.geomspace(0.05, 20.0, 80)
    pts = (radii[:, None, None] * u[None]).reshape(-1, 3)
    diff = np.linalg.norm(coil_fields(pts, beacon, "loop") - coil_fields(pts, beacon, "dipole"), axis=2)
    return radii, 2.0 * diff.max(axis=1).reshape(len(radii), n).max(axis=1)


def choose_model(r_hint: np.ndarray, beacon: Beacon, cov: np.ndarray, ratio: float = 0.1,
                 cache: dict | None = None) -> str:
    """"loop" where the dipole's error at r_hint (3,) [m, in D] matters, else "dipole".

    The finite-coil model costs ~7x more per linearize, so use it only where any coil's
    |B_loop - B_dipole| (:func:`model_error`, kept in ``cache`` for the next coil of the
    same r_hint) exceeds ``ratio`` times the smallest field std of ``cov`` (3, 3). The model error falls as |r|^-5, so
    this is a sharp, per-factor decision; far from the beacon a cached envelope (twice the
    error over 256 directions, at the next radius in) settles it without evaluating either.
    """
    lim = ratio * float(np.sqrt(np.linalg.eigvalsh(np.asarray(cov, dtype=float))[0]))
    try:
        radii, env = _error_envelope(beacon)
        i = int(np.searchsorted(radii, float(np.linalg.norm(r_hint)), side="right")) - 1
        if i >= 0 and env[i] <= lim:
            return "dipole"
    except TypeError:  # an unhashable beacon: no envelope
        pass
    if cache is None or "error" not in cache:
        error = model_error(r_hint, beacon)
        if cache is not None:
            cache["error"] = error
    else:
        error = cache["error"]
    return "loop" if error > lim else "dipole"


def magnetometer_from_body(R_BM: gtsam.Rot3 | None) -> np.ndarray | None:
    """R_MB (3, 3) of a configured misalignment R_BM; None for none or the identity."""
    if R_BM is None:
        return None
    R = R_BM.matrix()
    return None if np.allclose(R, np.eye(3), rtol=0.0, atol=1e-15) else np.ascontiguousarray(R.T)


def informative_rows(cov, what: str) -> tuple[np.ndarray | None, np.ndarray]:
    """(rows, covariance block) of the axes of ``cov`` (3, 3) [T^2] not lost to saturation
    (:func:`emfusion.frontend.measurements.axis_mask`): rows None and ``cov`` itself when all
    three are informative; raises EstimationError ("<what> is lost ...") when none is."""
    c = np.asarray(cov, dtype=float)
    ax = axis_mask(c) if c.shape == (3, 3) else np.ones(3, bool)
    if not ax.any():
        raise EstimationError(f"{what} is lost to saturation")
    if ax.all():
        return None, c
    rows = np.flatnonzero(ax)
    return rows, c[np.ix_(rows, rows)]


def field_error(field, z, R_MB, frame, kx, kd, ks, rows, this, values, jacobians):
    """CustomFactor callback: prediction - z (3,) [T], Jacobians w.r.t. (X, D[, s]).

    ``field``: a :func:`coil_model` function; ``R_MB``: R_BM^T or None (identity);
    ``frame`` "M" (with R_MB None: the body frame B) or "W"; ``ks``: scale key or None;
    ``rows``: the informative axes (None: all three), the error's and Jacobians' rows.
    Other factors call it with z = 0 for the prediction itself (and its Jacobians when
    ``jacobians`` is a list to fill)."""
    TX = values.atPose3(kx).matrix()
    TD = values.atPose3(kd).matrix()
    R_WB = TX[:3, :3]
    R_WD = TD[:3, :3]
    r = (TX[:3, 3] - TD[:3, 3]) @ R_WD  # R_WD^T (t_WB - t_WD)
    B, J = field(r, jacobians is not None)
    if frame == "M":
        R_AD = R_WB.T @ R_WD  # A = B (body), or M below
        if R_MB is not None:
            R_AD = R_MB @ R_AD
    else:
        R_AD = R_WD  # A = W
    b_unit = R_AD @ B
    if ks is None:
        s = 1.0
        b = b_unit
    else:
        s = values.atVector(ks)[0]
        b = s * b_unit
    if jacobians is not None:
        JA = R_AD @ J  # d b_A / d r (unscaled)
        if ks is not None:
            JA *= s
        HX = np.zeros((3, 6))
        if frame == "M" and R_MB is None:
            HX[:, 3:] = JA @ R_AD.T  # dr/dv_X = R_DB = R_AD^T here
        else:
            HX[:, 3:] = JA @ (R_WD.T @ R_WB)  # dr/dv_X = R_DB
        Sb = skew(b)
        if frame == "M":
            # rotation of X: b_B -> b_B + [b_B]x w ; with b_M = R_MB b_B: [b_M]x R_MB w
            HX[:, :3] = Sb if R_MB is None else Sb @ R_MB
        HD = np.empty((3, 6))
        HD[:, :3] = JA @ skew(r) - Sb @ R_AD  # R_AD [B]x = [R_AD B]x R_AD
        HD[:, 3:] = -JA
        if rows is None:
            jacobians[0] = HX
            jacobians[1] = HD
            if ks is not None:
                jacobians[2] = b_unit.reshape(3, 1)
        else:  # (2-D float64 arrays of the error's k rows: GTSAM copies them as matrices)
            jacobians[0] = np.ascontiguousarray(HX[rows])
            jacobians[1] = np.ascontiguousarray(HD[rows])
            if ks is not None:
                jacobians[2] = b_unit[rows].reshape(-1, 1)
    return b - z if rows is None else (b - z)[rows]


def make_dipole_factor(
    key_pose: int,
    key_dock: int,
    coil_index: int,
    z: np.ndarray,
    cov: np.ndarray,
    beacon: Beacon,
    model: str | None = None,
    robust: str | None = "huber",
    k: float | None = None,
    R_BM: gtsam.Rot3 | None = None,
    frame: str = "M",
    key_scale: int | None = None,
) -> gtsam.CustomFactor:
    """Field factor of coil ``coil_index`` on (X = T_WB, D = T_WD[, s]).

    Parameters
    ----------
    z : (3,) signed peak field of the coil [T], in frame M (``frame="M"``) or W ("W").
    cov : (3, 3) its covariance [T^2] from the front end (an axis at ``CLIPPED_VAR``: left out).
    beacon, model : coil geometry and field model ("dipole", "loop"; None = beacon.model).
    robust, k : "huber" (k default 1.345), "cauchy" (2.3849) or None; k in sigmas.
    R_BM : fixed magnetometer misalignment (None = identity); only used for frame "M".
    key_scale : optional Vector1 key of a coil-moment scale s multiplying the field.
    """
    zz = np.asarray(z, dtype=float).reshape(-1)
    if zz.shape != (3,) or not np.isfinite(zz).all():
        raise EstimationError(f"coil {coil_index}: field measurement must be 3 finite numbers, got {z!r}")
    if frame not in ("M", "W"):
        raise EstimationError(f"frame must be 'M' or 'W', got {frame!r}")
    rows, c = informative_rows(cov, f"coil {coil_index}: every axis of the field measurement")
    noise = robustify(gaussian_noise(c, f"coil {coil_index} field"), robust, k)
    R_MB = magnetometer_from_body(R_BM) if frame == "M" else None
    field = coil_model(beacon, coil_index, model)
    keys = [key_pose, key_dock] + ([key_scale] if key_scale is not None else [])
    return gtsam.CustomFactor(noise, keys, partial(field_error, field, zz, R_MB, frame, key_pose, key_dock,
                                                   key_scale, rows))
