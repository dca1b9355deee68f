"""Window-slope factors: the demodulator's amplitude slope, its carrier projection on a
simulated moving vehicle, the factor's Jacobians, the config switch and the smoothers."""

from __future__ import annotations

import dataclasses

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
from test_pipeline import truth_fields

from emfusion.config import config_from_dict, config_to_toml, load_config
from emfusion.errors import ConfigError
from emfusion.factors.dipole import make_dipole_factor
from emfusion.factors.field_slope import make_slope_factor
from emfusion.frontend import demodulator as dm
from emfusion.frontend.handshake import truth_handshake
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.physics.beacon import coil_fields
from emfusion.physics.magnetometer import excitation
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay
from emfusion.smoother.graph import X
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams

CFG = load_config()
BEACON = CFG.beacon
COV = (2e-8) ** 2 * np.eye(3)
XA, DA, XB, DB = 1, 2, 3, 4


def _state(rng, d):
    """Vehicle and dock poses with r at 0.2-0.8 m from the beacon; d: a nearby dock."""
    D = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.3) if d is None else d
    u = rng.normal(size=3)
    r = u / np.linalg.norm(u) * rng.uniform(0.2, 0.8)
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), D.transformFrom(r)), D


# ------------------------------------------------------------------ the factor

@pytest.mark.parametrize("model", ["dipole", "loop"])
@pytest.mark.parametrize("span", [1.0, 2.0])
def test_slope_factor_jacobians(model, span):
    rng = np.random.default_rng(7 if model == "dipole" else 8)
    R_BM = gtsam.Rot3.Expmap([0.02, -0.03, 0.01])
    for trial in range(3):
        Xa, Da = _state(rng, None)
        Db = Da.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.01), rng.normal(size=3) * 0.02))
        Xb = Xa.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.05), rng.normal(size=3) * 0.03))
        for rbm in (None, R_BM):
            f = make_slope_factor(XA, DA, XB, DB, trial % 3, np.full(3, 1e-7), COV, BEACON,
                                  span=span, model=model, robust=None, R_BM=rbm)
            check_jacobians(f, [Xa, Da, Xb, Db], [numericalDerivative41, numericalDerivative42,
                                                  numericalDerivative43, numericalDerivative44])


@pytest.mark.parametrize("model", ["dipole", "loop"])
@pytest.mark.parametrize("lost", [(), (1,), (0, 2)])
def test_slope_factor_with_scale_key_jacobians(model, lost):
    """The scale key s (online calibration, R_BM fixed) multiplies both predictions:
    Jacobians w.r.t. (X_a, D_a, X_b, D_b, s) against numerical ones, also with axes lost
    to saturation (k-row errors)."""
    from gtsam.utils.numerical_derivative import (
        numericalDerivative51,
        numericalDerivative52,
        numericalDerivative53,
        numericalDerivative54,
        numericalDerivative55,
    )

    from emfusion.frontend.measurements import CLIPPED_VAR

    rng = np.random.default_rng(17 if model == "dipole" else 18)
    R_BM = gtsam.Rot3.Expmap([0.02, -0.03, 0.01])
    cov = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]]) * 1e-14
    cov[list(lost), :] = 0.0
    cov[:, list(lost)] = 0.0
    cov[list(lost), list(lost)] = CLIPPED_VAR
    for trial in range(3):
        Xa, Da = _state(rng, None)
        Db = Da.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.01), rng.normal(size=3) * 0.02))
        Xb = Xa.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.05), rng.normal(size=3) * 0.03))
        for rbm in (None, R_BM):
            f = make_slope_factor(XA, DA, XB, DB, trial, rng.normal(size=3) * 1e-7, cov, BEACON,
                                  span=2.0, model=model, robust=None, R_BM=rbm, key_scale=5)
            assert list(f.keys()) == [XA, DA, XB, DB, 5] and f.dim() == 3 - len(lost)
            check_jacobians(f, [Xa, Da, Xb, Db, np.array([1.06])],
                            [numericalDerivative51, numericalDerivative52, numericalDerivative53,
                             numericalDerivative54, numericalDerivative55])


