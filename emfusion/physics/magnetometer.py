"""Magnetometer measurement model (paper Eq. "mag_field", written with named rotations).

B_M(t) = R_BM^T R_WB^T [ R_WD sum_i B_i(r) sin(w_i t + phi_i) + B_E,W ] + noise,
then quantised to the resolution and clipped to the range. r = R_WD^T (p_WB - p_WD) is
the magnetometer's position in the dock frame (the magnetometer sits at B's origin).
"""

from __future__ import annotations

import numpy as np


def excitation(t: np.ndarray, omegas: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """sin(w_i t + phi_i), shape (N, n_coils); t [s], omegas [rad/s], phases [rad]."""
    return np.sin(np.asarray(t)[:, None] * np.asarray(omegas)[None, :] + np.asarray(phases)[None, :])


def ideal_field_body(
    peak_fields_D: np.ndarray,
    exc: np.ndarray,
    R_WD: np.ndarray,
    R_WB: np.ndarray,
    R_BM: np.ndarray,
    earth_W: np.ndarray,
) -> np.ndarray:
    """Noise-free field in the magnetometer frame M, (N, 3) [T].

    peak_fields_D (N, n, 3): coil peak fields in D; exc (N, n): excitation factors;
    R_WD, R_WB (N, 3, 3) or (3, 3); R_BM (3, 3); earth_W (3,).
    """
    beacon_D = np.einsum("nij,ni->nj", peak_fields_D, exc)
    R_WD = np.broadcast_to(R_WD, (len(beacon_D), 3, 3))
    R_WB = np.broadcast_to(R_WB, (len(beacon_D), 3, 3))
    total_W = np.einsum("nab,nb->na", R_WD, beacon_D) + np.asarray(earth_W)[None, :]
    total_B = np.einsum("nba,nb->na", R_WB, total_W)  # R_WB^T
    return total_B @ R_BM  # row-vector form of R_BM^T b


def digitise(b: np.ndarray, resolution: float, full_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Quantise to ``resolution`` and clip to +-``full_range``; returns (values, saturated mask)."""
    q = np.round(b / resolution) * resolution if resolution > 0 else b.copy()
    saturated = np.abs(b) >= full_range
    return np.clip(q, -full_range, full_range), saturated
