"""Online self-calibration (emfusion.smoother.calibration): coil moment scales and the
magnetometer misalignment as global variables of the online and batch smoothers.

One 25 s dynamic dive (seed 1) with the paper's impairments (10 % moment error per coil,
5 deg misalignment per axis) and synthetic field windows (the smoother alone, as in
tests/test_smoother.py). Tolerances: the issue's targets (relative scales 1 %, dynamic
RMSE 15 mm) and the estimators' own reported std (4 sigma); NEES bound: a single 3-dof
draw is below chi2_3(0.975) = 9.35, and the keyframe mean of correlated draws is too."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative31,
    numericalDerivative32,
    numericalDerivative33,
)
from jacobians import check_jacobians
from smoother_dive import handshake_from_truth

from emfusion.calibration.factors import make_calibration_factor
from emfusion.config import config_from_dict, config_to_toml, load_config
from emfusion.errors import ConfigError, EstimationError
from emfusion.geometry import matrix_to_rpy
from emfusion.simulation.impairments import Impairments
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.calibration import Q_KEY, S, batch_estimate, online_estimate
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams, resolve
from emfusion.smoother.synthetic import synthetic_measurements

CFG = load_config()
WIN = 500_000_000
CHI2_3_975 = 9.348  # scipy.stats.chi2.ppf(0.975, 3)


@pytest.fixture(scope="module")
def dive():
    d, truth = simulate("dynamic", CFG, 1, Impairments(moment_error=0.1, misalignment_deg=5.0, seed=1),
                        SimOptions(duration_s=25.0, camera=False))
    return d, truth, synthetic_measurements(truth, CFG, seed=2), handshake_from_truth(truth, 1)


def _run(dive, calibrate, hook=None):
    d, _truth, fm, hs = dive
    sm = OnlineSmoother(CFG, hs, SmootherParams(calibrate=calibrate), measurement_grid=(int(fm.t_ns[0]), WIN))
    if hook is not None:
        hook(sm)
    return replay(sm, d, fm)


def _errors(est, truth):
    e = est.position - truth.interp_r(est.t_ns)
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(est.cov[:, :3, :3]), e)
    return math.sqrt(np.mean(np.sum(e**2, axis=1))), float(nees.mean())


def _check_estimate(est, truth, rel_tol=0.01):
    """Relative scales within the issue's 1 % and 4 reported sigma; common scale and
    misalignment within 4 sigma of the truth."""
    res = est.result(CFG)
    s = np.asarray(truth.meta["moment_scale"])
    g_true = float(np.exp(np.mean(np.log(s))))
    rel, rel_std = res.relative_scales()
    want = s / g_true
    assert np.all(np.abs(rel / want - 1) < rel_tol)
    assert np.all(np.abs(rel - want) < 4 * rel_std)
    g, gs = res.common_scale()
    assert abs(g - g_true) < 4 * gs
    assert gs < 0.1  # the handshake and the IMU pin it well below the 10 % prior
    err = np.degrees(matrix_to_rpy(res.R_BM.T @ np.asarray(truth.meta["R_BM"])))
    assert np.all(np.abs(err) < 4 * res.misalignment_std_deg)
    assert np.all(res.misalignment_std_deg[:2] < 1.0)  # roll/pitch from the fields (5 deg prior)
    return res


def test_calibration_factor_without_scale_key_jacobians():
    rng = np.random.default_rng(3)
    cov = np.diag([1.0, 2.0, 1.5]) * 1e-14
    for coil in range(3):
        D = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.3)
        u = rng.normal(size=3)
        X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), D.transformFrom(u / np.linalg.norm(u) * 0.5))
        Q = gtsam.Rot3.Expmap(rng.normal(size=3) * 0.1)
        f = make_calibration_factor(1, 2, None, 4, coil, np.full(3, 1e-6), cov, CFG.beacon, robust=None)
        assert list(f.keys()) == [1, 2, 4]
        check_jacobians(f, (X, D, Q), [numericalDerivative31, numericalDerivative32, numericalDerivative33])


def test_config_priors_and_switches():
    assert CFG.beacon.coils[0].moment_sigma == 0.1
    assert CFG.magnetometer.misalignment_sigma_deg == (5.0, 5.0, 5.0)
    import tomllib

    data = tomllib.loads(config_to_toml(CFG))
    assert config_from_dict(data) == CFG.replace(source="<dict>")
    bad = tomllib.loads(config_to_toml(CFG))
    bad["magnetometer"]["misalignment_sigma_deg"] = [1.0, -1.0, 1.0]
    with pytest.raises(ConfigError, match="misalignment_sigma_deg"):
        config_from_dict(bad)
    bad = tomllib.loads(config_to_toml(CFG))
    bad["beacon"]["coils"][1]["moment_sigma"] = -0.1
    with pytest.raises(ConfigError, match="moment_sigma"):
        config_from_dict(bad)
    # calibrate None: wherever the config gives a prior (the paper's file does); False: none
    assert SmootherParams().calibrate is None and resolve(SmootherParams(), CFG).calibrate is True
    hs = handshake_from_truth(simulate("dynamic", CFG, 1, options=SimOptions(duration_s=2.0, camera=False))[1])
    assert OnlineSmoother(CFG, hs).builder.calib is not None
    assert OnlineSmoother(CFG, hs, SmootherParams(calibrate=False)).builder.calib is None
    # per-parameter: a coil with sigma 0 keeps its moment, misalignment sigmas 0 -> no Q
    import dataclasses

    coils = tuple(dataclasses.replace(c, moment_sigma=0.0 if i == 1 else c.moment_sigma)
                  for i, c in enumerate(CFG.beacon.coils))
    cfg = CFG.replace(beacon=dataclasses.replace(CFG.beacon, coils=coils),
                      magnetometer=dataclasses.replace(CFG.magnetometer, misalignment_sigma_deg=(0.0, 0.0, 0.0)))
    sm = OnlineSmoother(cfg, hs, SmootherParams(calibrate=True))
    assert sm.builder.calib.keys == [S(0), S(2)]
    assert sm.state.isam.valueExists(S(0)) and not sm.state.isam.valueExists(S(1))
    assert not sm.state.isam.valueExists(Q_KEY)
    none = dataclasses.replace(cfg, beacon=dataclasses.replace(
        cfg.beacon, coils=tuple(dataclasses.replace(c, moment_sigma=0.0) for c in coils)))
    with pytest.raises(EstimationError, match="nothing to estimate"):
        OnlineSmoother(none, hs, SmootherParams(calibrate=True))


def test_online_calibration_recovers_hardware_and_consistency(dive):
    """Nominal config with the wrong hardware: ~30 mm and NEES ~40 (overconfident);
    calibrating: within the issue's 15 mm dynamic target, consistent, estimates within
    their std. Measured (seed 1): 29.9 -> 7.4 mm, NEES 42.9 -> 0.8."""
    truth = dive[1]
    nom = _run(dive, False)
    cal = _run(dive, True)
    r_nom, n_nom = _errors(nom.estimates(), truth)
    r_cal, n_cal = _errors(cal.estimates(), truth)
    assert r_cal < 0.015 and r_cal < 0.5 * r_nom
    assert n_nom > CHI2_3_975  # the nominal config is inconsistent with this hardware
    assert n_cal < CHI2_3_975
    _check_estimate(online_estimate(cal), truth)
    # the variables stay global: still in the fixed-lag smoother at the end of the dive
    assert all(cal.state.isam.valueExists(k) for k in cal.builder.calib.keys)
    # the window gate predicts with the estimates, not the configured hardware
    s = online_estimate(cal).scales
    np.testing.assert_allclose(cal.gate.beacon.moments, CFG.beacon.moments * s[:, None], rtol=1e-9)


def test_online_calibration_survives_a_reset(dive):
    """A forced reset mid-dive keeps the calibration at its estimate under its marginal
    std; the dive ends as accurate as without it (within the 15 mm target)."""
    seen = {}

    def hook(sm):
        orig = sm._update_new

        def upd(k, g, v):
            orig(k, g, v)
            if k == round(15.0 / sm.kf_dt_s):  # the keyframe at 15 s
                seen["before"] = online_estimate(sm)
                sm._reset(k, None, "test")
                seen["after"] = online_estimate(sm)

        sm._update_new = upd

    sm = _run(dive, True, hook)
    assert sm.counts["reset"] == 1
    b, a = seen["before"], seen["after"]
    np.testing.assert_allclose(a.scales, b.scales, rtol=1e-9)
    np.testing.assert_allclose(a.R_BM, b.R_BM, atol=1e-9)
    # the new prior is the old marginal: same std (the joint correlations are dropped)
    np.testing.assert_allclose(np.diag(a.scale_cov), np.diag(b.scale_cov), rtol=1e-6)
    np.testing.assert_allclose(a.misalignment_cov_rad, b.misalignment_cov_rad, rtol=1e-6, atol=1e-12)
    rmse, _ = _errors(sm.estimates(), dive[1])
    assert rmse < 0.015
    _check_estimate(online_estimate(sm), dive[1])


def test_batch_smoother_polishes_with_the_calibration(dive):
    """The batch smoother's recorded graph carries the calibration priors and factors:
    smaller error than online, estimates within their std (measured 3 mm here)."""
    d, truth, fm, hs = dive
    res = smooth(d, CFG, hs, fm, SmootherParams(calibrate=True))
    assert res.fallback is None
    graph, _ = res.online.recorded()
    n_cal = sum(1 for i in range(graph.size()) if graph.at(i) is not None
                and Q_KEY in list(graph.at(i).keys()))
    assert n_cal > 40  # window factors (one per window, its 3 coils in it) + the prior
    rmse, nees = _errors(res.estimates(), truth)
    nominal, _ = _errors(smooth(d, CFG, hs, fm, SmootherParams(calibrate=False)).estimates(), truth)
    assert rmse < 0.015 and rmse < 0.5 * nominal
    assert nees < CHI2_3_975
    est = batch_estimate(res)
    _check_estimate(est, truth)


def test_run_and_smooth_cli_report_the_calibration(tmp_path):
    """`emfusion run/smooth --calibrate`: summary.json carries the estimates with std."""
    import json

    from emfusion.cli import main
    from emfusion.geometry import quat_to_matrix
    from emfusion.simulation.simulate import write_simulation

    d, truth = simulate("dynamic", CFG, 2, Impairments(moment_error=0.1, seed=2),
                        SimOptions(duration_s=15.0, camera=False))
    write_simulation(tmp_path, d, truth, CFG)
    yaw = math.degrees(matrix_to_rpy(quat_to_matrix(truth.q_DB[0]))[2])
    init = ["--init-position", ",".join(f"{x:.4f}" for x in truth.r_D[0]), "--init-yaw", f"{yaw:.2f}",
            "--init-time", "0", "--truth", str(tmp_path / "truth.npz"), "--calibrate"]
    for cmd in ("run", "smooth"):
        out = tmp_path / cmd
        toml = tmp_path / f"{cmd}.toml"
        assert main([cmd, str(tmp_path / "dive.mcap"), "-o", str(out), *init,
                     "--calibrated-config", str(toml)]) == 0
        cal = json.loads((out / "summary.json").read_text())["calibration"]
        new = load_config(toml)  # the estimates, with their std as the next priors
        np.testing.assert_allclose([c.moment for c in new.beacon.coils],
                                   np.array([c.moment for c in CFG.beacon.coils]) * cal["moment_scale"])
        np.testing.assert_allclose([c.moment_sigma for c in new.beacon.coils],
                                   np.array(cal["moment_scale_std"]) / cal["moment_scale"])
        assert f"emfusion {cmd} --calibrate" in toml.read_text().splitlines()[0]
        s = np.asarray(truth.meta["moment_scale"])
        g = np.exp(np.mean(np.log(s)))
        assert len(cal["moment_scale"]) == 3 and len(cal["misalignment_std_deg"]) == 3
        assert abs(cal["common_scale"] - g) < 4 * cal["common_scale_std"]
        rel = np.asarray(cal["relative_scale"])
        assert np.all(np.abs(rel - s / g) < 4 * np.asarray(cal["relative_scale_std"]) + 2e-3)


def test_frequency_errors_tracked_calibrated_and_flown():
    """0.6 % coil frequency errors (the lab's 0.56-0.7 %) on a dive that starts at the
    handshake: the carrier tracker recovers the true frequencies (straight-line fit of its
    phase; std ~1e-4 Hz over 30 s); `calibrate` demodulates again at the tracked
    frequencies, and its config meets the dynamic target (the nominal references fly at
    ~17 mm since the front end's carrier phase is continuous at the tracker's start; before,
    every coil's sign flipped within 6 s: 913 / 883 mm online / batch)."""
    from emfusion.calibration.calibrate import calibrate, with_frequencies
    from emfusion.calibration.result import calibrated_config
    from emfusion.frontend.pipeline import smoother_measurements

    d, truth = simulate("dynamic", CFG, 1, Impairments(frequency_error=0.006, seed=1),
                        SimOptions(duration_s=30.0, camera=False))
    hs = handshake_from_truth(truth, 1)
    res = calibrate(d, CFG, hs, rows=False)
    f_true = np.asarray(truth.meta["true_frequencies_hz"])
    assert np.all(np.abs(res.frequencies_hz - f_true) < 4 * res.frequency_std_hz)
    assert np.all(res.frequency_std_hz < 1e-3)
    # the moments were fine: estimated as such from the re-demodulated windows
    rel, rel_std = res.relative_scales()
    assert np.all(np.abs(rel - 1) < 4 * rel_std + 2e-3)
    new = calibrated_config(CFG, res)
    np.testing.assert_allclose(new.beacon.frequencies_hz, res.frequencies_hz)
    err = {}
    for name, c in (("nominal", CFG), ("tracked frequencies", with_frequencies(CFG, res.frequencies_hz))):
        fm = smoother_measurements(d, c, hs)
        err[name], _ = _errors(smooth(d, c, hs, fm).estimates(), truth)
    # the smoother's front end removes the lock-in tracker's start step (continuous_phase),
    # so the nominal references now fly too (before that fix: every sign flipped, ~0.9 m)
    assert err["nominal"] < 0.05, err
    assert err["tracked frequencies"] < 0.015, err  # the dynamic target


def _slope_keys(graph):
    """Key lists of the recorded graph's window-slope factors (two poses and two docks,
    then the scales and Q)."""
    out = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        keys = list(f.keys())
        if len(keys) >= 5 and sum(gtsam.Symbol(k).chr() in (ord("x"), ord("d")) for k in keys) == 4:
            out.append(keys)
    return out


def test_online_calibration_takes_the_window_slope_factors(dive):
    """With calibrate=True the front end's window slopes become slope factors on the
    calibration variables (every coil's scale and Q): one per centre factor, the run finite
    and within the dynamic target (front-end windows of this dive; measured 11.2 mm with
    the slopes, 9.2 mm without: at 0.43-0.86 m the slopes cost ~1 mm here, with or without
    calibration)."""
    from emfusion.frontend.pipeline import smoother_measurements

    d, truth, _, hs = dive
    fm = smoother_measurements(d, CFG, hs)
    assert fm.slope is not None
    sm = OnlineSmoother(CFG, hs, SmootherParams(calibrate=True),
                        measurement_grid=(int(fm.t_ns[0]), round(CFG.frontend.window_s * 1e9)),
                        record=True)
    replay(sm, d, fm)
    n, nf = sm.counts["slope_factors"], sm.counts["field_factors"]
    assert nf > 100 and 0.95 * nf <= n <= nf
    graph, _ = sm.recorded()
    keys = _slope_keys(graph)  # one window factor per window: its coils' scales, then Q
    assert sum(len(k) - 5 for k in keys) == n
    assert all(k[-1] == Q_KEY and set(k[4:-1]) <= {S(0), S(1), S(2)} for k in keys)
    est = sm.estimates()
    assert np.all(np.isfinite(est.position)) and np.all(np.isfinite(est.cov))
    rmse, nees = _errors(est, truth)
    assert rmse < 0.015
    assert nees < CHI2_3_975
    _check_estimate(online_estimate(sm), truth)


def test_batch_calibration_takes_slope_factors_only_when_asked(dive):
    """batch_slope_factors keeps its meaning under calibration: off by default, on adds them
    to the polished graph (on Q) and the result stays within the batch's few mm (measured
    2.5 mm off, 2.6 mm on)."""
    from emfusion.frontend.pipeline import smoother_measurements

    d, truth, _, hs = dive
    fm = smoother_measurements(d, CFG, hs)
    for on in (False, True):
        res = smooth(d, CFG, hs, fm, SmootherParams(calibrate=True, batch_slope_factors=on))
        assert res.fallback is None
        keys = _slope_keys(res.graph)
        assert (len(keys) > 40) if on else not keys  # one per window
        assert all(k[-1] == Q_KEY for k in keys)
        rmse, _ = _errors(res.estimates(), truth)
        assert rmse < 0.005


def test_calibration_slope_factor_with_fixed_misalignment():
    """Q held fixed (misalignment sigmas 0): the graph's window-slope factor is the plain
    per-coil slope factors at the configured R_BM with the coils' scale keys (none for a coil
    held fixed): the same keys and the same robust error."""
    import dataclasses

    from emfusion.factors.field_slope import make_slope_factor
    from emfusion.geometry import rpy_to_matrix
    from emfusion.smoother.graph import GraphBuilder
    from emfusion.smoother.keys import D, X

    coils = tuple(dataclasses.replace(c, moment_sigma=0.0 if i == 1 else c.moment_sigma)
                  for i, c in enumerate(CFG.beacon.coils))
    cfg = CFG.replace(beacon=dataclasses.replace(CFG.beacon, coils=coils, model="dipole"),
                      magnetometer=dataclasses.replace(CFG.magnetometer, misalignment_rpy_deg=(2.0, -1.0, 3.0),
                                                       misalignment_sigma_deg=(0.0, 0.0, 0.0)))
    p = SmootherParams(calibrate=True, slope_rel_floor=0.0)
    builder = GraphBuilder(cfg, p)
    R = gtsam.Rot3(rpy_to_matrix(*np.radians([2.0, -1.0, 3.0])))
    rng = np.random.default_rng(4)
    Dk = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.2), rng.normal(size=3) * 0.2)
    Xa = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), Dk.transformFrom([0.3, -0.2, 0.25]))
    Xb = Xa.compose(gtsam.Pose3(gtsam.Rot3.Expmap([0.02, 0.01, -0.03]), [0.02, 0.0, 0.01]))
    cov = np.tile(np.eye(3) * 1e-14, (3, 1, 1))
    dz = rng.normal(size=(3, 3)) * 1e-7
    (f,), n = builder.slope_factors(1, 2, 2.0, dz, cov, np.ones(3, bool), np.array([0.3, -0.2, 0.25]))
    assert n == 3 and list(f.keys()) == [X(1), D(1), X(2), D(2), S(0), S(2)]
    v = gtsam.Values()
    for k, x in ((X(1), Xa), (D(1), Dk), (X(2), Xb), (D(2), Dk)):
        v.insert(k, x)
    v.insert(S(0), np.array([1.05]))
    v.insert(S(2), np.array([0.97]))
    ref = [make_slope_factor(X(1), D(1), X(2), D(2), i, dz[i], cov[i], cfg.beacon, span=2.0,
                             model="dipole", robust=p.robust, R_BM=R,
                             key_scale=None if i == 1 else S(i)) for i in range(3)]
    assert f.error(v) == pytest.approx(sum(g.error(v) for g in ref), rel=1e-10)