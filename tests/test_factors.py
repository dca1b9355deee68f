"""Tests of the GTSAM factors: analytic Jacobians against numerical derivatives, residuals,
robust weights, a small field-only graph, IMU preintegration, depth, speed, dock heave."""

from __future__ import annotations

import time

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative21,
    numericalDerivative22,
    numericalDerivative31,
    numericalDerivative32,
    numericalDerivative33,
    numericalDerivative41,
    numericalDerivative42,
    numericalDerivative43,
    numericalDerivative44,
    numericalDerivative51,
    numericalDerivative52,
    numericalDerivative53,
    numericalDerivative54,
    numericalDerivative55,
)
from jacobians import check_jacobians

from emfusion.config import load_config
from emfusion.errors import EstimationError
from emfusion.factors.dipole import choose_model, make_dipole_factor
from emfusion.factors.heave import (
    HeaveParams,
    make_dock_anchor,
    make_dock_between,
    make_dock_level_prior,
    make_dock_xy_factor,
    make_heave_factor,
    make_heave_rate_prior,
    oscillator_transition,
)
from emfusion.factors.imu import (
    bias_prior,
    imu_params,
    integrate_imu,
    make_imu_factor,
    make_preintegrated,
)
from emfusion.factors.motion import (
    depth_sigma,
    make_aruco_factor,
    make_depth_factor,
    make_speed_limit_factor,
    pressure_to_depth,
)
from emfusion.physics.beacon import coil_fields
from emfusion.physics.dipole import dipole_field, dipole_jacobian
from emfusion.physics.magnetometer import ideal_field_body
from emfusion.physics.point import dipole_point

CFG = load_config()
BEACON = CFG.beacon
SIG = 2e-7  # T, field noise per axis
COV = SIG**2 * np.eye(3)
X_, D_, S_ = 1, 2, 3


def random_pose(rng, rot=0.6, trans=0.3):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * rot), rng.normal(size=3) * trans)


def random_state(rng):
    """Dock and vehicle poses with nonzero rotations and r at 0.2-0.8 m from the beacon."""
    D = random_pose(rng, rot=0.3)
    u = rng.normal(size=3)
    r = u / np.linalg.norm(u) * rng.uniform(0.2, 0.8)
    X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), D.transformFrom(r))
    return X, D, r


def values_of(**kv):
    v = gtsam.Values()
    for key, val in kv.items():
        v.insert({"x": X_, "d": D_, "s": S_}[key], val)
    return v


# ------------------------------------------------------------------ physics fast path

def test_dipole_point_matches_vectorised_model():
    rng = np.random.default_rng(0)
    for _ in range(20):
        r, m = rng.normal(size=3), rng.normal(size=3)
        B, J = dipole_point(r, m, 1.2)
        np.testing.assert_allclose(B, dipole_field(r[None], m, 1.2)[0], rtol=1e-13, atol=0)
        np.testing.assert_allclose(J, dipole_jacobian(r[None], m, 1.2)[0], rtol=1e-12,
                                   atol=1e-15 * np.abs(J).max())
        assert dipole_point(r, tuple(m), 1.2, jacobian=False)[1] is None


# ------------------------------------------------------------------ dipole factor

@pytest.mark.parametrize("model", ["dipole", "loop"])
@pytest.mark.parametrize("frame", ["M", "W"])
def test_dipole_factor_jacobians(model, frame):
    rng = np.random.default_rng(1 if model == "dipole" else 2)
    R_BM = gtsam.Rot3.Expmap([0.02, -0.03, 0.01])
    for trial in range(3):
        X, D, _ = random_state(rng)
        coil = trial % 3
        f = make_dipole_factor(X_, D_, coil, np.full(3, 1e-6), COV, BEACON, model=model,
                               robust=None, R_BM=R_BM, frame=frame)
        check_jacobians(f, [X, D], [numericalDerivative21, numericalDerivative22])
        fs = make_dipole_factor(X_, D_, coil, np.zeros(3), COV, BEACON, model=model,
                                robust=None, frame=frame, key_scale=S_)
        check_jacobians(fs, [X, D, np.array([1.07])],
                        [numericalDerivative31, numericalDerivative32, numericalDerivative33])


