"""Beacon physics: dipole and finite-loop fields, their Jacobians, the magnetometer model.

References are closed forms, an independent Biot-Savart quadrature and magpylib (SI units
since v5: tesla, metres, A m^2; ``Circle(current, diameter)``), all seeded. magpylib uses
scipy's CODATA mu_0, which differs from our exact 4 pi 1e-7 by -1.3e-10 relative; with that
factor removed the two agree to ~1e-13.
"""

from __future__ import annotations

import dataclasses

import magpylib
import numpy as np
import pytest
from scipy.constants import mu_0 as MU0_CODATA
from scipy.integrate import quad
from scipy.spatial.transform import Rotation

from emfusion.config import MU0, load_config
from emfusion.geometry import rot_x, rot_z
from emfusion.physics.beacon import coil_field_jacobians, coil_fields, finite_coil, loop_fields
from emfusion.physics.dipole import dipole_field, dipole_jacobian
from emfusion.physics.loop import loop_field, loop_jacobian
from emfusion.physics.magnetometer import digitise, excitation, ideal_field_body

A = 0.06  # paper core radius, m
NI = 370 * 1.4  # ampere-turns of coil 3, A


@pytest.fixture(scope="module")
def beacon():
    return load_config().beacon


def random_points(n: int, seed: int, rmin: float = 0.1, rmax: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * rng.uniform(rmin, rmax, size=(n, 1))


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def central_difference(f, r: np.ndarray, h: np.ndarray) -> np.ndarray:
    """J[n, a, b] = (f(r + h e_b) - f(r - h e_b))_a / (2 h) with per-point steps h (N,)."""
    J = np.empty((len(r), 3, 3))
    for b in range(3):
        step = np.zeros_like(r)
        step[:, b] = h
        J[:, :, b] = (f(r + step) - f(r - step)) / (2.0 * h[:, None])
    return J


def rel_err(x: np.ndarray, ref: np.ndarray, axes) -> np.ndarray:
    return np.linalg.norm(x - ref, axis=axes) / np.linalg.norm(ref, axis=axes)


# ------------------------------------------------------------------ closed forms


def test_dipole_on_axis_and_equatorial_closed_form():
    m = 2.5  # A m^2
    for axis in (np.eye(3)[0], np.eye(3)[2], unit([1.0, -2.0, 0.5])):
        perp = unit(np.cross(axis, [0.3, 0.4, 0.5]))
        for d in (0.15, 0.6, 1.4):
            on = dipole_field(np.array([d * axis, -d * axis]), m * axis)
            np.testing.assert_allclose(on, np.tile(MU0 * m / (2 * np.pi * d**3) * axis, (2, 1)),
                                       rtol=1e-13, atol=0)
            eq = dipole_field(np.array([d * perp]), m * axis)[0]
            np.testing.assert_allclose(eq, -MU0 * m / (4 * np.pi * d**3) * axis, rtol=1e-13, atol=1e-25)


def test_loop_on_axis_closed_form():
    for axis in (np.eye(3)[2], np.eye(3)[1], unit([0.2, -0.7, 0.4])):
        z = np.array([0.0, 0.03, 0.15, -0.3, 0.6, 1.4, -3.0])
        B = loop_field(z[:, None] * axis, axis, A, NI)
        expected = MU0 * NI * A**2 / (2.0 * (A**2 + z**2) ** 1.5)
        np.testing.assert_allclose(B, expected[:, None] * axis, rtol=1e-13, atol=1e-22)
        assert not np.isnan(B).any()


def biot_savart_z(rho: float, z: float) -> float:
    """Independent reference: B_z of the loop in the z = 0 plane by quadrature of dl x R / R^3."""

    def integrand(phi):
        # wire at (a cos phi, a sin phi, 0), dl = a (-sin, cos, 0) dphi; field point (rho, 0, z)
        dx, dy, dz = rho - A * np.cos(phi), -A * np.sin(phi), z
        R3 = (dx * dx + dy * dy + dz * dz) ** 1.5
        return A * (-np.sin(phi) * dy - np.cos(phi) * dx) / R3  # (dl x R)_z / dphi

    val, _ = quad(integrand, 0.0, 2.0 * np.pi, epsabs=0.0, epsrel=1e-12, limit=200)
    return MU0 * NI / (4.0 * np.pi) * val


def test_loop_equatorial_against_biot_savart():
    for rho in (0.02, 0.1, 0.15, 0.6, 1.4):
        B = loop_field(np.array([[rho, 0.0, 0.0]]), [0, 0, 1], A, NI)[0]
        assert abs(B[0]) < 1e-20 and abs(B[1]) < 1e-20  # in-plane field has no radial part
        np.testing.assert_allclose(B[2], biot_savart_z(rho, 0.0), rtol=1e-10)


def test_loop_far_field_is_the_dipole():
    # the first correction to the dipole is O((a/r)^2), below 2 (a/r)^2 in every direction
    axis = unit([1.0, 1.0, 1.0])
    r = random_points(200, seed=7, rmin=30.0, rmax=60.0)
    Bl = loop_field(r, axis, A, NI)
    Bd = dipole_field(r, np.pi * A**2 * NI * axis)
    bound = 2.0 * (A / np.linalg.norm(r, axis=1)) ** 2
    assert (rel_err(Bl, Bd, 1) < bound).all()
    Jl = loop_jacobian(r, axis, A, NI)
    Jd = dipole_jacobian(r, np.pi * A**2 * NI * axis)
    assert (rel_err(Jl, Jd, (1, 2)) < 3.0 * bound).all()


def test_loop_centre_and_no_nan_on_axis():
    r = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [1e-300, 0.0, 0.2]])
    B = loop_field(r, [0, 0, 1], A, NI)
    J = loop_jacobian(r, [0, 0, 1], A, NI)
    assert np.isfinite(B).all() and np.isfinite(J).all()
    np.testing.assert_allclose(B[0], [0, 0, MU0 * NI / (2 * A)], rtol=1e-14)
    # symmetry: every first derivative vanishes at the centre of the loop
    assert np.abs(J[0]).max() < 1e-15 * MU0 * NI / A**2


