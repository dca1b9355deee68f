"""Calibration: factor Jacobians, CRLB against finite differences and Monte Carlo, the
k vs r^3 degeneracy, and a short calibration run that recovers the relative moment scales."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative41,
    numericalDerivative42,
    numericalDerivative43,
    numericalDerivative44,
)
from jacobians import check_jacobians

from emfusion.calibration.crlb import EpochNoise, epoch_jacobian, fisher, position_bound
from emfusion.calibration.factors import make_calibration_factor
from emfusion.calibration.observability import Priors, analyse, information, prior_information
from emfusion.config import config_from_dict, load_config
from emfusion.physics.beacon import coil_fields

CFG = load_config()
# the dipole (paper Eq. 1): the CRLB and observability checks below rest on its homogeneity
DIPOLE = CFG.replace(beacon=dataclasses.replace(CFG.beacon, model="dipole"))
COV = np.diag([1.0, 2.0, 1.5]) * 1e-14


@pytest.mark.parametrize("model", ["dipole", "loop"])
def test_calibration_factor_jacobians(model):
    rng = np.random.default_rng(5)
    for trial in range(3):
        D = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.3)
        u = rng.normal(size=3)
        r = u / np.linalg.norm(u) * rng.uniform(0.2, 0.8)
        X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), D.transformFrom(r))
        Q = gtsam.Rot3.Expmap(rng.normal(size=3) * 0.1)
        s = np.array([rng.uniform(0.9, 1.1)])
        f = make_calibration_factor(1, 2, 3, 4, trial, np.full(3, 1e-6), COV, CFG.beacon,
                                    model=model, robust=None)
        check_jacobians(f, (X, D, s, Q), [numericalDerivative41, numericalDerivative42,
                                          numericalDerivative43, numericalDerivative44])


def test_calibration_factor_prediction_is_rotated_scaled_field():
    r = np.array([0.4, -0.3, 0.2])
    Q = gtsam.Rot3.Expmap([0.05, -0.02, 0.08])
    f = make_calibration_factor(1, 2, 3, 4, 1, np.zeros(3), COV, CFG.beacon, model=CFG.beacon.model,
                                robust=None)
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(gtsam.Rot3(), r))
    v.insert(2, gtsam.Pose3())
    v.insert(3, np.array([1.1]))
    v.insert(4, Q)
    expect = Q.matrix().T @ (1.1 * coil_fields(r[None], CFG.beacon)[0, 1])
    np.testing.assert_allclose(f.unwhitenedError(v), expect, rtol=1e-12)


def test_crlb_jacobian_matches_finite_differences():
    r0 = np.array([0.6, 0.5, -0.4])
    A = epoch_jacobian(r0, DIPOLE, ("position", "yaw", "scales"))
    eps = 1e-7

    def model(th):
        r, psi, s = th[:3], th[3], th[4:]
        c, si = math.cos(psi), math.sin(psi)
        Rz = np.array([[c, -si, 0], [si, c, 0], [0, 0, 1.0]])
        return (coil_fields(r[None], DIPOLE.beacon)[0] * s[:, None] @ Rz.T).reshape(-1)

    th0 = np.r_[r0, 0.0, np.ones(3)]
    N = np.stack([(model(th0 + eps * e) - model(th0 - eps * e)) / (2 * eps) for e in np.eye(7)], 1)
    np.testing.assert_allclose(A, N, rtol=1e-6, atol=1e-8 * np.abs(N).max())
    # the common moment scale trades with the range: F singular with all scales free
    assert position_bound(fisher(r0, DIPOLE, 1e-8, ("position", "scales"))) == math.inf
    assert math.isfinite(position_bound(fisher(r0, DIPOLE, 1e-8, ("position", "scales")),
                                        prior=np.r_[0, 0, 0, 0.01, 0.01, 0.01]))


def test_crlb_issue_claim_at_1p4m():
    """One lock-in output at 1.4 m: about 4 cm (position only), worse with the yaw free."""
    noise = EpochNoise.from_config(DIPOLE)
    assert 0.8 < noise.lockin_looks_per_s < 0.84
    u = np.ones(3) / math.sqrt(3)
    b = position_bound(fisher(1.4 * u, DIPOLE, noise.lockin_sigma))
    by = position_bound(fisher(1.4 * u, DIPOLE, noise.lockin_sigma, ("position", "yaw")))
    assert 0.035 < b < 0.05
    assert 0.055 < by < 0.08
    # equal information per second from both front ends (white noise)
    a = noise.lockin_looks_per_s / noise.lockin_sigma**2
    w = noise.window_per_s / noise.window_sigma**2
    assert abs(a / w - 1) < 0.05


def test_crlb_matches_lm_monte_carlo():
    """Scatter of the baseline LM (position + yaw) at 0.7 m against the bound."""
    from emfusion.baseline.lm import DipoleLM

    r = np.array([0.5, 0.4, -0.25])
    sigma = 2e-8
    lm = DipoleLM(DIPOLE.beacon.moments, DIPOLE.beacon.mu_r)
    B = coil_fields(r[None], DIPOLE.beacon)[0]
    rng = np.random.default_rng(11)
    est = np.array([lm.solve(B + rng.normal(0, sigma, B.shape), np.r_[r, 0.0], sigma).x
                    for _ in range(1500)])
    C = np.linalg.inv(fisher(r, DIPOLE, sigma, ("position", "yaw")))
    emp = np.cov(est.T)
    # relative standard error of a variance from 1500 samples: sqrt(2/1500) = 3.7 %
    np.testing.assert_allclose(np.diag(emp), np.diag(C), rtol=0.15)


def test_observability_degeneracies():
    """Free positions: common scale unobservable without a position fix; attitude held:
    misalignment trades with the dock rotation."""
    rng = np.random.default_rng(2)
    t = np.linspace(0, 1, 40)
    r = np.column_stack([0.7 - 0.5 * t, 0.3 + 0.1 * t, -0.3 + 0.05 * np.sin(6 * t)])
    R_held = np.broadcast_to(np.eye(3), (40, 3, 3)).copy()
    F = information(r, R_held, DIPOLE, 3e-8, positions="free")
    o = analyse(F)
    assert o.rank <= 9 - 3 - 1  # 3 misalignment/dock pairs + the common scale
    rigid = analyse(information(r, R_held, DIPOLE, 3e-8, positions="rigid"))
    assert rigid.rank == 12  # exact IMU translation pins the scale and the dock rotation
    from emfusion.geometry import so3_exp

    R_turn = np.stack([so3_exp(rng.normal(size=3) * 0.3) for _ in range(40)])
    o2 = analyse(information(r, R_turn, DIPOLE, 3e-8, positions="free"))
    assert o2.rank == 8  # attitude changes separate misalignment from dock; k stays free
    pr = prior_information(Priors(scale=0.1), 9)
    with_prior = analyse(F + pr)
    assert with_prior.common_scale_std <= 0.1 + 1e-9 or with_prior.common_scale_std == math.inf


def test_calibrated_toml_round_trips(tmp_path):
    from emfusion.calibration.result import CalibrationResult, calibrated_config, calibrated_toml

    res = CalibrationResult(np.array([1.1, 0.9, 0.95]), np.eye(3) * 1e-4, np.eye(3),
                            np.array([1.0, -2.0, 0.5]), np.eye(3) * 1e-6,
                            np.array([16.01, 20.0, 25.0]), np.array([1e-4, np.nan, 1e-4]))
    text = calibrated_toml(CFG, res, "dive.mcap")
    import tomllib

    new = config_from_dict(tomllib.loads(text))
    want = calibrated_config(CFG, res)
    assert new.beacon == want.beacon
    np.testing.assert_allclose(new.beacon.moments, CFG.beacon.moments * res.scales[:, None], rtol=1e-12)
    assert new.magnetometer.misalignment_rpy_deg == (1.0, -2.0, 0.5)
    assert new.beacon.coils[1].frequency_hz == CFG.beacon.coils[1].frequency_hz
    assert "+-" in text.splitlines()[2]


def test_calibrate_short_static_dive_recovers_relative_scales():
    """30 s of the static scenario (beacon rigidly mounted: no waves), 10 % moment errors.

    The common scale k is pinned only by the handshake's absolute position (2 mm per axis
    at |r0|): sigma_k >= 3 * 0.002 / |r0| (field ~ k / r^3), the IMU's two 10 cm hops add
    little; the estimator must reach that bound, be consistent with the truth, and its
    position RMSE must lie within 3 sigma of its own reported position uncertainty."""
    from emfusion.calibration.calibrate import calibrate
    from emfusion.evaluation import error_stats, position_errors
    from emfusion.frontend.handshake import manual_handshake
    from emfusion.geometry import quat_to_matrix
    from emfusion.simulation.impairments import Impairments
    from emfusion.simulation.simulate import SimOptions, simulate

    dive, truth = simulate("static", CFG, 1, Impairments(moment_error=0.1, seed=1),
                           SimOptions(camera=False, duration_s=30.0))
    k = int(np.searchsorted(truth.t_ns, truth.t_ns[0] + 6 * 10**9))
    hs = manual_handshake(truth.r_D[k], int(truth.t_ns[k]), R_DB=quat_to_matrix(truth.q_DB[k]),
                          position_std_m=0.002)
    res = calibrate(dive, CFG, hs, fixed_dock=True)
    s = np.asarray(truth.meta["moment_scale"])
    rel, rel_std = res.relative_scales()
    want = s / np.exp(np.mean(np.log(s)))
    assert np.all(np.abs(rel / want - 1) < 0.01)  # issue target: relative scales within 1 %
    assert np.all(np.abs(rel - want) < 4 * rel_std + 1e-3)
    g, gs = res.common_scale()
    bound = 3 * 0.002 / np.linalg.norm(truth.r_D[k])  # 1.24 % at the first grid point
    assert 0.8 * bound < gs < 1.05 * bound
    assert abs(g - np.exp(np.mean(np.log(s)))) < 3 * gs
    est = res.estimates()
    rms_std = math.sqrt(np.mean(np.trace(est.cov[est.valid][:, :3, :3], axis1=1, axis2=2)))
    rmse = error_stats(position_errors(est, truth)).rmse_m
    assert rmse < 3 * rms_std  # the scale error is common to all keyframes: one draw
    assert rmse < 0.003  # issue target (given the initial position), this seed
    assert res.rest.sum() > 0.3 * len(res.rest)  # two 8 s dwells detected
    assert np.all(np.abs(res.frequencies_hz - CFG.beacon.frequencies_hz) < 1e-3)


def test_calibrate_cli_writes_a_config_that_flies_better(tmp_path):
    """`emfusion calibrate` on a simulated MCAP: the TOML loads, carries the relative moments
    within 1 % and the common scale within 3 reported sigma, and the batch smoother flown
    with it has a smaller position RMSE than with the nominal config."""
    import json

    from emfusion.calibration.calibrate import CalibrationPriors, calibrate
    from emfusion.cli import main
    from emfusion.evaluation import error_stats, position_errors
    from emfusion.frontend.handshake import manual_handshake
    from emfusion.geometry import matrix_to_rpy, quat_to_matrix
    from emfusion.io.dive_mcap import read_dive
    from emfusion.simulation.impairments import Impairments
    from emfusion.simulation.simulate import SimOptions, simulate, write_simulation

    dive, truth = simulate("static", CFG, 2, Impairments(moment_error=0.1, seed=2),
                           SimOptions(camera=False, duration_s=25.0))
    write_simulation(tmp_path, dive, truth, CFG)
    k = int(np.searchsorted(truth.t_ns, truth.t_ns[0] + 4 * 10**9))
    r0 = truth.r_D[k]
    yaw = math.degrees(matrix_to_rpy(quat_to_matrix(truth.q_DB[k]))[2])
    init = ["--init-position", ",".join(f"{x:.4f}" for x in r0), "--init-yaw", f"{yaw:.2f}",
            "--init-time", "4"]
    out, js = tmp_path / "cal.toml", tmp_path / "cal.json"
    assert main(["calibrate", str(tmp_path / "dive.mcap"), *init, "--init-std", "0.002",
                 "--fixed-dock", "-o", str(out), "--json", str(js)]) == 0
    cal = load_config(out)
    summ = json.loads(js.read_text())
    m = np.array([c.moment for c in cal.beacon.coils])
    s_true = np.asarray(truth.meta["moment_scale"])
    got = m / np.array([c.moment for c in CFG.beacon.coils])
    g_true = np.exp(np.mean(np.log(s_true)))
    g = np.exp(np.mean(np.log(got)))
    assert np.all(np.abs((got / g) / (s_true / g_true) - 1) < 0.01)
    assert abs(g - g_true) < 3 * summ["common_scale_std"]
    # fly both configs: the same graph with the hardware held fixed (= batch smoothing)
    d2 = read_dive(tmp_path / "dive.mcap", CFG.topics)
    hs = manual_handshake(np.round(r0, 4), dive.t0_ns + 4 * 10**9, yaw=math.radians(round(yaw, 2)))
    fixed = CalibrationPriors(estimate_scales=False, estimate_misalignment=False)
    e = [error_stats(position_errors(calibrate(d2, c, hs, priors=fixed).estimates(), truth)).rmse_m
         for c in (CFG, cal)]
    assert e[1] < 0.5 * e[0]


def test_common_scale_bound_is_the_dipole_homogeneity():
    """(k, r) -> (c^3 k, c r) leaves the fields unchanged, so a position prior of std
    sigma_p at r0 bounds ln k by 3 sigma_p / r0: check the invariance and the formula."""
    from emfusion.calibration.crlb import common_scale_bound

    r = np.array([0.3, 0.15, 0.35])
    c = 1.01
    np.testing.assert_allclose(coil_fields(c * r[None], DIPOLE.beacon)[0] * c**3,
                               coil_fields(r[None], DIPOLE.beacon)[0], rtol=1e-12)
    sk, sr = common_scale_bound(float(np.linalg.norm(r)), 0.002, 0.64)
    assert abs(sk - 3 * 0.002 / np.linalg.norm(r)) < 1e-15
    assert abs(sr - 0.002 * 0.64 / np.linalg.norm(r)) < 1e-15


def test_continuous_carrier_phase_removes_the_tracker_start_step():
    """The lock-in tracker's phase is 0 until its first update and then jumps to the first
    measured carrier phase; `calibrate`'s front end removes that step (per coil, latched
    across chunks), so the windows right after it are not projected cos(step) short.
    Dynamic seed 5 with noise, handshake 4 s in (the step at ~4.1 s): every valid window's
    amplitude within 4.5 reported sigma of the truth (36 values; the front end as-is was
    22 sigma / 44 % low there)."""
    from emfusion.calibration.calibrate import tracked_measurements
    from emfusion.frontend.handshake import manual_handshake
    from emfusion.frontend.pipeline import continuous_phase
    from emfusion.geometry import quat_to_matrix
    from emfusion.simulation.impairments import Impairments
    from emfusion.simulation.simulate import SimOptions, simulate
    from emfusion.smoother.synthetic import synthetic_measurements

    psi = np.array([[0.0, 0.0], [0.0, 0.0], [1.2, 0.0], [1.3, -2.0]])
    a, p0 = continuous_phase(psi[:3], None)
    b, p1 = continuous_phase(psi[3:], p0)
    np.testing.assert_allclose(np.vstack([a, b]), [[0, 0], [0, 0], [0, 0], [0.1, 0]], atol=1e-15)
    np.testing.assert_allclose(p1, [1.2, -2.0])
    dive, truth = simulate("dynamic", CFG, 5, Impairments(moment_error=0.1, seed=5),
                           SimOptions(camera=False, duration_s=10.0))
    k = int(np.searchsorted(truth.t_ns, truth.t_ns[0] + 4 * 10**9))
    hs = manual_handshake(truth.r_D[k], int(truth.t_ns[k]), R_DB=quat_to_matrix(truth.q_DB[k]),
                          position_std_m=0.002)
    fm, _ = tracked_measurements(dive, CFG, hs)
    syn = synthetic_measurements(truth, CFG, seed=0, sigma=1e-15, t0_ns=int(fm.t_ns[0]) - 250_000_000)
    n = min(len(fm), len(syn))
    ok = fm.valid[:n].all(axis=1)
    assert ok.sum() >= 10
    amp = np.linalg.norm(fm.b[:n], axis=2) - np.linalg.norm(syn.b[:n], axis=2)
    z = amp / np.sqrt(np.trace(fm.cov[:n], axis1=2, axis2=3) / 3)
    assert np.abs(z[ok]).max() < 4.5


def test_misalignment_yaw_within_half_a_degree_when_the_vehicle_rolls_and_pitches():
    """Yaw misalignment (about body z) commutes with the vehicle's yaw, so heading turns
    alone do not separate it from the dock's yaw (measured: 0.78 deg error with +-1 deg of
    yaw, 0.56 deg with +-30 deg); rolling and pitching do (observability.md). Dynamic 40 s,
    5 deg misalignment per axis, the vehicle rolling +-15 deg and pitching +-10 deg while it
    yaws +-30 deg: every axis within the issue's 0.5 deg and within 3 reported sigma."""
    from emfusion.calibration.calibrate import calibrate, tracked_measurements
    from emfusion.frontend.handshake import manual_handshake
    from emfusion.geometry import matrix_to_rpy, quat_to_matrix
    from emfusion.simulation.impairments import Impairments
    from emfusion.simulation.simulate import SimOptions, simulate
    from emfusion.simulation.trajectory import Attitude, ScenarioOptions
    from emfusion.smoother.params import SmootherParams

    opt = SimOptions(camera=False, duration_s=40.0, scenario=ScenarioOptions(
        attitude=Attitude(amplitudes_deg=(15.0, 10.0, 30.0), periods_s=(7.0, 9.0, 30.0))))
    dive, truth = simulate("dynamic", CFG, 1, Impairments(misalignment_deg=5.0, seed=1), opt)
    k = int(np.searchsorted(truth.t_ns, truth.t_ns[0] + 4_000_000_000))  # in the first hold
    hs = manual_handshake(truth.r_D[k], int(truth.t_ns[k]), R_DB=quat_to_matrix(truth.q_DB[k]),
                          position_std_m=0.002)
    fm = tracked_measurements(dive, CFG, hs)[0]
    cal = calibrate(dive, CFG, hs, fm, SmootherParams(velocity_prior_sigma=0.02), rows=False)
    err = np.degrees(matrix_to_rpy(cal.R_BM.T @ np.asarray(truth.meta["R_BM"])))
    assert np.all(np.abs(err) < 0.5), err
    assert np.all(np.abs(err) < 3 * cal.misalignment_std_deg), (err, cal.misalignment_std_deg)


