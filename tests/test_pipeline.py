"""Front-end pipelines on a simulated docking dive: honest statistics, right signs, causal."""

import itertools

import numpy as np
import pytest

from emfusion.config import load_config
from emfusion.frontend.handshake import find_handshake
from emfusion.frontend.pipeline import FieldFrontend, baseline_measurements, smoother_measurements
from emfusion.geometry import quat_to_matrix
from emfusion.physics.beacon import coil_fields
from emfusion.simulation.simulate import simulate


@pytest.fixture(scope="module")
def dive_truth():
    cfg = load_config()
    dive, truth = simulate("docking", cfg, seed=11)
    return cfg, dive, truth, find_handshake(dive, cfg)


def truth_fields(cfg, truth, t_ns, frame):
    """True signed coil fields at t_ns in the magnetometer frame M (no misalignment) or H."""
    r = truth.interp_r(t_ns)
    B = coil_fields(r, cfg.beacon, truth.meta.get("field_model", "dipole"))
    if frame == "H":  # H = dock frame at the handshake; the dock only heaves here
        return B
    k = np.clip(np.searchsorted(truth.t_ns, t_ns), 0, len(truth.t_ns) - 1)
    R_DB = np.array([quat_to_matrix(q) for q in truth.q_DB[k]])
    return np.einsum("wji,wnj->wni", R_DB, B)


def test_windowed_measurements_are_unbiased_with_honest_covariance(dive_truth):
    cfg, dive, truth, hs = dive_truth
    fm = smoother_measurements(dive, cfg, hs)
    assert fm.frame == "M" and np.all(np.diff(fm.t_ns) > 0)
    B = truth_fields(cfg, truth, fm.t_ns, "M")
    z = (fm.b - B) / fm.sigma
    for i in range(3):
        zi = z[fm.valid[:, i], i].ravel()
        assert len(zi) > 90
        # normalised errors: std 1 within sampling error (n ~ 100-250: +-15 %) and a small
        # allowance for the rotation during a window; mean ~0 (no lag: stamps are centres)
        assert 0.8 < zi.std() < 1.25, (i, zi.std())
        assert abs(zi.mean()) < 0.25


def test_no_sign_errors_on_strong_components(dive_truth):
    cfg, dive, truth, hs = dive_truth
    fm = smoother_measurements(dive, cfg, hs)
    B = truth_fields(cfg, truth, fm.t_ns, fm.frame)
    strong = (np.abs(B) > 4 * fm.sigma) & fm.valid[:, :, None]
    wrong = (np.sign(fm.b) != np.sign(B)) & strong
    assert strong.sum() > 300
    assert wrong.sum() == 0


def test_baseline_chain_is_in_the_handshake_frame_and_lags(dive_truth):
    """The paper's chain: full rate, H frame, and its output matches the truth best about
    one low-pass group delay (1.04 s) in the past."""
    cfg, dive, truth, hs = dive_truth
    bm = baseline_measurements(dive, cfg, hs)
    assert bm.frame == "H" and bm.t_ns[0] >= hs.t_ns
    assert np.median(np.diff(bm.t_ns)) == 5_000_000
    amp = np.abs(bm.b)
    rms = []
    for delay in (0.0, 1.04, 2.0):
        B = np.abs(coil_fields(truth.interp_r(bm.t_ns - int(delay * 1e9)), cfg.beacon))
        rms.append(np.sqrt(np.mean((amp - B)[bm.valid] ** 2)))
    assert rms[1] < rms[0] and rms[1] < rms[2]


