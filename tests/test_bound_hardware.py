"""Error-state bound with the beacon hardware unknown within its priors (coil moment scales,
magnetometer misalignment; emfusion.calibration.errorstate): the limit of vanishing priors,
the ordering against the known-hardware bound, the measurement Jacobian against central
differences of an independent prediction and of the estimator's calibration factor."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from emfusion.calibration import bound_report as br
from emfusion.calibration import errorstate as es
from emfusion.calibration.factors import make_calibration_factor
from emfusion.config import load_config
from emfusion.geometry import so3_exp
from emfusion.physics.beacon import coil_fields
from emfusion.smoother.calibration import scaled_beacon

CFG = load_config()
CAM = np.diag([4e-7, 6e-7, 8e-7, 3e-7, 3e-7, 3e-7])  # (0.6-0.9 mm, 0.03 deg)^2
BINS = ((0.0, 0.3), (0.3, 0.6), (0.6, 1.0), (1.0, 1.5))


def approach(T: float = 14.0, dt: float = 0.05) -> es.TruthPath:
    """3 s hold at (1.2, 0.4, -0.3) m, then 0.1 m/s towards the beacon, yawing and rolling."""
    t = np.arange(0.0, T + 1e-9, dt)
    r0 = np.array([1.2, 0.4, -0.3])
    u = np.clip(t - 3.0, 0.0, None) * 0.1 / np.linalg.norm(r0)
    p = r0 * (1.0 - np.clip(u, 0.0, 0.85))[:, None]
    R = np.array([so3_exp([0.1 * np.sin(0.7 * x), 0.05, 2.5 + 0.05 * x]) for x in t])
    return es.TruthPath(t, p, R, np.tile([0.0, 0.0, es.G], (len(t), 1)))


def sensors(cfg=CFG, cam_times=None, **kw) -> es.Sensors:
    """The config's sensors, the estimators' dock model, sightings at 0, 0.3, 0.6, 0.9 s."""
    ct = np.arange(0.0, 1.0, 0.3) if cam_times is None else cam_times
    s = es.Sensors.from_config(cfg, CAM, ct)
    return dataclasses.replace(s, **{**es.dock_model(cfg.dock), **kw})


def bounds(path, s, cfg=CFG, mask=None):
    return br.range_bin_bounds(path, es.run(path, s, cfg), s, BINS, mask)


def test_hardware_states_layout_and_priors():
    s = sensors(**es.hardware_priors(CFG))
    sc, mis = es.hardware_states(s)
    n0 = es.state_size(sensors())
    assert [i for i, *_ in sc + mis] == list(range(n0, n0 + 6))
    P0 = es.initial_cov(s)
    np.testing.assert_allclose(np.sqrt(np.diag(P0)[n0:n0 + 3]),
                               [c.moment_sigma for c in CFG.beacon.coils])
    np.testing.assert_allclose(np.sqrt(np.diag(P0)[n0 + 3:]),
                               np.radians(CFG.magnetometer.misalignment_sigma_deg))
    # a coil or axis of sigma 0 gets no state; the states are constants (no dynamics, no noise)
    s2 = sensors(scale_sigma=(0.1, 0.0, 0.05), misalignment_sigma=(0.0, 0.01, 0.0))
    sc2, mis2 = es.hardware_states(s2)
    assert [c for _, c, _ in sc2] == [0, 2] and [a for _, a, _ in mis2] == [1]
    F, Qc = es.continuous(np.eye(3), np.array([0.0, 0.0, es.G]), s2)
    assert not F[n0:].any() and not F[:, n0:].any() and not Qc[n0:].any()


def test_vanishing_priors_give_the_known_hardware_bound():
    path = approach()
    known = bounds(path, sensors())
    assert bounds(path, sensors(scale_sigma=(0.0,) * 3, misalignment_sigma=(0.0,) * 3)) == known
    tiny = bounds(path, sensors(scale_sigma=(1e-7,) * 3, misalignment_sigma=(1e-7,) * 3))
    for b in BINS:
        np.testing.assert_allclose(tiny[b], known[b], rtol=1e-9)


def test_within_priors_bound_is_never_below_the_known_one():
    path = approach()
    known = bounds(path, sensors())
    prior = bounds(path, sensors(**es.hardware_priors(CFG)))
    for b in BINS:
        assert prior[b][0] >= known[b][0] * (1 - 1e-12)
        assert prior[b][1] >= known[b][1] * (1 - 1e-12)
        assert prior[b][1] <= prior[b][0] * (1 + 1e-12)  # smoothing never knows less


@pytest.mark.parametrize("model", ["dipole", "loop"])
def test_hardware_jacobian_matches_differences(model):
    """Columns d b_M / d s_i and d b_M / d w (R_BM = Exp(w), b_M = R_BM^T b_B) against central
    differences of the field prediction and of the estimator's calibration factor (its Q
    perturbed on the right, Q Exp(w), as GTSAM's Rot3 retract)."""
    cfg = CFG.replace(beacon=dataclasses.replace(CFG.beacon, model=model))
    r, R = np.array([0.7, -0.4, 0.25]), so3_exp([0.3, -0.2, 1.9])
    s = sensors(cfg, scale_sigma=(0.1, 0.1, 0.1), misalignment_sigma=(0.05, 0.05, 0.05))
    b = es.field_jacobian(r, R, cfg)[0]
    H = es.hardware_jacobian(b, s)
    assert H.shape == (9, 6)

    def predict(x):  # x = (s_1, s_2, s_3, w)
        B = coil_fields(r[None], scaled_beacon(cfg, 1.0 + x[:3]))[0]
        return (B @ R @ so3_exp(x[3:])).reshape(-1)  # rows: (Exp(w)^T R^T B_i)^T

    keys = [gtsam.symbol("x", 0), gtsam.symbol("d", 0), gtsam.symbol("s", 0), gtsam.symbol("q", 0)]

    def factor_predict(x):
        out = []
        for i in range(3):
            f = make_calibration_factor(*keys, i, np.zeros(3), 1e-16 * np.eye(3), cfg.beacon,
                                        model=model, robust=None)
            v = gtsam.Values()
            v.insert(keys[0], gtsam.Pose3(gtsam.Rot3(R), r))
            v.insert(keys[1], gtsam.Pose3())
            v.insert(keys[2], np.array([1.0 + x[i]]))
            v.insert(keys[3], gtsam.Rot3().retract(x[3:]))
            out.append(f.unwhitenedError(v))
        return np.concatenate(out)

    h = 1e-6
    np.testing.assert_allclose(predict(np.zeros(6)), b, rtol=1e-12, atol=0)
    np.testing.assert_allclose(factor_predict(np.zeros(6)), b, rtol=1e-9, atol=0)
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        for fn in (predict, factor_predict):
            d = (fn(e) - fn(-e)) / (2 * h)
            np.testing.assert_allclose(H[:, j], d, rtol=0, atol=1e-7 * np.abs(H).max())
    # the field rows of the measurement carry these columns where the hardware states sit
    path = es.TruthPath(np.zeros(1), r[None], R[None], np.array([[0.0, 0.0, es.G]]))
    (Hm, _), = es.measurements(path, s, cfg, 0, {"field"})
    np.testing.assert_array_equal(Hm[:, -6:], H)


