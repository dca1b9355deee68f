"""Field of the three-coil beacon in the dock frame D, for the configured field model.

``coil_fields(r, beacon)`` returns the peak field vector of every coil, B_i(r) (N, n, 3)
[T], at magnetometer positions r (N, 3) [m] in D; the instantaneous field of coil i is
B_i(r) sin(w_i t + phi_i). ``coil_field_jacobians`` returns dB_i/dr (N, n, 3, 3) [T/m].
Model "dipole" is the paper's Eq. 1; "loop" is the exact field of a circular current loop
of the core's diameter carrying N I (see :mod:`emfusion.physics.loop`), or, for a coil with
a winding length L > 0 (``Coil.length_m``), of its winding (:func:`winding`): a uniform
solenoid, the loop field averaged over the length by 6-point Gauss-Legendre quadrature
(within 0.02 % of a uniform winding from 0.12 m for L <= 0.12 m and the paper's 0.12 m
cores; tests/test_physics.py), or ``Coil.sections`` = n coaxial loops at the middles of
their shares of L (n <= 6 exactly; more as the uniform winding of the same second moment
along the axis, length L sqrt(1 - 1/n^2)).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from emfusion.config import MU0, Beacon, Coil
from emfusion.physics.dipole import dipole_field, dipole_jacobian
from emfusion.physics.loop import _basis, loop_field, loop_field_jacobian, loop_jacobian

MODELS = ("dipole", "loop")
_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)


def winding(c) -> tuple[np.ndarray, np.ndarray] | None:
    """The loops standing for coil c's winding: (axial offsets z (K,) [m], weights (K,),
    summing to 1), or None for one flat loop (``length_m`` 0, or a single section)."""
    L, n = float(c.length_m), int(c.sections)
    if L <= 0 or n == 1:
        return None
    if 1 < n <= len(_GL_X):  # the sections themselves
        return (np.arange(n) + 0.5) / n * L - 0.5 * L, np.full(n, 1.0 / n)
    if n > len(_GL_X):  # many sections: the uniform winding of the same second moment
        L *= np.sqrt(1.0 - 1.0 / n**2)
    return 0.5 * L * _GL_X, 0.5 * _GL_W


def _finite(fn, r: np.ndarray, c, mu_r: float) -> np.ndarray:
    """``fn`` (loop_field or loop_jacobian) of coil c: one loop, or the weighted sum over the
    loops of its winding (one vectorised call over all of them)."""
    axis = np.asarray(c.axis, dtype=float)
    current = c.moment / (np.pi * c.radius_m**2)
    wd = winding(c)
    if wd is None:
        return fn(r, axis, c.radius_m, current, mu_r)
    z, w = wd  # (K,) axial offsets [m], weights
    rr = (r[:, None, :] - z[None, :, None] * axis).reshape(-1, 3)
    f = fn(rr, axis, c.radius_m, current, mu_r)
    return np.tensordot(w, f.reshape(len(r), len(z), *f.shape[1:]), axes=(0, 1))


def finite_coil(c: Coil, mu_r: float):
    """Model "loop" of one coil at one point: a function r (3,) [m, D], jac -> (B (3,) [T],
    dB/dr (3, 3) [T/m] or None), the values of :func:`coil_fields` and
    :func:`coil_field_jacobians` (the same operations) from one evaluation of the elliptic
    integrals, the coil's constants precomputed. Cached per (coil, mu_r)."""
    try:
        return _finite_coil(c, float(mu_r))
    except TypeError:  # an unhashable coil
        return _finite_coil.__wrapped__(c, float(mu_r))


@lru_cache(maxsize=64)
def _finite_coil(c: Coil, mu_r: float):
    axis = np.asarray(c.axis, dtype=float)
    U = _basis(axis)
    cc = MU0 * mu_r * (c.moment / (np.pi * c.radius_m**2))
    a = float(c.radius_m)
    wd = winding(c)
    if wd is None:
        def one(r: np.ndarray, jac: bool):
            B, J = loop_field_jacobian(r.reshape(1, 3), U, a, cc, jac)
            return B[0], (J[0] if J is not None else None)

        return one
    za = wd[0][:, None] * axis  # (K, 3) centres of the winding's loops [m]
    k = len(wd[0])
    w = wd[1].reshape(1, k)

    def solenoid(r: np.ndarray, jac: bool):
        # = _finite's (r[:, None, :] - z[None, :, None] * axis).reshape(-1, 3) and tensordot
        B, J = loop_field_jacobian(r.reshape(1, 3) - za, U, a, cc, jac)
        return (np.dot(w, B)[0], np.dot(w, J.reshape(k, 9)).reshape(3, 3) if jac else None)

    return solenoid


def loop_fields(r: np.ndarray, beacon: Beacon) -> np.ndarray:
    """Model "loop": the peak field of each coil (n_coils, 3) [T] at one point r (3,) [m, D]
    (= ``coil_fields(r[None], beacon, "loop")[0]``, by :func:`finite_coil`)."""
    return np.array([finite_coil(c, beacon.mu_r)(r, False)[0] for c in beacon.coils])


def _check_model(model: str) -> None:
    if model not in MODELS:
        raise ValueError(f"unknown field model {model!r}; use one of {MODELS}")


def coil_fields(r: np.ndarray, beacon: Beacon, model: str | None = None) -> np.ndarray:
    """Peak field of each coil (N, n_coils, 3) [T] at points r (N, 3) [m] in the dock frame."""
    model = model or beacon.model
    _check_model(model)
    r = np.atleast_2d(np.asarray(r, dtype=float))
    out = np.empty((len(r), len(beacon.coils), 3))
    for i, c in enumerate(beacon.coils):
        axis = np.asarray(c.axis)
        if model == "dipole":
            out[:, i] = dipole_field(r, c.moment * axis, beacon.mu_r)
        else:
            out[:, i] = _finite(loop_field, r, c, beacon.mu_r)
    return out


def coil_field_jacobians(r: np.ndarray, beacon: Beacon, model: str | None = None) -> np.ndarray:
    """dB_i/dr (N, n_coils, 3, 3) [T/m] at points r (N, 3) [m] in the dock frame."""
    model = model or beacon.model
    _check_model(model)
    r = np.atleast_2d(np.asarray(r, dtype=float))
    out = np.empty((len(r), len(beacon.coils), 3, 3))
    for i, c in enumerate(beacon.coils):
        axis = np.asarray(c.axis)
        if model == "dipole":
            out[:, i] = dipole_jacobian(r, c.moment * axis, beacon.mu_r)
        else:
            out[:, i] = _finite(loop_jacobian, r, c, beacon.mu_r)
    return out
