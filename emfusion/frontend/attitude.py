"""Vehicle attitude in the handshake frame H from gyro integration, and sample rotation.

H is fixed at the handshake: aligned with the dock frame D at that moment (SPEC: the
world frame W), so R_HB(t_h) = R_DB from the ArUco handshake, and afterwards

    R_HB(t_{k+1}) = R_HB(t_k) Exp(w_k dt_k),   w_k = (g_k + g_{k+1}) / 2 (trapezoidal)

with the body-frame gyro g [rad/s] and the actual stamp spacing dt_k. Samples before the
handshake are integrated backwards with the transposed increments. The product of the
N increments is computed as a parallel prefix scan (log2 N batched 3x3 products), and
re-orthonormalised (a Newton step). Magnetometer samples are rotated with R_HM = R_HB R_BM, with R_HB
interpolated at the magnetometer stamps (geodesic interpolation between IMU samples).
"""

from __future__ import annotations

import numpy as np

from emfusion.errors import DiveError


def so3_exp_batch(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for rotation vectors phi (N, 3) [rad] -> (N, 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    # R = I + a K + b K^2 with K = [phi]x and K^2 = phi phi^T - th^2 I
    R = b[:, None, None] * (phi[:, :, None] * phi[:, None, :])
    d = 1.0 - b * th**2
    for i in range(3):
        R[:, i, i] += d
    ap = a[:, None] * phi
    R[:, 0, 1] -= ap[:, 2]
    R[:, 1, 0] += ap[:, 2]
    R[:, 0, 2] += ap[:, 1]
    R[:, 2, 0] -= ap[:, 1]
    R[:, 1, 2] -= ap[:, 0]
    R[:, 2, 1] += ap[:, 0]
    return R


def so3_log_batch(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) of rotations (N, 3, 3) (angles below pi)."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.where(th < 1e-8, 0.5 + th**2 / 12.0, th / (2.0 * np.sin(np.maximum(th, 1e-300))))
    return v * s[:, None]


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    """One Newton step towards the nearest rotation (R is orthonormal to ~1e-14 already)."""
    return 1.5 * R - 0.5 * R @ np.transpose(R, (0, 2, 1)) @ R


def _prefix_products(D: np.ndarray) -> np.ndarray:
    """P_k = D_0 D_1 ... D_k for (N, 3, 3), by a Hillis-Steele scan."""
    P = D.copy()
    d = 1
    while d < len(P):
        P[d:] = P[:-d] @ P[d:]
        d *= 2
    return P


def usable_imu(t_ns: np.ndarray, *arrays: np.ndarray) -> np.ndarray:
    """(N,) mask of IMU samples to use: finite values and a stamp later than every earlier
    one (duplicated, out-of-order and non-finite samples are skipped)."""
    t = np.asarray(t_ns, dtype=np.int64)
    ok = np.ones(len(t), bool)
    for a in arrays:
        a = np.asarray(a, dtype=float)
        if len(t) and a.size:  # (reshape(0, -1) is ambiguous: no samples, nothing to mask)
            ok &= np.isfinite(a).reshape(len(t), -1).all(axis=1)
    if len(t) > 1:
        ok[1:] &= t[1:] > np.maximum.accumulate(t)[:-1]
    return ok


def integrate_gyro(t_ns: np.ndarray, gyro: np.ndarray, R_HB_h: np.ndarray,
                   t_h_ns: int) -> np.ndarray:
    """R_HB (N, 3, 3) at the IMU stamps from gyro (N, 3) [rad/s, body] and R_HB at t_h.

    t_h_ns is the handshake stamp; the nearest IMU sample at or after it carries R_HB_h.
    Samples :func:`usable_imu` rejects are skipped; their rows repeat the last good one.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    g = np.asarray(gyro, dtype=float)
    ok = usable_imu(t, g)
    if not ok.all() and ok.sum() >= 2:
        R_ok = integrate_gyro(t[ok], g[ok], R_HB_h, t_h_ns)
        src = np.maximum.accumulate(np.where(ok, np.arange(len(t)), -1))
        src = np.where(src < 0, np.flatnonzero(ok)[0], src)
        pos = np.cumsum(ok) - 1
        return R_ok[np.maximum(pos[src], 0)]
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise DiveError("attitude: need >= 2 IMU samples with finite gyro and increasing stamps")
    dt = np.diff(t).astype(float) * 1e-9
    inc = so3_exp_batch(0.5 * (g[:-1] + g[1:]) * dt[:, None])  # R_{k}^T R_{k+1}
    h = int(np.clip(np.searchsorted(t, t_h_ns), 0, len(t) - 1))
    R = np.empty((len(t), 3, 3))
    R[h] = R_HB_h
    if h < len(t) - 1:
        R[h + 1:] = np.asarray(R_HB_h) @ _prefix_products(inc[h:])
    if h > 0:
        back = _prefix_products(np.transpose(inc[:h][::-1], (0, 2, 1)))
        R[:h] = (np.asarray(R_HB_h) @ back)[::-1]
    return _orthonormalise(R)


def interpolate_rotations(t_src_ns: np.ndarray, R_src: np.ndarray,
                          t_ns: np.ndarray) -> np.ndarray:
    """Geodesic interpolation of R_src (M, 3, 3) at stamps t_src to stamps t (clamped)."""
    ts = np.asarray(t_src_ns, dtype=np.int64)
    t = np.asarray(t_ns, dtype=np.int64)
    k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
    span = np.maximum((ts[k + 1] - ts[k]).astype(float), 1.0)
    u = np.clip((t - ts[k]).astype(float) / span, 0.0, 1.0)
    rel = np.einsum("nji,njk->nik", R_src[k], R_src[k + 1])
    return R_src[k] @ so3_exp_batch(so3_log_batch(rel) * u[:, None])


def handshake_rotations(mag_t_ns: np.ndarray, imu_t_ns: np.ndarray, gyro: np.ndarray,
                        R_HB_h: np.ndarray, t_h_ns: int,
                        R_BM: np.ndarray | None = None) -> np.ndarray:
    """R_HM (N, 3, 3) per magnetometer sample: gyro-integrated R_HB times R_BM
    (unusable IMU samples skipped, see :func:`usable_imu`)."""
    ok = usable_imu(imu_t_ns, gyro)
    t_ok = np.asarray(imu_t_ns, dtype=np.int64)[ok]
    R_HB = interpolate_rotations(t_ok, integrate_gyro(t_ok, np.asarray(gyro)[ok], R_HB_h, t_h_ns),
                                 mag_t_ns)
    return R_HB if R_BM is None else R_HB @ np.asarray(R_BM)


def rotate(R_HM: np.ndarray, field_M: np.ndarray) -> np.ndarray:
    """Rotate samples (N, 3) from M into H with R_HM (N, 3, 3)."""
    return np.einsum("nij,nj->ni", R_HM, field_M)