@pytest.mark.parametrize("model", ["dipole", "loop"])
@pytest.mark.parametrize("lost", [(2,), (0, 1)])
def test_dipole_factor_with_axes_lost_to_saturation(model, lost):
    """Axes at CLIPPED_VAR are left out: a k-row error (the full factor's other rows, whitened
    by the kept covariance block), k x 6 Jacobians against numerical derivatives."""
    from emfusion.frontend.measurements import CLIPPED_VAR

    rng = np.random.default_rng(5)
    R_BM = gtsam.Rot3.Expmap([0.02, -0.03, 0.01])
    cov = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]]) * 1e-14
    keep = np.setdiff1d(np.arange(3), lost)
    cl = cov.copy()
    cl[list(lost), :] = 0.0
    cl[:, list(lost)] = 0.0
    cl[list(lost), list(lost)] = CLIPPED_VAR
    for trial in range(3):
        X, D, _ = random_state(rng)
        z = rng.normal(size=3) * 1e-6
        full = make_dipole_factor(X_, D_, trial, z, cov, BEACON, model=model, robust=None, R_BM=R_BM)
        f = make_dipole_factor(X_, D_, trial, z, cl, BEACON, model=model, robust=None, R_BM=R_BM)
        assert f.dim() == len(keep)
        v = values_of(x=X, d=D)
        e_full = full.unwhitenedError(v)
        np.testing.assert_allclose(f.unwhitenedError(v), e_full[keep], rtol=1e-12)
        ek = e_full[keep]
        np.testing.assert_allclose(f.error(v), 0.5 * ek @ np.linalg.solve(cov[np.ix_(keep, keep)], ek),
                                   rtol=1e-9)
        check_jacobians(f, [X, D], [numericalDerivative21, numericalDerivative22])
        fs = make_dipole_factor(X_, D_, trial, z, cl, BEACON, model=model, robust=None,
                                frame="M", key_scale=S_)
        check_jacobians(fs, [X, D, np.array([1.07])],
                        [numericalDerivative31, numericalDerivative32, numericalDerivative33])
    every = np.eye(3) * CLIPPED_VAR
    with pytest.raises(EstimationError, match="every axis"):
        make_dipole_factor(X_, D_, 0, np.zeros(3), every, BEACON, model=model)


@pytest.mark.parametrize("model", ["dipole", "loop"])
def test_dipole_factor_zero_at_truth_and_whitened(model):
    rng = np.random.default_rng(3)
    X, D, r = random_state(rng)
    R_BM = gtsam.Rot3.Expmap([0.01, 0.02, -0.015])
    peak = coil_fields(r[None], BEACON, model)  # (1, 3, 3) in D
    cov = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]]) * 1e-14
    L = np.linalg.cholesky(cov)
    v = values_of(x=X, d=D)
    for i in range(3):
        exc = np.eye(3)[i][None]
        z_M = ideal_field_body(peak, exc, D.rotation().matrix(), X.rotation().matrix(), R_BM.matrix(), np.zeros(3))[0]
        f = make_dipole_factor(X_, D_, i, z_M, cov, BEACON, model=model, robust=None, R_BM=R_BM)
        assert f.error(v) < 1e-20
        z_W = D.rotation().matrix() @ peak[0, i]
        fw = make_dipole_factor(X_, D_, i, z_W, cov, BEACON, model=model, robust=None, frame="W")
        assert fw.error(v) < 1e-20
        delta = rng.normal(size=3) * 3e-7
        f2 = make_dipole_factor(X_, D_, i, z_M + delta, cov, BEACON, model=model, robust=None, R_BM=R_BM)
        w = np.linalg.solve(L, -delta)  # whitened residual of prediction - z
        np.testing.assert_allclose(f2.unwhitenedError(v), -delta, rtol=1e-9, atol=1e-21)
        assert f2.error(v) == pytest.approx(0.5 * w @ w, rel=1e-9)


