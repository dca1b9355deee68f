"""Heave as a sum of oscillators, the sea fit, and their [dock] config fields."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative51,
    numericalDerivative52,
    numericalDerivative53,
    numericalDerivative54,
    numericalDerivative55,
)
from jacobians import check_jacobians
from scipy.linalg import expm

from emfusion.calibration.sea import fit_sea, with_sea
from emfusion.config import Dock, config_from_dict, load_config
from emfusion.errors import ConfigError, EstimationError
from emfusion.factors.heave import (
    HeaveParams,
    heave_from_config,
    heave_state,
    make_heave_factor,
    make_heave_rate_prior,
    state_map,
    stationary_state_cov,
    sum_transition,
)

THREE = HeaveParams(components=((7.0, 0.05, 0.035), (5.0, 0.1, 0.02), (4.0, 0.2, 0.01)))


def _A(osc):
    A = np.zeros((2 * len(osc), 2 * len(osc)))
    for i, (w, z, _) in enumerate(osc):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[0.0, 1.0], [-w * w, -2 * z * w]]
    return A


def test_sum_transition_matches_expm_and_stationary_cov():
    osc = THREE.oscillators
    Phi, Q = sum_transition(osc, 0.25)
    np.testing.assert_allclose(Phi, expm(_A(osc) * 0.25), rtol=1e-10, atol=1e-12)
    # stationary covariance P: P = Phi P Phi^T + Q (discrete Lyapunov), diag(s^2, (w s)^2)
    P = stationary_state_cov(THREE)
    np.testing.assert_allclose(Phi @ P @ Phi.T + Q, P, rtol=1e-9, atol=1e-14)


def test_oscillator_sum_monte_carlo_stationary_std():
    rng = np.random.default_rng(3)
    Phi, Q = sum_transition(THREE.oscillators, 0.5)
    L = np.linalg.cholesky(Q)
    n_chain, n_step = 400, 400
    s = rng.multivariate_normal(np.zeros(6), stationary_state_cov(THREE), n_chain)
    for _ in range(n_step):
        s = s @ Phi.T + rng.normal(size=(n_chain, 6)) @ L.T
    z = s[:, 0::2].sum(axis=1)
    # std of a sample std of n = 400 Gaussian values: ~ sigma / sqrt(2 n) = 3.5 %; 4 sigma
    assert abs(z.std() / THREE.heave_std - 1.0) < 0.14


def test_state_map_roundtrip():
    rng = np.random.default_rng(4)
    s = rng.normal(size=6)
    H = heave_state(THREE, s)
    assert H.shape == (THREE.state_dim,) == (5,)
    np.testing.assert_allclose(state_map(3) @ np.r_[s[0::2].sum(), H], s, atol=1e-15)
    np.testing.assert_array_equal(state_map(1), np.eye(2))


def test_sum_factor_jacobians_and_zero_error():
    rng = np.random.default_rng(5)
    f = make_heave_factor(1, 2, 3, 4, 0.25, THREE, key_mean=5)
    def pose():
        return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.05), rng.normal(size=3) * 0.05)
    args = [pose(), rng.normal(size=5) * 0.03, pose(), rng.normal(size=5) * 0.03, np.array([0.02])]
    check_jacobians(f, args, [numericalDerivative51, numericalDerivative52, numericalDerivative53,
                              numericalDerivative54, numericalDerivative55])
    # the exact propagation of a full state s0 -> Phi s0 has zero error
    Phi, _ = sum_transition(THREE.oscillators, 0.25)
    s0 = rng.normal(size=6) * 0.02
    s1 = Phi @ s0
    m = 0.03
    v2 = _vals([gtsam.Pose3(gtsam.Rot3(), [0, 0, m + s0[0::2].sum()]), heave_state(THREE, s0),
                gtsam.Pose3(gtsam.Rot3(), [0, 0, m + s1[0::2].sum()]), heave_state(THREE, s1), np.array([m])])
    np.testing.assert_allclose(f.unwhitenedError(v2), 0.0, atol=1e-12)


def _vals(x):
    v = gtsam.Values()
    for k, a in enumerate(x, start=1):
        v.insert(k, a)
    return v


def test_heave_rate_prior_dimension():
    assert make_heave_rate_prior(1, THREE).dim() == 5
    assert make_heave_rate_prior(1, HeaveParams()).dim() == 1


def test_fit_sea_recovers_periods_of_two_lines():
    rng = np.random.default_rng(6)
    t = np.arange(0.0, 60.0, 0.25)
    z = 0.05 * np.sin(2 * np.pi * t / 7 + 1) + 0.03 * np.sin(2 * np.pi * t / 5 + 2) + rng.normal(0, 0.005, len(t))
    fit = fit_sea(t, z)
    periods = sorted(c[0] for c in fit.components[:2])
    # frequency CRLB of a line: ~ sqrt(12 / N) sigma / (2 pi A T); here < 0.2 % -> 1 % is loose
    np.testing.assert_allclose(periods, [5.0, 7.0], rtol=0.01)
    stds = [c[2] for c in sorted(fit.components[:2], key=lambda c: c[0])]
    np.testing.assert_allclose(stds, [0.03 / math.sqrt(2), 0.05 / math.sqrt(2)], rtol=0.25)
    hp = with_sea(HeaveParams(), fit)
    assert len(hp.oscillators) == len(fit.components) >= 2


def test_fit_sea_single_swell_and_short_record():
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 60.0, 0.25)
    fit = fit_sea(t, 0.06 * np.sin(2 * np.pi * t / 9 + 0.3) + rng.normal(0, 0.003, len(t)))
    assert abs(fit.components[0][0] - 9.0) < 0.09
    with pytest.raises(EstimationError, match="too short"):
        fit_sea(t[:12], np.zeros(12))


def test_dock_config_sum_of_oscillators():
    hp = heave_from_config(Dock(wave_periods_s=(7.0, 5.0), heave_stds_m=(0.04, 0.02), heave_dampings=(0.05,)))
    assert hp.components == ((7.0, 0.05, 0.04), (5.0, 0.05, 0.02))
    assert hp.state_dim == 3 and math.isclose(hp.heave_std, math.hypot(0.04, 0.02))
    # single-oscillator fields (the EKF's model): variance-weighted period, heave_damping
    assert math.isclose(hp.wave_period_s, (0.04**2 * 7 + 0.02**2 * 5) / (0.04**2 + 0.02**2))
    assert hp.damping == Dock().heave_damping and math.isclose(hp.amplitude_m, hp.heave_std)
    # default: the single oscillator, unchanged
    old = heave_from_config(Dock())
    assert old.components == () and old.state_dim == 1 and old.amplitude_m == 0.05
    one = heave_from_config(Dock(wave_periods_s=(8.0,)))
    assert one.components == () and one.wave_period_s == 8.0


@pytest.mark.parametrize("dock, key", [
    ({"wave_periods_s": [7.0, -5.0]}, "dock.wave_periods_s"),
    ({"wave_periods_s": [7.0, 5.0], "heave_stds_m": [0.01, 0.02, 0.03]}, "dock.heave_stds_m"),
    ({"heave_dampings": [0.1]}, "dock.heave_dampings"),
    ({"wave_periods_s": [7.0, 5.0], "heave_dampings": [0.0]}, "dock.heave_dampings"),
    ({"fit_sea": 1}, "dock.fit_sea"),
])
def test_dock_config_validation_names_the_key(dock, key):
    import tomllib

    from emfusion.config import config_to_toml

    data = tomllib.loads(config_to_toml(load_config()))
    data["dock"].update(dock)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        config_from_dict(data)


def test_fit_sea_reference_guard():
    """Lines: the fit beats the configured single oscillator; broadband filtered noise that a
    few lines do not describe: the configured model is kept (accepted False)."""
    from scipy.signal import butter, lfilter

    ref = HeaveParams().oscillators
    rng = np.random.default_rng(8)
    t = np.arange(0.0, 60.0, 0.25)
    z = 0.05 * np.sin(2 * np.pi * t / 7 + 1) + 0.03 * np.sin(2 * np.pi * t / 5 + 2) + rng.normal(0, 0.005, len(t))
    assert fit_sea(t, z, reference=ref).accepted
    b, a = butter(2, [0.1, 0.25], btype="band", fs=4.0)
    zb = lfilter(b, a, rng.normal(size=len(t) + 400))[400:]
    zb *= 0.04 / zb.std()
    fit = fit_sea(t, zb + rng.normal(0, 0.02, len(t)), reference=ref)
    assert not fit.accepted and fit.reference_bic <= min(fit.bic.values())


def test_sea_dock_roundtrip_through_config():
    import tomllib

    from emfusion.calibration.sea import SeaFit, sea_dock
    from emfusion.config import config_to_toml

    fit = SeaFit(components=((7.0042, 0.02, 0.0325), (4.9843, 0.0204, 0.0172)), noise_std_m=0.01, bic={}, n=1)
    cfg = load_config()
    cfg2 = config_from_dict(tomllib.loads(config_to_toml(cfg.replace(dock=sea_dock(cfg.dock, fit)))))
    hp = heave_from_config(cfg2.dock)
    assert hp.components == ((7.0042, 0.02, 0.0325), (4.9843, 0.0204, 0.0172))
    one = sea_dock(cfg.dock, SeaFit(components=((9.0, 0.03, 0.04),), noise_std_m=0.01, bic={}, n=1))
    assert (one.wave_period_s, one.heave_damping, one.heave_std_m, one.wave_periods_s) == (9.0, 0.03, 0.04, ())


@pytest.fixture(scope="module")
def docking():
    """A simulated docking dive (5 + 3 cm heave at 7 / 5 s, not told to any fit), seed 1."""
    from emfusion.frontend.handshake import truth_handshake
    from emfusion.simulation.simulate import SimOptions, simulate

    dive, truth = simulate("docking", load_config(), 1, options=SimOptions(camera=False))
    return dive, truth, truth_handshake(truth)


def test_calibrate_writes_the_fitted_sea_into_dock(docking):
    """`emfusion calibrate`'s sea step on the docking dive: the written [dock] loads and has
    the two periods within 2 %."""
    import tomllib

    from emfusion.cli.calibrate import _with_sea
    from emfusion.config import config_to_toml

    dive, _truth, hs = docking
    cfg = load_config()
    text = _with_sea("# header\n" + config_to_toml(cfg), dive, cfg, hs)
    new = config_from_dict(tomllib.loads(text))
    assert text.startswith("# header") and "sea (dock heave oscillators" in text
    periods = sorted(new.dock.wave_periods_s)[-2:]
    np.testing.assert_allclose(periods, [5.0, 7.0], rtol=0.02)


def test_batch_and_online_fly_two_fitted_oscillators(docking):
    """The batch's fitted sea (two oscillators: a 3-entry heave variable) runs through the
    whole batch, including the IMU-predicted output between its keyframes, and the online
    smoother flies the [dock] written from it: estimates every 0.1 s, finite, positive
    definite. Measured (seed 1): batch heave 10.7 -> 4.6 mm with the fit, position within
    1.5 m 18.2 -> 14.8 mm; online 47.1 -> 45.9 mm."""
    from emfusion.calibration.sea import sea_dock
    from emfusion.compare import heave_rmse
    from emfusion.smoother.batch import replay, smooth
    from emfusion.smoother.online import OnlineSmoother

    dive, truth, hs = docking
    cfg = load_config()

    def check(e):
        assert np.all(np.diff(e.t_ns[1:20]) == 100_000_000)
        assert np.all(np.isfinite(e.position)) and np.linalg.eigvalsh(e.cov).min() > 0
        near = np.linalg.norm(truth.interp_r(e.t_ns), axis=1) < 1.5
        err = e.position[near] - truth.interp_r(e.t_ns[near])
        return float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), heave_rmse(e, truth)

    plain = check(smooth(dive, cfg, hs, fit_sea=False).estimates())
    res = smooth(dive, cfg, hs, fit_sea=True)
    fitted = check(res.estimates())
    assert res.sea is not None and res.sea.accepted and len(res.sea.components) == 2
    np.testing.assert_allclose(sorted(c[0] for c in res.sea.components), [5.0, 7.0], rtol=0.02)
    assert fitted[1] < 0.6 * plain[1] and fitted[0] < plain[0], (plain, fitted)
    online = []
    for c in (cfg, cfg.replace(dock=sea_dock(cfg.dock, res.sea))):
        sm = OnlineSmoother(c, hs, frontend="auto")
        online.append(check(replay(sm, dive).estimates()))
    assert online[1][0] < 1.1 * online[0][0], online


def test_batch_sea_fit_on_a_still_dock(dyn):
    """The shared dynamic dive (the dock does not move) under the default hanging model: the
    fit finds a dock that hardly heaves (std < 5 mm, vs 5 cm configured) and the batch
    position RMSE drops (measured 2.12 -> 1.57 mm)."""
    from emfusion.smoother.batch import smooth

    dive, truth, fm, hs = dyn
    cfg = load_config()
    rmse = []
    for fit in (False, True):
        res = smooth(dive, cfg, hs, fm, fit_sea=fit)
        e = res.estimates()
        rmse.append(float(np.sqrt(np.mean(np.sum((e.position - truth.interp_r(e.t_ns)) ** 2, axis=1)))))
    assert res.sea is not None and res.sea.accepted
    assert math.sqrt(sum(c[2] ** 2 for c in res.sea.components)) < 0.005
    assert rmse[1] < 0.9 * rmse[0], rmse
