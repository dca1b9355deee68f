"""ArUco rendering, detection, pose covariance and the handshake (seeded, fast).

Poses: the body B (magnetometer) at a distance d from the beacon centre, facing it, with
small random yaw/roll/pitch and lateral/vertical offsets; the camera is 0.3 m ahead of B
(emfusion/data/paper.toml), so at the paper's handshake (d = 1.4 m) it is 1.0 m from the marker.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import cv2
import numpy as np
import pytest

from emfusion.config import load_config
from emfusion.dive import CameraInfo, Dive, ImageFrame, ImuSamples, MagSamples
from emfusion.errors import EstimationError
from emfusion.frontend import aruco as A
from emfusion.frontend.handshake import (
    add_init_arguments,
    find_handshake,
    handshake_from_args,
    manual_handshake,
    parse_position,
)
from emfusion.geometry import rot_z, rpy_to_matrix, so3_log
from emfusion.simulation.camera import camera_info, render_frame, visible_markers

CFG = load_config()
R_BC, P_BC = A.camera_extrinsics(CFG)
K0, D0 = CFG.camera.K, np.zeros(5)
T0 = 1_700_000_000_000_000_000


def body_pose(d: float, bearing: float, rng: np.random.Generator):
    """R_DB, p_DB: body at distance d along ``bearing`` (rad, in D), facing the dock."""
    R_DB = rot_z(np.pi + bearing + rng.uniform(-0.1, 0.1)) @ rpy_to_matrix(
        rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0)
    p_DB = np.array([np.cos(bearing), np.sin(bearing), 0.0]) * d
    p_DB += rot_z(bearing) @ np.array([0.0, rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)])
    return R_DB, p_DB


def camera_pose(R_DB, p_DB):
    return R_DB @ R_BC, p_DB + R_DB @ P_BC


def measure(d, bearing=0.0, n=20, seed=0, jpeg=False, cfg=CFG):
    """Position errors (n, 3), NEES of position (n,), marker id sets, timings (s)."""
    errs, nees, ids, t_render, t_detect = [], [], [], [], []
    K, D = cfg.camera.K, np.asarray(cfg.camera.distortion)
    for k in range(n):
        rng = np.random.default_rng(seed + k)
        dk = d if np.isscalar(d) else rng.uniform(*d)
        R_DB, p_DB = body_pose(dk, bearing, rng)
        t = time.perf_counter()
        img = render_frame(cfg, *camera_pose(R_DB, p_DB), rng)
        t_render.append(time.perf_counter() - t)
        assert img is not None and img.shape == (cfg.camera.height, cfg.camera.width)
        if jpeg:
            _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
            img = A.decode_image(ImageFrame(t_ns=T0, format="jpeg", data=buf.tobytes()))
        t = time.perf_counter()
        obs = A.estimate_dock_pose(A.detect_markers(img, cfg, K, D), cfg, K, D, T0)
        t_detect.append(time.perf_counter() - t)
        assert obs is not None, f"no detection at pose {k}"
        b = A.body_in_dock(obs, cfg)
        e = b.r_D - p_DB
        errs.append(e)
        nees.append(e @ np.linalg.solve(b.cov[:3, :3], e))
        ids.append(obs.marker_ids)
    return np.array(errs), np.array(nees), ids, np.array(t_render), np.array(t_detect)


def report(label, errs, nees, t_render, t_detect):
    nrm = np.linalg.norm(errs, axis=1) * 1e3
    print(f"\n{label}: |e| mean {nrm.mean():.1f} mm, max {nrm.max():.1f} mm, per-axis std "
          f"{np.round(errs.std(0) * 1e3, 1)} mm, position NEES mean {nees.mean():.2f} (3), "
          f"render {np.median(t_render) * 1e3:.1f} ms, detect {np.median(t_detect) * 1e3:.1f} ms")


# ----------------------------------------------------------------------------- rendering

def test_render_deterministic_and_none_when_facing_away():
    R_DB, p_DB = body_pose(1.4, 0.0, np.random.default_rng(0))
    a = render_frame(CFG, *camera_pose(R_DB, p_DB), np.random.default_rng(5))
    b = render_frame(CFG, *camera_pose(R_DB, p_DB), np.random.default_rng(5))
    assert a.dtype == np.uint8 and np.array_equal(a, b)
    # Turned away from the dock: the markers are behind the camera.
    R_away = rot_z(0.0) @ np.eye(3)
    assert render_frame(CFG, *camera_pose(R_away, p_DB), np.random.default_rng(0)) is None
    # Looking at the dock from above: every marker face is edge-on or hidden.
    R_DC_down = rpy_to_matrix(np.pi, 0.0, 0.0)  # optical z = -D z
    assert visible_markers(CFG, R_DC_down, np.array([0.0, 0.0, 1.5])) == []
    assert render_frame(CFG, R_DC_down, np.array([0.0, 0.0, 1.5]), np.random.default_rng(0)) is None
    # Marker partly outside the image: not "in view".
    assert visible_markers(CFG, *camera_pose(rot_z(np.pi + 0.6), np.array([1.4, 0, 0]))) == []


def test_camera_info_matches_config():
    info = camera_info(CFG, T0)
    assert info.t_ns == T0 and (info.width, info.height) == (1280, 960)
    np.testing.assert_array_equal(info.K, CFG.camera.K)


# ----------------------------------------------------------------------------- accuracy

def test_frontal_single_marker_at_paper_handshake():
    """B at 1.4 m facing the +x marker: position error and covariance consistency."""
    errs, nees, ids, tr, td = measure(1.4)
    report("frontal, B at 1.4 m (camera 1.0 m from the marker)", errs, nees, tr, td)
    assert all(i == (0,) for i in ids)
    # One 0.1 m marker seen from 1 m: its normal (hence the dock's yaw, and the lateral
    # position through the 1.3 m lever arm) is the weak direction. Range is mm-accurate.
    nrm = np.linalg.norm(errs, axis=1)
    assert nrm.mean() < 0.015
    assert np.abs(errs[:, 0]).max() < 0.003
    # Covariance consistent: position NEES is chi^2_3 (mean 3); no pose beyond 0.999.
    assert 3 / 3 < nees.mean() < 3 * 3
    assert nees.max() < 16.3


def test_frontal_range_1_to_1_6_m_and_jpeg():
    errs, nees, _, tr, td = measure((1.0, 1.6), seed=100)
    report("frontal, B at 1.0-1.6 m", errs, nees, tr, td)
    errs_j, nees_j, _, trj, tdj = measure((1.0, 1.6), seed=100, jpeg=True)
    report("same, JPEG quality 80", errs_j, nees_j, trj, tdj)
    for e, q in ((errs, nees), (errs_j, nees_j)):
        assert np.linalg.norm(e, axis=1).mean() < 0.015
        assert 1.0 < q.mean() < 9.0
    # JPEG costs little: it inflates the (noise-limited) range scatter by under 50 %.
    assert errs_j[:, 0].std() < 1.5 * errs[:, 0].std()


def test_oblique_two_markers():
    errs, nees, ids, tr, td = measure(1.4, bearing=math.radians(45.0), seed=200)
    report("oblique 45 deg, two markers", errs, nees, tr, td)
    assert all(i == (0, 1) for i in ids)
    assert np.linalg.norm(errs, axis=1).max() < 0.005
    assert 1.0 < nees.mean() < 9.0
    assert np.median(tr) < 0.1 and np.median(td) < 0.1


def test_distortion_rendered_and_removed():
    cam = dataclasses.replace(CFG.camera, distortion=(-0.12, 0.05, 0.0005, -0.0003, 0.0))
    cfg = CFG.replace(camera=cam)
    errs, _, _, _, _ = measure(1.4, bearing=math.radians(30.0), n=4, seed=300, cfg=cfg)
    assert np.linalg.norm(errs, axis=1).max() < 0.01


# ----------------------------------------------------------------------------- Jacobians

def _pose_obs(seed=1):
    rng = np.random.default_rng(seed)
    R_DB, p_DB = body_pose(1.4, 0.4, rng)
    R_DC, p_DC = camera_pose(R_DB, p_DB)
    return R_DC.T, -R_DC.T @ p_DC


def test_reprojection_jacobian_matches_finite_differences():
    R_CD, p_CD = _pose_obs()
    X = np.concatenate(list(A.marker_object_points(CFG).values()))
    uv = np.zeros((len(X), 2))
    r0, J = A._reprojection(X, uv, R_CD, p_CD, K0, D0)
    h = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        Rk = cv2.Rodrigues(d[:3])[0] @ R_CD
        rk, _ = A._reprojection(X, uv, Rk, p_CD + d[3:], K0, D0)
        np.testing.assert_allclose((rk - r0) / h, J[:, k], rtol=1e-4, atol=1e-3)


def test_body_in_dock_propagation_matches_finite_differences():
    R_CD, p_CD = _pose_obs(2)
    obs = A.DockObservation(0, R_CD, p_CD, np.eye(6), (0,), 0.0)
    b0 = A.body_in_dock(obs, CFG)
    h = 1e-6
    Jn = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        o = A.DockObservation(0, cv2.Rodrigues(d[:3])[0] @ R_CD, p_CD + d[3:], np.eye(6), (0,), 0)
        b = A.body_in_dock(o, CFG)
        Jn[:3, k] = (b.r_D - b0.r_D) / h
        dR = b.R_DB @ b0.R_DB.T
        Jn[3:, k] = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / h
    np.testing.assert_allclose(Jn @ Jn.T, b0.cov, atol=1e-6)


# ----------------------------------------------------------------------------- intrinsics

def test_camera_info_precedence_and_missing_intrinsics():
    K_info = np.array([[1100.0, 0, 640], [0, 1100.0, 480], [0, 0, 1]])
    info = CameraInfo(T0, 1280, 960, K_info, np.zeros(5))
    K, _ = A.intrinsics(CFG, info, (1280, 960))
    np.testing.assert_array_equal(K, K_info)  # the dive's CameraInfo wins
    no_info = CFG.replace(camera=dataclasses.replace(CFG.camera, use_camera_info=False))
    np.testing.assert_array_equal(A.intrinsics(no_info, info, (1280, 960))[0], CFG.camera.K)
    uncal = CameraInfo(T0, 1280, 960, np.zeros((3, 3)), np.zeros(5))  # ROS: K = 0
    np.testing.assert_array_equal(A.intrinsics(CFG, uncal, (1280, 960))[0], CFG.camera.K)
    with pytest.raises(EstimationError, match=r"no camera intrinsics for 640x480.*CameraInfo"):
        A.intrinsics(CFG, None, (640, 480))
    with pytest.raises(EstimationError, match="for 1280x960 images"):
        A.intrinsics(CFG, info, (640, 480))
    # A frame rendered with fx = 1100: right with the CameraInfo, biased without it.
    cfg_1100 = CFG.replace(camera=dataclasses.replace(CFG.camera, fx=1100.0, fy=1100.0))
    rng = np.random.default_rng(3)
    R_DB, p_DB = body_pose(1.4, 0.0, rng)
    img = render_frame(cfg_1100, *camera_pose(R_DB, p_DB), rng)
    frame = ImageFrame(T0, "png", cv2.imencode(".png", img)[1].tobytes())
    good = A.body_in_dock(A.observe_frame(frame, CFG, info), CFG)
    bad = A.body_in_dock(A.observe_frame(frame, no_info, info), CFG)
    assert np.linalg.norm(good.r_D - p_DB) < 0.02
    assert np.linalg.norm(bad.r_D - p_DB) > 0.05


def test_decode_raw_images():
    g = (np.arange(12 * 10) % 251).astype(np.uint8).reshape(10, 12)
    padded = np.zeros((10, 16), np.uint8)
    padded[:, :12] = g
    out = A.decode_image(ImageFrame(T0, "mono8", padded.tobytes(), width=12, height=10))
    np.testing.assert_array_equal(out, g)
    bgr = np.dstack([g, g, g])
    out = A.decode_image(ImageFrame(T0, "bgr8", bgr.tobytes(), width=12, height=10))
    np.testing.assert_array_equal(out, g)
    from emfusion.errors import DiveError
    with pytest.raises(DiveError, match=f"stamp {T0}"):
        A.decode_image(ImageFrame(T0, "jpeg", b"not a jpeg"))


# ----------------------------------------------------------------------------- handshake

def _dive(n_frames=8, away=()):
    """A hovering vehicle at the paper's handshake, 10 Hz JPEG frames."""
    rng = np.random.default_rng(11)
    R_DB, p_DB = body_pose(1.4, math.radians(25.0), rng)
    frames = []
    for k in range(n_frames):
        R = rot_z(0.0) if k in away else R_DB
        img = render_frame(CFG, *camera_pose(R, p_DB), rng)
        if img is None:
            img = np.full((960, 1280), 120, np.uint8)
        buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
        frames.append(ImageFrame(T0 + k * 100_000_000, "jpeg", buf))
    t = T0 + np.arange(0, 200) * 5_000_000
    dive = Dive(MagSamples(t, np.zeros((200, 3))),
                ImuSamples(t, np.zeros((200, 3)), np.zeros((200, 3))),
                images=frames, camera_info=camera_info(CFG, T0), source="test.mcap")
    return dive, R_DB, p_DB