def test_robust_loss_downweights_outlier():
    rng = np.random.default_rng(4)
    X, D, r = random_state(rng)
    v = values_of(x=X, d=D)
    z = (X.rotation().matrix().T @ D.rotation().matrix() @ coil_fields(r[None], BEACON)[0, 0])
    k = 1.345
    for offset_sigmas, expect_down in ((0.5, False), (10.0, True)):
        zo = z + np.array([offset_sigmas * SIG, 0.0, 0.0])
        plain = make_dipole_factor(X_, D_, 0, zo, COV, BEACON, robust=None)
        hub = make_dipole_factor(X_, D_, 0, zo, COV, BEACON, robust="huber", k=k)
        e = np.linalg.norm(plain.whitenedError(v))
        assert e == pytest.approx(offset_sigmas, rel=1e-9)
        weight = hub.noiseModel().robust().weight(e)
        assert weight == pytest.approx(min(1.0, k / e), rel=1e-12)
        Ap, bp = plain.linearize(v).jacobian()
        Ah, bh = hub.linearize(v).jacobian()
        np.testing.assert_allclose(Ah, np.sqrt(weight) * Ap, rtol=1e-9, atol=1e-12 * np.abs(Ap).max())
        np.testing.assert_allclose(bh, np.sqrt(weight) * bp, rtol=1e-9, atol=1e-12)
        assert (weight < 0.2) == expect_down
    cau = make_dipole_factor(X_, D_, 0, z + np.array([10 * SIG, 0, 0]), COV, BEACON, robust="cauchy")
    assert cau.noiseModel().robust().weight(10.0) == pytest.approx(1.0 / (1.0 + (10.0 / 2.3849) ** 2))


def test_choose_model_uses_loop_only_near_the_beacon():
    d = np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)
    assert choose_model(0.2 * d, BEACON, COV) == "loop"  # dipole ~15 % off, ~1e-5 T
    assert choose_model(2.0 * d, BEACON, COV) == "dipole"  # model error ~1e-11 T << 2e-8 T
    # the decision is the stated criterion, evaluated independently
    for rn in (0.4, 0.6, 0.9):
        diff = coil_fields(rn * d[None], BEACON, "loop")[0] - coil_fields(rn * d[None], BEACON, "dipole")[0]
        expect = "loop" if np.linalg.norm(diff, axis=1).max() > 0.1 * SIG else "dipole"
        assert choose_model(rn * d, BEACON, COV) == expect


def test_dipole_factor_bad_input():
    with pytest.raises(EstimationError, match="positive definite"):
        make_dipole_factor(X_, D_, 0, np.zeros(3), -COV, BEACON)
    with pytest.raises(EstimationError, match="coil_index"):
        make_dipole_factor(X_, D_, 5, np.zeros(3), COV, BEACON)
    with pytest.raises(EstimationError, match="3 finite"):
        make_dipole_factor(X_, D_, 0, np.zeros(2), COV, BEACON)
    with pytest.raises(EstimationError, match="robust"):
        make_dipole_factor(X_, D_, 0, np.zeros(3), COV, BEACON, robust="tukey!")


@pytest.mark.parametrize("model", ["dipole", "loop"])
def test_static_graph_recovers_r(model):
    """Static vehicle, 5 noisy field samples per coil, dock anchored: r within its covariance."""
    rng = np.random.default_rng(5)
    r_true = np.array([0.35, -0.15, 0.2])
    R_WB = gtsam.Rot3.Ypr(0.4, -0.1, 0.2)
    X_true = gtsam.Pose3(R_WB, r_true)  # dock at identity: t_WB = r
    peak = coil_fields(r_true[None], BEACON, model)[0]
    graph = gtsam.NonlinearFactorGraph()
    graph.add(make_dock_anchor(D_))
    for i in range(3):
        b_M = R_WB.matrix().T @ peak[i]
        for _ in range(5):
            graph.add(make_dipole_factor(X_, D_, i, b_M + rng.normal(size=3) * SIG, COV, BEACON,
                                         model=model, robust="huber"))
    init = gtsam.Values()
    init.insert(D_, gtsam.Pose3())
    init.insert(X_, X_true.retract(np.r_[0.05, -0.05, 0.05, 0.03, 0.03, -0.03]))
    res = gtsam.GaussNewtonOptimizer(graph, init).optimize()
    X = res.atPose3(X_)
    cov_t = gtsam.Marginals(graph, res).marginalCovariance(X_)[3:, 3:]  # body-frame tangent
    R = X.rotation().matrix()
    cov_r = R @ cov_t @ R.T
    err = X.translation() - r_true
    assert err @ np.linalg.solve(cov_r, err) < 16.27  # chi2(3) 99.9 %
    # informative: started ~6 cm off (plus 0.09 rad), predicted and actual errors well below
    assert np.sqrt(np.trace(cov_r)) < 0.01 and np.linalg.norm(err) < 0.01