def test_calibrate_honours_the_configured_dock_mount():
    """``[dock] mount = "fixed"`` gives calibration's first pass the rigid-dock model, as the
    ``--fixed-dock`` flag does; a hanging dock keeps the configured oscillator."""
    import dataclasses

    from emfusion.calibration.calibrate import first_pass_params
    from emfusion.factors.heave import FIXED_DOCK, heave_from_config

    fixed = CFG.replace(dock=dataclasses.replace(CFG.dock, mount="fixed"))
    assert first_pass_params(None, fixed).heave == FIXED_DOCK
    assert first_pass_params(None, CFG, fixed_dock=True).heave == FIXED_DOCK
    hanging = first_pass_params(None, CFG)
    assert hanging.heave == heave_from_config(CFG.dock) != FIXED_DOCK
    assert not hanging.calibrate


# ------------------------------------------------------------------ window-slope factors

def _slope_state(rng):
    """(X_a, D_a, X_b, D_b): r at 0.2-0.8 m, b a short move of the vehicle and the dock."""
    Da = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.3)
    u = rng.normal(size=3)
    Xa = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)),
                     Da.transformFrom(u / np.linalg.norm(u) * rng.uniform(0.2, 0.8)))
    Db = Da.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.01), rng.normal(size=3) * 0.02))
    Xb = Xa.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.05), rng.normal(size=3) * 0.03))
    return Xa, Da, Xb, Db


