"""Tests of the IMU prediction with covariance (emfusion/smoother/predict.py): the
propagation Jacobians against numerical differences of the prediction itself, the
preintegration noise against a Monte Carlo of noisy IMU samples, the outage switch."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from emfusion.config import load_config
from emfusion.factors.heave import HeaveParams, make_heave_factor
from emfusion.factors.imu import imu_params
from emfusion.smoother.predict import Anchor, Predictor

CFG = load_config()
RATE = 200.0
T0 = 1_000_000_000
GAP = 50_000_000
SEA1 = HeaveParams()  # one oscillator, nh = 1
NS = 21 + SEA1.state_dim  # its anchor tangent dimension
SEA2 = HeaveParams(components=((7.0, 0.05, 0.03), (5.0, 0.1, 0.02)))  # two oscillators, nh = 3


def _imu(duration_s=0.4, seed=0):
    """A turning, accelerating vehicle's (t_ns, gyro, accel) from T0 - 1 sample on."""
    n = int(duration_s * RATE) + 2
    t = T0 - 5_000_000 + np.arange(n, dtype=np.int64) * 5_000_000
    s = (t - T0) * 1e-9
    gyro = np.stack([0.05 + 0.1 * s, -0.02 + 0.0 * s, 0.3 - 0.2 * s], axis=1)
    accel = np.stack([0.2 + 0.5 * s, -0.1 + 0.0 * s, 9.81 + 0.3 * s], axis=1)
    return t, gyro, accel


def _anchor(cov=None, dx=None, hp=SEA1):
    """Anchor state, optionally perturbed by dx (21 + nh,) in the module's tangent layout."""
    nh = hp.state_dim
    dx = np.zeros(21 + nh) if dx is None else dx
    x = gtsam.Pose3(gtsam.Rot3.Ypr(0.4, 0.05, -0.03), np.array([0.5, -0.2, -0.8])).retract(dx[0:6])
    v = np.array([0.1, 0.0, 0.05]) + dx[6:9]
    b = gtsam.imuBias.ConstantBias(np.array([2e-3, -1e-3, 3e-3]) + dx[9:12], np.array([1e-4, 0.0, -2e-4]) + dx[12:15])
    d = gtsam.Pose3(gtsam.Rot3.Ypr(0.02, 0.01, -0.01), np.array([0.003, -0.002, 0.02])).retract(dx[15:21])
    h = np.array([0.02, 0.01, -0.03][:nh]) + dx[21:]
    return Anchor(T0, x, v, b, d, h, 0.01, cov)


def _predictor(hp=SEA1):
    return Predictor(imu_params(CFG.imu), imu_params(CFG.imu), hp, GAP)


def _state(pred, ref):
    """Prediction as a (21 + nh,) tangent relative to the prediction ``ref`` (bias: the anchor's)."""
    out = np.zeros(21 + len(ref.h))
    out[0:6] = ref.x.localCoordinates(pred.x)
    out[6:9] = pred.v - ref.v
    out[15:21] = ref.d.localCoordinates(pred.d)
    out[21:] = pred.h - ref.h
    return out


def _numerical_F(t_end, hp, eps=1e-6):
    t, g, a = _imu()
    p = _predictor(hp)
    p.set_anchor(_anchor(hp=hp))
    ref = p.predict(t_end, t, g, a)
    ns = 21 + hp.state_dim
    F = np.zeros((ns, ns))
    for i in range(ns):
        cols = []
        for sgn in (1.0, -1.0):
            dx = np.zeros(ns)
            dx[i] = sgn * eps
            q = _predictor(hp)
            q.set_anchor(_anchor(dx=dx, hp=hp))
            cols.append(_state(q.predict(t_end, t, g, a), ref))
        F[:, i] = (cols[0] - cols[1]) / (2 * eps)
    F[9:15, 9:15] = np.eye(6)  # the bias is held (random walk in the noise)
    return F


@pytest.mark.parametrize("hp", [SEA1, SEA2], ids=["one oscillator", "two oscillators"])
@pytest.mark.parametrize("t_end", [T0 + 100_000_000, T0 + 400_000_000])
def test_propagation_matches_numerical_differences(t_end, hp):
    """F P F^T of the predictor (its covariance minus the one from a zero anchor covariance)
    equals the numerically differentiated prediction's: exactly (1e-4 relative) for pose,
    velocity, dock and heave variable; bias columns are leading order in dt (neglected
    terms O(|w| dt / 2) relative: 6 % at 0.3 rad/s over 0.4 s)."""
    t, g, a = _imu()
    Fn = _numerical_F(t_end, hp)
    NS = 21 + hp.state_dim
    rng = np.random.default_rng(1)
    sig = np.r_[np.full(3, 0.02), np.full(3, 0.01), np.full(3, 0.02), np.full(3, 1e-3), np.full(3, 1e-4),
                np.full(3, 0.01), np.full(3, 0.01), np.full(hp.state_dim, 0.01)]
    A = rng.normal(size=(NS, NS)) * 0.3 + np.eye(NS)
    C = A @ A.T
    P0 = C / np.sqrt(np.outer(np.diag(C), np.diag(C))) * np.outer(sig, sig)
    for part, tol in (("state", 1e-4), ("bias", 0.08)):
        m = np.zeros(NS, bool)
        m[9:15] = True
        if part == "state":
            m = ~m
        P = P0 * np.outer(m, m)
        p = _predictor(hp)
        p.set_anchor(_anchor(cov=P, hp=hp))
        got = p.predict(t_end, t, g, a).cov
        p0 = _predictor(hp)
        p0.set_anchor(_anchor(cov=np.zeros((NS, NS)), hp=hp))
        got = got - p0.predict(t_end, t, g, a).cov
        want = Fn @ P @ Fn.T
        s_got, s_want = np.sqrt(np.diag(got)), np.sqrt(np.diag(want))
        keep = s_want > 1e-9
        np.testing.assert_allclose(s_got[keep], s_want[keep], rtol=tol, err_msg=part)


