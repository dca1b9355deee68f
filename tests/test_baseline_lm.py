"""The paper's LM solve (baseline): exact recovery, covariance honesty, range penalty, gating."""

import numpy as np
import pytest

from emfusion.baseline.lm import DipoleLM
from emfusion.baseline.positioning import BaselineOptions, run_baseline
from emfusion.config import load_config
from emfusion.geometry import rot_z
from emfusion.physics.beacon import coil_fields


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def fields_H(cfg, r, psi):
    """Signed coil fields in the handshake frame for a dock yawed by psi: Rz(psi) B_i(r)."""
    return coil_fields(np.atleast_2d(r), cfg.beacon, "dipole")[0] @ rot_z(psi).T


@pytest.mark.parametrize("r", [(0.5, 0.3, 0.35), (-0.4, 0.6, -0.5), (1.3, -0.2, 0.05)])
def test_noise_free_recovery(cfg, r):
    r = np.asarray(r)
    lm = DipoleLM(cfg.beacon.moments)
    b = fields_H(cfg, r, 0.2)
    res = lm.solve(b, np.r_[r * 1.1 + 0.02, 0.0], 1e-8)
    assert res.converged
    np.testing.assert_allclose(res.x, np.r_[r, 0.2], atol=1e-7)


def test_monte_carlo_error_matches_gauss_newton_covariance(cfg):
    rng = np.random.default_rng(7)
    r, psi, sig = np.array([0.5, 0.3, 0.35]), 0.1, 2e-8
    lm = DipoleLM(cfg.beacon.moments)
    b = fields_H(cfg, r, psi)
    C = lm.covariance(np.r_[r, psi], b, sig)
    errs = np.array([lm.solve(b + rng.normal(0, sig, b.shape), np.r_[r, psi], sig).x - np.r_[r, psi]
                     for _ in range(400)])
    # Normalised estimation error squared: mean of chi^2_4 is 4; 400 draws give std 0.14.
    nees = np.einsum("ni,ij,nj->n", errs, np.linalg.inv(C), errs)
    assert abs(nees.mean() - 4.0) < 0.6


def test_range_penalty_keeps_solution_inside(cfg):
    lm = DipoleLM(cfg.beacon.moments, max_range_m=2.5)
    b = fields_H(cfg, np.array([3.0, 0.0, 0.0]), 0.0)  # a field only explainable outside
    res = lm.solve(b, np.array([2.0, 0.1, 0.1, 0.0]), 2e-8)
    assert np.linalg.norm(res.x[:3]) < 2.5 + 1e-3


def test_gate_rejects_jump_and_cannot_lock_out(cfg):
    r0 = np.array([0.5, 0.3, 0.35])
    t = (np.arange(600) * 5e6).astype(np.int64)  # 200 Hz
    b = np.repeat(fields_H(cfg, r0, 0.0)[None], len(t), axis=0)
    b[100] = fields_H(cfg, r0 + [0.3, 0, 0], 0.0)  # single outlier 0.3 m away
    b[200:] = fields_H(cfg, r0 + [0.2, 0, 0], 0.0)  # a real (fast) move of 0.2 m
    sigma = np.full_like(b, 2e-8)
    res = run_baseline(cfg, t, b, sigma, r0, BaselineOptions(window=1))
    assert not res.accepted[100] and res.accepted[99] and res.accepted[101]
    # after the step, rejections last only until v_max dt + margin exceeds 0.2 m (~1.2 s)
    assert res.accepted[-1]
    np.testing.assert_allclose(res.r[-1], r0 + [0.2, 0, 0], atol=1e-6)
    # expected rejections: until v_max dt + 4 sigma_d (sigma_d at the new point) covers 0.2 m
    C = DipoleLM(cfg.beacon.moments).covariance(np.r_[r0 + [0.2, 0, 0], 0.0], b[-1], 2e-8)
    margin = 4.0 * np.sqrt(2.0 * np.trace(C[:3, :3]))
    expected = int(np.ceil((0.2 - margin) / (0.15 * 0.005))) - 1
    assert abs((res.n_rejected - 1) - expected) <= 1


def test_moving_average_and_activation(cfg):
    r0 = np.array([0.5, 0.3, 0.35])
    t = (np.arange(100) * 5e6).astype(np.int64)
    b = np.repeat(fields_H(cfg, r0, 0.0)[None], len(t), axis=0)
    b[:10] = 0.0  # silent beacon: inactive
    rng = np.random.default_rng(3)
    b[10:] += rng.normal(0, 2e-8, b[10:].shape)
    res = run_baseline(cfg, t, b, np.full_like(b, 2e-8), r0, BaselineOptions(window=50))
    assert res.n_inactive == 10 and len(res.t_ns) == 90
    np.testing.assert_allclose(res.r[-1], res.r_raw[res.accepted][-50:].mean(axis=0), atol=1e-12)


def test_tracked_signs_keep_the_lm_off_the_mirror(cfg):
    """The dynamic line crosses the plane x_D = 0, where four components change sign: the
    paper's per-component sign logic confirms the flips late and its LM follows the mirror
    solution for seconds; the same lock-in and LM signed by the carrier-phase tracker
    (``baseline_tracked``) stays on the right solution through the crossing."""
    from emfusion.baseline.dive import run_baseline_dive, run_tracked_baseline
    from emfusion.campaign import truth_handshake
    from emfusion.evaluation import error_stats, position_errors
    from emfusion.simulation.simulate import SimOptions, simulate

    dive, truth = simulate("dynamic", cfg, seed=4, options=SimOptions(camera=False))
    hs = truth_handshake(truth, seed=4)
    _, lagcomp, _ = run_baseline_dive(dive, cfg, hs)
    tracked, res = run_tracked_baseline(dive, cfg, hs)
    assert tracked.label == "baseline_tracked" and len(tracked.t_ns) == len(res.t_ns) > 1000
    paper = error_stats(position_errors(lagcomp, truth))
    ours = error_stats(position_errors(tracked, truth))
    assert paper.max_m > 0.15  # the mirror excursion (measured 0.29 m)
    assert ours.max_m < 0.06 and ours.rmse_m < 0.03  # measured 3.7 cm / 2.0 cm