def _clipped(cov, lost):
    from emfusion.frontend.measurements import CLIPPED_VAR

    c = cov.copy()
    c[list(lost), :] = 0.0
    c[:, list(lost)] = 0.0
    c[list(lost), list(lost)] = CLIPPED_VAR
    return c


COV_CORR = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]]) * 1e-14


@pytest.mark.parametrize("model", ["dipole", "loop"])
@pytest.mark.parametrize("lost", [(), (2,), (0, 1)])
def test_calibration_slope_factor_jacobians(model, lost):
    """Against numerical derivatives w.r.t. every key, with and without the scale key and
    with axes lost to saturation (k-row errors)."""
    from gtsam.utils.numerical_derivative import (
        numericalDerivative51,
        numericalDerivative52,
        numericalDerivative53,
        numericalDerivative54,
        numericalDerivative55,
        numericalDerivative61,
        numericalDerivative62,
        numericalDerivative63,
        numericalDerivative64,
        numericalDerivative65,
        numericalDerivative66,
    )

    from emfusion.calibration.factors import make_calibration_slope_factor

    rng = np.random.default_rng(11 if model == "dipole" else 12)
    cov = _clipped(COV_CORR, lost)
    for trial in range(3):
        Xa, Da, Xb, Db = _slope_state(rng)
        Q = gtsam.Rot3.Expmap(rng.normal(size=3) * 0.1)
        s = np.array([rng.uniform(0.9, 1.1)])
        dz = rng.normal(size=3) * 1e-7
        f = make_calibration_slope_factor(1, 2, 3, 4, 5, 6, trial, dz, cov, CFG.beacon, span=2.0,
                                          model=model, robust=None)
        assert list(f.keys()) == [1, 2, 3, 4, 5, 6] and f.dim() == 3 - len(lost)
        check_jacobians(f, (Xa, Da, Xb, Db, s, Q),
                        [numericalDerivative61, numericalDerivative62, numericalDerivative63,
                         numericalDerivative64, numericalDerivative65, numericalDerivative66])
        f = make_calibration_slope_factor(1, 2, 3, 4, None, 6, trial, dz, cov, CFG.beacon,
                                          model=model, robust=None)
        assert list(f.keys()) == [1, 2, 3, 4, 6]
        check_jacobians(f, (Xa, Da, Xb, Db, Q),
                        [numericalDerivative51, numericalDerivative52, numericalDerivative53,
                         numericalDerivative54, numericalDerivative55])


