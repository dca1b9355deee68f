"""Variable keys of the smoother's factor graph (``gtsam.symbol_shorthand``).

Per keyframe k: X(k) = T_WB (Pose3), V(k) world velocity of B (Vector3, m/s), B(k) IMU
bias (ConstantBias), D(k) = T_WD (Pose3), H(k) dock heave state (Vector, m and m/s). Global:
O_KEY depth of W's origin below the surface (Vector1, m), M_KEY the dock's mean depth in W
(Vector1, m). The calibration variables are in :mod:`emfusion.smoother.calibration`.
"""

from __future__ import annotations

from gtsam.symbol_shorthand import B, D, H, M, O, V, X

__all__ = ["M_KEY", "O_KEY", "B", "D", "H", "V", "X", "keyframe_keys"]

O_KEY = O(0)
M_KEY = M(0)  # the dock's mean depth in W (heave oscillator about it)


def keyframe_keys(k: int) -> tuple[int, ...]:
    """The keys of keyframe k: X, V, B, D, H."""
    return X(k), V(k), B(k), D(k), H(k)
