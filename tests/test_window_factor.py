"""Window factors (emfusion.factors.window) against the per-coil factors they replace:
the same Gauss-Newton system (augmented Hessian) and the same robust error, for centre
values and slopes, fixed or estimated misalignment, scales on some coils, a finite-coil
model, an axis lost to saturation and outliers that switch the robust loss on."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative21,
    numericalDerivative22,
)
from jacobians import check_jacobians

from emfusion.calibration.factors import make_calibration_factor, make_calibration_slope_factor
from emfusion.config import load_config
from emfusion.errors import EstimationError
from emfusion.factors.dipole import coil_model, make_dipole_factor
from emfusion.factors.field_slope import make_slope_factor
from emfusion.factors.window import CoilTerm, make_window_factor, make_window_slope_factor
from emfusion.frontend.measurements import CLIPPED_VAR

CFG = load_config()
BEACON = CFG.beacon
SIG = 2e-7  # T
XA, DA, XB, DB, Q = (gtsam.symbol("x", 1), gtsam.symbol("d", 1), gtsam.symbol("x", 2),
                     gtsam.symbol("d", 2), gtsam.symbol("q", 0))
S = [gtsam.symbol("s", i) for i in range(3)]


def _state(rng, values):
    """Random dock and vehicle poses at 0.2-0.8 m, for keyframes 1 and 2."""
    for kx, kd in ((XA, DA), (XB, DB)):
        D = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.3)
        u = rng.normal(size=3)
        r = u / np.linalg.norm(u) * rng.uniform(0.2, 0.8)
        values.insert(kx, gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), D.transformFrom(r)))
        values.insert(kd, D)


def _case(seed, scales, with_q, lost):
    rng = np.random.default_rng(seed)
    v = gtsam.Values()
    _state(rng, v)
    for i in scales:
        v.insert(S[i], np.array([1.0 + 0.05 * rng.normal()]))
    if with_q:
        v.insert(Q, gtsam.Rot3.Expmap(rng.normal(size=3) * 0.05))
    covs = []
    for i in range(3):
        A = rng.normal(size=(3, 3)) * SIG
        c = A @ A.T + SIG**2 * np.eye(3)
        if lost and i == 1:
            c[2, :] = c[:, 2] = 0.0
            c[2, 2] = CLIPPED_VAR
        covs.append(c)
    return rng, v, covs


def _hessian(factors, values, keys):
    g = gtsam.GaussianFactorGraph()
    for f in factors:
        g.push_back(f.linearize(values))
    return g.augmentedHessian(gtsam.Ordering(keys))


def _compare(per_coil, window, values, keys):
    e_ref = sum(f.error(values) for f in per_coil)
    assert window.error(values) == pytest.approx(e_ref, rel=1e-10)
    H_ref = _hessian(per_coil, values, keys)
    H = _hessian([window], values, keys)
    np.testing.assert_allclose(H, H_ref, rtol=1e-9, atol=1e-9 * np.abs(H_ref).max())


@pytest.mark.parametrize("robust", ["huber", "cauchy", None])
@pytest.mark.parametrize("with_q,scales,lost,models,aligned", [
    (False, (), False, ("dipole",) * 3, True),  # the default config: R_BM the identity
    (False, (), False, ("dipole",) * 3, False),
    (False, (0, 2), True, ("dipole", "loop", "dipole"), False),
    (True, (0, 1, 2), False, ("dipole",) * 3, False),
    (True, (1,), True, ("loop", "dipole", "dipole"), False),
])
def test_window_factor_is_the_per_coil_factors(robust, with_q, scales, lost, models, aligned):
    rng, v, covs = _case(7, scales, with_q, lost)
    R_BM = None if with_q or aligned else gtsam.Rot3.Expmap([0.02, -0.03, 0.01])
    ks = [S[i] if i in scales else None for i in range(3)]
    for outliers in (False, True):  # truth plus noise; then coil 0 far off (robust loss on)
        centre, slope_a = [], []
        for i in range(3):  # the prediction: a per-coil factor's error with z = 0
            if with_q:
                pred = make_calibration_factor(XA, DA, ks[i], Q, i, np.zeros(3), SIG**2 * np.eye(3),
                                               BEACON, model=models[i], robust=None)
            else:
                pred = make_dipole_factor(XA, DA, i, np.zeros(3), SIG**2 * np.eye(3), BEACON,
                                          model=models[i], robust=None, R_BM=R_BM, key_scale=ks[i])
            z = pred.unwhitenedError(v) + rng.normal(size=3) * SIG
            centre.append(z + (40 * SIG if outliers and i == 0 else 0.0))
            slope_a.append(rng.normal(size=3) * 1e-6)
        if with_q:
            ref = [make_calibration_factor(XA, DA, ks[i], Q, i, centre[i], covs[i], BEACON,
                                           model=models[i], robust=robust) for i in range(3)]
            ref_s = [make_calibration_slope_factor(XA, DA, XB, DB, ks[i], Q, i, slope_a[i],
                                                   covs[i], BEACON, span=2.0, model=models[i],
                                                   robust=robust) for i in range(3)]
        else:
            ref = [make_dipole_factor(XA, DA, i, centre[i], covs[i], BEACON, model=models[i],
                                      robust=robust, R_BM=R_BM, key_scale=ks[i]) for i in range(3)]
            ref_s = [make_slope_factor(XA, DA, XB, DB, i, slope_a[i], covs[i], BEACON, span=2.0,
                                       model=models[i], robust=robust, R_BM=R_BM,
                                       key_scale=ks[i]) for i in range(3)]
        terms = [CoilTerm(coil_model(BEACON, i, models[i]), centre[i], covs[i], ks[i])
                 for i in range(3)]
        kw = {"key_misalignment": Q} if with_q else {"R_BM": R_BM}
        win = make_window_factor(XA, DA, terms, robust, None, **kw)
        sterms = [CoilTerm(coil_model(BEACON, i, models[i]), slope_a[i], covs[i], ks[i], span=2.0)
                  for i in range(3)]
        wins = make_window_slope_factor(XA, DA, XB, DB, sterms, robust, None, **kw)
        extra = [S[i] for i in scales] + ([Q] if with_q else [])
        _compare(ref, win, v, [XA, DA] + extra)
        _compare(ref_s, wins, v, [XA, DA, XB, DB] + extra)
        assert list(win.keys()) == [XA, DA] + extra
        if outliers and robust is not None:  # coil 0's loss is past its quadratic part
            plain = (make_calibration_factor(XA, DA, ks[0], Q, 0, centre[0], covs[0], BEACON,
                                             model=models[0], robust=None) if with_q else
                     make_dipole_factor(XA, DA, 0, centre[0], covs[0], BEACON, model=models[0],
                                        robust=None, R_BM=R_BM, key_scale=ks[0]))
            assert ref[0].error(v) < 0.5 * plain.error(v)


def test_window_factor_jacobians_numerical():
    """Without a robust loss the returned error is the whitened one: GTSAM's numerical
    derivatives of it match the analytic Jacobians."""
    rng, v, covs = _case(3, (), False, False)
    terms = [CoilTerm(coil_model(BEACON, i, "dipole"), rng.normal(size=3) * 1e-6, covs[i])
             for i in range(3)]
    f = make_window_factor(XA, DA, terms, None, None, R_BM=gtsam.Rot3.Expmap([0.01, 0.02, -0.01]))
    check_jacobians(f, [v.atPose3(XA), v.atPose3(DA)], [numericalDerivative21, numericalDerivative22])


def test_window_factor_bad_input():
    f = coil_model(BEACON, 0, "dipole")
    with pytest.raises(EstimationError, match="no coil"):
        make_window_factor(XA, DA, [])
    with pytest.raises(EstimationError, match="coil 2: measurement must be 3 finite"):
        make_window_factor(XA, DA, [CoilTerm(f, np.array([1.0, np.nan, 0.0]), SIG**2 * np.eye(3),
                                             coil=2)])
    with pytest.raises(EstimationError, match="coil 0: span must be > 0"):
        make_window_slope_factor(XA, DA, XB, DB, [CoilTerm(f, np.zeros(3), SIG**2 * np.eye(3), span=0.0)])
    with pytest.raises(EstimationError, match="not positive definite"):
        make_window_factor(XA, DA, [CoilTerm(f, np.zeros(3), -np.eye(3))])
    with pytest.raises(EstimationError, match="unknown robust loss"):
        make_window_factor(XA, DA, [CoilTerm(f, np.zeros(3), SIG**2 * np.eye(3))], robust="l1")


@pytest.mark.parametrize("calibrate", [False, True])
def test_builder_world_frame_windows_keep_one_factor_per_coil(calibrate):
    """Fields the front end rotated into the handshake frame ("H", the lock-in chain) carry
    no misalignment: the builder makes the world-frame dipole factor per coil (with the
    coil's scale key when calibrating), a magnetometer-frame window one window factor."""
    from emfusion.smoother.graph import GraphBuilder
    from emfusion.smoother.keys import D, X
    from emfusion.smoother.params import SmootherParams

    builder = GraphBuilder(CFG, SmootherParams(calibrate=calibrate))
    b = np.full((3, 3), 1e-6)
    cov = np.tile(SIG**2 * np.eye(3), (3, 1, 1))
    valid = np.array([True, False, True])
    r = np.array([0.3, -0.2, 0.5])
    fs, n = builder.field_factors(4, b, cov, valid, r, "H")
    assert n == 2 and len(fs) == 2
    for f, i in zip(fs, (0, 2), strict=True):
        assert list(f.keys()) == [X(4), D(4)] + ([S[i]] if calibrate else [])
    fm, nm = builder.field_factors(4, b, cov, valid, r, "M")
    assert nm == 2 and len(fm) == 1
    assert list(fm[0].keys()) == [X(4), D(4)] + ([S[0], S[2], Q] if calibrate else [])