@pytest.mark.parametrize("lost", [(), (1,), (0, 2)])
def test_calibration_slope_factor_is_the_rotated_scaled_field_difference(lost):
    """e = Q^T s (b_B(X_b, D_b) - b_B(X_a, D_a)) - span dz on the kept axes of M, from the
    vectorised field model (not the factors' callbacks); whitened by span^2 times the kept
    covariance block; at Q = R_BM and s = 1 it is the fixed-misalignment slope factor."""
    from emfusion.calibration.factors import make_calibration_slope_factor
    from emfusion.factors.field_slope import make_slope_factor

    rng = np.random.default_rng(13)
    keep = np.setdiff1d(np.arange(3), lost)
    cov = _clipped(COV_CORR, lost)
    Xa, Da, Xb, Db = _slope_state(rng)
    Q = gtsam.Rot3.Expmap([0.05, -0.02, 0.08])
    dz = rng.normal(size=3) * 1e-7

    def b_B(X, D, coil):
        r = D.transformTo(X.translation())
        R_BD = X.rotation().matrix().T @ D.rotation().matrix()
        return R_BD @ coil_fields(np.asarray(r)[None], CFG.beacon)[0, coil]

    for coil in range(3):
        v = gtsam.Values()
        for kk, x in ((1, Xa), (2, Da), (3, Xb), (4, Db), (5, np.array([1.07])), (6, Q)):
            v.insert(kk, x)
        want = (Q.matrix().T @ (1.07 * (b_B(Xb, Db, coil) - b_B(Xa, Da, coil))) - 2.0 * dz)[keep]
        f = make_calibration_slope_factor(1, 2, 3, 4, 5, 6, coil, dz, cov, CFG.beacon, span=2.0,
                                          robust=None)
        np.testing.assert_allclose(f.unwhitenedError(v), want, rtol=1e-9)
        ck = 4.0 * COV_CORR[np.ix_(keep, keep)]
        assert f.error(v) == pytest.approx(0.5 * want @ np.linalg.solve(ck, want), rel=1e-9)
        # the fixed-misalignment factor with the scale key: the same error
        g = make_slope_factor(1, 2, 3, 4, coil, dz, cov, CFG.beacon, span=2.0, robust=None,
                              R_BM=Q, key_scale=5)
        assert list(g.keys()) == [1, 2, 3, 4, 5]
        np.testing.assert_allclose(g.unwhitenedError(v), want, rtol=1e-9)


