"""Small dense kernels of the windowed least-squares demodulator: a QR solve with R^-1,
Legendre columns and a column median, each the same values as the NumPy call it replaces
at a fraction of its per-call overhead (a window is ~100 x 15)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack


def lstsq_qr(A: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares coefficients of A (n, k) x = y (n, p) by Householder QR, A = Q R, and
    R^-1 (k, k) (for the covariance (A^T A)^-1 = R^-1 R^-T): x = R^-1 (Q^T y)[:k].

    LAPACK directly (dgeqrf, Q^T y by dormqr without forming Q, dtrtri): what
    ``np.linalg.qr`` and ``inv`` compute, at half their call overhead on a 100 x 15 window."""
    n, k = A.shape
    qr, tau, _, info = lapack.dgeqrf(A)
    if info == 0:
        qty, _, info = lapack.dormqr("L", "T", qr, tau, y, max(64 * y.shape[1], 1))
    if info == 0:
        rinv, info = lapack.dtrtri(np.triu(qr[:k]))
    if info != 0:  # (a zero pivot: the singular case np.linalg.inv refuses too)
        raise np.linalg.LinAlgError(f"windowed LS: singular design matrix ({n} x {k}, info {info})")
    return rinv @ qty[:k], rinv


def legendre_columns(u: np.ndarray, out: np.ndarray) -> None:
    """Legendre polynomials P_0 .. P_d of u (n,) into the columns of out (n, d + 1), by
    the recurrence of numpy's ``legvander`` (the same values), without its overhead."""
    out[:, 0] = 1.0
    if out.shape[1] > 1:
        out[:, 1] = u
    for i in range(2, out.shape[1]):
        out[:, i] = (out[:, i - 1] * u * (2 * i - 1) - out[:, i - 2] * (i - 1)) / i


def median0(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=0) of finite a (n, p), n >= 1, by one partial sort (the same values)."""
    n = len(a)
    h = n // 2
    if n % 2:
        return np.partition(a, h, axis=0)[h]
    p = np.partition(a, (h - 1, h), axis=0)
    return (p[h - 1] + p[h]) / 2.0
