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

import numpy as np

from emfusion.config import Beacon
from emfusion.physics.dipole import dipole_field, dipole_jacobian
from emfusion.physics.loop import loop_field, loop_jacobian

MODELS = ("dipole", "loop")
_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)


def winding(c) -> tuple[np.ndarray, np.ndarray] | None:
    """The loops standing for coil c's winding: (axial offsets z (K,) [m], weights (K,),
    summing to 1), or None for one flat loop (``length_m`` 0, or a single section)."""
    L, n = float(c.length_m), int(getattr(c, "sections", 0))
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
