"""The error-state layout of :class:`emfusion.filter.ekf.ErrorStateEKF` and its chi-square gate.

Error state (21): dp (m, W), dv (m/s, W), dtheta (rad, right perturbation in B), db_a
(m/s^2, B), db_g (rad/s, B), dp_WD (m, W; its z is the dock heave), dheave_rate (m/s),
dpsi_D (rad), dO (m, depth of W's origin below the surface).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.stats import chi2

P_, V_, TH, BA, BG, DP = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                          slice(12, 15), slice(15, 18))
DZ, DH, DY, DO = 17, 18, 19, 20
DIM = 21
EZ = np.array([0.0, 0.0, 1.0])  # the vertical (z of W and D)


@lru_cache(maxsize=64)
def chi2_gate(prob: float, dof: int) -> float:
    """The chi-square quantile at probability ``prob`` for ``dof`` degrees of freedom."""
    return float(chi2.ppf(prob, dof))