def test_loop_continuous_across_near_axis_branch():
    # the series branch is used for rho < 1e-3 L, L = sqrt(a^2 + z^2); both sides agree to
    # ~1e-12 of the natural scales |B| and |B| / L (near the centre J itself is ~rho/L smaller)
    for z in (0.0, 0.2, 2.5):
        L = np.sqrt(A**2 + z**2)
        r = np.array([[1e-3 * L * (1 - 1e-9), 0, z], [1e-3 * L * (1 + 1e-9), 0, z]])
        B = loop_field(r, [0, 0, 1], A, NI)
        J = loop_jacobian(r, [0, 0, 1], A, NI)
        assert np.linalg.norm(B[0] - B[1]) < 1e-11 * np.linalg.norm(B[0])
        assert np.linalg.norm(J[0] - J[1]) < 1e-10 * np.linalg.norm(B[0]) / L


# ------------------------------------------------------------------ magpylib


def test_dipole_model_matches_magpylib(beacon):
    r = random_points(1000, seed=1)
    B = coil_fields(r, beacon, model="dipole")
    for i, c in enumerate(beacon.coils):
        ref = magpylib.misc.Dipole(moment=c.moment * np.asarray(c.axis)).getB(r)
        assert rel_err(B[:, i], ref, 1).max() < 1e-9
        assert rel_err(B[:, i], ref * (MU0 / MU0_CODATA), 1).max() < 1e-12


def test_loop_model_matches_magpylib(beacon):
    r = random_points(1000, seed=2)
    B = coil_fields(r, beacon, model="loop")
    for i, c in enumerate(beacon.coils):
        rot = Rotation.align_vectors([c.axis], [[0.0, 0.0, 1.0]])[0]  # magpylib loops lie in xy
        ref = magpylib.current.Circle(current=c.turns * c.current_a, diameter=c.core_diameter_m,
                                      orientation=rot).getB(r)
        assert rel_err(B[:, i], ref, 1).max() < 1e-6
        assert rel_err(B[:, i], ref * (MU0 / MU0_CODATA), 1).max() < 1e-11


def test_loop_model_matches_magpylib_tilted_axis():
    axis = unit([0.3, -0.8, 0.52])
    r = random_points(300, seed=3)
    rot = Rotation.align_vectors([axis], [[0.0, 0.0, 1.0]])[0]
    ref = magpylib.current.Circle(current=NI, diameter=2 * A, orientation=rot).getB(r)
    assert rel_err(loop_field(r, axis, A, NI), ref, 1).max() < 1e-6


