"""A marker sighting taken between keyframes: the ArUco pose prior moved to its own stamp.

A sighting stamped t_k + dt measures T_DB(t_k + dt). Attached to keyframe k, the prior
predicts the poses at the sighting's stamp from keyframe k's velocities: the vehicle at
p_WB + V dt (world velocity V, m/s), the dock at p_WD + (0, 0, hdot dt) (heave rate hdot =
H[0], m/s); orientations held (rates x 0.05 s are below a sighting's attitude std). Error
T_meas.localCoordinates(T_DB,pred) (BetweenFactorPose3's), covariance in GTSAM's Pose3
tangent (rotation, translation). The alternative, inflating the position covariance by
(v_max dt)^2, made every sighting 7.5 mm wide when keyframes and camera frames sit 0.05 s
apart (0.15 m/s speed limit), against ~1 mm for the sighting itself at 1.4 m.

Jacobians are central differences on GTSAM's retract (a sighting per second: ~0.3 ms).
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from emfusion.factors.dipole import gaussian_noise, robustify

_H = 1e-6


def _predict(dt, x: gtsam.Pose3, d: gtsam.Pose3, v: np.ndarray, h: np.ndarray) -> gtsam.Pose3:
    xs = gtsam.Pose3(x.rotation(), x.translation() + np.asarray(v) * dt)
    ds = gtsam.Pose3(d.rotation(), d.translation() + np.array([0.0, 0.0, float(h[0]) * dt]))
    return ds.between(xs)


def _sighting_error(T_meas, dt, kd, kx, kv, kh, this, values, jacobians):
    d, x = values.atPose3(kd), values.atPose3(kx)
    v, h = values.atVector(kv), values.atVector(kh)

    def err(d_, x_, v_, h_):
        return T_meas.localCoordinates(_predict(dt, x_, d_, v_, h_))

    e = err(d, x, v, h)
    if jacobians is not None:
        out = [np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 3)), np.zeros((6, len(h)))]
        for i in range(6):
            dx = np.zeros(6)
            dx[i] = _H
            out[0][:, i] = (err(d.retract(dx), x, v, h) - err(d.retract(-dx), x, v, h)) / (2 * _H)
            out[1][:, i] = (err(d, x.retract(dx), v, h) - err(d, x.retract(-dx), v, h)) / (2 * _H)
        for i in range(3):
            dv = np.zeros(3)
            dv[i] = _H
            out[2][:, i] = (err(d, x, v + dv, h) - err(d, x, v - dv, h)) / (2 * _H)
        dh = np.zeros(len(h))
        dh[0] = _H
        out[3][:, 0] = (err(d, x, v, h + dh) - err(d, x, v, h - dh)) / (2 * _H)
        for j in range(4):
            jacobians[j] = out[j]
    return e


def make_sighting_factor(key_dock: int, key_pose: int, key_vel: int, key_heave: int,
                         T_DB: gtsam.Pose3, cov: np.ndarray, dt_s: float,
                         robust: str | None = None, k: float | None = None) -> gtsam.CustomFactor:
    """Marker sighting T_DB at keyframe time + ``dt_s`` on (D_k, X_k, V_k, H_k) (see module)."""
    noise = robustify(gaussian_noise(cov, "marker sighting"), robust, k)
    fn = partial(_sighting_error, T_DB, float(dt_s), key_dock, key_pose, key_vel, key_heave)
    return gtsam.CustomFactor(noise, [key_dock, key_pose, key_vel, key_heave], fn)
