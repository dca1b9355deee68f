"""Magnetic dipole field (paper Eq. 1) and its analytic Jacobian, vectorised over points.

B(r) = mu/(4 pi) [3 (m . r) r - m r^2] / r^5, with r (N, 3) in metres, m (3,) in A m^2,
mu = mu0 mu_r; B in tesla. The Jacobian is dB/dr in T/m.
"""

from __future__ import annotations

import numpy as np

from emfusion.config import MU0


def dipole_field(r: np.ndarray, m: np.ndarray, mu_r: float = 1.0) -> np.ndarray:
    """Field (N, 3) at points r (N, 3) [m] of a dipole m (3,) [A m^2] at the origin."""
    r = np.atleast_2d(np.asarray(r, dtype=float))
    m = np.asarray(m, dtype=float)
    r2 = np.einsum("ij,ij->i", r, r)
    inv_r5 = r2 ** -2.5
    mr = r @ m
    k = MU0 * mu_r / (4.0 * np.pi)
    return k * (3.0 * mr[:, None] * r - r2[:, None] * m[None, :]) * inv_r5[:, None]


def dipole_jacobian(r: np.ndarray, m: np.ndarray, mu_r: float = 1.0) -> np.ndarray:
    """dB/dr (N, 3, 3) [T/m]: J[n, a, b] = d B_a / d r_b at point n.

    dB/dr = k [3 (r m^T + (m.r) I + m r^T) / r^5 - 15 (m.r) r r^T / r^7].
    """
    r = np.atleast_2d(np.asarray(r, dtype=float))
    m = np.asarray(m, dtype=float)
    r2 = np.einsum("ij,ij->i", r, r)
    inv_r5 = r2 ** -2.5
    mr = r @ m
    k = MU0 * mu_r / (4.0 * np.pi)
    rm = r[:, :, None] * m[None, None, :]  # r m^T
    mrT = m[None, :, None] * r[:, None, :]  # m r^T
    rrT = r[:, :, None] * r[:, None, :]
    J = 3.0 * (rm + mrT + mr[:, None, None] * np.eye(3)[None]) - 15.0 * (mr / r2)[:, None, None] * rrT
    return k * J * inv_r5[:, None, None]