@pytest.mark.parametrize("length", [0.03, 0.12])
def test_solenoid_model_matches_magpylib(beacon, length):
    """A coil with a winding length: the 4-point Gauss-Legendre solenoid against magpylib's
    sum of 400 loops evenly spread over the length (a uniform winding), from 0.12 m out."""
    import dataclasses

    coils = tuple(dataclasses.replace(c, length_m=length) for c in beacon.coils)
    sol = dataclasses.replace(beacon, coils=coils)
    r = random_points(300, seed=5)
    r = r[np.linalg.norm(r, axis=1) >= 0.12]
    B = coil_fields(r, sol, model="loop")
    n = 400
    offsets = ((np.arange(n) + 0.5) / n - 0.5) * length
    for i, c in enumerate(coils):
        rot = Rotation.align_vectors([c.axis], [[0.0, 0.0, 1.0]])[0]
        axis = np.asarray(c.axis, float)
        ref = sum(magpylib.current.Circle(current=c.turns * c.current_a / n, diameter=c.core_diameter_m,
                                          orientation=rot, position=o * axis).getB(r)
                  for o in offsets) * (MU0 / MU0_CODATA)
        assert rel_err(B[:, i], ref, 1).max() < 2e-4
        # and the flat loop of the same coil is several per cent off there
        flat = coil_fields(r, beacon, model="loop")[:, i]
        assert rel_err(flat, ref, 1).max() > (0.002 if length < 0.05 else 0.05)


@pytest.mark.parametrize("sections", [2, 3, 5, 9])
def test_sectioned_winding_matches_magpylib(beacon, sections):
    """A winding in n sections (coaxial groups of turns at the middles of their shares of
    0.11 m): n <= 6 summed exactly, against magpylib's n loops down to 0.08 m (inside the
    winding's reach, where the uniform solenoid is 2-20 % off); n = 9 as the uniform
    winding of the same second moment, from 0.12 m."""
    import dataclasses

    length = 0.11
    coils = tuple(dataclasses.replace(c, length_m=length, sections=sections)
                  for c in beacon.coils)
    sec = dataclasses.replace(beacon, coils=coils)
    r = random_points(400, seed=8)
    near = 0.08 if sections <= 6 else 0.12
    r = r[np.linalg.norm(r, axis=1) >= near]
    B = coil_fields(r, sec, model="loop")
    offsets = ((np.arange(sections) + 0.5) / sections - 0.5) * length
    for i, c in enumerate(coils):
        rot = Rotation.align_vectors([c.axis], [[0.0, 0.0, 1.0]])[0]
        axis = np.asarray(c.axis, float)
        ref = sum(magpylib.current.Circle(current=c.turns * c.current_a / sections,
                                          diameter=c.core_diameter_m, orientation=rot,
                                          position=o * axis).getB(r)
                  for o in offsets) * (MU0 / MU0_CODATA)
        assert rel_err(B[:, i], ref, 1).max() < (1e-8 if sections <= 6 else 2e-3)
    if sections <= 3:  # the uniform solenoid of the length is far off this close
        uni = dataclasses.replace(beacon, coils=tuple(dataclasses.replace(c, length_m=length)
                                                      for c in beacon.coils))
        off = rel_err(coil_fields(r, uni, model="loop")[:, 0], B[:, 0], 1).max()
        assert off > (0.05 if sections == 2 else 0.02)


@pytest.mark.parametrize("sections", [0, 3])
def test_solenoid_jacobian_matches_central_differences(beacon, sections):
    import dataclasses

    sol = dataclasses.replace(beacon, coils=tuple(
        dataclasses.replace(c, length_m=0.1, sections=sections) for c in beacon.coils))
    r = random_points(200, seed=6)
    r = r[np.linalg.norm(r, axis=1) >= 0.15]
    h = 1e-5 * (np.linalg.norm(r, axis=1) - 0.1)
    Ja = coil_field_jacobians(r, sol, model="loop")
    for i in range(len(sol.coils)):
        Jn = central_difference(lambda x, i=i: coil_fields(x, sol, model="loop")[:, i], r, h)
        assert rel_err(Ja[:, i], Jn, (1, 2)).max() < 1e-6


