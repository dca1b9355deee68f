"""Weak coils (sign-logic SNR below 3) in the fusion: signed right, used, and never alone."""

from __future__ import annotations

import dataclasses

import numpy as np

from emfusion.config import load_config
from emfusion.frontend.handshake import truth_handshake
from emfusion.frontend.measurements import split_coils
from emfusion.frontend.pipeline import smoother_measurements
from emfusion.geometry import quat_to_matrix
from emfusion.physics.beacon import coil_fields
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.params import SmootherParams

CFG = load_config()


def test_split_coils_by_debiased_snr():
    sigma = 1e-8
    cov = np.repeat((sigma**2 * np.eye(3))[None], 4, axis=0)
    b = np.array([[10, 0, 0], [0, 2, 0], [0, 0, 10], [np.nan, 0, 0]]) * sigma
    strong, weak = split_coils(b, cov, np.array([True, True, False, True]))
    # |b|^2 - tr cov = (100 - 3) sigma^2 -> SNR 9.8; (4 - 3) sigma^2 -> SNR 1: weak;
    # an invalid or non-finite coil is neither
    assert strong.tolist() == [True, False, False, False]
    assert weak.tolist() == [False, True, False, False]


def test_weak_coils_of_the_descent_are_used_and_signed_like_the_model():
    dive, truth = simulate("docking", CFG, seed=2, options=SimOptions(camera=False, duration_s=30.0))
    hs = truth_handshake(truth)
    old = CFG.replace(frontend=dataclasses.replace(CFG.frontend, fusion_min_snr=1e9))
    fm, fo = smoother_measurements(dive, CFG, hs), smoother_measurements(dive, old, hs)
    np.testing.assert_array_equal(fm.t_ns, fo.t_ns)
    np.testing.assert_array_equal(fm.b, fo.b)
    assert np.all(fm.valid | ~fo.valid)  # the sign logic's coils stay
    added = fm.valid & ~fo.valid
    # the 1.4 m descent has coils below the sign logic's SNR 3 (measured: ~20 % of them)
    assert added.sum() >= 10
    i = np.searchsorted(truth.t_ns, fm.t_ns).clip(0, len(truth.t_ns) - 1)
    B_D = coil_fields(truth.interp_r(fm.t_ns), CFG.beacon)  # (W, n, 3) in D
    R_DB = np.array([quat_to_matrix(q) for q in truth.q_DB[i]])
    B_M = np.einsum("wji,wnj->wni", R_DB, B_D)  # M = B (no misalignment simulated)
    dot = np.einsum("wni,wni->wn", fm.b, B_M)
    assert np.all(dot[added] > 0)  # every added coil carries the model's sign
    # and what it measures is the model's field within its noise (whitened, per component)
    z = (fm.b - B_M)[added] / np.sqrt(np.einsum("wnii->wni", fm.cov))[added]
    assert np.sqrt(np.mean(z**2)) < 1.5


def test_a_faded_signal_does_not_drag_the_estimators():
    """Leave-range fault (dynamic seed 2, the signal at its 3 m level over [8, 12) s): the
    faded windows' coils are weak; a window of weak coils only is skipped, a weak coil of an
    accepted window must agree with the prediction. Without the split the first version
    dragged this dive to 0.27 m (EKF) and 0.13 m (batch, never back)."""
    from emfusion.filter.dive import run_filter
    from emfusion.simulation import faults
    from emfusion.smoother.batch import replay
    from emfusion.smoother.online import OnlineSmoother

    dive, truth = simulate("dynamic", CFG, seed=2, options=SimOptions(camera=False, duration_s=20.0))
    dive, _ = faults.leave_range(dive, truth, 8.0, 4.0, cfg=CFG)
    hs = truth_handshake(truth)
    fm = smoother_measurements(dive, CFG, hs)
    t_fm = (fm.t_ns - truth.t_ns[0]) * 1e-9
    faded = (t_fm > 9.5) & (t_fm < 11.5)
    weak = np.array([split_coils(fm.b[w], fm.cov[w], fm.valid[w])[1] for w in range(len(fm))])
    assert weak[faded].any()  # the front end passes faded coils as weak
    # the hardware held fixed: calibrating, the fading coils pull their moment scales down
    # and the state with them (13 cm at 12 s, back by 14 s; docs/faults.md)
    sm = OnlineSmoother(CFG, hs, SmootherParams(calibrate=False),
                        measurement_grid=(int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns)))))
    online = replay(sm, dive, fm).estimates()
    assert sm.counts["window_weak_only"] > 0
    for est in (online, run_filter(dive, CFG, hs, measurements=fm)):
        e = np.linalg.norm(est.position - truth.interp_r(est.t_ns), axis=1)
        t = (est.t_ns - truth.t_ns[0]) * 1e-9
        assert e.max() < 0.10, e.max()  # measured 4.1 cm online, 5.4 cm EKF
        assert e[t > 14.0].max() < 0.03  # measured 0.9 / 1.0 cm
