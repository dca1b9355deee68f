"""The handshake: the vehicle's pose in the dock frame when EM navigation starts.

Vision: the first few consecutive camera frames in which the dock's markers are seen (and,
when a signal test is given, the beacon is above the activation threshold) are averaged
(:func:`find_handshake`). Manual: a user-given position, optional yaw and stamp
(``--init-position X,Y,Z --init-yaw DEG --init-time S``), as in the paper's lab test,
which was initialised from its first measurement point (:func:`manual_handshake`).

Covariances are 6x6 in ROS order (x, y, z, rot x, rot y, rot z): position of the
magnetometer in D (m), and the attitude perturbation R_DB = Exp(dphi) R_DB_hat with dphi
expressed in D (rad).
"""

from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from emfusion.config import Config
from emfusion.dive import Dive
from emfusion.errors import DiveError, EstimationError
from emfusion.geometry import matrix_to_quat, matrix_to_rpy, rot_z

log = logging.getLogger(__name__)

# Errors of consecutive frames of a hovering vehicle are mostly the same (same view, same
# view-dependent corner biases; measured in tests/test_aruco.py): the averaged covariance
# is cov * (RHO + (1 - RHO) / n). Averaging mainly guards against one bad frame.
FRAME_CORRELATION = 0.8
GATE_SIGMA = 5.0  # frames further apart than this (plus allowed motion) are not averaged
MAX_TURN_RATE = 0.3  # rad/s of relative yaw/roll/pitch allowed between averaged frames


@dataclass
class Handshake:
    """Pose of B in D at ``t_ns``; ``cov`` in ROS order (see module docstring)."""

    t_ns: int
    r_D: np.ndarray  # (3,) magnetometer position in D, m
    R_DB: np.ndarray  # (3, 3) body attitude in D
    yaw_rad: float  # the body's yaw in D
    cov: np.ndarray  # (6, 6)
    marker_ids: tuple[int, ...] = ()
    source: str = "aruco"  # "aruco" or "manual"
    n_frames: int = 0
    reprojection_rms_px: float = float("nan")

    def cov_gtsam(self) -> np.ndarray:
        """Covariance of gtsam.Pose3(R_DB, r_D) in its tangent: (omega, v), both in B."""
        T = np.zeros((6, 6))
        T[:3, 3:] = self.R_DB.T  # omega_B = R^T dphi_D
        T[3:, :3] = self.R_DB.T  # v_B = R^T dr_D
        return T @ self.cov @ T.T

    def to_dict(self, t0_ns: int | None = None) -> dict[str, Any]:
        """JSON-ready summary (stamps in ns; times relative to ``t0_ns`` when given)."""
        rpy = matrix_to_rpy(self.R_DB)
        R_BD = self.R_DB.T
        d: dict[str, Any] = {
            "source": self.source,
            "stamp_ns": int(self.t_ns),
            "position_m": [float(x) for x in self.r_D],
            "position_std_m": [float(math.sqrt(max(v, 0.0))) for v in np.diag(self.cov)[:3]],
            "orientation_xyzw": [float(x) for x in matrix_to_quat(self.R_DB)],
            "body_rpy_in_dock_deg": [float(x) for x in np.degrees(rpy)],
            "body_yaw_in_dock_deg": float(np.degrees(self.yaw_rad)),
            "dock_yaw_in_body_deg": float(np.degrees(math.atan2(R_BD[1, 0], R_BD[0, 0]))),
            "yaw_std_deg": float(np.degrees(math.sqrt(max(self.cov[5, 5], 0.0)))),
            "covariance_ros": [[float(x) for x in row] for row in self.cov],
            "markers": [int(i) for i in self.marker_ids],
            "frames_averaged": int(self.n_frames),
        }
        if t0_ns is not None:
            d["time_s"] = (int(self.t_ns) - int(t0_ns)) * 1e-9
        if self.source == "aruco":
            d["reprojection_rms_px"] = float(self.reprojection_rms_px)
        return d


# ----------------------------------------------------------------------------- manual

