"""Motion factors: speed limit on the world velocity, depth from pressure, ArUco pose prior.

Frames per docs/data-contract.md: X = T_WB (Pose3), V = world velocity of B (Vector3, m/s),
D = T_WD.
W's z is up, so depth below the surface is d = d_W - z_WB, where d_W is the depth of W's
origin (the dock at the handshake), known or estimated as a Vector1 variable.
"""

from __future__ import annotations

from functools import lru_cache, partial

import gtsam
import numpy as np

from emfusion.config import Depth
from emfusion.errors import EstimationError
from emfusion.factors.dipole import gaussian_noise, robustify


@lru_cache(maxsize=256)
def _isotropic(n: int, sigma: float) -> gtsam.noiseModel.Isotropic:
    """Isotropic noise model (immutable, so shared by the factors that use it)."""
    return gtsam.noiseModel.Isotropic.Sigma(n, sigma)


def _speed_error(vmax, kv, this, values, jacobians):
    v = values.atVector(kv)
    s = float(np.sqrt(v @ v))
    if s > vmax:
        if jacobians is not None:
            jacobians[0] = (v / s).reshape(1, 3)
        return np.array([s - vmax])
    if jacobians is not None:
        jacobians[0] = np.zeros((1, 3))
    return np.zeros(1)


def make_speed_limit_factor(key_vel: int, max_speed: float, sigma: float = 0.02) -> gtsam.CustomFactor:
    """Soft hinge on the world speed: error max(0, |V| - max_speed) [m/s], std ``sigma``.

    One-sided, so it adds nothing below the limit (zero Jacobian there). Put it on the
    world velocity V_k, not the dock-relative one (dock heave makes that larger).
    """
    if not max_speed > 0 or not sigma > 0:
        raise EstimationError(f"speed limit needs max_speed > 0 and sigma > 0, got {max_speed}, {sigma}")
    return gtsam.CustomFactor(_isotropic(1, float(sigma)), [key_vel], partial(_speed_error, float(max_speed), key_vel))


def pressure_to_depth(pressure_pa: np.ndarray | float, depth: Depth) -> np.ndarray:
    """Depth below the surface [m] from absolute pressure [Pa]: (p - p_atm) / (rho g)."""
    p = np.asarray(pressure_pa, dtype=float)
    return (p - depth.atmospheric_pressure_pa) / (depth.water_density * depth.gravity)


def depth_sigma(depth: Depth) -> float:
    """Std of one depth measurement [m] from the pressure noise [Pa]."""
    return depth.noise_std_pa / (depth.water_density * depth.gravity)


def _depth_error(d_meas, d_w, kx, ko, this, values, jacobians):
    T = values.atPose3(kx).matrix()
    o = values.atVector(ko)[0] if ko is not None else d_w
    if jacobians is not None:
        H = np.zeros((1, 6))
        H[0, 3:] = -T[2, :3]  # d t_z / d v = row z of R_WB
        jacobians[0] = H
        if ko is not None:
            jacobians[1] = np.ones((1, 1))
    return np.array([o - T[2, 3] - d_meas])


def make_depth_factor(key_pose: int, depth_m: float, sigma_m: float,
                      key_origin_depth: int | None = None, origin_depth_m: float = 0.0) -> gtsam.CustomFactor:
    """Depth factor on X: error (d_W - z_WB) - depth_m [m].

    d_W (depth of W's origin) is ``origin_depth_m`` or, with ``key_origin_depth``, a
    Vector1 variable estimated from the data (nothing else fixes it).
    """
    if not np.isfinite(depth_m) or not sigma_m > 0:
        raise EstimationError(f"depth factor needs a finite depth and sigma > 0, got {depth_m}, {sigma_m}")
    noise = _isotropic(1, float(sigma_m))
    keys = [key_pose] + ([key_origin_depth] if key_origin_depth is not None else [])
    fn = partial(_depth_error, float(depth_m), float(origin_depth_m), key_pose, key_origin_depth)
    return gtsam.CustomFactor(noise, keys, fn)


def make_aruco_factor(key_dock: int, key_pose: int, T_DB: gtsam.Pose3, cov: np.ndarray,
                      robust: str | None = None, k: float | None = None) -> gtsam.BetweenFactorPose3:
    """ArUco relative-pose prior: BetweenFactorPose3(D, X, T_DB), error Log(T_DB^-1 T_WD^-1 T_WB).

    ``cov`` (6, 6) is in GTSAM's Pose3 tangent order (rotation rad, then translation m),
    about T_DB on the right; reorder a ROS-order (x, y, z, rx, ry, rz) covariance first.
    """
    noise = robustify(gaussian_noise(cov, "ArUco pose prior"), robust, k)
    return gtsam.BetweenFactorPose3(key_dock, key_pose, T_DB, noise)