def test_find_handshake_vision_with_snr_gate():
    dive, R_DB, p_DB = _dive(away=(0, 1))
    hs = find_handshake(dive, CFG, snr_ok=lambda t: t >= T0 + 300_000_000)
    assert hs.source == "aruco" and hs.n_frames == 5
    assert hs.t_ns == T0 + 500_000_000  # mean of frames 3..7
    assert np.linalg.norm(hs.r_D - p_DB) < 0.01
    e = hs.r_D - p_DB
    assert e @ np.linalg.solve(hs.cov[:3, :3], e) < 16.3  # chi^2_3, 0.999
    assert np.linalg.norm(so3_log(hs.R_DB @ R_DB.T)) < 3 * math.sqrt(np.trace(hs.cov[3:, 3:]))
    assert abs(hs.yaw_rad - math.atan2(R_DB[1, 0], R_DB[0, 0])) < math.radians(1.0)
    # gtsam tangent (rotation first, body frame) is the same covariance rotated.
    G = hs.cov_gtsam()
    assert np.allclose(np.linalg.eigvalsh(G), np.linalg.eigvalsh(hs.cov))
    with pytest.raises(EstimationError, match="below the activation threshold"):
        find_handshake(dive, CFG, snr_ok=lambda t: False)


def test_find_handshake_errors():
    dive, _, _ = _dive(n_frames=2, away=(0, 1))
    with pytest.raises(EstimationError, match="no frame of 2 .* shows the dock's markers"):
        find_handshake(dive, CFG)
    dive.images = []
    with pytest.raises(EstimationError, match="no camera frames.*--init-position"):
        find_handshake(dive, CFG)


