"""Tests of the error-state EKF (emfusion/filter): field Jacobian, accuracy and covariance
consistency on a simulated dynamic dive, innovation gating, causality, output schedule, CLI;
the iterated update near the beacon, a 10 % coil-moment error, leaving the detection range
and an IMU outage (the last three through the real front end).

The dive is the smoother tests' 25 s dynamic dive (5 s hold, then 0.1 m/s along a line at
0.43-0.87 m) with the simulator's noisy IMU and depth; field windows are synthesised from
the truth (the windowed demodulator's product), so these tests isolate the filter.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import chi2

import emfusion.filter.ekf as E
from emfusion.config import load_config
from emfusion.filter.dive import filter_dive, run_filter
from emfusion.filter.ekf import ErrorStateEKF, FilterParams
from emfusion.frontend.handshake import manual_handshake, truth_handshake
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.geometry import quat_to_matrix, rpy_to_matrix, so3_exp
from emfusion.io.estimates import PoseEstimates
from emfusion.physics.beacon import coil_fields
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.synthetic import synthetic_measurements

CFG = load_config()


def _handshake(truth, seed=0):
    """Handshake at t0 from truth plus a draw from its own covariance (1 cm, 2 deg)."""
    return truth_handshake(truth, 0.0, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def dyn():
    dive, truth = simulate("dynamic", CFG, seed=1, options=SimOptions(duration_s=25.0, camera=False))
    fm = synthetic_measurements(truth, CFG, seed=2)
    hs = _handshake(truth)
    return dive, truth, fm, hs, filter_dive(dive, CFG, hs, fm)


def _perturb(x, d):
    x = x.copy()
    x.p = x.p + d[E.P_]
    x.R = x.R @ so3_exp(d[E.TH])
    x.pD = x.pD + d[E.DP]
    x.yaw_D += d[E.DY]
    return x


def _rejected(res) -> int:
    c = res.counts
    return c["field_rejected"] + c["field_inconsistent"] + c["field_rejected_iterated"]


@pytest.mark.parametrize("model", ["dipole", "loop"])
def test_field_jacobian_matches_finite_differences(model):
    import dataclasses

    cfg = dataclasses.replace(CFG, beacon=dataclasses.replace(CFG.beacon, model=model))
    hs = manual_handshake([0.5, 0.3, -0.4], 0, R_DB=rpy_to_matrix(0.1, -0.2, 2.0))
    ekf = ErrorStateEKF(cfg, hs, R_BM=rpy_to_matrix(0.03, -0.02, 0.05))
    ekf.x.pD = np.array([0.01, -0.02, 0.05])
    ekf.x.yaw_D = 0.1
    x0 = ekf.x.copy()
    _, H = ekf.field_model()
    Hn = np.zeros_like(H)
    eps = 1e-6
    for j in range(E.DIM):
        d = np.zeros(E.DIM)
        d[j] = eps
        Hn[:, :, j] = (ekf.field_model(_perturb(x0, d))[0] - ekf.field_model(_perturb(x0, -d))[0]) / (2 * eps)
    # central differences: truncation ~ eps^2 |d3B| / |dB| ~ 1e-12 / r^2, far below 1e-6
    assert np.abs(H - Hn).max() < 1e-6 * np.abs(H).max()


def test_dynamic_accuracy_and_consistency(dyn):
    _, truth, fm, _, res = dyn
    est = res.estimates
    assert isinstance(est, PoseEstimates) and est.label == "filter"
    err = est.position - truth.interp_r(est.t_ns)
    late = (est.t_ns - est.t_ns[0]) > 5e9  # after the handshake transient
    rmse = np.sqrt(np.mean(np.sum(err[late] ** 2, axis=1)))
    # the smoother's online engine reaches 1.5 cm on this dive; the filter must be close
    assert rmse < 0.03, rmse
    assert est.valid[late].all()
    # NEES: with a consistent covariance ~1 % of samples exceed the 99 % chi-square(3)
    # point; errors are correlated over seconds, so allow five times that
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(est.cov[:, :3, :3]), err)
    assert np.mean(nees[late] > chi2.ppf(0.99, 3)) < 0.05, np.mean(nees[late])
    # and the covariance is not wildly pessimistic either
    assert np.mean(nees[late]) > 0.3
    assert res.counts["field_updates"] >= 0.9 * len(fm)
    assert np.all(np.linalg.eigvalsh(est.cov) > 0)


def test_outputs_on_smoother_schedule(dyn):
    _, _, fm, hs, res = dyn
    t = res.estimates.t_ns
    assert t[0] == hs.t_ns
    assert np.all(np.diff(t[1:]) == 100_000_000)  # 10 Hz grid through the window centres
    assert set(fm.t_ns[fm.t_ns <= t[-1]].tolist()) <= set(t.tolist())


def test_gating_rejects_injected_outlier(dyn):
    dive, truth, fm, hs, res = dyn
    w = int(np.searchsorted(fm.t_ns, truth.t_ns[0] + 12_000_000_000))
    b = fm.b.copy()
    b[w, 1] *= -1.0  # a sign slip of one coil (the front end's typical gross error)
    bad = FieldMeasurements(fm.t_ns, b, fm.cov, fm.valid, fm.flags, fm.frame, fm.source)
    r2 = filter_dive(dive, CFG, hs, bad)
    # no position fits a window with one coil's sign flipped (its own fit's RMS is far
    # above the limit), so it is rejected before the NIS gate is even needed
    assert r2.counts["field_inconsistent"] == res.counts["field_inconsistent"] + 1
    assert _rejected(r2) == _rejected(res) + 1
    # rejected = as if the window had not been there (no update, same state afterwards)
    valid = fm.valid.copy()
    valid[w] = False
    r3 = filter_dive(dive, CFG, hs, FieldMeasurements(fm.t_ns, fm.b, fm.cov, valid, fm.flags,
                                                      fm.frame, fm.source))
    np.testing.assert_allclose(r2.estimates.position, r3.estimates.position, atol=1e-12)
    # and the filter without the outlier stays within its accuracy of the clean run
    assert np.abs(r2.estimates.position - res.estimates.position).max() < 0.01


def test_causal_no_future_windows(dyn):
    """Estimates at t <= T use only windows that have ended by T (centre + half window)."""
    dive, truth, fm, hs, res = dyn
    T = int(truth.t_ns[0]) + 15_000_000_000
    half = round(CFG.frontend.window_s * 1e9) // 2
    b = fm.b.copy()
    late = fm.t_ns + half > T
    b[late] *= 1.05  # different (still plausible) future windows
    alt = filter_dive(dive, CFG, hs, FieldMeasurements(fm.t_ns, b, fm.cov, fm.valid, fm.flags,
                                                       fm.frame, fm.source))
    m = res.estimates.t_ns <= T
    np.testing.assert_array_equal(alt.estimates.position[m], res.estimates.position[m])
    assert not np.array_equal(alt.estimates.position[~m], res.estimates.position[~m])


def test_frontend_measurements_default_and_bad_frame(dyn):
    dive, _, fm, hs, _ = dyn
    wrong = FieldMeasurements(fm.t_ns, fm.b, fm.cov, fm.valid, fm.flags, "H", fm.source)

    with pytest.raises(ValueError, match="frame M"):
        run_filter(dive, CFG, hs, wrong)


def test_cli_on_sample_dive(tmp_path):
    from pathlib import Path

    from emfusion.cli import main

    root = Path(__file__).resolve().parents[1] / "data" / "sample_dive"
    out = tmp_path / "f"
    assert main(["filter", str(root / "dive.mcap"), "-o", str(out), "--truth", str(root / "truth.npz")]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "filter" and s["estimates"] > 400
    assert s["rmse_m"] < 0.15  # docking sample with the real front end (benchmarks/filter.md)
    assert (out / "estimates.mcap").stat().st_size > 0
    rows = (out / "filter.tum").read_text().splitlines()
    assert len(rows) == s["valid"] and len(rows[0].split()) == 8


# ------------------------------------------------------------- robustness (IEKF, faults)

@pytest.mark.parametrize("d0", [[0.04, -0.03, 0.03], [0.05, 0.0, 0.0]])
def test_iterated_update_converges_near_the_beacon(d0):
    """At 0.3 m a 5 cm prior error changes the field by ~50 %: one linearised step leaves a
    second-order error of order cm; three Gauss-Newton iterations reach the window's own
    precision (noise-free fields here, so ~0 up to the prior's pull)."""
    r_true = np.array([0.12, -0.08, 0.25])
    b = coil_fields(r_true[None], CFG.beacon)[0]  # W = D, R_WB = I, R_BM = I
    cov = np.tile(np.eye(3) * 3e-8**2, (3, 1, 1))
    err = {}
    for it in (1, 3):
        hs = manual_handshake(r_true + np.array(d0), 0, position_std_m=0.05)
        ekf = ErrorStateEKF(CFG, hs, FilterParams(iterations=it))
        assert ekf.update_field(b, cov, np.ones(3, bool))
        err[it] = float(np.linalg.norm(ekf.x.r_D - r_true))
    assert err[1] > 0.01, err  # the plain EKF is visibly off (17-29 mm measured)
    assert err[3] < 0.001, err  # the IEKF: 0.14-0.16 mm measured


@pytest.fixture(scope="module")
def moment_error():
    """The 25 s dynamic dive with 10 % coil-moment errors (the estimator keeps the nominal
    moments) through the real front end, handshake from the truth."""
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.simulation.impairments import Impairments

    dive, truth = simulate("dynamic", CFG, seed=1, impairments=Impairments(moment_error=0.1, seed=1),
                           options=SimOptions(duration_s=25.0, camera=False))
    hs = _handshake(truth)
    return dive, truth, hs, smoother_measurements(dive, CFG, hs)


def _err(est, truth):
    return np.linalg.norm(est.position - truth.interp_r(est.t_ns), axis=1)


def test_moment_error_stays_bounded_and_is_reported(moment_error):
    """Bound: a moment error dm/m moves the dipole-range solution by ~(dm/m)/3 of the range
    (|B| ~ m / r^3): 3.3 % of <= 0.87 m = 2.9 cm, plus the filter's 2 cm noise level ->
    RMSE < 5 cm; max < 10 cm (twice that). The model error must show, not be hidden: the
    windows' own variance factors are well above 1 and the mean NEES stays below 10."""
    dive, truth, hs, fm = moment_error
    res = filter_dive(dive, CFG, hs, fm)
    est = res.estimates
    e = _err(est, truth)
    late = (est.t_ns - est.t_ns[0]) > 5e9
    rmse = float(np.sqrt(np.mean(e[late] ** 2)))
    assert rmse < 0.05, rmse  # 2.7 cm measured (the previous filter: 1.3 m)
    assert e[late].max() < 0.10, e[late].max()  # 4.8 cm
    assert np.median(res.variance_factors) > 2.0  # 27 here, 1.0 on the clean dive
    cov = est.cov[:, :3, :3]
    err = est.position - truth.interp_r(est.t_ns)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    assert np.mean(nees[late]) < 10.0, np.mean(nees[late])  # 4.6
    # most windows are used (not gated out while the IMU drifts)
    assert res.counts["field_updates"] >= 0.8 * len(fm)


@pytest.fixture(scope="module")
def fault_dive():
    """tests/test_faults.py's dive: 20 s dynamic, seed 3, handshake from the truth."""
    dive, truth = simulate("dynamic", CFG, seed=3, options=SimOptions(duration_s=20.0, camera=False))
    hs = manual_handshake(truth.r_D[0], int(truth.t_ns[0]), R_DB=quat_to_matrix(truth.q_DB[0]))
    return dive, truth, hs


def _settle_s(est, truth, t_back_s, thr, horizon_s=6.0):
    """Seconds after t_back until the error stays below thr (up to t_back + horizon)."""
    t = (est.t_ns - truth.t_ns[0]) * 1e-9
    e = _err(est, truth)
    m = (t >= t_back_s) & (t <= t_back_s + horizon_s)
    bad = np.flatnonzero(m & (e > thr))
    return 0.0 if len(bad) == 0 else float(t[bad[-1] + 1] - t_back_s)


def test_reacquires_within_3s_after_leaving_range(fault_dive):
    """The beacon signal fades to its 3 m level at 3 s and is back at 7 s: the filter must
    be within max(3 x its clean level, 2 cm) again by 10 s, via a re-acquisition."""
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.simulation import faults as F

    dive, truth, hs = fault_dive
    d, _ = F.leave_range(dive, truth, 3.0, 4.0, cfg=CFG)
    res = filter_dive(d, CFG, hs, smoother_measurements(d, CFG, hs))
    est = res.estimates
    t = (est.t_ns - truth.t_ns[0]) * 1e-9
    e = _err(est, truth)
    level = float(np.median(e[(t > 1.0) & (t < 3.0)]))
    thr = max(3 * level, 0.02)
    rec = _settle_s(est, truth, 7.0, thr)
    assert rec <= 3.0, (rec, thr)  # 0.55 s measured
    assert res.counts["reacquired"] >= 1
    # the reported std grew while the signal was lost and is back at its level after
    std = np.sqrt(np.trace(est.cov[:, :3, :3], axis1=1, axis2=2))
    assert std[np.searchsorted(t, 6.5)] > 3 * std[np.searchsorted(t, 2.5)]
    assert std[np.searchsorted(t, 11.0)] < 0.05


def test_imu_dropout_is_bridged(fault_dive):
    """A 1 s IMU outage at 8 s (on the move): the state coasts (no stale sample is held),
    the covariance grows, and the error over the gap + 3 s stays within max(3 x the clean
    run's level, 3 cm); holding the last sample over the gap (the old behaviour) does not."""
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.simulation import faults as F

    dive, truth, hs = fault_dive
    clean = filter_dive(dive, CFG, hs, smoother_measurements(dive, CFG, hs)).estimates
    d, _ = F.dropout(dive, truth, 8.0, 1.0, stream="imu")
    fm = smoother_measurements(d, CFG, hs)
    res = filter_dive(d, CFG, hs, fm)
    est = res.estimates
    assert res.counts["coast_steps"] > 0
    e, e0 = _err(est, truth), _err(clean, truth)
    t = (est.t_ns - truth.t_ns[0]) * 1e-9
    level = float(np.median(e0[(t > 1.0) & (t < 8.0)]))
    gap = (t >= 8.0) & (t <= 12.0)
    assert e[gap].max() < max(3 * level, 0.03), (e[gap].max(), level)  # 2.7 cm vs 1.9 cm level
    assert e[t > 12.0].max() < 0.03  # 0.6 cm measured
    # the covariance grows over the gap more than over the same second of the clean run
    std = np.sqrt(np.trace(est.cov[:, :3, :3], axis1=1, axis2=2))
    std0 = np.sqrt(np.trace(clean.cov[:, :3, :3], axis1=1, axis2=2))
    i = np.searchsorted(t, 8.9)
    assert std[i] > 1.5 * std0[i]  # 6.7 vs 2.0 cm measured
    held = filter_dive(d, CFG, hs, fm, FilterParams(imu_gap_s=10.0)).estimates
    assert _err(held, truth)[gap].max() > 0.2  # 35 cm, then 1.75 m: the failure this fixes