@pytest.mark.parametrize("length, sections", [(0.0, 0), (0.1, 0), (0.1, 3)])
def test_finite_coil_point_equals_vectorised_model(beacon, length, sections):
    # the one-point evaluator of the factors is the vectorised model called on that point,
    # operation for operation (bit for bit), off the axis, within the near-axis series and
    # on it; the field alone too. (Over many points at once the quadrature's matrix product
    # has another shape, and BLAS may round its last bit otherwise: 1e-15 relative.)
    b = dataclasses.replace(beacon, coils=tuple(
        dataclasses.replace(c, length_m=length, sections=sections) for c in beacon.coils))
    r = random_points(100, seed=11, rmin=0.15)
    axis = unit(b.coils[0].axis)
    r = np.vstack([r, 0.3 * axis, 0.3 * axis + 1e-7 * unit(np.cross(axis, [1.0, 2.0, 3.0]))])
    fs = [finite_coil(c, b.mu_r) for c in b.coils]
    for n in range(len(r)):
        B, J = coil_fields(r[n:n + 1], b, "loop")[0], coil_field_jacobians(r[n:n + 1], b, "loop")[0]
        for i, f in enumerate(fs):
            Bn, Jn = f(r[n].copy(), True)
            assert np.array_equal(Bn, B[i]) and np.array_equal(Jn, J[i])
            Bf, none = f(r[n].copy(), False)
            assert none is None and np.array_equal(Bf, B[i])
        assert np.array_equal(loop_fields(r[n], b), B)
    Ball = coil_fields(r, b, "loop")
    one = np.array([loop_fields(x, b) for x in r])
    assert np.abs(one - Ball).max() <= 1e-14 * np.abs(Ball).max()


# ------------------------------------------------------------------ Jacobians


def distance_to_sources(r: np.ndarray) -> np.ndarray:
    """Lower bound on the distance to any coil wire (all coils centred, radius A)."""
    return np.linalg.norm(r, axis=1) - A


@pytest.mark.parametrize("model", ["dipole", "loop"])
def test_jacobians_match_central_differences(beacon, model):
    # Central differences with h = 1e-5 d (d = distance to the nearest wire) have truncation
    # error ~ (h/d)^2 |B'''| d^2 / 6 ~ 1e-9 |J| and rounding eps |B| / h ~ 1e-10 |J|, so a
    # relative tolerance of 1e-7 leaves two orders of magnitude of margin.
    r = random_points(400, seed=4)
    h = 1e-5 * distance_to_sources(r)
    Ja = coil_field_jacobians(r, beacon, model=model)
    for i in range(len(beacon.coils)):
        Jn = central_difference(lambda x, i=i: coil_fields(x, beacon, model=model)[:, i], r, h)
        assert rel_err(Ja[:, i], Jn, (1, 2)).max() < 1e-7


@pytest.mark.parametrize("rho", [0.0, 1e-12, 1e-9, 1e-6, 1e-4])
def test_loop_jacobian_near_axis(rho):
    axis = unit([0.1, 0.2, 1.0])
    U = np.linalg.svd(axis[None, :])[2][1:]  # two unit vectors perpendicular to the axis
    z = np.array([0.3, -0.05, 1.0, -2.5])
    r = z[:, None] * axis + rho * unit(U[0] + 0.5 * U[1])
    h = np.full(len(r), 1e-6)  # steps cross the axis; the field is smooth there
    Ja = loop_jacobian(r, axis, A, NI)
    Jn = central_difference(lambda x: loop_field(x, axis, A, NI), r, h)
    # here |r| >= 0.05 m, so truncation (h/d)^2 ~ 1e-9 and rounding eps d / h ~ 1e-9
    assert rel_err(Ja, Jn, (1, 2)).max() < 1e-7
    assert np.isfinite(Ja).all()


# ------------------------------------------------------------------ dipole vs loop


def test_dipole_vs_loop_discrepancy_on_axis(beacon):
    # On the axis the ratio is exact: B_loop / B_dip = (1 + a^2/z^2)^(-3/2). The paper quotes
    # ~2.6 % at 0.45 m, ~5 % at 0.3 m, ~20 % at 0.15 m; the physics gives 2.61 %, 5.71 %,
    # 19.96 % ((dip - loop) / dip; 2.68 %, 6.06 %, 24.9 % relative to the loop).
    coil = beacon.coils[2]
    n = np.asarray(coil.axis)
    bands = {0.45: (2.55, 2.65), 0.30: (5.6, 5.8), 0.15: (19.9, 20.0)}
    for d, (lo, hi) in bands.items():
        bd = coil_fields(np.array([d * n]), beacon, model="dipole")[0, 2] @ n
        bl = coil_fields(np.array([d * n]), beacon, model="loop")[0, 2] @ n
        pct = 100.0 * (bd - bl) / bd
        assert lo < pct < hi
        assert abs(pct / 100.0 - (1.0 - (1.0 + (coil.radius_m / d) ** 2) ** -1.5)) < 1e-12


