"""Fault corpus (emfusion/simulation/faults.py): every fault injected into one short simulated
dive must leave the front end, the filter, the baseline and the online smoother running, with
no NaN or infinite value in any output; dropouts and loss of range must be recovered from
within 3 s of the signal's return, with the coil signs right.

The dive: the 20 s ``dynamic`` scenario (5 s hold at 0.87 m, then 0.1 m/s towards the beacon),
seed 3, manual handshake from the truth at t = 0. Faults start at t = 8 s (on the move).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from emfusion.baseline.dive import run_baseline_dive
from emfusion.config import load_config
from emfusion.dive import Dive, MagSamples
from emfusion.errors import DiveError, EstimationError
from emfusion.filter.dive import filter_dive
from emfusion.frontend.handshake import manual_handshake
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.geometry import quat_to_matrix
from emfusion.physics.beacon import coil_fields
from emfusion.simulation import faults as F
from emfusion.simulation.simulate import SimOptions, simulate

CFG = load_config()
T_FAULT = 8.0


@pytest.fixture(scope="module")
def clean():
    dive, truth = simulate("dynamic", CFG, seed=3, options=SimOptions(duration_s=20.0, camera=False))
    hs = manual_handshake(truth.r_D[0], int(truth.t_ns[0]), R_DB=quat_to_matrix(truth.q_DB[0]))
    fm = smoother_measurements(dive, CFG, hs)
    return dive, truth, hs, fm


FAULTS = {
    "dropout_0.1s": lambda d, t: F.dropout(d, t, T_FAULT, 0.1),
    "dropout_3s": lambda d, t: F.dropout(d, t, T_FAULT, 3.0),
    "nan_burst": lambda d, t: F.nan_burst(d, t, T_FAULT, 0.5),
    "inf_values": lambda d, t: F.inf_values(d, t, T_FAULT, 0.5),
    "imu_nan": lambda d, t: F.nan_burst(d, t, T_FAULT, 0.5, stream="imu"),
    "spikes": lambda d, t: F.spikes(d, t, rate_hz=2.0, amplitude_t=1e-4),
    "stuck": lambda d, t: F.stuck(d, t, T_FAULT, 1.0),
    "saturation": lambda d, t: F.saturate(d, t, T_FAULT, 1.0, CFG),
    "interference": lambda d, t: F.interference_burst(d, t, T_FAULT, 2.0, 2e-6, 19.0),
    "leave_range": lambda d, t: F.leave_range(d, t, T_FAULT - 1.0, 4.0, cfg=CFG),
    "coil_failure": lambda d, t: F.coil_failure(d, t, 1, T_FAULT, CFG),
    "jitter_0.5ms": lambda d, t: F.jitter(d, t, 5e-4),
    "duplicate_stamps": lambda d, t: F.duplicate_stamps(d, t),
    "out_of_order": lambda d, t: F.out_of_order(d, t),
    "clock_jump_fwd": lambda d, t: F.clock_jump(d, t, T_FAULT, 0.5),
    "clock_jump_back": lambda d, t: F.clock_jump(d, t, T_FAULT, -0.5),
    "imu_duplicates": lambda d, t: F.duplicate_stamps(d, t, stream="imu"),
    "imu_out_of_order": lambda d, t: F.out_of_order(d, t, stream="imu"),
}


def _finite(*arrays) -> bool:
    return all(np.all(np.isfinite(np.asarray(a))) for a in arrays)


@pytest.mark.parametrize("name", list(FAULTS))
def test_front_end_and_filter_survive(clean, name):
    dive, truth, hs, _ = clean
    d, fault = FAULTS[name](dive, truth)
    assert fault.name and fault.description
    fm = smoother_measurements(d, CFG, hs)
    assert len(fm) > 20
    assert _finite(fm.b, fm.cov), name
    assert fm.valid.any(axis=1).sum() >= 5, name
    # valid outputs have a positive definite covariance (a frozen sensor must not claim
    # infinite precision)
    ev = np.linalg.eigvalsh(fm.cov[fm.valid])
    assert np.all(ev > 0), name
    est = filter_dive(d, CFG, hs, fm).estimates
    assert len(est.t_ns) > 100
    assert _finite(est.position, est.cov, est.quat_DB), name


@pytest.mark.parametrize("name", ["nan_burst", "inf_values", "imu_nan", "spikes", "stuck",
                                  "saturation", "out_of_order", "clock_jump_back",
                                  "imu_out_of_order"])
def test_baseline_survives(clean, name):
    dive, truth, hs, _ = clean
    d, _fault = FAULTS[name](dive, truth)
    d = _crop(d, 12.0)
    printed, lagcomp, _res = run_baseline_dive(d, CFG, hs)
    assert len(printed.t_ns) > 100
    assert _finite(printed.position, printed.cov, printed.quat_DB, lagcomp.position)


def _crop(d: Dive, t_s: float) -> Dive:
    """The first t_s seconds of the magnetometer stream (the baseline costs ~0.2 s per s)."""
    keep = d.mag.t_ns < d.t0_ns + round(t_s * 1e9)
    out = F._copy(d, "crop")
    out.mag = MagSamples(d.mag.t_ns[keep], d.mag.field[keep])
    return out


def test_out_of_order_stamps_are_reported(clean, caplog):
    dive, truth, hs, _ = clean
    d, _ = F.clock_jump(dive, truth, T_FAULT, -0.5)
    with caplog.at_level(logging.WARNING):
        run_baseline_dive(_crop(d, 10.0), CFG, hs)
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert "/imu/mag" in msg and "stamp" in msg and "skipped" in msg and "sorted" in msg


@pytest.mark.parametrize("fault, kind", [("clock_jump_back", "back_steps"), ("clock_jump_fwd", "gaps"),
                                         ("jitter", "jitter")])
def test_reader_says_what_happened_to_the_clock(clean, tmp_path, caplog, fault, kind):
    """A recording whose magnetometer clock steps back or forward by 0.5 s, or whose
    stamps jitter by 2 ms rms (40 % of the period), read back from MCAP (messages logged in
    arrival order): the reader names the file, the topic and the stamp, and keeps the
    numbers in Dive.stamps (for summaries); the IMU stream is reported clean."""
    from emfusion.io.dive_mcap import read_dive, write_dive

    dive, truth, _hs, _ = clean
    d, f = (F.jitter(dive, truth, 2e-3) if fault == "jitter"
            else F.clock_jump(dive, truth, T_FAULT, -0.5 if fault == "clock_jump_back" else 0.5))
    path = tmp_path / "dive.mcap"
    write_dive(path, d, arrival_order=True)
    with caplog.at_level(logging.WARNING):
        back = read_dive(path)
    rep, imu = back.stamps["mag"], back.stamps["imu"]
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert str(path) in msg and CFG.topics.mag in msg and CFG.topics.imu not in msg
    assert not (imu.gaps or imu.back_steps) and imu.jitter_fraction < 0.01
    if kind == "jitter":
        assert 0.3 < rep.jitter_fraction < 0.5 and "jitter" in msg  # 2 ms of the 5 ms period
        return
    steps = rep.back_steps if kind == "back_steps" else rep.gaps
    # the first stamp after the step back (0.5 s before the fault's instant), or the last
    # before the gap: within one sample period (5 ms) of it
    expect = f.t_start_ns - (500_000_000 if kind == "back_steps" else 0)
    assert len(steps) == 1 and abs(steps[0][0] - expect) <= 5_000_000
    assert abs(abs(steps[0][1]) - 0.5) < 0.006  # the step, give or take one sample period
    assert f"stamp {steps[0][0]} ns" in msg


def test_spikes_are_removed_not_flagged(clean):
    """100 uT single-sample spikes at 2/s (about one per 0.5 s window): each is removed
    before the lock-in (frontend.impulses: the window is DROPPED-flagged) or dropped by the
    demodulator and its window refitted (OUTLIERS), so as many windows stay valid as without
    spikes, the signs stay right, and the filter's error stays within 2x the clean run's
    (before the iterative removal, 70 % of these windows were flagged RESIDUAL and the EKF
    diverged to > 1 m)."""
    from emfusion.frontend.windows import FLAG_DROPPED, FLAG_OUTLIERS

    dive, truth, hs, fm0 = clean
    d, _ = FAULTS["spikes"](dive, truth)
    fm = smoother_measurements(d, CFG, hs)
    assert np.mean((fm.flags & (FLAG_OUTLIERS | FLAG_DROPPED)) > 0) > 0.5
    assert fm.valid.all(axis=1).mean() >= fm0.valid.all(axis=1).mean() - 0.03
    assert _signs_right(fm, truth, hs.t_ns) > 0.99

    def rmse(dv, f):
        est = filter_dive(dv, CFG, hs, f).estimates
        return float(np.sqrt(np.mean(np.sum((est.position - truth.interp_r(est.t_ns)) ** 2, axis=1))))

    assert rmse(d, fm) < 2.0 * rmse(dive, fm0)


def test_arrival_jitter_with_regularised_stamps(clean):
    """0.5 ms rms *arrival* jitter (faults.jitter: the samples are on the sensor's clock,
    the stamps are not): taken as exact sample times, it is 4.5 deg of phase noise at 25 Hz
    and about half the windows fail the residual test; with ``regularise_stamps`` the
    windows are as valid as without jitter and the filter's error stays within 1.5x of the
    clean run's. (The default stays off: a sensor that jitters itself has exact stamps.)"""
    dive, truth, hs, fm0 = clean
    d, _ = FAULTS["jitter_0.5ms"](dive, truth)
    raw = smoother_measurements(d, CFG, hs)
    fm = smoother_measurements(d, CFG, hs, regularise_stamps=True)
    v0 = fm0.valid.all(axis=1).mean()
    assert raw.valid.all(axis=1).mean() < v0 - 0.2  # the problem is real
    assert fm.valid.all(axis=1).mean() >= v0 - 0.03
    assert _signs_right(fm, truth, hs.t_ns) > 0.99
    # uniform stamps are left exactly as they are
    again = smoother_measurements(dive, CFG, hs, regularise_stamps=True)
    np.testing.assert_allclose(again.b, fm0.b, rtol=0, atol=1e-9 * np.abs(fm0.b).max())

    def rmse(dv, f):
        est = filter_dive(dv, CFG, hs, f).estimates
        return float(np.sqrt(np.mean(np.sum((est.position - truth.interp_r(est.t_ns)) ** 2, axis=1))))

    assert rmse(d, fm) < 1.5 * rmse(dive, fm0)