def test_dipole_linearize_timing(record_property):
    """Measures linearize() cost (reported, not asserted) and checks the result is sane."""
    rng = np.random.default_rng(6)
    X, D, _ = random_state(rng)
    v = values_of(x=X, d=D)
    out = {}
    for model, n in (("dipole", 2000), ("loop", 200)):
        f = make_dipole_factor(X_, D_, 1, np.zeros(3), COV, BEACON, model=model)
        lf = f.linearize(v)
        assert lf.jacobian()[0].shape == (3, 12)
        t0 = time.process_time()  # CPU time: less sensitive to other jobs on the machine
        for _ in range(n):
            f.linearize(v)
        out[model] = (time.process_time() - t0) / n * 1e6
        record_property(f"linearize_us_{model}", round(out[model], 1))
    print(f"dipole factor linearize: {out['dipole']:.1f} us (dipole), {out['loop']:.1f} us (loop)")
    assert all(np.isfinite(list(out.values())))


# ------------------------------------------------------------------ motion factors

def test_speed_limit_factor():
    f = make_speed_limit_factor(X_, 0.15, sigma=0.02)
    v = gtsam.Values()
    v.insert(X_, np.array([0.1, 0.05, 0.0]))  # 0.112 m/s: inside the limit
    assert f.error(v) == 0.0
    A, _ = f.linearize(v).jacobian()
    assert not A.any()
    fast = np.array([0.2, -0.1, 0.05])
    v.update(X_, fast)
    s = np.linalg.norm(fast)
    assert f.error(v) == pytest.approx(0.5 * ((s - 0.15) / 0.02) ** 2)

    def h(x):
        vv = gtsam.Values()
        vv.insert(X_, x)
        return f.whitenedError(vv)

    from gtsam.utils.numerical_derivative import numericalDerivative11
    A, _ = f.linearize(v).jacobian()
    np.testing.assert_allclose(A, numericalDerivative11(h, fast), rtol=1e-7)


def test_depth_factor():
    rng = np.random.default_rng(7)
    d = CFG.depth
    p = d.atmospheric_pressure_pa + 3.0 * d.water_density * d.gravity
    assert pressure_to_depth(p, d) == pytest.approx(3.0)
    assert depth_sigma(d) == pytest.approx(20.0 / (1025.0 * 9.81))
    X = random_pose(rng)
    z = X.translation()[2]
    f = make_depth_factor(X_, 2.5 - z, 0.01, origin_depth_m=2.5)
    assert f.error(values_of(x=X)) < 1e-24
    check_jacobians(f, [X], [lambda h, x: numericalDerivative21(lambda a, _: h(a), x, None)])
    fo = make_depth_factor(X_, 2.0, 0.01, key_origin_depth=S_)
    check_jacobians(fo, [X, np.array([2.3])], [numericalDerivative21, numericalDerivative22])
    with pytest.raises(EstimationError):
        make_depth_factor(X_, float("nan"), 0.01)


def test_aruco_factor_is_relative_pose():
    rng = np.random.default_rng(8)
    D, X = random_pose(rng), random_pose(rng)
    T_DB = D.between(X)
    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    f = make_aruco_factor(D_, X_, T_DB, cov)
    v = values_of(x=X, d=D)
    assert f.error(v) < 1e-18
    Xp = X.compose(gtsam.Pose3(gtsam.Rot3(), [0.01, 0.0, 0.0]))  # 1 cm along body x
    v.update(X_, Xp)
    assert f.error(v) == pytest.approx(0.5 * (0.01 / 0.01) ** 2, rel=1e-6)


# ------------------------------------------------------------------ IMU

