"""ArUco front end: detect the dock's markers and estimate the dock pose in the camera.

Pipeline per frame: :func:`decode_image` -> :func:`detect_markers` (``cv2.aruco`` with
sub-pixel corner refinement) -> :func:`estimate_dock_pose` (per-marker IPPE_SQUARE seeds,
then one Levenberg-Marquardt PnP on all corners of all visible markers in dock
coordinates, covariance sigma^2 (J^T J)^-1 from the reprojection residual) ->
:func:`body_in_dock` (through the extrinsic T_BC to the magnetometer position r_D and the
attitude R_DB, covariance propagated).

Frames: D dock, C camera (OpenCV optical), B body (magnetometer at B's origin); marker
frame Mk: x right, y up, z out of the face, centre at ``position_m`` in D.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from emfusion.config import Config
from emfusion.dive import CameraInfo, ImageFrame
from emfusion.errors import DiveError, EstimationError
from emfusion.geometry import matrix_to_rpy, rpy_to_matrix, skew

log = logging.getLogger(__name__)

# Prior corner noise (px) pooled with the residual estimate: with one marker the residual
# has only 2 degrees of freedom, far too few to estimate sigma on its own. The edge-fit
# corners of rendered frames err by about 0.06 px (tests/test_aruco.py).
CORNER_SIGMA_PX = 0.08
PRIOR_DOF = 8.0
MAX_VIEW_ANGLE_DEG = 60.0
STEEP_RMS_FACTOR = 2.0
SUPPORTED_DISTORTION = ("plumb_bob", "rational_polynomial", "")


@dataclass
class DockObservation:
    """Dock pose in the camera frame from one image.

    ``cov`` is 6x6, rotation first: (dtheta, dp) with R_CD = Exp(dtheta) R_CD_hat and
    p_CD = p_CD_hat + dp, both expressed in C (radians, metres).
    """

    t_ns: int
    R_CD: np.ndarray
    p_CD: np.ndarray
    cov: np.ndarray
    marker_ids: tuple[int, ...]
    reprojection_rms_px: float


@dataclass
class BodyInDock:
    """Magnetometer position r_D (m) and attitude R_DB from one observation.

    ``cov`` is 6x6 in ROS order (x, y, z, rot x, rot y, rot z): position in D and the
    rotation perturbation R_DB = Exp(dphi) R_DB_hat with dphi expressed in D.
    """

    t_ns: int
    r_D: np.ndarray
    R_DB: np.ndarray
    cov: np.ndarray
    marker_ids: tuple[int, ...]
    reprojection_rms_px: float

    @property
    def yaw_rad(self) -> float:
        """The body's yaw in D (ROS roll-pitch-yaw of R_DB)."""
        return float(matrix_to_rpy(self.R_DB)[2])


# ----------------------------------------------------------------------------- images

_RAW = {"mono8": (1, np.uint8), "8uc1": (1, np.uint8), "mono16": (1, np.uint16),
        "16uc1": (1, np.uint16), "bgr8": (3, np.uint8), "rgb8": (3, np.uint8),
        "bgra8": (4, np.uint8), "rgba8": (4, np.uint8)}