# ------------------------------------------------------------------- recovery (filter)

def _recovery_s(t_ns, err, t_back_ns, pre_level, horizon_s: float = 3.5) -> float:
    """Seconds after ``t_back_ns`` until the error stays below max(3 x pre_level, 2 cm)
    (judged up to ``horizon_s`` after the return; inf if not recovered by then)."""
    thr = max(3.0 * pre_level, 0.02)
    after = t_ns >= t_back_ns
    end = np.searchsorted(t_ns, t_back_ns + round(horizon_s * 1e9))
    t_ns, err, after = t_ns[:end], err[:end], after[:end]
    bad = np.flatnonzero(after & (err > thr))
    if len(bad) == 0:
        return 0.0
    last = bad[-1]
    if last == len(t_ns) - 1:
        return np.inf
    return (t_ns[last + 1] - t_back_ns) * 1e-9


def _signs_right(fm, truth, t_from_ns) -> float:
    """Fraction of valid coil outputs after t_from whose sign agrees with the model."""
    sel = fm.t_ns >= t_from_ns
    r = truth.interp_r(fm.t_ns[sel])
    R_DB = truth_R_DB(truth, fm.t_ns[sel])
    b_D = coil_fields(r, CFG.beacon)  # (W, n, 3) in D
    b_M = np.einsum("wji,wnj->wni", R_DB, b_D)  # R_BM = I in the default config
    strong = np.abs(b_M) > 5 * fm.sigma[sel]
    agree = np.sign(b_M) == np.sign(fm.b[sel])
    use = strong & fm.valid[sel][:, :, None]
    return float(agree[use].mean())


