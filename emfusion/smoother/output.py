"""Smoother outputs: per-keyframe estimates (relative pose + covariance, dock heave,
velocity, health) and their conversion to :class:`~emfusion.io.estimates.PoseEstimates`.

Relative pose T_DB = T_WD^-1 T_WB: position r (m, in D), attitude R_DB, covariance in ROS
order (x, y, z, rot x, rot y, rot z) read in the dock frame. Velocity is the vehicle's
world velocity V (m/s, frame W: the controller's frame; W = dock frame at the handshake).
Health bits (:class:`emfusion.types.Health`): IMU_ONLY (no field factor for
``field_timeout_s``), SATURATED (magnetometer saturated within the last second), LARGE_COV
(position std > ``valid_max_std_m``, also clears ``valid``), NONFINITE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from emfusion.io.estimates import PoseEstimates
from emfusion.types import Health

_I6 = np.eye(6)

IMU_ONLY, SATURATED, LARGE_COV, NONFINITE = (int(Health.IMU_ONLY), int(Health.SATURATED),
                                             int(Health.LARGE_COV), int(Health.NONFINITE))


@dataclass
class Estimate:
    """One keyframe's estimate (see the module docstring for frames and units)."""

    t_ns: int
    r_D: np.ndarray  # (3,)
    q_DB: np.ndarray  # (4,) xyzw
    cov: np.ndarray  # (6, 6) ROS order, dock frame
    velocity_W: np.ndarray  # (3,)
    dock_z: float
    heave_rate: float
    valid: bool
    health: Health

    @property
    def position_std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov)[:3], 0.0, None))

    def health_names(self) -> list[str]:
        """The names of the health bits set, lower case (e.g. ["imu_only"])."""
        return [b.name.lower() for b in Health if self.health & b]


def make_estimate(t_ns: int, x: gtsam.Pose3, d: gtsam.Pose3, vel: np.ndarray, h: float,
                  joint: np.ndarray, valid_max_std_m: float, field_stale: bool = False,
                  saturated: bool = False) -> Estimate:
    """Estimate from X = T_WB, D = T_WD and their joint (12, 12) GTSAM covariance."""
    T = d.between(x)
    rot = T.rotation()
    R = rot.matrix()
    # the covariance of T_DB (xi_T = xi_X - Ad(T^-1) xi_D) in ROS order, inlined (hot path)
    J = np.empty((6, 12))
    J[:, :6] = _I6
    np.negative(T.inverse().AdjointMap(), out=J[:, 6:])
    Z = np.zeros((6, 6))
    Z[:3, 3:] = R  # ROS order (translation first), rotated into the dock frame
    Z[3:, :3] = R
    ZJ = Z @ J
    cov = ZJ @ joint @ ZJ.T
    cov = 0.5 * (cov + cov.T)
    r = np.asarray(T.translation(), dtype=float)
    q = rot.toQuaternion().coeffs()  # (x, y, z, w)
    q = (q if q[3] >= 0 else -q) / math.sqrt(q.dot(q))  # = np.linalg.norm(q), without its wrapper
    health = (IMU_ONLY if field_stale else 0) | (SATURATED if saturated else 0)
    # all finite iff the sum is (a NaN or inf propagates); exact check only if it is not
    ok = math.isfinite(float(r.sum()) + float(cov.sum())) or bool(
        np.isfinite(r).all() and np.isfinite(cov).all())
    if not ok:
        health |= NONFINITE
    elif math.sqrt(max(max(cov[0, 0], cov[1, 1], cov[2, 2]), 0.0)) > valid_max_std_m:
        health |= LARGE_COV
        ok = False
    return Estimate(int(t_ns), r, q, cov, np.asarray(vel, dtype=float).copy(),
                    float(d.translation()[2]), float(h), ok, Health(health))


class EstimateLog:
    """Emitted estimates: the last one always, all of them when ``keep``."""

    def __init__(self, keep: bool = True) -> None:
        self.keep = keep
        self.rows: list[Estimate] = []
        self.last: Estimate | None = None

    def append(self, e: Estimate) -> None:
        self.last = e
        if self.keep:
            self.rows.append(e)

    def __len__(self) -> int:
        return len(self.rows)

    def to_pose_estimates(self, label: str) -> PoseEstimates:
        return to_pose_estimates(self.rows, label)


def to_pose_estimates(rows: list[Estimate], label: str) -> PoseEstimates:
    n = len(rows)
    if n == 0:
        return PoseEstimates(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)),
                             np.zeros((0, 6, 6)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool),
                             label)
    return PoseEstimates(
        t_ns=np.array([e.t_ns for e in rows], dtype=np.int64),
        position=np.array([e.r_D for e in rows]), quat_DB=np.array([e.q_DB for e in rows]),
        cov=np.array([e.cov for e in rows]), velocity=np.array([e.velocity_W for e in rows]),
        dock_z=np.array([e.dock_z for e in rows]), valid=np.array([e.valid for e in rows]),
        label=label)


def health_array(rows: list[Estimate]) -> np.ndarray:
    return np.array([e.health for e in rows], dtype=np.int64)