def decode_image(frame: ImageFrame) -> np.ndarray:
    """Grey (H, W) uint8 image from CompressedImage bytes (jpeg/png) or raw Image data."""
    fmt = (frame.format or "").lower()
    raw = fmt.split(";")[0].strip()
    if raw in _RAW and frame.width > 0 and "compressed" not in fmt:
        ch, dtype = _RAW[raw]
        buf = np.frombuffer(frame.data, dtype=dtype)
        n = frame.width * frame.height * ch
        if buf.size < n:
            raise DiveError(f"image at stamp {frame.t_ns}: {raw} data has {buf.size} values, "
                            f"expected {n} for {frame.width}x{frame.height}")
        # Rows may be padded (step > width * channels): take the row stride from the size.
        img = buf[: (buf.size // frame.height) * frame.height].reshape(frame.height, -1)
        img = img[:, : frame.width * ch].reshape(frame.height, frame.width, ch)
        if dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        if ch == 1:
            return np.ascontiguousarray(img[..., 0])
        code = {"bgr8": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY,
                "bgra8": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY}[raw]
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    if any(k in fmt for k in ("jpeg", "jpg", "png", "compressed")) or frame.width == 0:
        img = cv2.imdecode(np.frombuffer(frame.data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DiveError(f"image at stamp {frame.t_ns}: cannot decode {frame.format!r} "
                            f"({len(frame.data)} bytes)")
        return img
    raise DiveError(f"image at stamp {frame.t_ns}: unsupported encoding {frame.format!r} "
                    f"(supported: jpeg, png, {', '.join(_RAW)})")


# ----------------------------------------------------------------------------- intrinsics

def _usable_info(info: CameraInfo, size: tuple[int, int] | None) -> str | None:
    """Reason why a CameraInfo cannot be used, or None when it can."""
    K = np.asarray(info.K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        return "its K is zero or invalid (uncalibrated camera)"
    if (info.distortion_model or "").lower() not in SUPPORTED_DISTORTION:
        return f"distortion model {info.distortion_model!r} is not supported"
    if size is not None and info.width > 0 and (info.width, info.height) != size:
        return f"it is for {info.width}x{info.height} images"
    return None


def intrinsics(cfg: Config, camera_info: CameraInfo | None = None,
               image_size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera matrix K (3, 3) and distortion D for images of ``image_size`` (W, H).

    The dive's CameraInfo wins when ``cfg.camera.use_camera_info`` and it is usable;
    otherwise the config's intrinsics, if they are for that image size. Raises
    :class:`EstimationError` when neither applies.
    """
    reasons = []
    if cfg.camera.use_camera_info:
        if camera_info is None:
            reasons.append(f"the dive has no CameraInfo (topic {cfg.topics.camera_info})")
        else:
            why = _usable_info(camera_info, image_size)
            if why is None:
                return (np.asarray(camera_info.K, dtype=float).reshape(3, 3),
                        np.asarray(camera_info.D, dtype=float).ravel())
            reasons.append(f"the dive's CameraInfo is unusable: {why}")
            log.warning("ignoring CameraInfo: %s; falling back to %s [camera]", why, cfg.source)
    else:
        reasons.append("camera.use_camera_info is false")
    cam = cfg.camera
    if image_size is None or (cam.width, cam.height) == tuple(image_size):
        return cam.K, np.asarray(cam.distortion, dtype=float)
    reasons.append(f"the config's [camera] intrinsics ({cfg.source}) are for "
                   f"{cam.width}x{cam.height} images")
    w, h = image_size
    raise EstimationError(f"no camera intrinsics for {w}x{h} images: " + "; ".join(reasons))


# ----------------------------------------------------------------------------- detection

@functools.lru_cache(maxsize=8)
def make_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    """ArUco detector for a predefined dictionary name, with sub-pixel corner refinement."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 5
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.005
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return cv2.aruco.ArucoDetector(d, params)


def detect_markers(grey: np.ndarray, cfg: Config, K: np.ndarray | None = None,
                   D: np.ndarray | None = None) -> dict[int, np.ndarray]:
    """{marker id: (4, 2) corners TL, TR, BR, BL in pixels} for configured markers only.

    With intrinsics K, D the corners are further refined by :func:`refine_corners`.
    """
    det = make_detector(cfg.markers.dictionary)
    corners, ids, _ = det.detectMarkers(grey)
    known = {m.id for m in cfg.markers.markers}
    out: dict[int, np.ndarray] = {}
    if ids is None:
        return out
    cells = det.getDictionary().markerSize + 2
    for c, i in zip(corners, ids.ravel()):
        i = int(i)
        if i in known and i not in out:  # a duplicate id is a false detection: keep the first
            c = np.asarray(c, dtype=float).reshape(4, 2)
            if K is not None:
                Dk = np.zeros(5) if D is None else D
                # Twice: the detector's corner on a steeply viewed marker can be off by
                # several pixels; a second pass starts from the fitted edges.
                c1 = refine_corners(grey, c, K, Dk, cells)
                c2 = refine_corners(grey, c1, K, Dk, cells)
                c = c2 if np.max(np.linalg.norm(c2 - c1, axis=1)) < 0.5 else c1
            out[i] = c
    return out


def refine_corners(grey: np.ndarray, corners: np.ndarray, K: np.ndarray,
                   D: np.ndarray, cells: int = 6) -> np.ndarray:
    """Edge-fit refinement of one marker's (4, 2) corners (TL, TR, BR, BL, pixels).

    The outer edge of the black border is located along its normal at many points (the
    centroid of the dark-to-bright gradient, unbiased for a symmetric blur), a line is
    fitted to each side in undistorted pixel coordinates and adjacent lines are
    intersected. Far less biased than a 5-pixel ``cornerSubPix`` window on a blurred
    corner. ``cells`` is the marker's width in cells (bits + 2 border cells). Returns the
    input corners when a side cannot be fitted.
    """
    P = np.asarray(corners, dtype=float).reshape(4, 2)
    centre = P.mean(axis=0)
    side = np.linalg.norm(P - np.roll(P, -1, axis=0), axis=1)
    w = float(np.clip(0.6 * side.min() / cells, 1.0, 4.0))  # stay inside one cell
    offs = np.arange(-w, w + 1e-9, 0.25)
    mid_offs = 0.5 * (offs[1:] + offs[:-1])
    distorted = np.any(np.asarray(D) != 0.0)
    lines = []
    for k in range(4):
        a, b = P[k], P[(k + 1) % 4]
        L = float(np.linalg.norm(b - a))
        t = (b - a) / L
        n = np.array([-t[1], t[0]])
        if n @ (0.5 * (a + b) - centre) < 0:
            n = -n  # outward: black inside, white quiet border outside
        s = np.linspace(0.15, 0.85, max(8, int(0.7 * L))) * L
        pts = a + s[:, None, None] * t + offs[None, :, None] * n  # (m, J, 2)
        prof = cv2.remap(grey, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(float)
        g = np.diff(prof, axis=1)
        g = np.where(g > 0.2 * g.max(axis=1, keepdims=True), g, 0.0)
        gs = g.sum(axis=1)
        ok = gs > 20.0  # grey levels of contrast across the edge
        if ok.sum() < 4:
            return P
        e = (g[ok] @ mid_offs) / gs[ok]
        q = a + s[ok, None] * t + e[:, None] * n
        if distorted:
            q = cv2.undistortPoints(q.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
        c = q.mean(axis=0)
        _, _, vt = np.linalg.svd(q - c)
        normal = vt[1]
        lines.append(np.array([normal[0], normal[1], -normal @ c]))
    out = np.empty((4, 2))
    for k in range(4):  # corner k lies on sides k-1 and k
        x = np.cross(lines[k - 1], lines[k])
        if abs(x[2]) < 1e-12:
            return P
        out[k] = x[:2] / x[2]
    if distorted:
        xn = np.c_[(out - K[:2, 2]) / np.diag(K)[:2], np.ones(4)]
        out = cv2.projectPoints(xn, np.zeros(3), np.zeros(3), K, D)[0].reshape(4, 2)
    if np.max(np.linalg.norm(out - P, axis=1)) > max(2.0, 0.2 * side.min()):  # went astray
        return P
    return out


def marker_object_points(cfg: Config) -> dict[int, np.ndarray]:
    """{id: (4, 3) corners in D}, in the detector's TL, TR, BR, BL order (= IPPE_SQUARE's)."""
    h = 0.5 * cfg.markers.size_m
    local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    out = {}
    for m in cfg.markers.markers:
        R = rpy_to_matrix(*np.deg2rad(m.rpy_deg))
        out[m.id] = np.asarray(m.position_m, dtype=float) + local @ R.T
    return out


def _reprojection(X_D: np.ndarray, uv: np.ndarray, R_CD: np.ndarray, p_CD: np.ndarray,
                  K: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residual (2N,) projected - observed and its Jacobian (2N, 6) w.r.t. (dtheta, dp) in C."""
    Y = X_D @ R_CD.T + p_CD
    proj, jac = cv2.projectPoints(Y, np.zeros(3), np.zeros(3), K, D)
    res = (proj.reshape(-1, 2) - uv).ravel()
    A = jac[:, 3:6].reshape(-1, 2, 3)  # d uv / d p_C per point
    J = np.concatenate([A @ -np.stack([skew(y) for y in Y - p_CD]), A], axis=2)
    return res, J.reshape(-1, 6)


def _view_angles(detections, ids, local, K, D) -> dict[int, float]:
    """Angle (deg) between each marker's normal and the line of sight (IPPE pose)."""
    angles = {}
    for i in ids:
        try:
            ok, rv, tv = cv2.solvePnP(local, detections[i], K, D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        except cv2.error:
            continue
        if ok:
            n = cv2.Rodrigues(rv)[0][:, 2]
            t = tv.ravel()
            angles[i] = math.degrees(math.acos(np.clip(-n @ t / np.linalg.norm(t), -1, 1)))
    return angles


def _fit(detections, ids, obj, local, markers, K, D, t_ns):
    """Best refined PnP over all IPPE seeds of the markers ``ids``: (rss, R_CD, p_CD)."""
    X_D = np.concatenate([obj[i] for i in ids])
    uv = np.concatenate([detections[i] for i in ids])
    best = None
    for i in ids:
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(local, detections[i], K, D,
                                                     flags=cv2.SOLVEPNP_IPPE_SQUARE)
        except cv2.error as e:  # degenerate corners
            log.debug("IPPE failed for marker %d at %d: %s", i, t_ns, e)
            continue
        m = markers[i]
        R_DM = rpy_to_matrix(*np.deg2rad(m.rpy_deg))
        for rv, tv in zip(rvecs[:n], tvecs[:n]):
            R_CD = cv2.Rodrigues(rv)[0] @ R_DM.T
            p_CD = tv.ravel() - R_CD @ np.asarray(m.position_m)
            rv_d, tv_d = cv2.solvePnPRefineLM(X_D, uv, K, D, cv2.Rodrigues(R_CD)[0],
                                              p_CD.reshape(3, 1).copy())
            R_CD = cv2.Rodrigues(rv_d)[0]
            p_CD = tv_d.ravel()
            res, _ = _reprojection(X_D, uv, R_CD, p_CD, K, D)
            rss = float(res @ res)
            if np.all((X_D @ R_CD.T + p_CD)[:, 2] > 0) and (best is None or rss < best[0]):
                best = (rss, R_CD, p_CD)
    return best, X_D, uv


def estimate_dock_pose(detections: dict[int, np.ndarray], cfg: Config, K: np.ndarray,
                       D: np.ndarray, t_ns: int = 0) -> DockObservation | None:
    """Fuse the detected markers into one dock pose T_CD (None when nothing is detected).

    Markers seen more than MAX_VIEW_ANGLE_DEG off their normal (narrow in the image, corners
    biased by tenths of a pixel) are kept only while the fused fit stays consistent
    (RMS <= STEEP_RMS_FACTOR * CORNER_SIGMA_PX); otherwise the face-on markers are used alone.
    """
    if not detections:
        return None
    obj = marker_object_points(cfg)
    ids = tuple(sorted(detections))
    h = 0.5 * cfg.markers.size_m
    local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    markers = {m.id: m for m in cfg.markers.markers}
    best, X_D, uv = _fit(detections, ids, obj, local, markers, K, D, t_ns)
    if len(ids) > 1 and (best is None
                         or best[0] / len(uv) > (STEEP_RMS_FACTOR * CORNER_SIGMA_PX) ** 2):
        angles = _view_angles(detections, ids, local, K, D)
        keep = tuple(i for i in ids if angles.get(i, 90.0) <= MAX_VIEW_ANGLE_DEG)
        if keep and keep != ids:
            alt, X2, uv2 = _fit(detections, keep, obj, local, markers, K, D, t_ns)
            if alt is not None:
                log.debug("dropping steep markers %s at %d", sorted(set(ids) - set(keep)), t_ns)
                best, X_D, uv, ids = alt, X2, uv2, keep
    if best is None:
        return None
    rss, R_CD, p_CD = best
    res, J = _reprojection(X_D, uv, R_CD, p_CD, K, D)
    dof = res.size - 6
    sigma2 = (rss + PRIOR_DOF * CORNER_SIGMA_PX**2) / (dof + PRIOR_DOF)
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    return DockObservation(t_ns=int(t_ns), R_CD=R_CD, p_CD=p_CD, cov=0.5 * (cov + cov.T),
                           marker_ids=ids, reprojection_rms_px=float(np.sqrt(rss / len(uv))))


# ----------------------------------------------------------------------------- body pose

def camera_extrinsics(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """R_BC (3, 3) and p_BC (3,) of the camera in the body frame."""
    return (rpy_to_matrix(*np.deg2rad(cfg.camera.rpy_deg)),
            np.asarray(cfg.camera.position_m, dtype=float))


def body_in_dock(obs: DockObservation, cfg: Config) -> BodyInDock:
    """T_DB = T_CD^-1 T_BC^-1: magnetometer position r_D, attitude R_DB, ROS-order covariance.

    Linearisation: with a = p_CB - p_CD (in C), r_D = R_CD^T a, so
    dr = R^T [a]x dtheta - R^T dp and dphi = -R^T dtheta.
    """
    R_BC, p_BC = camera_extrinsics(cfg)
    R = obs.R_CD
    p_CB = -R_BC.T @ p_BC
    a = p_CB - obs.p_CD
    r_D = R.T @ a
    R_DB = R.T @ R_BC.T
    Jm = np.zeros((6, 6))
    Jm[:3, :3] = R.T @ skew(a)
    Jm[:3, 3:] = -R.T
    Jm[3:, :3] = -R.T
    cov = Jm @ obs.cov @ Jm.T
    return BodyInDock(t_ns=obs.t_ns, r_D=r_D, R_DB=R_DB, cov=0.5 * (cov + cov.T),
                      marker_ids=obs.marker_ids, reprojection_rms_px=obs.reprojection_rms_px)


def observe_frame(frame: ImageFrame, cfg: Config,
                  camera_info: CameraInfo | None = None) -> DockObservation | None:
    """Decode, detect and estimate the dock pose of one dive image (None: no marker)."""
    grey = decode_image(frame)
    K, D = intrinsics(cfg, camera_info, (grey.shape[1], grey.shape[0]))
    detections = detect_markers(grey, cfg, K, D)
    if not detections:
        return None
    return estimate_dock_pose(detections, cfg, K, D, frame.t_ns)
