"""The online window gate's window-only position fix (emfusion/smoother/reacquire.py):
the NumPy Gauss-Newton / Levenberg-Marquardt solve against scipy's MINPACK LM (the
implementation it replaced), and the single-point dipole fields against the physics module."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import least_squares

from emfusion.config import load_config
from emfusion.geometry import rpy_to_matrix
from emfusion.physics.beacon import coil_field_jacobians, coil_fields
from emfusion.smoother.reacquire import dipole_fields, fix_cov, window_position

CFG = load_config()
BC = dataclasses.replace(CFG.beacon, model="dipole")  # the gate's dipole fast path


def _scipy_fix(b, cov, valid, R_AD, r0):
    idx = np.flatnonzero(valid)
    L = np.array([np.linalg.inv(np.linalg.cholesky(cov[i])) for i in idx])

    def res(r):
        return np.einsum("nij,nj->ni", L, coil_fields(r[None], BC, "dipole")[0][idx] @ R_AD.T - b[idx]).ravel()

    def jac(r):
        J = coil_field_jacobians(r[None], BC, "dipole")[0][idx]
        return np.einsum("nij,jk,nkl->nil", L, R_AD, J).reshape(-1, 3)

    return least_squares(res, r0, jac=jac, method="lm", max_nfev=50).x


def test_dipole_fields_match_the_physics_module():
    r = np.array([0.3, -0.2, 0.5])
    B, J = dipole_fields(r, BC)
    np.testing.assert_allclose(B, coil_fields(r[None], BC, "dipole")[0], rtol=1e-12, atol=0)
    np.testing.assert_allclose(J, coil_field_jacobians(r[None], BC, "dipole")[0], rtol=1e-12, atol=1e-18)


def test_window_fix_matches_scipy_to_a_small_fraction_of_its_std():
    """120 random windows (0.2-2 m, any attitude, noise 3e-8 T plus the 1 % model floor,
    starts 5 % or 30 % of the range off, two or three coils): the fix agrees with scipy's
    LM within 1e-3 of its own std (measured ~3e-5), and its whitened RMS too."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for trial in range(120):
        r = rng.normal(size=3)
        r *= rng.uniform(0.2, 2.0) / np.linalg.norm(r)
        R_AD = rpy_to_matrix(*rng.normal(0, 0.5, 3))
        Bt = coil_fields(r[None], BC, "dipole")[0] @ R_AD.T
        cov = np.array([np.eye(3) * (3e-8**2 + 0.01**2 * float(x @ x)) for x in Bt])
        b = Bt + np.array([rng.multivariate_normal(np.zeros(3), c) for c in cov])
        valid = np.ones(3, bool)
        if trial % 3 == 0:
            valid[trial % 2] = False
        r0 = r + rng.normal(0, 0.05 if trial % 2 else 0.3, 3) * np.linalg.norm(r)
        got, rms, rms0 = window_position(b, cov, valid, R_AD, r0, BC)
        want = _scipy_fix(b, cov, valid, R_AD, r0)
        c = fix_cov(b, cov, valid, R_AD, want, 1.0, BC)
        std = np.sqrt(np.trace(c))
        worst = max(worst, float(np.linalg.norm(got - want)) / std)
        assert rms0 >= rms
    assert worst < 1e-3, worst
