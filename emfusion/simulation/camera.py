"""Synthetic camera: renders the dock's ArUco markers as a grey image.

The camera is the OpenCV optical frame C (x right, y down, z forward) at pose T_DC in the
dock frame D: a dock point p_D is seen at p_C = R_DC^T (p_D - p_DC). Markers are real
ArUco patterns (``cv2.aruco.generateImageMarker``) with a one-cell white quiet border,
mounted on darker plates of the dock housing, warped into the image with the pinhole
homography of ``cfg.camera.K``. Lens distortion, when configured, is applied exactly by
remapping the ideal image through ``cv2.undistortPoints`` of the pixel grid (cached).
Blur (``cfg.camera.blur_px``, Gaussian sigma in pixels) and white pixel noise
(``cfg.camera.pixel_noise``, grey levels) follow; all randomness comes from ``rng``.
"""

from __future__ import annotations

import functools
import logging

import cv2
import numpy as np

from emfusion.config import Config
from emfusion.dive import CameraInfo
from emfusion.geometry import rpy_to_matrix

log = logging.getLogger(__name__)

QUIET_CELLS = 1  # white border around the black marker border, in marker cells
WHITE, BLACK = 225.0, 30.0  # printed marker grey levels
PLATE_GREY = 70.0  # housing plate around each marker
BACKGROUND_GREY = 120.0
PLATE_SCALE = (1.6, 3.0)  # plate width, height in marker sizes (around the marker centre)


def _rad(deg) -> np.ndarray:
    return np.deg2rad(np.asarray(deg, dtype=float))


def marker_corners_local(size_m: float, scale: float = 1.0) -> np.ndarray:
    """(4, 3) corners in the marker frame, order TL, TR, BR, BL (the IPPE_SQUARE order).

    Marker frame: x right, y up, z out of the face; ``scale`` enlarges the square.
    """
    h = 0.5 * size_m * scale
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def marker_poses(cfg: Config) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """[(id, R_DMk (3,3), p_DMk (3,))] of the configured markers."""
    return [(m.id, rpy_to_matrix(*_rad(m.rpy_deg)), np.asarray(m.position_m, dtype=float))
            for m in cfg.markers.markers]


@functools.lru_cache(maxsize=64)
def _marker_texture(dictionary: str, marker_id: int, cell_px: int) -> np.ndarray:
    """Float32 marker image incl. quiet border; (n+2+2q) cells of ``cell_px`` pixels."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, marker_id, cells * cell_px, borderBits=1)
    pad = QUIET_CELLS * cell_px
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    return (BLACK + (WHITE - BLACK) * (img.astype(np.float32) / 255.0)).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _distortion_maps(K: tuple, D: tuple, width: int, height: int):
    """For each distorted output pixel, where to sample the ideal (undistorted) image."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
    Km = np.array(K, dtype=float).reshape(3, 3)
    und = cv2.undistortPoints(pts, Km, np.array(D, dtype=float), P=Km).reshape(height, width, 2)
    return und[..., 0].astype(np.float32), und[..., 1].astype(np.float32)


@functools.lru_cache(maxsize=8)
def _illumination(width: int, height: int, seed: int) -> np.ndarray:
    """Smooth multiplicative shading (0.8..1.2) standing in for uneven underwater light."""
    g = np.random.default_rng(seed)
    coarse = g.uniform(0.8, 1.2, size=(6, 8)).astype(np.float32)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)