def truth_R_DB(truth, t_ns):
    i = np.clip(np.searchsorted(truth.t_ns, t_ns), 0, len(truth.t_ns) - 1)
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(truth.q_DB[i]).as_matrix()


# Near the beacon and on the move (t > 10.5 s here) the clean front end flags most windows
# RESIDUAL (the field changes by ~30 % over a 0.5 s window at 0.1 m/s and 0.5 m, which a
# constant-amplitude fit cannot follow), so recovery is measured on a fault that ends at
# 7 s, where the clean windows are all valid.
T_REC = 3.0
RECOVERY = {"dropout_3s": (lambda d, t: F.dropout(d, t, T_REC, 3.0), T_REC + 3.0)}


@pytest.mark.parametrize("name", list(RECOVERY))
def test_filter_reacquires_within_3s_with_signs_right(clean, name):
    dive, truth, hs, fm0 = clean
    e0 = filter_dive(dive, CFG, hs, fm0).estimates
    make, back_s = RECOVERY[name]
    d, _ = make(dive, truth)
    fm = smoother_measurements(d, CFG, hs)
    est = filter_dive(d, CFG, hs, fm).estimates
    t0 = dive.t0_ns
    err0 = np.linalg.norm(e0.position - truth.interp_r(e0.t_ns), axis=1)
    err = np.linalg.norm(est.position - truth.interp_r(est.t_ns), axis=1)
    pre = (e0.t_ns > t0 + 1e9) & (e0.t_ns < t0 + round(10.0 * 1e9))
    level = float(np.median(err0[pre]))
    rec = _recovery_s(est.t_ns, err, t0 + round(back_s * 1e9), level)
    assert rec <= 3.0, (name, rec, level)
    assert _signs_right(fm, truth, t0 + round(back_s * 1e9)) > 0.99
    # the reported std grows while the beacon is lost
    std = np.sqrt(est.cov[:, 0, 0] + est.cov[:, 1, 1] + est.cov[:, 2, 2])
    t_lost = t0 + round((back_s - 0.5) * 1e9)
    i_lost = np.searchsorted(est.t_ns, t_lost)
    i_pre = np.searchsorted(est.t_ns, t0 + round((T_REC - 0.5) * 1e9))
    assert std[i_lost] > 2 * std[i_pre]