def test_slope_factor_is_the_difference_of_two_field_predictions():
    """e = b(X_b, D_b) - b(X_a, D_a) - span dz, with b the dipole factor's prediction."""
    rng = np.random.default_rng(9)
    R_BM = gtsam.Rot3.Expmap([0.01, 0.02, -0.015])
    Xa, Da = _state(rng, None)
    Xb, Db = _state(rng, Da.compose(gtsam.Pose3(gtsam.Rot3(), [0.0, 0.0, 0.03])))
    v = gtsam.Values()
    for k, p in ((XA, Xa), (DA, Da), (XB, Xb), (DB, Db)):
        v.insert(k, p)
    dz = rng.normal(size=3) * 1e-7
    for i in range(3):
        pa = make_dipole_factor(XA, DA, i, np.zeros(3), COV, BEACON, robust=None, R_BM=R_BM)
        pb = make_dipole_factor(XB, DB, i, np.zeros(3), COV, BEACON, robust=None, R_BM=R_BM)
        want = pb.unwhitenedError(v) - pa.unwhitenedError(v) - 2.0 * dz
        f = make_slope_factor(XA, DA, XB, DB, i, dz, COV, BEACON, span=2.0, robust=None, R_BM=R_BM)
        np.testing.assert_allclose(f.unwhitenedError(v), want, rtol=1e-12, atol=1e-22)
        # whitened with span^2 cov
        w = want / (2.0 * np.sqrt(COV[0, 0]))
        assert f.error(v) == pytest.approx(0.5 * w @ w, rel=1e-9)


def test_slope_factor_refuses_bad_input():
    with pytest.raises(Exception, match="field slope must be 3 finite"):
        make_slope_factor(XA, DA, XB, DB, 0, [np.nan, 0, 0], COV, BEACON)
    with pytest.raises(Exception, match="span must be > 0"):
        make_slope_factor(XA, DA, XB, DB, 0, np.zeros(3), COV, BEACON, span=0.0)
    with pytest.raises(Exception, match="field slope: covariance is not positive definite"):
        make_slope_factor(XA, DA, XB, DB, 0, np.zeros(3), np.zeros((3, 3)), BEACON)


# ------------------------------------------------------------------ the demodulator

