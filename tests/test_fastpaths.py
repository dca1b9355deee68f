"""Hot-path shortcuts of the online smoother against the straightforward computations they
replace (speed work): the gate's NIS and fit, the anchor's joint marginal read in one
piece, the IMU buffer's filtered extend, the saturation pre-check, depth from pressure and
the median by one partition."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np

from emfusion.config import load_config
from emfusion.factors.motion import pressure_to_depth
from emfusion.geometry import rpy_to_matrix
from emfusion.physics.beacon import coil_field_jacobians, coil_fields
from emfusion.smoother import reacquire
from emfusion.smoother.depth import depth_m
from emfusion.smoother.feed import ImuBuffer, saturated
from emfusion.smoother.keys import B, D, H, V, X
from emfusion.smoother.predict import anchor_cov

CFG = load_config()
BC = dataclasses.replace(CFG.beacon, model="dipole")  # the gate's dipole fast path


def _window(rng, valid):
    r = np.array([0.4, -0.3, 1.1])
    R_AD = rpy_to_matrix(0.1, -0.2, 0.7)
    cov = np.array([np.diag(rng.uniform(1, 4, 3)) * 1e-16 for _ in range(3)])
    b = coil_fields(r[None], BC, "dipole")[0] @ R_AD.T + 1e-8 * rng.standard_normal((3, 3))
    return r + 0.01 * rng.standard_normal(3), b, cov, np.asarray(valid), R_AD


def test_window_nis_is_the_textbook_innovation_test():
    rng = np.random.default_rng(3)
    for valid in ([True, True, True], [True, False, True], [False, True, False]):
        r, b, cov, valid, R_AD = _window(rng, valid)
        P_r = np.diag([4e-4, 1e-4, 9e-4])
        idx = np.flatnonzero(valid)
        J = np.concatenate([R_AD @ coil_field_jacobians(r[None], BC, "dipole")[0][i] for i in idx])
        y = np.concatenate([b[i] - R_AD @ coil_fields(r[None], BC, "dipole")[0][i] for i in idx])
        S = J @ P_r @ J.T
        for n, i in enumerate(idx):
            S[3 * n:3 * n + 3, 3 * n:3 * n + 3] += cov[i]
        nis, m = reacquire.window_nis(b, cov, valid, R_AD, r, P_r, BC)
        assert m == 3 * len(idx)
        np.testing.assert_allclose(nis, y @ np.linalg.solve(S, y), rtol=1e-9)


def test_fit_from_the_shared_evaluation_is_the_same_fit():
    rng = np.random.default_rng(4)
    r0, b, cov, valid, R_AD = _window(rng, [True, True, True])
    at_r0 = reacquire._nis(b, cov, valid, R_AD, r0, np.eye(3) * 1e-4, BC)[2]
    a = reacquire._fit(b, cov, valid, R_AD, r0, BC)
    c = reacquire._fit(b, cov, valid, R_AD, r0, BC, at_r0=at_r0)
    for x, y in zip(a, c, strict=True):
        np.testing.assert_array_equal(x, y)


def test_small_solve_is_lapack_lu_and_flags_singular_systems():
    rng = np.random.default_rng(5)
    A = rng.standard_normal((3, 3))
    A = A @ A.T + np.eye(3)
    y = rng.standard_normal(3)
    np.testing.assert_allclose(reacquire._solve(A, y), np.linalg.solve(A, y), rtol=1e-12)
    assert reacquire._solve(np.ones((3, 3)), y) is None


def test_anchor_marginal_in_one_piece_equals_the_blocks_by_key():
    """anchor_cov reads JointMarginal.fullMatrix (key order asked for) when it matches the
    blocks; compare with the block-by-block assembly on a correlated 5-variable iSAM2."""
    isam = gtsam.ISAM2()
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    nD = gtsam.noiseModel.Diagonal.Sigmas
    g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), nD(np.r_[0.01, 0.02, 0.03, 0.1, 0.2, 0.3])))
    g.add(gtsam.PriorFactorPose3(D(0), gtsam.Pose3(), nD(np.full(6, 0.05))))
    g.add(gtsam.BetweenFactorPose3(D(0), X(0), gtsam.Pose3(), nD(np.full(6, 0.02))))
    g.add(gtsam.PriorFactorVector(V(0), np.zeros(3), nD(np.r_[0.1, 0.2, 0.3])))
    g.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), nD(np.full(6, 1e-3))))
    g.add(gtsam.PriorFactorVector(H(0), np.zeros(1), nD(np.r_[0.05])))
    pim = gtsam.PreintegratedCombinedMeasurements(gtsam.PreintegrationCombinedParams.MakeSharedU(9.81))
    pim.integrateMeasurement(np.r_[0.1, 0.0, 9.81], np.r_[0.0, 0.01, 0.0], 0.1)
    g.add(gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim))  # couples X, V, B
    for key, val in ((X(0), gtsam.Pose3()), (D(0), gtsam.Pose3()), (X(1), gtsam.Pose3())):
        v.insert(key, val)
    for key in (V(0), V(1)):
        v.insert(key, np.zeros(3))
    v.insert(H(0), np.zeros(1))
    for key in (B(0), B(1)):
        v.insert(j=key, constant_bias=gtsam.imuBias.ConstantBias())
    isam.update(g, v)
    keys = [X(0), V(0), B(0), D(0), H(0)]
    jm = isam.jointMarginalCovariance(gtsam.KeyVector(keys))
    off = np.cumsum([0, 6, 3, 6, 6, 1])
    ref = np.block([[jm.at(a, b) for b in keys] for a in keys])
    assert ref.shape == (off[-1], off[-1]) and np.abs(ref[:6, 6:15]).max() > 0  # correlated
    np.testing.assert_array_equal(jm.fullMatrix(), ref)  # the key order the shortcut relies on
    np.testing.assert_array_equal(anchor_cov(isam, 0), ref)


def test_imu_buffer_extend_from_drops_only_the_early_samples():
    t = np.arange(10, dtype=np.int64) * 5
    g, a = np.arange(30.0).reshape(10, 3), -np.arange(30.0).reshape(10, 3)
    buf = ImuBuffer(capacity=4)
    assert not buf.extend_from(100, t, g, a) and len(buf) == 0
    assert buf.extend_from(20, t, g, a)
    bt, bg, ba = buf.arrays()
    np.testing.assert_array_equal(bt, t[4:])
    np.testing.assert_array_equal(bg, g[4:])
    np.testing.assert_array_equal(ba, a[4:])


def test_saturation_precheck_and_depth_from_pressure():
    f = np.array([[1e-6, -2e-6, 0.0], [0.0, -4e-6, 1e-6]])
    assert saturated(f, 4e-6) and saturated(-f, 4e-6) and not saturated(f, 4.1e-6)
    assert not saturated(np.zeros((0, 3)), 1.0)
    for p in (101325.0, 150000.25, 98000.0):
        assert depth_m(p, CFG.depth) == float(pressure_to_depth(p, CFG.depth))


def test_median0_is_numpys_median():
    """The demodulator's and the impulse filter's median by one partition."""
    from emfusion.frontend.lsq import median0

    rng = np.random.default_rng(3)
    for n in (1, 2, 61, 399, 400):
        x = np.abs(rng.normal(size=(n, 3)))
        np.testing.assert_array_equal(median0(x), np.median(x, axis=0))