def test_preintegration_noise_matches_monte_carlo():
    """Noisy IMU samples (white, the configured densities; bias random walk) predicted from a
    fixed anchor: the spread of the predicted pose and velocity matches the covariance
    grown from a zero anchor covariance (400 draws: std within 4 sqrt(1/(2 n)) = 14 %)."""
    t, g, a = _imu()
    t_end = T0 + 400_000_000
    p = _predictor()
    p.set_anchor(_anchor(cov=np.zeros((NS, NS))))
    ref = p.predict(t_end, t, g, a)
    rng = np.random.default_rng(2)
    dt = 1.0 / RATE
    sg, sa = CFG.imu.gyro_noise_density / np.sqrt(dt), CFG.imu.accel_noise_density / np.sqrt(dt)
    n = 400
    errs = np.zeros((n, NS))
    for k in range(n):
        q = _predictor()
        q.set_anchor(_anchor(cov=np.zeros((NS, NS))))
        errs[k] = _state(q.predict(t_end, t, g + rng.normal(0, sg, g.shape), a + rng.normal(0, sa, a.shape)), ref)
    std_mc = errs[:, :9].std(axis=0)
    std = np.sqrt(np.diag(ref.cov)[:9])
    # integration_sigma (1e-4 m/sqrt(s) in the position) is model slack, not sample noise
    std_pos = np.sqrt(np.maximum(np.diag(ref.cov)[3:6] - 1e-8 * 0.4, 0.0))
    np.testing.assert_allclose(std_mc[[0, 1, 2, 6, 7, 8]], std[[0, 1, 2, 6, 7, 8]], rtol=4 / np.sqrt(2 * n))
    np.testing.assert_allclose(std_mc[3:6], std_pos, rtol=4 / np.sqrt(2 * n))


def test_outage_switches_to_coast_noise():
    """A 0.2 s hole in the samples: the prediction coasts with the wider coast noise."""
    t, g, a = _imu()
    keep = (t < T0 + 100_000_000) | (t > T0 + 300_000_000)
    coast = imu_params(CFG.imu)
    coast.setAccelerometerCovariance(np.eye(3) * 0.1**2)
    p = Predictor(imu_params(CFG.imu), coast, HeaveParams(), GAP)
    p.set_anchor(_anchor(cov=np.zeros((NS, NS))))
    p.predict(T0 + 80_000_000, t[keep], g[keep], a[keep])
    assert not p.coasting
    wide = p.predict(T0 + 400_000_000, t[keep], g[keep], a[keep])
    assert p.coasting
    q = _predictor()
    q.set_anchor(_anchor(cov=np.zeros((NS, NS))))
    normal = q.predict(T0 + 400_000_000, t, g, a)
    assert np.trace(wide.cov[6:9, 6:9]) > 100 * np.trace(normal.cov[6:9, 6:9])


def test_dock_prediction_follows_the_heave_factor():
    """With two oscillators, the predicted dock (z, H) is the heave factor's mean (its error
    between anchor and prediction is zero), and the dock part of the prediction noise
    whitened by that factor has unit covariance: the predictor uses the graph's dock model."""
    t, g, a = _imu()
    t_end = T0 + 400_000_000
    p = _predictor(SEA2)
    anchor = _anchor(cov=np.zeros((24, 24)), hp=SEA2)
    p.set_anchor(anchor)
    pred = p.predict(t_end, t, g, a)
    f = make_heave_factor(1, 2, 3, 4, 0.4, SEA2, key_mean=5)
    v = gtsam.Values()
    for k, x in ((1, anchor.d), (2, anchor.h), (3, pred.d), (4, pred.h), (5, np.array([anchor.m]))):
        v.insert(k, x)
    assert np.abs(f.unwhitenedError(v)).max() < 1e-12
    # the factor's error is linear in (z_1, H_1) at a fixed anchor: A0 (z_1 - m, H_1) - ...
    J = f.linearize(v).jacobian()[0][:, 6 + 3:6 + 3 + 6 + 3]  # columns of D_1 then H_1
    J = np.hstack([J[:, 3:6], J[:, 6:]])  # D_1 translation (dock body), H_1
    idx = np.r_[18:21, 21:24]
    W = J @ pred.noise[np.ix_(idx, idx)] @ J.T  # whitened: the factor's noise is the identity
    np.testing.assert_allclose(W, np.eye(4), atol=1e-6)
