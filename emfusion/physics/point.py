"""Single-point fast path of the dipole model (paper Eq. 1) for factor callbacks.

Same formula as :mod:`emfusion.physics.dipole` (tested against it to ~1e-15 relative),
evaluated with Python scalars at one point so that a GTSAM callback does not pay NumPy's
per-call overhead several times: B(r) = k [3 (m.r) r - r^2 m] / r^5 and
dB/dr = k [3 (r m^T + m r^T + (m.r) I) - 15 (m.r) r r^T / r^2] / r^5, k = mu0 mu_r / 4 pi.
"""

from __future__ import annotations

import math

import numpy as np

from emfusion.config import MU0


def dipole_point(r: np.ndarray, m: np.ndarray, mu_r: float = 1.0, jacobian: bool = True):
    """Field B (3,) [T] and, if asked, dB/dr (3, 3) [T/m] (else None) at one point r (3,) [m].

    r and m may be (3,) arrays or 3-sequences of floats (tuples are fastest for m).
    """
    x, y, z = r.tolist() if isinstance(r, np.ndarray) else map(float, r)
    mx, my, mz = m.tolist() if isinstance(m, np.ndarray) else map(float, m)
    r2 = x * x + y * y + z * z
    c = MU0 * mu_r / (4.0 * math.pi) / (r2 * r2 * math.sqrt(r2))  # k / r^5
    mr = mx * x + my * y + mz * z
    t = 3.0 * mr
    B = np.array([c * (t * x - r2 * mx), c * (t * y - r2 * my), c * (t * z - r2 * mz)])
    if not jacobian:
        return B, None
    q = 15.0 * mr / r2
    qx, qy, qz = q * x, q * y, q * z
    xy = c * (3.0 * (x * my + mx * y) - qx * y)
    xz = c * (3.0 * (x * mz + mx * z) - qx * z)
    yz = c * (3.0 * (y * mz + my * z) - qy * z)
    J = np.array([
        [c * (6.0 * x * mx + t - qx * x), xy, xz],
        [xy, c * (6.0 * y * my + t - qy * y), yz],
        [xz, yz, c * (6.0 * z * mz + t - qz * z)],
    ])
    return B, J
