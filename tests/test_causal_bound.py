"""Error-state bound model (emfusion.calibration.errorstate): closed forms, the one-window CRLB,
the field Jacobian and the RTS smoother against a batch information solution."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from emfusion.calibration import bound_report as br
from emfusion.calibration import errorstate as es
from emfusion.calibration.crlb import fisher, position_bound
from emfusion.config import load_config
from emfusion.geometry import so3_exp, so3_log

CFG = load_config()
ZERO = {"accel_nd": 0.0, "gyro_nd": 0.0, "accel_rw": 0.0, "gyro_rw": 0.0, "accel_b0": 0.0,
        "gyro_b0": 0.0}
CAM = np.diag([4e-7, 6e-7, 8e-7, 3e-7, 3e-7, 3e-7])  # (0.6-0.9 mm, 0.03 deg)^2


def sensors(**kw) -> es.Sensors:
    s = es.Sensors.from_config(CFG, CAM, np.array([0.0]))
    return dataclasses.replace(s, **kw)


def static(T: float, dt: float, r=(1.27, 0.59, 0.0), R=None) -> es.TruthPath:
    R = np.eye(3) if R is None else R
    t = np.arange(0.0, T + 1e-9, dt)
    n = len(t)
    return es.TruthPath(t, np.tile(r, (n, 1)), np.tile(R, (n, 1, 1)), np.tile([0.0, 0.0, es.G], (n, 1)))


def imu_only(s: es.Sensors, T: float = 8.0) -> np.ndarray:
    path = static(T, 0.1)
    P0 = np.diag(np.r_[np.zeros(9), np.full(3, s.accel_b0**2), np.full(3, s.gyro_b0**2), 1.0])
    res = es.run(path, s, CFG, use=frozenset(), smooth=False, P0=P0)
    return br.pos_std(path, res["Pf"], s)[-1]


def test_imu_closed_forms():
    c = CFG.imu
    T = 8.0
    assert imu_only(sensors(**{**ZERO, "accel_nd": c.accel_noise_density}))[0] == pytest.approx(
        math.sqrt(c.accel_noise_density**2 * T**3 / 3), rel=1e-9)
    assert imu_only(sensors(**{**ZERO, "accel_b0": c.accel_bias_init}))[2] == pytest.approx(
        c.accel_bias_init * T**2 / 2, rel=1e-9)
    assert imu_only(sensors(**{**ZERO, "accel_rw": c.accel_bias_random_walk}))[1] == pytest.approx(
        math.sqrt(c.accel_bias_random_walk**2 * T**5 / 20), rel=1e-9)
    # gyro bias -> tilt b t -> horizontal position g b t^3 / 6 (no vertical error)
    sd = imu_only(sensors(**{**ZERO, "gyro_b0": c.gyro_bias_init}))
    assert sd[0] == pytest.approx(es.G * c.gyro_bias_init * T**3 / 6, rel=1e-9)
    assert sd[2] < 1e-12


@pytest.mark.parametrize("r", [(1.2688, 0.5917, 0.0), (0.3, 0.15, -0.5)])
def test_one_window_equals_crlb(r):
    """Flat position prior, attitude known, no IMU noise: the KF update is the CRLB."""
    r = np.asarray(r)
    s = sensors(**ZERO, flat=10.0)
    one = static(s.window_s / 2, s.window_s / 2, r, so3_exp([0.1, -0.2, 2.5]))
    P0 = np.diag(np.r_[np.full(3, 100.0), np.zeros(3), np.full(3, 1e-20), np.zeros(6), 1.0])
    res = es.run(one, s, CFG, use=frozenset({"field"}), smooth=False, P0=P0)
    got = np.linalg.norm(br.pos_std(one, res["Pf"], s)[-1])
    assert got == pytest.approx(position_bound(fisher(r, CFG, s.field_sigma), prior=np.full(3, 10.0)),
                                rel=1e-6)


def test_field_jacobian_matches_differences():
    r, R = np.array([1.1, 0.5, -0.4]), so3_exp([0.3, -0.2, 1.9])
    H = es.field_jacobian(r, R, CFG)[1]
    h = 1e-6
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        d = (es.field_jacobian(r + e[:3], so3_exp(e[3:]) @ R, CFG)[0]
             - es.field_jacobian(r - e[:3], so3_exp(-e[3:]) @ R, CFG)[0]) / (2 * h)
        np.testing.assert_allclose(H[:, j], d, rtol=0, atol=1e-7 * np.abs(H).max())


def test_rts_equals_batch_information_without_process_noise():
    """No process noise: x_k = Phi_k..1 x_0, so the smoothed covariance at t = 0 is the inverse
    of P0^-1 + sum (H Phi)^T R^-1 (H Phi) over every measurement (a batch solution)."""
    s = sensors(**{**ZERO, "accel_b0": CFG.imu.accel_bias_init, "gyro_b0": CFG.imu.gyro_bias_init},
                cam_times=np.array([0.0, 0.5]))
    path = static(2.0, 0.05)
    path.R = np.array([so3_exp([0.02 * np.sin(t), 0.01 * t, 2.0 + 0.05 * t]) for t in path.t])
    path.p = path.p + np.outer(path.t, [-0.02, -0.01, -0.03])
    res = es.run(path, s, CFG)
    P0 = es.initial_cov(s)
    info = np.linalg.inv(P0)
    sched = es.schedule(path, s)
    Phi = np.eye(len(P0))
    for k in range(len(path.t)):
        if k:
            Rm = path.R[k - 1] @ so3_exp(so3_log(path.R[k - 1].T @ path.R[k]) / 2)
            F, Qc = es.continuous(Rm, 0.5 * (path.f[k - 1] + path.f[k]), s)
            Phi = es.discretise(F, Qc, path.t[1] - path.t[0])[0] @ Phi
        kinds = {u for u in es.ALL if k in sched[u]}
        for H, Rn in es.measurements(path, s, CFG, k, kinds):
            A = H @ Phi
            info += A.T @ np.linalg.solve(Rn, A)
    want = np.linalg.inv(info)
    np.testing.assert_allclose(np.sqrt(np.diag(res["Ps"][0])), np.sqrt(np.diag(want)), rtol=1e-5)
    # the smoother never knows less than the filter
    assert np.all(np.diag(res["Ps"][5]) <= np.diag(res["Pf"][5]) * (1 + 1e-9))


def test_rmse_spread_matches_monte_carlo():
    """One dive's RMSE for an estimator at the bound: e_k = A_k e_{k-1} + u_k, u_k independent
    with Cov = Pf_k - A_k Pf_{k-1} A_k^T (PSD: A is the filter's own error transition)."""
    s = sensors(cam_times=np.arange(0.0, 3.0, 0.3))
    path = static(12.0, 0.1, r=(0.9, 0.4, -0.3))
    res = es.run(path, s, CFG, smooth=False)
    mask = np.ones(len(path.t), bool)
    _, (q05, q50, q95), (m, v) = br.rmse_spread(path, res, s, mask, stride=1)
    rng = np.random.default_rng(3)
    Pf, A = res["Pf"], res["A"]
    e = rng.multivariate_normal(np.zeros(len(Pf[0])), Pf[0], 4000)
    sq = np.sum(e[:, :3] ** 2, 1)
    for k in range(1, len(path.t)):
        U = Pf[k] - A[k] @ Pf[k - 1] @ A[k].T
        w, V = np.linalg.eigh(0.5 * (U + U.T))
        assert w.min() > -1e-9 * w.max()
        e = e @ A[k].T + (rng.standard_normal(e.shape) * np.sqrt(np.clip(w, 0, None))) @ V.T
        sq += np.sum(e[:, :3] ** 2, 1)
    mse = sq / len(path.t)
    n = len(mse)
    # exact moments against the Monte Carlo, 4 standard errors
    assert abs(mse.mean() - m) < 4 * mse.std() / math.sqrt(n)
    se_var = math.sqrt(np.mean((mse - mse.mean()) ** 4) - mse.var() ** 2) / math.sqrt(n)
    assert abs(mse.var() - v) < 4 * se_var
    # the two-moment chi-square quantiles are an approximation: they bracket the MC median
    assert q05 < np.quantile(np.sqrt(mse), 0.5) < q95
    assert q05 < q50 < q95
