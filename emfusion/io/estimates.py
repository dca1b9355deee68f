"""Estimate output: relative pose, dock heave and velocity as ROS 2 messages in an MCAP.

For each estimate set with label L, under a prefix P (default ``/emfusion``):

- ``P/L/pose``: geometry_msgs/msg/PoseWithCovarianceStamped, frame_id ``dock``: position
  r(t) (the magnetometer's position in D, m), orientation R_DB(t) (xyzw), covariance
  (6x6 row-major) in ROS order (x, y, z, rot x, rot y, rot z);
- ``P/L/dock``: geometry_msgs/msg/PointStamped, frame_id ``world``: (0, 0, z_WD(t)), the
  dock's heave, when the set has ``dock_z``;
- ``P/L/velocity``: geometry_msgs/msg/Vector3Stamped (frame_id ``velocity_frame``,
  default ``world``), when the set has ``velocity``.

Only samples with ``valid`` set (and finite values) are written. Viewable in Foxglove,
readable by ``evo_ape mcap`` / ``evo_traj mcap``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emfusion.errors import DiveError
from emfusion.io.mcap_writer import RosMcapWriter, header_f64_messages
from emfusion.io.messages import RosMcapReader, stamp_to_ns

logger = logging.getLogger(__name__)

POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
DOCK_TYPE = "geometry_msgs/msg/PointStamped"
VEL_TYPE = "geometry_msgs/msg/Vector3Stamped"
_SWAP = np.array([3, 4, 5, 0, 1, 2])


@dataclass
class PoseEstimates:
    """A time series of relative-pose estimates (one estimator's output)."""

    t_ns: np.ndarray  # (N,) int64 header stamps; the estimate describes the state at t
    position: np.ndarray  # (N, 3) r in D, m
    quat_DB: np.ndarray  # (N, 4) xyzw, R_DB
    cov: np.ndarray  # (N, 6, 6) ROS order (x, y, z, rot x, rot y, rot z), dock frame
    velocity: np.ndarray | None = None  # (N, 3) m/s in ``velocity_frame``
    dock_z: np.ndarray | None = None  # (N,) m, z_WD (heave)
    valid: np.ndarray | None = None  # (N,) bool; None means all valid
    label: str = "estimate"
    velocity_frame: str = "world"

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        n = len(self.t_ns)
        self.position = np.asarray(self.position, dtype=np.float64).reshape(n, 3)
        self.quat_DB = np.asarray(self.quat_DB, dtype=np.float64).reshape(n, 4)
        self.cov = np.asarray(self.cov, dtype=np.float64).reshape(n, 6, 6)
        if self.velocity is not None:
            self.velocity = np.asarray(self.velocity, dtype=np.float64).reshape(n, 3)
        if self.dock_z is not None:
            self.dock_z = np.asarray(self.dock_z, dtype=np.float64).reshape(n)
        self.valid = (np.ones(n, bool) if self.valid is None
                      else np.asarray(self.valid, dtype=bool).reshape(n))

    def topic(self, prefix: str = "/emfusion", what: str = "pose") -> str:
        return f"{prefix.rstrip('/')}/{self.label}/{what}"


def gtsam_cov_to_ros(cov: np.ndarray, R_DB: np.ndarray | None = None) -> np.ndarray:
    """GTSAM Pose3 covariance (rotation first, translation second) -> ROS order.

    Without ``R_DB`` only the blocks are swapped. GTSAM's Pose3 tangent is in the body
    frame (T' = T Exp(xi)); ROS PoseWithCovariance is read in the parent frame (here the
    dock frame, fixed axes), so pass ``R_DB`` ((3, 3) or (N, 3, 3)) to also rotate both
    blocks: Sigma_D = diag(R, R) Sigma_B diag(R, R)^T. Works on (6, 6) or (N, 6, 6).
    """
    cov = np.asarray(cov, dtype=np.float64)
    if R_DB is not None:
        cov = _rotate(cov, np.asarray(R_DB, dtype=np.float64))
    return cov[..., _SWAP, :][..., :, _SWAP]


def ros_cov_to_gtsam(cov: np.ndarray, R_DB: np.ndarray | None = None) -> np.ndarray:
    """Inverse of :func:`gtsam_cov_to_ros` (ROS order, dock frame -> GTSAM order, body)."""
    cov = np.asarray(cov, dtype=np.float64)[..., _SWAP, :][..., :, _SWAP]
    if R_DB is not None:
        cov = _rotate(cov, np.swapaxes(np.asarray(R_DB, dtype=np.float64), -1, -2))
    return cov


def _rotate(cov: np.ndarray, R: np.ndarray) -> np.ndarray:
    Z = np.zeros(R.shape[:-2] + (6, 6))
    Z[..., :3, :3] = R
    Z[..., 3:, 3:] = R
    return Z @ cov @ np.swapaxes(Z, -1, -2)


def write_estimates(path: str | Path, estimates: PoseEstimates | list[PoseEstimates],
                    topic_prefix: str = "/emfusion") -> None:
    """Write one or more estimate sets to an MCAP file (see the module docstring)."""
    sets = [estimates] if isinstance(estimates, PoseEstimates) else list(estimates)
    labels = [e.label for e in sets]
    if len(set(labels)) != len(labels):
        raise DiveError(f"{path}: estimate labels must be unique, got {labels}")
    events = []
    for k, e in enumerate(sets):
        ok = e.valid & np.all(np.isfinite(e.position), 1) & np.all(np.isfinite(e.quat_DB), 1)
        for i in np.flatnonzero(ok):
            events.append((int(e.t_ns[i]), k, int(i)))
        if (~ok & e.valid).any():
            logger.warning("%s: %d valid %s estimates with non-finite pose not written", path,
                           int((~ok & e.valid).sum()), e.label)
    events.sort()
    cdr = [_encoded(e) for e in sets]
    with RosMcapWriter(path) as w:
        for t, k, i in events:
            e, (pose, dock, vel) = sets[k], cdr[k]
            w.write_cdr(e.topic(topic_prefix), POSE_TYPE, pose[i], t)
            if dock is not None and dock[i] is not None:
                w.write_cdr(e.topic(topic_prefix, "dock"), DOCK_TYPE, dock[i], t)
            if vel is not None and vel[i] is not None:
                w.write_cdr(e.topic(topic_prefix, "velocity"), VEL_TYPE, vel[i], t)


def _encoded(e: PoseEstimates) -> tuple[list, list | None, list | None]:
    """CDR bytes of every sample's pose, heave and velocity messages (None where not
    finite); the rows that are not written get placeholders that are never used."""
    n = len(e.t_ns)
    t = np.where(e.valid, e.t_ns, 0)
    vals = np.hstack([np.nan_to_num(e.position), np.nan_to_num(e.quat_DB), e.cov.reshape(n, 36)])
    pose = header_f64_messages(t, "dock", vals)
    dock = vel = None
    if e.dock_z is not None:
        z = np.column_stack([np.zeros((n, 2)), e.dock_z])
        dock = [m if ok else None for m, ok in zip(
            header_f64_messages(t, "world", np.nan_to_num(z)), np.isfinite(e.dock_z), strict=True)]
    if e.velocity is not None:
        ok = np.all(np.isfinite(e.velocity), axis=1)
        vel = [m if g else None for m, g in zip(
            header_f64_messages(t, e.velocity_frame, np.nan_to_num(e.velocity)), ok, strict=True)]
    return pose, dock, vel


def read_estimates(path: str | Path, topic: str) -> PoseEstimates:
    """Read the pose topic ``topic`` (``.../L/pose``) and its ``dock``/``velocity`` siblings.

    Samples are sorted by stamp; heave and velocity are matched to poses by exact stamp
    (NaN where a pose has none). Label is L. Raises DiveError if the topic is absent.
    """
    base = topic.removesuffix("/pose")
    dock_t, vel_t = f"{base}/dock", f"{base}/velocity"
    reader = RosMcapReader(path, [topic, dock_t, vel_t])
    poses: dict[int, tuple] = {}
    dock: dict[int, float] = {}
    vel: dict[int, list[float]] = {}
    vel_frame = "world"
    for raw in reader:
        m = raw.msg
        try:
            t = stamp_to_ns(m.header.stamp)
            if raw.topic == topic:
                pp, c = m.pose.pose, m.pose.covariance
                poses.setdefault(t, ([pp.position.x, pp.position.y, pp.position.z],
                                     [pp.orientation.x, pp.orientation.y, pp.orientation.z,
                                      pp.orientation.w], list(c)))
            elif raw.topic == dock_t:
                dock.setdefault(t, float(m.point.z))
            else:
                vel.setdefault(t, [m.vector.x, m.vector.y, m.vector.z])
                vel_frame = m.header.frame_id
        except (AttributeError, TypeError, ValueError) as exc:
            reader.issue(f"topic {raw.topic}, log time {raw.log_time_ns} ns: not a "
                         f"{POSE_TYPE}-family message ({exc!r}); skipped")
    if not poses:
        present = ", ".join(sorted(reader.channels)) or "none"
        raise DiveError(f"{reader.path}: no messages on estimate topic {topic}; "
                        f"topics present: {present}")
    ts = np.array(sorted(poses), dtype=np.int64)
    rows = [poses[int(t)] for t in ts]
    nan3 = [np.nan] * 3
    return PoseEstimates(
        t_ns=ts, position=np.array([r[0] for r in rows]), quat_DB=np.array([r[1] for r in rows]),
        cov=np.array([r[2] for r in rows]).reshape(-1, 6, 6),
        velocity=np.array([vel.get(int(t), nan3) for t in ts]) if vel else None,
        dock_z=np.array([dock.get(int(t), np.nan) for t in ts]) if dock else None,
        label=base.rsplit("/", 1)[-1], velocity_frame=vel_frame)


def list_estimate_topics(path: str | Path) -> list[str]:
    """Pose topics (PoseWithCovarianceStamped) in an MCAP file."""
    reader = RosMcapReader(path, topics=[])
    for _ in reader:
        pass
    return sorted(t for t, ty in reader.channels.items() if ty == POSE_TYPE)