def test_imu_integration_intervals_and_static_factor():
    imu = CFG.imu
    params = imu_params(imu)
    t_ns = np.arange(0, 1_000_000_001, 5_000_000, dtype=np.int64) + 1_700_000_000_000_000_000
    n = len(t_ns)
    gyro, accel = np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1))  # level, at rest
    t0, tm, t1 = t_ns[0] + 1_234_567, t_ns[0] + 500_000_001, t_ns[-1]
    pim_a, pim_b = make_preintegrated(params), make_preintegrated(params)
    integrate_imu(pim_a, t_ns, gyro, accel, t0, tm)
    integrate_imu(pim_b, t_ns, gyro, accel, tm, t1)
    assert pim_a.deltaTij() + pim_b.deltaTij() == pytest.approx((t1 - t0) * 1e-9, abs=1e-12)
    f = make_imu_factor(1, 2, 3, 4, 5, pim_a, key_b1=6)
    v = gtsam.Values()
    for k, val in ((1, gtsam.Pose3()), (3, gtsam.Pose3()), (2, np.zeros(3)), (4, np.zeros(3)),
                   (5, gtsam.imuBias.ConstantBias()), (6, gtsam.imuBias.ConstantBias())):
        v.insert(k, val)
    assert f.error(v) < 1e-12
    assert bias_prior(5, imu).error(v) == 0.0
    with pytest.raises(EstimationError):
        integrate_imu(pim_a, t_ns, gyro, accel, t1, t0)


def test_imu_constant_acceleration_prediction():
    params = imu_params(CFG.imu, combined=False)
    t_ns = np.arange(0, 2_000_000_000, 5_000_000, dtype=np.int64)
    n = len(t_ns)
    a_x = 0.05
    accel = np.tile([a_x, 0.0, 9.81], (n, 1))
    pim = make_preintegrated(params)
    integrate_imu(pim, t_ns, np.zeros((n, 3)), accel, 0, 2_000_000_000)
    nav = pim.predict(gtsam.NavState(), gtsam.imuBias.ConstantBias())
    np.testing.assert_allclose(nav.position(), [0.5 * a_x * 4.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(nav.velocity(), [a_x * 2.0, 0.0, 0.0], atol=1e-9)
    assert isinstance(make_imu_factor(1, 2, 3, 4, 5, pim), gtsam.ImuFactor)


# ------------------------------------------------------------------ dock heave

def test_oscillator_discretisation():
    p = HeaveParams()
    _, Q = oscillator_transition(p.omega, p.damping, p.amplitude_m, 500.0)
    np.testing.assert_allclose(Q, np.diag([p.amplitude_m**2, (p.omega * p.amplitude_m) ** 2]),
                               rtol=1e-9, atol=1e-12)  # stationary covariance
    Phi1, Q1 = oscillator_transition(p.omega, p.damping, p.amplitude_m, 0.1)
    Phi2, Q2 = oscillator_transition(p.omega, p.damping, p.amplitude_m, 0.2)
    np.testing.assert_allclose(Phi1 @ Phi1, Phi2, rtol=1e-12)  # semigroup
    np.testing.assert_allclose(Phi1 @ Q1 @ Phi1.T + Q1, Q2, rtol=1e-10)


def test_heave_factor_jacobians():
    rng = np.random.default_rng(9)
    f = make_heave_factor(1, 2, 3, 4, 0.1, HeaveParams())
    args = [random_pose(rng, 0.05), np.array([0.03]), random_pose(rng, 0.05), np.array([-0.02])]
    check_jacobians(f, args, [numericalDerivative41, numericalDerivative42, numericalDerivative43,
                              numericalDerivative44])


def test_heave_factor_with_mean_depth_jacobians_and_zero():
    rng = np.random.default_rng(11)
    p = HeaveParams()
    f = make_heave_factor(1, 2, 3, 4, 0.1, p, key_mean=5)
    args = [random_pose(rng, 0.05), np.array([0.03]), random_pose(rng, 0.05), np.array([-0.02]),
            np.array([0.07])]
    check_jacobians(f, args, [numericalDerivative51, numericalDerivative52, numericalDerivative53,
                              numericalDerivative54, numericalDerivative55])
    # z = m + h: the error depends on z - m only, so a common shift of z and m changes nothing
    Phi, _ = oscillator_transition(p.omega, p.damping, p.amplitude_m, 0.1)
    h0 = np.array([0.02, 0.05])
    h1 = Phi @ h0
    for m in (0.0, 0.07):
        v = gtsam.Values()
        v.insert(1, gtsam.Pose3(gtsam.Rot3(), [0, 0, m + h0[0]]))
        v.insert(2, h0[1:])
        v.insert(3, gtsam.Pose3(gtsam.Rot3(), [0, 0, m + h1[0]]))
        v.insert(4, h1[1:])
        v.insert(5, np.array([m]))
        np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-12)


def test_dock_xy_factor_jacobians_and_stationary_std():
    rng = np.random.default_rng(12)
    p = HeaveParams(xy_sigma_m=0.02, xy_tau_s=10.0)
    f = make_dock_xy_factor(1, 2, 0.1, p)
    check_jacobians(f, [random_pose(rng, 0.2), random_pose(rng, 0.2)],
                    [numericalDerivative21, numericalDerivative22])
    # chain of n factors from x_0 = 0: Var(x_n) = s^2 (1 - a^(2n)) -> s^2 (Gauss-Markov)
    a = np.exp(-0.1 / 10.0)
    q = f.noiseModel().sigmas()[0] ** 2
    n = 1000
    np.testing.assert_allclose(q * (1 - a ** (2 * n)) / (1 - a * a), 0.02**2 * (1 - a ** (2 * n)), rtol=1e-9)


def test_heave_estimated_from_field():
    """Vehicle held in W, dock heaving 5 cm at the wave period: dock z recovered from fields."""
    rng = np.random.default_rng(10)
    p = HeaveParams(amplitude_m=0.05)
    dt, n = 0.1, 40
    t = np.arange(n) * dt
    z_true = 0.05 * np.sin(p.omega * t)
    X_true = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), [0.4, 0.1, 0.25])
    X0 = 10_000
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X0, X_true, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    init = gtsam.Values()
    init.insert(X0, X_true)
    D = lambda k: 2 * k
    Wk = lambda k: 2 * k + 1
    graph.add(make_dock_anchor(D(0), HeaveParams(anchor_sigma=1e-3)))
    graph.add(make_heave_rate_prior(Wk(0), p))
    for k in range(n):
        Dk = gtsam.Pose3(gtsam.Rot3(), [0.0, 0.0, z_true[k]])
        r = Dk.transformTo(X_true.translation())
        peak = coil_fields(r[None], BEACON, "dipole")[0]
        for i in range(3):
            b = X_true.rotation().matrix().T @ peak[i]
            graph.add(make_dipole_factor(X0, D(k), i, b + rng.normal(size=3) * SIG, COV, BEACON))
        graph.add(make_dock_level_prior(D(k), p))
        if k:
            graph.add(make_dock_between(D(k - 1), D(k), dt, p))
            graph.add(make_heave_factor(D(k - 1), Wk(k - 1), D(k), Wk(k), dt, p))
        init.insert(D(k), gtsam.Pose3())
        init.insert(Wk(k), np.zeros(1))
    res = gtsam.GaussNewtonOptimizer(graph, init).optimize()
    z_est = np.array([res.atPose3(D(k)).translation()[2] for k in range(n)])
    rms = np.sqrt(np.mean((z_est - z_true) ** 2))
    assert rms < 5e-3  # per-state sigma_z ~ sigma_B / (|dB/dz| 3) ~ 1 mm; 1.6 mm seen
    rp = [np.abs(res.atPose3(D(k)).rotation().rpy()[:2]).max() for k in range(n)]
    assert max(rp) < np.radians(1.0)