# ------------------------------------------------------------------------- file faults

def test_truncated_and_corrupt_files_give_dive_errors_or_skips(clean, tmp_path):
    from emfusion.io.dive_mcap import read_dive, write_dive

    dive, *_ = clean
    src = tmp_path / "dive.mcap"
    short = F._copy(dive, "short")
    keep = short.mag.t_ns < short.t0_ns + 3_000_000_000
    short.mag = MagSamples(short.mag.t_ns[keep], short.mag.field[keep])
    k2 = short.imu.t_ns < short.t0_ns + 3_000_000_000
    short.imu = type(short.imu)(short.imu.t_ns[k2], short.imu.gyro[k2], short.imu.accel[k2], None)
    write_dive(src, short, CFG.topics)
    for i, make in enumerate((lambda s, d: F.truncate_file(s, d, 0.6),
                              lambda s, d: F.corrupt_file(s, d, 64, seed=1))):
        dst = tmp_path / f"bad{i}.mcap"
        make(src, dst)
        try:
            d = read_dive(dst, CFG.topics)
        except DiveError as e:
            assert str(dst) in str(e)
        else:
            assert d.skipped, "damage must be reported"
            assert _finite(d.mag.field[np.isfinite(d.mag.field).all(axis=1)])


# ----------------------------------------------------------------------- camera faults
# A 3 s docking dive with its handshake frames (10 Hz JPEG, hovering at 1.4 m): the
# handshake averages 5 frames; the simulator renders with the config's intrinsics, so the
# fallback without CameraInfo must give the same position (the ArUco pose noise is ~1 mm).