def test_manual_handshake_and_init_arguments(capsys):
    assert parse_position("1.4, 0,-0.2") == (1.4, 0.0, -0.2)
    for bad in ("1.4,0", "a,b,c", "1,2,3,4", "1,nan,0", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="X,Y,Z"):
            parse_position(bad)
    p = argparse.ArgumentParser(prog="emfusion x")
    add_init_arguments(p)
    with pytest.raises(SystemExit) as ex:
        p.parse_args(["--init-position", "1.4;0;0"])
    assert ex.value.code == 2
    assert "--init-position: expected X,Y,Z" in capsys.readouterr().err

    dive, _, _ = _dive(n_frames=0)
    args = p.parse_args(["--init-position", "1.4,0,0", "--init-yaw", "180", "--init-time", "0.5"])
    hs = handshake_from_args(args, dive, CFG)
    assert hs.source == "manual" and hs.t_ns == dive.t0_ns + 500_000_000
    np.testing.assert_allclose(hs.r_D, [1.4, 0.0, 0.0])
    assert abs(abs(hs.yaw_rad) - math.pi) < 1e-12
    np.testing.assert_allclose(hs.R_DB @ [1, 0, 0], [-1, 0, 0], atol=1e-12)
    hs = manual_handshake([0.5, 0.2, -0.5], T0)
    assert hs.cov[5, 5] == pytest.approx(math.pi**2)  # attitude unknown
    with pytest.raises(EstimationError, match="--init-yaw needs --init-position"):
        handshake_from_args(p.parse_args(["--init-yaw", "10"]), dive, CFG)
    with pytest.raises(EstimationError, match="no camera frames"):
        handshake_from_args(p.parse_args([]), dive, CFG)