@pytest.mark.parametrize("length", [0.0, 0.12])
def test_choose_model_envelope_gives_the_exact_decision(length):
    """The cached far-field envelope only short-cuts: on 3000 random points (0.1-5 m) and
    noise levels (1e-10 to 1e-6 T) the decision equals the exact per-point comparison of
    model_error with ratio x sigma, and a shared cache gives the same."""
    import dataclasses

    from emfusion.factors.dipole import model_error

    beacon = dataclasses.replace(BEACON, model="loop", coils=tuple(
        dataclasses.replace(c, length_m=length) for c in BEACON.coils))
    rng = np.random.default_rng(11)
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = u * np.exp(rng.uniform(np.log(0.1), np.log(5.0), (3000, 1)))
    sig = np.exp(rng.uniform(np.log(1e-10), np.log(1e-6), 3000))
    n_loop = 0
    for p, s in zip(pts, sig):
        cov = np.eye(3) * s * s
        exact = "loop" if model_error(p, beacon) > 0.1 * s else "dipole"
        cache: dict = {}
        assert choose_model(p, beacon, cov, cache=cache) == exact
        assert choose_model(p, beacon, cov * 4.0, cache=cache) == (
            "loop" if model_error(p, beacon) > 0.2 * s else "dipole")
        n_loop += exact == "loop"
    assert 300 < n_loop < 2700  # both decisions are exercised