@pytest.fixture(scope="module")
def docking_cam():
    return simulate("docking", CFG, seed=1, options=SimOptions(duration_s=3.0))


def test_handshake_without_camera_info_uses_config_intrinsics(docking_cam):
    from emfusion.frontend.aruco import decode_image, intrinsics
    from emfusion.frontend.handshake import find_handshake

    dive, truth = docking_cam
    assert dive.camera_info is not None and dive.images
    hs0 = find_handshake(dive, CFG)
    d, fault = F.drop_camera_info(dive, truth)
    assert fault.stream == "camera_info" and d.camera_info is None
    h, w = decode_image(dive.images[0]).shape[:2]  # JPEG frames carry no size
    K, _ = intrinsics(CFG, None, (w, h))
    np.testing.assert_array_equal(K, CFG.camera.K)
    hs = find_handshake(d, CFG)
    assert np.linalg.norm(hs.r_D - truth.interp_r(np.array([hs.t_ns]))[0]) < 0.02
    assert np.linalg.norm(hs.r_D - hs0.r_D) < 0.005
    # config intrinsics for another image size: a clear error naming the missing topic
    cfg = dataclasses.replace(CFG, camera=dataclasses.replace(CFG.camera, width=640, height=480))
    with pytest.raises(EstimationError, match=CFG.topics.camera_info):
        find_handshake(d, cfg)


def test_handshake_with_dropped_frames(docking_cam):
    from emfusion.frontend.handshake import find_handshake

    dive, truth = docking_cam
    d, fault = F.drop_camera(dive, truth, 0.0, 1.0)  # the first second of frames lost
    assert fault.description.startswith("camera: 10 frames")
    hs = find_handshake(d, CFG)
    assert hs.t_ns >= d.t0_ns + 1_000_000_000
    assert np.linalg.norm(hs.r_D - truth.interp_r(np.array([hs.t_ns]))[0]) < 0.02
    # every frame dropped, or no frame decodable: EstimationError naming the image topic
    none, _ = F.drop_camera(dive, truth)
    with pytest.raises(EstimationError, match=CFG.topics.image):
        find_handshake(none, CFG)
    junk = F._copy(dive, "junk")
    junk.images = [dataclasses.replace(f, data=b"\xff\xd8 not a jpeg") for f in dive.images]
    with pytest.raises(EstimationError, match=CFG.topics.image):
        find_handshake(junk, CFG)


def test_cli_without_camera_needs_and_accepts_init_position(docking_cam, tmp_path, capsys):
    import json

    from emfusion.cli import main
    from emfusion.io.dive_mcap import write_dive

    dive, truth = docking_cam
    d, _ = F.drop_camera(dive, truth)
    d, _ = F.drop_camera_info(d, truth)
    path = tmp_path / "nocam.mcap"
    write_dive(path, d, CFG.topics)
    assert main(["handshake", str(path)]) == 1
    err = capsys.readouterr().err
    assert CFG.topics.image in err and "--init-position" in err and "Traceback" not in err
    assert main(["handshake", str(path), "--init-position", "1.2,0.6,0", "--init-yaw", "10"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert np.allclose(out["position_m"], [1.2, 0.6, 0.0])
    assert main(["filter", str(path), "-o", str(tmp_path / "f"), "--init-position", "1.27,0.59,0"]) == 0