def manual_handshake(position, t_ns: int, yaw: float | None = None,
                     R_DB: np.ndarray | None = None, position_std_m: float = 0.01,
                     rotation_std_rad: float = math.radians(2.0)) -> Handshake:
    """A user-given handshake: magnetometer ``position`` in D (m) at ``t_ns``.

    Attitude: ``R_DB`` if given, else a level body with ``yaw`` (rad, the body's yaw in D),
    else unknown: identity with a rotation std of pi (uninformative; the caller must get
    the attitude elsewhere).
    """
    r = np.asarray(position, dtype=float).reshape(-1)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise EstimationError(f"handshake position must be 3 finite numbers (m), got {position!r}")
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * position_std_m**2
    if R_DB is not None:
        R = np.asarray(R_DB, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise EstimationError("handshake R_DB must be a 3x3 rotation matrix")
        cov[3:, 3:] = np.eye(3) * rotation_std_rad**2
    elif yaw is not None:
        if not math.isfinite(yaw):
            raise EstimationError(f"handshake yaw must be finite, got {yaw!r}")
        R = rot_z(yaw)
        cov[3:, 3:] = np.eye(3) * rotation_std_rad**2
    else:
        R = np.eye(3)
        cov[3:, 3:] = np.eye(3) * math.pi**2
    return Handshake(t_ns=int(t_ns), r_D=r, R_DB=R, yaw_rad=float(matrix_to_rpy(R)[2]),
                     cov=cov, source="manual")


def truth_handshake(truth, t_s: float = 0.0, rng: np.random.Generator | None = None) -> Handshake:
    """Manual handshake from simulated truth ``t_s`` after its start (magnetometer position
    and attitude), plus, when ``rng`` is given, one draw from the handshake's own covariance
    (1 cm, 2 deg): what a vision handshake would deliver, without rendering frames."""
    from emfusion.geometry import quat_to_matrix, so3_exp

    k = int(np.searchsorted(truth.t_ns, truth.t_ns[0] + round(t_s * 1e9)))
    k = min(k, len(truth.t_ns) - 1)
    hs = manual_handshake(truth.r_D[k], int(truth.t_ns[k]), R_DB=quat_to_matrix(truth.q_DB[k]))
    if rng is not None:
        d = rng.multivariate_normal(np.zeros(6), hs.cov)
        hs.r_D = hs.r_D + d[:3]
        hs.R_DB = so3_exp(d[3:]) @ hs.R_DB
    return hs


# ----------------------------------------------------------------------------- vision

def _average(views: list) -> Handshake:
    """Average consistent per-frame BodyInDock estimates into one Handshake."""
    n = len(views)
    r = np.mean([v.r_D for v in views], axis=0)
    U, _, Vt = np.linalg.svd(np.sum([v.R_DB for v in views], axis=0))  # chordal L2 mean
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    cov = np.mean([v.cov for v in views], axis=0) * (FRAME_CORRELATION
                                                      + (1.0 - FRAME_CORRELATION) / n)
    t0 = views[0].t_ns
    t = t0 + round(float(np.mean([v.t_ns - t0 for v in views])))
    ids = tuple(sorted({i for v in views for i in v.marker_ids}))
    rms = float(np.sqrt(np.mean([v.reprojection_rms_px**2 for v in views])))
    return Handshake(t_ns=t, r_D=r, R_DB=R, yaw_rad=float(matrix_to_rpy(R)[2]), cov=cov,
                     marker_ids=ids, source="aruco", n_frames=n, reprojection_rms_px=rms)


def _consistent(a, b, cfg: Config) -> bool:
    """Whether two frames' poses agree within 5 sigma plus the motion allowed between them.

    A gate against a wrong (mirrored) single-marker solution, not a test of stillness:
    the dock heaves, so consecutive poses legitimately differ by more than their noise.
    """
    from emfusion.geometry import so3_log

    dt = abs(a.t_ns - b.t_ns) * 1e-9
    dr = float(np.linalg.norm(a.r_D - b.r_D))
    dphi = float(np.linalg.norm(so3_log(a.R_DB @ b.R_DB.T)))
    S = a.cov + b.cov
    sr = math.sqrt(max(np.trace(S[:3, :3]), 0.0))
    sphi = math.sqrt(max(np.trace(S[3:, 3:]), 0.0))
    return (dr <= GATE_SIGMA * sr + 2.0 * cfg.limits.max_speed_m_s * dt
            and dphi <= GATE_SIGMA * sphi + MAX_TURN_RATE * dt)


def find_handshake(dive: Dive, cfg: Config, snr_ok: Callable[[int], bool] | None = None,
                   n_frames: int = 5, max_span_s: float = 1.0,
                   t_min_ns: int | None = None) -> Handshake:
    """Vision handshake from the dive's camera frames.

    The first frame stamped >= ``t_min_ns`` in which the dock's markers are detected and
    ``snr_ok(t_ns)`` holds (when given) starts the handshake; up to ``n_frames``
    consecutive such frames within ``max_span_s`` that agree with it (within noise and the
    motion the limits allow) are averaged, stamped at their mean time (exact for uniform
    relative motion). Raises
    :class:`EstimationError` when no frame qualifies.
    """
    from emfusion.frontend.aruco import body_in_dock, observe_frame

    frames = [f for f in dive.images if t_min_ns is None or f.t_ns >= t_min_ns]
    if not frames:
        where = "" if t_min_ns is None else " at or after the --init-time"
        raise EstimationError(
            f"{dive.source}: no camera frames on {cfg.topics.image}{where}; "
            "give --init-position X,Y,Z (and --init-yaw DEG) for a manual handshake")
    views: list = []
    seen = weak = 0
    for f in frames:
        if views and (f.t_ns - views[0].t_ns) * 1e-9 > max_span_s:
            break
        try:
            obs = observe_frame(f, cfg, dive.camera_info)
        except DiveError as e:
            log.warning("%s: skipping camera frame: %s", dive.source, e)
            obs = None
        good = obs is not None
        if good:
            seen += 1
            if snr_ok is not None and not snr_ok(int(f.t_ns)):
                weak += 1
                good = False
        if not good:
            if views:
                break  # the run of consecutive good frames ended
            continue
        view = body_in_dock(obs, cfg)
        if views and not _consistent(view, views[0], cfg):
            break
        views.append(view)
        if len(views) >= n_frames:
            break
    if not views:
        if seen and weak == seen:
            raise EstimationError(
                f"{dive.source}: markers seen in {seen} frames but the beacon signal was "
                "below the activation threshold in all of them")
        raise EstimationError(
            f"{dive.source}: no frame of {len(frames)} on {cfg.topics.image} shows the "
            f"dock's markers ({cfg.markers.dictionary}, ids "
            f"{[m.id for m in cfg.markers.markers]}); give --init-position for a manual "
            "handshake")
    hs = _average(views)
    log.info("handshake at %d ns from %d frame(s), markers %s", hs.t_ns, hs.n_frames,
             list(hs.marker_ids))
    return hs


# ----------------------------------------------------------------------------- CLI glue

def parse_position(text: str) -> tuple[float, float, float]:
    """Parse ``X,Y,Z`` (metres) for --init-position; argparse.ArgumentTypeError if bad."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(
            f"expected X,Y,Z: three comma-separated finite numbers in metres "
            f"(e.g. 1.4,0,0), got {text!r}")
    return vals  # type: ignore[return-value]


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def add_init_arguments(parser: argparse.ArgumentParser) -> None:
    """Add --init-position, --init-yaw, --init-time (manual or delayed handshake)."""
    g = parser.add_argument_group("handshake")
    g.add_argument("--init-position", type=parse_position, metavar="X,Y,Z",
                   help="manual handshake: magnetometer position in the dock frame, m "
                        "(skips the ArUco handshake)")
    g.add_argument("--init-yaw", type=_finite_float, metavar="DEG",
                   help="with --init-position: the body's yaw in the dock frame, degrees")
    g.add_argument("--init-time", type=_finite_float, metavar="SECONDS",
                   help="handshake time relative to the first magnetometer stamp, s "
                        "(with --init-position: its stamp; else: search frames from here)")


def handshake_from_args(args: argparse.Namespace, dive: Dive, cfg: Config,
                        snr_ok: Callable[[int], bool] | None = None,
                        n_frames: int = 5) -> Handshake:
    """Manual handshake when --init-position is given, else the ArUco handshake.

    Without --init-position, --init-time (if given) is where the frame search starts.
    """
    pos = getattr(args, "init_position", None)
    yaw = getattr(args, "init_yaw", None)
    t_rel = getattr(args, "init_time", None)
    if isinstance(pos, str):
        try:
            pos = parse_position(pos)
        except argparse.ArgumentTypeError as e:
            raise EstimationError(f"--init-position: {e}") from None
    t_ns = None if t_rel is None else dive.t0_ns + round(float(t_rel) * 1e9)
    if pos is not None:
        return manual_handshake(pos, dive.t0_ns if t_ns is None else t_ns,
                                yaw=None if yaw is None else math.radians(float(yaw)))
    if yaw is not None:
        raise EstimationError("--init-yaw needs --init-position (a manual handshake)")
    return find_handshake(dive, cfg, snr_ok=snr_ok, n_frames=n_frames, t_min_ns=t_ns)