@pytest.mark.parametrize("lost", [(2,), (0, 1)])
def test_calibration_factor_leaves_out_clipped_axes(lost):
    """Axes at CLIPPED_VAR (in M) are left out: the full factor's other rows, the kept
    covariance block, Jacobians against numerical ones."""
    rng = np.random.default_rng(14)
    keep = np.setdiff1d(np.arange(3), lost)
    cl = _clipped(COV_CORR, lost)
    for coil in range(3):
        D = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.3)
        u = rng.normal(size=3)
        X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), D.transformFrom(u / np.linalg.norm(u) * 0.5))
        Q = gtsam.Rot3.Expmap(rng.normal(size=3) * 0.1)
        s = np.array([1.04])
        z = rng.normal(size=3) * 1e-6
        full = make_calibration_factor(1, 2, 3, 4, coil, z, COV_CORR, CFG.beacon, robust=None)
        f = make_calibration_factor(1, 2, 3, 4, coil, z, cl, CFG.beacon, robust=None)
        assert f.dim() == len(keep)
        v = gtsam.Values()
        for kk, x in ((1, X), (2, D), (3, s), (4, Q)):
            v.insert(kk, x)
        ek = full.unwhitenedError(v)[keep]
        np.testing.assert_allclose(f.unwhitenedError(v), ek, rtol=1e-12)
        np.testing.assert_allclose(f.error(v), 0.5 * ek @ np.linalg.solve(COV_CORR[np.ix_(keep, keep)], ek),
                                   rtol=1e-9)
        check_jacobians(f, (X, D, s, Q), [numericalDerivative41, numericalDerivative42,
                                          numericalDerivative43, numericalDerivative44])
    from emfusion.errors import EstimationError
    from emfusion.frontend.measurements import CLIPPED_VAR

    with pytest.raises(EstimationError, match="every axis"):
        make_calibration_factor(1, 2, 3, 4, 0, np.zeros(3), np.eye(3) * CLIPPED_VAR, CFG.beacon)