def _project(pts_C: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Ideal pinhole projection (N, 3) camera points -> (N, 2) pixels."""
    uvw = pts_C @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def visible_markers(cfg: Config, R_DC: np.ndarray, p_DC: np.ndarray) -> list[int]:
    """Ids of markers fully in view: facing the camera, corners in front and inside the image."""
    cam = cfg.camera
    K, Dist = cam.K, np.asarray(cam.distortion, dtype=float)
    R_CD = np.asarray(R_DC, dtype=float).T
    p_DC = np.asarray(p_DC, dtype=float)
    out = []
    for mid, R_DM, p_DM in marker_poses(cfg):
        corners_D = p_DM + marker_corners_local(cfg.markers.size_m) @ R_DM.T
        pts_C = (corners_D - p_DC) @ R_CD.T
        normal_C = R_CD @ R_DM[:, 2]
        centre_C = R_CD @ (p_DM - p_DC)
        if normal_C @ centre_C >= 0.0 or np.any(pts_C[:, 2] <= 1e-3):
            continue
        uv, _ = cv2.projectPoints(pts_C, np.zeros(3), np.zeros(3), K, Dist)
        uv = uv.reshape(-1, 2)
        if np.all((uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1)
                  & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)):
            out.append(mid)
    return out


def render_frame(cfg: Config, R_DC: np.ndarray, p_DC: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray | None:
    """Render one (H, W) uint8 grey frame seen from camera pose T_DC, or None.

    Parameters
    ----------
    cfg : Config
        Uses ``cfg.markers`` (layout in D) and ``cfg.camera`` (K, distortion, size, blur,
        pixel noise).
    R_DC, p_DC : (3, 3), (3,)
        Camera orientation and position in the dock frame D (metres).
    rng : numpy Generator
        Source of the background texture and pixel noise (deterministic given its state).

    Returns None when no marker is fully in view (see :func:`visible_markers`).
    """
    cam = cfg.camera
    W, H = cam.width, cam.height
    R_DC = np.asarray(R_DC, dtype=float)
    p_DC = np.asarray(p_DC, dtype=float)
    if not visible_markers(cfg, R_DC, p_DC):
        return None
    R_CD = R_DC.T
    K = cam.K
    size = cfg.markers.size_m

    # Background: mid-grey with coarse texture, deterministic from rng.
    coarse = rng.normal(BACKGROUND_GREY, 12.0, size=(H // 32 + 1, W // 32 + 1)).astype(np.float32)
    img = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_LINEAR)

    # Painter's order: far markers first. Only faces turned to the camera, fully in front.
    faces = []
    for mid, R_DM, p_DM in marker_poses(cfg):
        centre_C = R_CD @ (p_DM - p_DC)
        if (R_CD @ R_DM[:, 2]) @ centre_C >= 0.0:
            continue
        faces.append((centre_C[2], mid, R_DM, p_DM))
    faces.sort(key=lambda f: -f[0])
    for _, mid, R_DM, p_DM in faces:
        plate = marker_corners_local(size) * np.array([PLATE_SCALE[0], PLATE_SCALE[1], 0.0])
        plate_C = (p_DM + plate @ R_DM.T - p_DC) @ R_CD.T
        if np.any(plate_C[:, 2] <= 1e-3):
            continue
        poly = np.round(_project(plate_C, K) * 16.0)
        if np.abs(poly).max() < 2**20:
            cv2.fillConvexPoly(img, poly.astype(np.int32), PLATE_GREY, cv2.LINE_AA, shift=4)
        _warp_marker(img, cfg, mid, R_DM, p_DM, R_CD, p_DC, K)

    img *= _illumination(W, H, 7)
    if np.any(np.asarray(cam.distortion) != 0.0):
        mx, my = _distortion_maps(tuple(K.ravel()), tuple(cam.distortion), W, H)
        img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if cam.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), cam.blur_px)
    if cam.pixel_noise > 0:
        # OpenCV's (thread-local) generator seeded from rng: Gaussian noise 4x faster than
        # NumPy's, still deterministic given rng's state.
        cv2.setRNGSeed(int(rng.integers(2**31 - 1)))
        noise = np.empty((H, W), np.float32)
        cv2.randn(noise, 0.0, float(cam.pixel_noise))
        img += noise
    return cv2.convertScaleAbs(cv2.max(img, 0.0))  # rounds and saturates to 0..255


def _warp_marker(img: np.ndarray, cfg: Config, mid: int, R_DM: np.ndarray, p_DM: np.ndarray,
                 R_CD: np.ndarray, p_DC: np.ndarray, K: np.ndarray) -> None:
    """Warp marker ``mid`` (with quiet border) into ``img`` in place, inside its bounding box."""
    d_cells = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.markers.dictionary))
    cells = d_cells.markerSize + 2
    total = cells + 2 * QUIET_CELLS
    size = cfg.markers.size_m
    outer_C = (p_DM + marker_corners_local(size, total / cells) @ R_DM.T - p_DC) @ R_CD.T
    if np.any(outer_C[:, 2] <= 1e-3):
        return
    dst = _project(outer_C, K)
    # Texture pixels no smaller than image pixels: bilinear upsampling then renders each
    # edge as an unaliased ramp whose 50 % crossing is exact (no staircase bias).
    side_px = np.min(np.linalg.norm(dst - np.roll(dst, 1, axis=0), axis=1))
    cell_px = int(np.clip(np.floor(side_px / total), 2, 64))
    tex = _marker_texture(cfg.markers.dictionary, mid, cell_px)
    n = tex.shape[0]
    # Pixel centres at integer coordinates: the texture spans [-0.5, n - 0.5].
    src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
    H_img, W_img = img.shape
    x0, y0 = np.floor(dst.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W_img), min(y1, H_img)
    if x1 <= x0 or y1 <= y0:
        return
    Hm = cv2.getPerspectiveTransform(src.astype(np.float32), (dst - [x0, y0]).astype(np.float32))
    roi = np.ascontiguousarray(img[y0:y1, x0:x1])
    cv2.warpPerspective(tex, Hm, (x1 - x0, y1 - y0), dst=roi, flags=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_TRANSPARENT)
    img[y0:y1, x0:x1] = roi


def camera_info(cfg: Config, t_ns: int) -> CameraInfo:
    """The configured intrinsics as a :class:`CameraInfo` stamped ``t_ns`` (plumb_bob)."""
    cam = cfg.camera
    return CameraInfo(t_ns=int(t_ns), width=cam.width, height=cam.height, K=cam.K.copy(),
                      D=np.asarray(cam.distortion, dtype=float).copy(),
                      distortion_model="plumb_bob")