def test_bench_dive_within_priors_causal_bound():
    """A bench dive (independent simulator, seed 3, nominal config) with camera sightings
    through its hold: the within-priors causal bound exceeds the known-hardware one in every
    bin, the bound grows with the prior (the filter's covariance is monotone in P0), and
    the hardware is learnt (static states: their causal std never grows)."""
    from emfusion.simulation.independent import draw_scenario, simulate_bench
    from emfusion.simulation.truth import PHASES

    sc = draw_scenario(3, "plain")
    _dive, truth, cfg = simulate_bench(sc, camera=False)
    path = es.path_from_truth(truth, 0.05)
    ph = np.asarray(truth.phase)[np.clip(np.searchsorted(truth.t_s, path.t - 1e-9), 0,
                                         len(truth.t_s) - 1)]
    mask = ph != PHASES.index("handshake")
    s = sensors(cfg, cam_times=np.arange(0.0, sc.hold_s, 0.3))
    hw = es.hardware_priors(cfg)
    known = bounds(path, s, cfg, mask)
    causal = {}
    for k in (0.5, 1.0, 2.0):
        sk = dataclasses.replace(s, **{f: tuple(k * x for x in v) for f, v in hw.items()})
        res = es.run(path, sk, cfg, smooth=k == 1.0)
        causal[k] = br.range_bin_bounds(path, res, sk, BINS, mask)
        if k == 1.0:
            sc_, mis = es.hardware_states(sk)
            idx = [i for i, *_ in sc_ + mis]
            sd = np.sqrt(np.diagonal(res["Pf"][:, idx][:, :, idx], axis1=1, axis2=2))
            assert np.all(np.diff(sd, axis=0) <= 1e-12 * sd[:-1])
            assert np.all(sd[-1] < 0.5 * sd[0])
    print({b: (known[b], causal[1.0][b]) for b in BINS})
    for b in BINS:
        assert known[b][0] < causal[0.5][b][0] <= causal[1.0][b][0] <= causal[2.0][b][0]
        assert known[b][1] <= causal[1.0][b][1]
    lo = (1.0, 1.5)
    assert causal[1.0][lo][0] > known[lo][0] * (1 + 1e-3)  # the hardware's share is not round-off