def test_demodulator_slope_is_the_linear_amplitude_change_and_nearly_uncorrelated():
    """Tones whose amplitudes change linearly in time: the fitted slope is the change from
    each window's centre to its end; the centre and slope (Legendre P0, P1 times the
    carrier) are nearly uncorrelated in the fit's own covariance."""
    n = 1600  # 8 s at 200 Hz
    t0 = 1_700_000_000_000_000_000
    t_ns = t0 + np.arange(n, dtype=np.int64) * 5_000_000
    t = (t_ns - t0) * 1e-9
    A0 = coil_fields(np.array([[0.5, 0.3, 0.2]]), BEACON)[0]  # (nc, 3)
    rate = 0.3 * A0  # [T/s]: 30 % per second
    phases = np.array([0.3, 1.0, -2.0])
    exc = excitation(t, 2 * np.pi * BEACON.frequencies_hz, phases)  # (n, nc)
    b = np.einsum("nij,ni->nj", A0[None] + rate[None] * t[:, None, None], exc) + 2e-5
    w = dm.demodulate_windows(CFG, t_ns, b, t0_ns=t0)
    full = slice(0, n // 100)  # the complete 0.5 s windows
    half = 0.5 * CFG.frontend.window_s
    want = (rate * half)[None] * np.exp(1j * phases)[None, :, None]
    np.testing.assert_allclose(w.dz[full], np.broadcast_to(want, w.dz[full].shape),
                               rtol=1e-6, atol=1e-6 * np.abs(want).max())
    # correlation of each (Re, Im) centre component with its slope component, per axis
    c, cs, cx = w.cov[full], w.cov_dz[full], w.cov_zdz[full]
    d = np.arange(c.shape[-1])
    rho = cx[..., d, d] / np.sqrt(c[..., d, d] * cs[..., d, d])
    assert np.abs(rho).max() < 0.05, np.abs(rho).max()
    # the slope's variance is about 3x the centre's (uniform samples: var P1 coef = 3 var P0)
    assert 2.5 < np.median(cs[..., d, d] / c[..., d, d]) < 3.5


@pytest.fixture(scope="module")
def still_sensor_dive():
    """A noise-free docking dive (ideal sensors) with the truth handshake."""
    dive, truth = simulate("docking", CFG, seed=1, options=SimOptions(camera=False, noise=False))
    return dive, truth, truth_handshake(truth, rng=np.random.default_rng(101))


def test_exported_slope_is_the_field_change_across_the_window(still_sensor_dive):
    """On a moving vehicle (noise-free sensors), the slope projected on the carrier phase is
    the true field change across the window (half of start to end) within its std, while
    the centre-to-end change differs by the field's curvature where the field is strong."""
    dive, truth, hs = still_sensor_dive
    fm = smoother_measurements(dive, CFG, hs)
    assert fm.slope is not None and fm.slope.shape == fm.b.shape
    half = round(CFG.frontend.window_s * 1e9) // 2
    Bs, Bc, Be = (truth_fields(CFG, truth, fm.t_ns + dt, "M") for dt in (-half, 0, half))
    sd = np.sqrt(np.einsum("wnii->wni", fm.slope_cov))
    r = np.linalg.norm(truth.interp_r(fm.t_ns), axis=1)
    m = fm.valid & ((r > 0.3) & (r < 1.0))[:, None]
    assert m.sum() > 100
    central = (fm.slope - 0.5 * (Be - Bs))[m] / sd[m]
    to_end = (fm.slope - (Be - Bc))[m] / sd[m]
    assert np.sqrt(np.mean(central**2)) < 1.5
    assert np.sqrt(np.mean(to_end**2)) > 2.0 * np.sqrt(np.mean(central**2))
    # the slope is information: well above its std there
    assert np.median(np.linalg.norm(0.5 * (Be - Bs)[m], axis=1) / sd[m].max(axis=1)) > 10


# ------------------------------------------------------------------ config and smoother

def test_config_refuses_slope_factors_without_the_amplitude_slope():
    import tomllib

    data = tomllib.loads(config_to_toml(CFG))
    data["frontend"].update(slope_factors=True, ls_amplitude_slope=False)
    with pytest.raises(ConfigError, match=r"frontend\.slope_factors.*ls_amplitude_slope"):
        config_from_dict(data, "x.toml")
    data["frontend"]["slope_factors"] = "yes"
    with pytest.raises(ConfigError, match=r"frontend\.slope_factors.*true/false"):
        config_from_dict(data, "x.toml")


def test_online_smoother_ties_window_start_and_end_keyframes(still_sensor_dive):
    dive, _, hs = still_sensor_dive
    fm = smoother_measurements(dive, CFG, hs)
    grid = (int(fm.t_ns[0]), round(CFG.frontend.window_s * 1e9))
    counts = {}
    for on in (False, True):
        cfg = CFG.replace(frontend=dataclasses.replace(CFG.frontend, slope_factors=on))
        # (the plain slope factor: with calibration it also takes the S_i and Q keys)
        sm = OnlineSmoother(cfg, hs, SmootherParams(calibrate=False), measurement_grid=grid,
                            record=True)
        replay(sm, dive, fm)
        counts[on] = sm.counts
        if on:
            graph, _ = sm.recorded()
            index = {X(k): k for k in range(len(sm.times))}
            spans = set()
            for j in range(graph.size()):
                keys = list(graph.at(j).keys())
                if len(keys) == 4 and keys[0] in index and keys[2] in index:
                    spans.add(sm.times[index[keys[2]]] - sm.times[index[keys[0]]])
            assert spans == {grid[1]}  # window start to end
    assert counts[False]["slope_factors"] == 0
    n, nf = counts[True]["slope_factors"], counts[True]["field_factors"]
    assert nf > 100 and 0.95 * nf <= n <= nf  # one per centre factor (the last may lack its end)


def test_batch_graph_takes_slope_factors_only_when_asked(still_sensor_dive):
    from emfusion.smoother.batch import fixed_lag_pass
    from emfusion.smoother.graph import SmootherParams, resolve

    dive, _, hs = still_sensor_dive
    fm = smoother_measurements(dive, CFG, hs)
    grid = (int(fm.t_ns[0]), round(CFG.frontend.window_s * 1e9))
    n = {}
    for on in (False, True):
        p = resolve(SmootherParams(batch_slope_factors=on), CFG)
        n[on] = fixed_lag_pass(dive, CFG, hs, p, fm, measurement_grid=grid).counts["slope_factors"]
    assert n[False] == 0 and n[True] > 100
