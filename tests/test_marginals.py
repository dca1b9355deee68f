"""Block-tridiagonal keyframe marginals (emfusion.smoother.marginals) against gtsam.Marginals."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from emfusion.config import load_config
from emfusion.frontend.handshake import truth_handshake
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import gauss_newton, replay
from emfusion.smoother.calibration import Q_KEY, S
from emfusion.smoother.keys import D, X
from emfusion.smoother.marginals import (
    chain_marginals,
    joint_xd,
    joint_xd_blocks,
)
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams
from emfusion.smoother.synthetic import synthetic_measurements

CFG = load_config()


@pytest.fixture(scope="module")
def solved():
    """A 12 s dynamic dive's recorded graph (with depth: the global O and M variables),
    solved by Gauss-Newton."""
    dive, truth = simulate("dynamic", CFG, seed=4, options=SimOptions(duration_s=12.0, camera=False))
    fm = synthetic_measurements(truth, CFG, seed=5)
    hs = truth_handshake(truth, 0.0, np.random.default_rng(4))
    sm = OnlineSmoother(CFG, hs, SmootherParams(lag_s=2.0, calibrate=False), measurement_grid=(int(fm.t_ns[0]), 500_000_000),
                        record=True, keep_history=False)
    replay(sm, dive, fm)
    graph, vals = sm.recorded()
    vals, *_ = gauss_newton(graph, vals)
    return graph, vals, len(sm.times)


def test_keyframe_marginals_equal_gtsam(solved):
    graph, vals, n = solved
    cm = chain_marginals(graph, vals, n)
    sig = None if cm is None else cm.keyframes
    assert sig is not None and sig.shape == (n, 22, 22)
    marg = gtsam.Marginals(graph, vals)
    J = joint_xd_blocks(sig)
    for k in (0, 1, n // 3, n // 2, n - 2, n - 1):
        ref = joint_xd(marg, X(k), D(k))
        # both are exact inverses of the same information matrix: float64 round-off only
        np.testing.assert_allclose(J[k], ref, rtol=0, atol=1e-7 * np.abs(ref).max())
        # single-variable marginals of the other blocks too (V at 6:9, H at 21)
        np.testing.assert_allclose(sig[k][6:9, 6:9], marg.marginalCovariance(gtsam.symbol("v", k)),
                                   rtol=1e-6, atol=0)


def test_non_chain_graph_is_declined(solved):
    """A factor linking keyframes 0 and 2 breaks the block-tridiagonal form: None (the
    batch smoother then falls back to gtsam.Marginals)."""
    graph, vals, n = solved
    g = gtsam.NonlinearFactorGraph(graph)
    g.add(gtsam.BetweenFactorPose3(X(0), X(2), vals.atPose3(X(0)).between(vals.atPose3(X(2))),
                                   gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    assert chain_marginals(g, vals, n) is None


@pytest.fixture(scope="module")
def solved_calibrating():
    """The same dive with the coil-moment scales S(i) and the misalignment Q in the graph
    (the default wherever the config gives them a prior, as the paper's does)."""
    dive, truth = simulate("dynamic", CFG, seed=4, options=SimOptions(duration_s=12.0, camera=False))
    fm = synthetic_measurements(truth, CFG, seed=5)
    hs = truth_handshake(truth, 0.0, np.random.default_rng(4))
    sm = OnlineSmoother(CFG, hs, SmootherParams(lag_s=2.0, calibrate=True),
                        measurement_grid=(int(fm.t_ns[0]), 500_000_000), record=True, keep_history=False)
    replay(sm, dive, fm)
    graph, vals = sm.recorded()
    vals, *_ = gauss_newton(graph, vals)
    return graph, vals, len(sm.times), sm.builder.calib


def test_chain_marginals_with_calibration_variables_equal_gtsam(solved_calibrating):
    """S(i) and Q are global variables of the chain: the keyframe blocks and the globals'
    joint covariance equal gtsam.Marginals' (the batch smoother used to fall back to
    gtsam.Marginals and a joint query every fifth keyframe whenever it calibrated)."""
    graph, vals, n, cal = solved_calibrating
    assert cal is not None and len(cal.coils) == 3 and cal.has_q
    cm = chain_marginals(graph, vals, n)
    assert cm is not None and cm.keyframes.shape == (n, 22, 22)
    marg = gtsam.Marginals(graph, vals)
    J = joint_xd_blocks(cm.keyframes)
    for k in (0, n // 2, n - 1):
        ref = joint_xd(marg, X(k), D(k))
        np.testing.assert_allclose(J[k], ref, rtol=0, atol=1e-7 * np.abs(ref).max())
    keys = [S(i) for i in cal.coils]
    ours, ref = cm.jointMarginalCovariance(keys), marg.jointMarginalCovariance(gtsam.KeyVector(keys))
    for a in keys:
        for b in keys:
            np.testing.assert_allclose(ours.at(a, b), ref.at(a, b), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(cm.marginalCovariance(Q_KEY), marg.marginalCovariance(Q_KEY), rtol=1e-6)
    # the calibration summary reads the same numbers from either
    a, b = cal.estimate_from(vals, cm), cal.estimate_from(vals, marg)
    np.testing.assert_allclose(a.scale_cov, b.scale_cov, rtol=1e-6, atol=1e-12)
    with pytest.raises(KeyError, match="x0"):
        cm.marginalCovariance(X(0))