def test_streaming_in_arrival_order_matches_batch(dive_truth):
    """Interleaved 50 ms chunks (as online) give the batch result up to the gyro
    extrapolation over < 5 ms (the only difference: batch interpolates)."""
    cfg, dive, _truth, hs = dive_truth
    ref = smoother_measurements(dive, cfg, hs)
    fe = FieldFrontend(cfg)
    parts = []
    t_start = int(hs.t_ns) - int(6e9)
    edges = np.arange(t_start, int(dive.mag.t_ns[-1]) + 50_000_000, 50_000_000)
    started = False
    for a, b in itertools.pairwise(edges):
        ii = (dive.imu.t_ns >= a) & (dive.imu.t_ns < b)
        mi = (dive.mag.t_ns >= a) & (dive.mag.t_ns < b)
        fe.push_imu(dive.imu.t_ns[ii], dive.imu.gyro[ii])
        if not started and b > hs.t_ns:
            parts.append(fe.set_handshake(hs))
            started = True
        parts.append(fe.push_mag(dive.mag.t_ns[mi], dive.mag.field[mi]))
    parts.append(fe.flush())
    t = np.concatenate([p.t_ns for p in parts])
    b = np.concatenate([p.b for p in parts])
    common, ia, ib = np.intersect1d(t[:-1], ref.t_ns[:-1], return_indices=True)  # full windows
    assert len(common) == len(ref) - 1
    d = np.abs(b[ia] - ref.b[ib]) / ref.sigma[ib]
    assert np.max(d[ref.valid[ib]]) < 0.05  # far below the noise


def test_streaming_attitude_equals_batch_geodesic_interpolation():
    """R_HM at jittered magnetometer stamps from chunked gyro pushes (prefix products per
    chunk, interpolation along each gyro increment, extrapolation past the newest gyro
    sample) == the batch chain (whole-dive integration, geodesic interpolation) to rounding."""
    from emfusion.frontend.attitude import handshake_rotations
    from emfusion.frontend.handshake import manual_handshake

    cfg = load_config()
    rng = np.random.default_rng(3)
    t0 = 1_700_000_000_000_000_000
    n = 1200
    t_imu = t0 + np.arange(n, dtype=np.int64) * 5_000_000 + rng.integers(-800_000, 800_000, n)
    ti = (t_imu - t0) * 1e-9
    gyro = np.column_stack([0.3 * np.sin(0.9 * ti), 0.2 * np.cos(0.4 * ti), 0.5 + 0.1 * ti])
    t_mag = t0 + 3_000_000 + np.arange(n, dtype=np.int64) * 5_000_000 + rng.integers(-2_000_000, 2_000_000, n)
    hs = manual_handshake((0.8, 0.1, 0.0), int(t_imu[200]) - 1_000_000, yaw=0.4)
    fe = FieldFrontend(cfg)
    fe.push_imu(t_imu[:150], gyro[:150])
    fe.push_imu(t_imu[150:300], gyro[150:300])
    fe.set_handshake(hs)  # the buffered 1.5 s: batch integration
    got, want = [], []
    for a in range(300, n, 97):
        b = min(a + 97, n)
        fe.push_imu(t_imu[a:b], gyro[a:b])
        # magnetometer stamps within the kept 2 s of history, and up to 4 ms past the newest
        tm = t_mag[(t_mag >= t_imu[b - 300]) & (t_mag <= t_imu[b - 1] + 4_000_000)]
        R = fe._R_HM(tm)
        ref = handshake_rotations(tm, t_imu[:b], gyro[:b], hs.R_DB, int(hs.t_ns), fe.R_BM)
        inside = tm <= t_imu[b - 1]  # (past the newest: extrapolated; the batch holds)
        got.append(R[inside])
        want.append(ref[inside])
        dt = (tm[~inside] - t_imu[b - 1]) * 1e-9
        if not len(dt):
            continue
        last = handshake_rotations(t_imu[b - 1:b], t_imu[:b], gyro[:b], hs.R_DB, int(hs.t_ns))[0]
        turn = np.array([quat_to_matrix(np.r_[np.sin(0.5 * w) * gyro[b - 1] / np.linalg.norm(gyro[b - 1]),
                                               np.cos(0.5 * w)]) for w in np.linalg.norm(gyro[b - 1]) * dt])
        got.append(R[~inside])
        want.append(last @ turn @ fe.R_BM)
    np.testing.assert_allclose(np.concatenate(got), np.concatenate(want), rtol=0, atol=1e-12)