def test_dipole_vs_loop_equatorial_sign(beacon):
    # In the coil plane the loop field is STRONGER than the dipole (-2.0 % at 0.45 m).
    coil = beacon.coils[0]
    r = np.array([[0.0, 0.45, 0.0]])
    bd = coil_fields(r, beacon, model="dipole")[0, 0, 0]
    bl = coil_fields(r, beacon, model="loop")[0, 0, 0]
    assert bd < 0 and bl < bd
    assert 1.9 < 100 * (bl - bd) / bd < 2.1
    assert coil.radius_m == 0.06


# ------------------------------------------------------------------ magnetometer


def test_excitation():
    t = np.array([0.0, 0.01, 0.5])
    w = 2 * np.pi * np.array([16.0, 20.0, 25.0])
    ph = np.array([0.0, 0.3, -1.0])
    e = excitation(t, w, ph)
    assert e.shape == (3, 3)
    np.testing.assert_allclose(e[1, 1], np.sin(2 * np.pi * 20.0 * 0.01 + 0.3), rtol=1e-15)


def test_ideal_field_identity_zero_excitation_is_earth():
    n = 5
    peaks = np.random.default_rng(0).normal(size=(n, 3, 3)) * 1e-5
    earth = np.array([2e-5, 1.3e-5, -3.5e-5])
    b = ideal_field_body(peaks, np.zeros((n, 3)), np.eye(3), np.eye(3), np.eye(3), earth)
    np.testing.assert_array_equal(b, np.tile(earth, (n, 1)))


def test_ideal_field_rotated_by_hand():
    # coil field (1, 0, 0) in D at excitation 0.5 -> (0.5, 0, 0); R_WD = Rz(90) -> W (0, 0.5, 0);
    # plus earth (1, 2, 3) -> (1, 2.5, 3); R_WB = Rx(90): R_WB^T v = (v_x, v_z, -v_y) -> (1, 3, -2.5);
    # R_BM = Rz(90): R_BM^T v = (v_y, -v_x, v_z) -> (3, -1, -2.5).
    peaks = np.array([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    exc = np.array([[0.5, 0.7]])
    b = ideal_field_body(peaks, exc, rot_z(np.pi / 2), rot_x(np.pi / 2), rot_z(np.pi / 2),
                         np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(b, [[3.0, -1.0, -2.5]], atol=1e-15)


def test_ideal_field_batch_rotations_match_per_sample():
    rng = np.random.default_rng(5)
    n = 6
    peaks, exc = rng.normal(size=(n, 3, 3)), rng.normal(size=(n, 3))
    R_WD, R_WB = Rotation.random(n, random_state=1).as_matrix(), Rotation.random(n, random_state=2).as_matrix()
    R_BM = Rotation.from_euler("xyz", [0.01, -0.02, 0.03]).as_matrix()
    earth = np.array([0.2, 0.13, -0.35])
    b = ideal_field_body(peaks, exc, R_WD, R_WB, R_BM, earth)
    for k in range(n):
        ref = R_BM.T @ R_WB[k].T @ (R_WD[k] @ (peaks[k].T @ exc[k]) + earth)
        np.testing.assert_allclose(b[k], ref, rtol=1e-13, atol=1e-15)


def test_digitise_quantises_and_flags_saturation():
    res, full = 0.5, 2.5
    b = np.array([0.26, -0.74, 3.0, -2.5, 2.49, -7.0, 0.1])
    v, sat = digitise(b, res, full)
    np.testing.assert_allclose(v, [0.5, -0.5, 2.5, -2.5, 2.5, -2.5, 0.0])
    np.testing.assert_array_equal(sat, [False, False, True, True, False, True, False])
    # on a realistic scale: multiples of 1.5 mG, error <= half a step where not saturated
    cfg = dataclasses.asdict(load_config().magnetometer)
    res, full = cfg["resolution_tesla"], cfg["range_tesla"]
    x = np.random.default_rng(6).uniform(-3e-4, 3e-4, size=(1000, 3))
    v, sat = digitise(x, res, full)
    assert np.all(np.abs(v) <= full)
    np.testing.assert_array_equal(sat, np.abs(x) >= full)
    ok = ~sat
    assert np.all(np.abs(v[ok] - x[ok]) <= res / 2 * (1 + 1e-9))
    np.testing.assert_allclose(v[ok] / res, np.round(v[ok] / res), atol=1e-9)
