"""Exact field of a circular current loop (complete elliptic integrals) and its Jacobian.

The loop of radius a [m] carries the ampere-turns N I [A]; it is centred at the origin
in the plane perpendicular to the unit vector ``axis`` (positive current circulates
right-handed about ``axis``, so the field at the centre points along ``axis``). Far from
the loop the field equals a dipole of moment pi a^2 N I ``axis`` [A m^2].

In local cylindrical coordinates (rho, z) about the axis, with C = mu N I / pi,
alpha^2 = (a - rho)^2 + z^2, beta^2 = (a + rho)^2 + z^2 and parameter m = k^2 = 4 a rho / beta^2
(SciPy's ``ellipk(m)``/``ellipe(m)`` convention)::

    B_z   = C / (2 alpha^2 beta) [(a^2 - r^2) E(m) + alpha^2 K(m)]
    B_rho = C z / (2 alpha^2 beta rho) [(a^2 + r^2) E(m) - alpha^2 K(m)]

The Jacobian uses dK/dm = (E - (1 - m) K) / (2 m (1 - m)), dE/dm = (E - K) / (2 m) for
dB_z/drho and dB_z/dz; curl B = 0 gives dB_rho/dz = dB_z/drho and div B = 0 gives
dB_rho/drho = -B_rho/rho - dB_z/dz. Two cancellations are avoided: the B_rho bracket is
beta^2 g(m) with g = (1 - m/2) E - (1 - m) K = O(m^2), summed from its power series for
m < 0.1; and within rho < 1e-3 sqrt(a^2 + z^2) of the axis (including rho = 0) the
off-axis expansion of the on-axis field to O(rho^3) is used (truncation ~ 1e-12).
Against 40-digit mpmath the field agrees to ~1e-12 and the Jacobian to ~2e-11 (relative)
for 0.1 m < |r| < 3 m and a = 0.06 m.
The field is singular on the wire itself (rho = a, z = 0).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.special import ellipe, ellipk

from emfusion.config import MU0

# Use the near-axis series where rho / sqrt(a^2 + z^2) is below this (see module docstring).
_SERIES_RHO = 1e-3
# Below this m, g(m) = (1 - m/2) E - (1 - m) K = O(m^2) is summed from its power series.
_SERIES_M = 0.1
_N_TERMS = 24


def _g_coefficients(n_terms: int) -> np.ndarray:
    """Power-series coefficients of g(m) = (1 - m/2) E(m) - (1 - m) K(m) (g_0 = g_1 = 0)."""
    c = np.ones(n_terms + 1)
    for n in range(1, n_terms + 1):
        c[n] = c[n - 1] * (2 * n - 1) / (2 * n)
    k = 0.5 * np.pi * c**2
    e = -k / (2.0 * np.arange(n_terms + 1) - 1.0)
    g = e - k
    g[1:] += k[:-1] - 0.5 * e[:-1]
    g[:2] = 0.0  # cancel exactly
    return g


_G = _g_coefficients(_N_TERMS)
_G_REV = tuple(float(x) for x in _G[-2::-1])  # the Horner steps of polyval(m, _G), as floats


def _g(m: np.ndarray, K: np.ndarray, E: np.ndarray) -> np.ndarray:
    """g(m) without the O(1) cancellation of the closed form at small m."""
    out = (1.0 - 0.5 * m) * E - (1.0 - m) * K
    small = m < _SERIES_M
    if small.any():
        ms = m[small]
        out[small] = np.polynomial.polynomial.polyval(ms, _G)
    return out


def _basis(axis: np.ndarray) -> np.ndarray:
    """Orthonormal basis U (3, 3), columns (e1, e2, n): local loop frame expressed in D."""
    a = np.asarray(axis, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"loop axis must be a 3-vector, got {axis!r}")
    return _basis_of(float(a[0]), float(a[1]), float(a[2]))


@lru_cache(maxsize=64)
def _basis_of(x: float, y: float, z: float) -> np.ndarray:
    """:func:`_basis` of the axis (x, y, z), cached (a coil's axis is fixed; the cross
    products cost more than the field itself)."""
    n = np.array([x, y, z], dtype=float)
    nn = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(nn) or nn == 0.0:
        raise ValueError(f"loop axis must be a non-zero vector, got {(x, y, z)!r}")
    n = n / nn
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(helper, n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    U = np.column_stack([e1, e2, n])
    U.setflags(write=False)
    return U


def _cylindrical(r: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    U = _basis(axis)
    rl = np.atleast_2d(np.asarray(r, dtype=float)) @ U  # local coordinates (N, 3)
    rho = np.hypot(rl[:, 0], rl[:, 1])
    return U, rl, rho, rl[:, 2]


def _onaxis_derivatives(a: float, z: np.ndarray) -> tuple[np.ndarray, ...]:
    """f = (a^2+z^2)^(-3/2) and its first four z-derivatives (on-axis field shape)."""
    q = a * a + z * z
    f0 = q**-1.5
    f1 = -3.0 * z * q**-2.5
    f2 = 3.0 * (4.0 * z * z - a * a) * q**-3.5
    f3 = 15.0 * z * (3.0 * a * a - 4.0 * z * z) * q**-4.5
    f4 = 45.0 * (a**4 - 12.0 * a * a * z * z + 8.0 * z**4) * q**-5.5
    return f0, f1, f2, f3, f4


def _local(a: float, rho: np.ndarray, z: np.ndarray, c: float, want_jac: bool) -> dict[str, np.ndarray]:
    """Local-frame quantities: bz, brho_r (= B_rho / rho) and, if asked, the partials
    bz_rho_r (= dB_z/drho / rho), bz_z (= dB_z/dz), w (= (dB_rho/drho - B_rho/rho) / rho^2).

    c = mu N I [T m]. Dividing by rho keeps everything finite on the axis.
    """
    near = rho < _SERIES_RHO * np.sqrt(a * a + z * z)
    if not near.any():  # every point off the axis (the usual case): no masked copies
        return _off_axis(a, rho, z, c, want_jac)
    n = len(rho)
    out = {k: np.empty(n) for k in ("bz", "brho_r", "bz_rho_r", "bz_z", "w")}
    far = ~near

    if near.any():  # off-axis expansion of B0(z) = c a^2/2 f(z)
        rs, zs = rho[near], z[near]
        f0, f1, f2, f3, f4 = _onaxis_derivatives(a, zs)
        k0 = 0.5 * c * a * a
        r2 = rs * rs
        out["bz"][near] = k0 * (f0 - 0.25 * r2 * f2)
        out["brho_r"][near] = k0 * (-0.5 * f1 + r2 / 16.0 * f3)
        out["bz_rho_r"][near] = k0 * (-0.5 * f2 + r2 / 16.0 * f4)
        out["bz_z"][near] = k0 * (f1 - 0.25 * r2 * f3)
        out["w"][near] = k0 * f3 / 8.0

    if far.any():
        for k, v in _off_axis(a, rho[far], z[far], c, want_jac).items():
            out[k][far] = v
    return out


def _bz_gradient(a, rf, zf, C, r2, al2, be, be2, m, K, E, P, Q):
    """(dB_z/drho, dB_z/dz) off the axis from the terms of B_z = C P / Q (arrays or Python
    floats: the same operations either way, so :func:`_one_point` stays bit for bit)."""
    dK = (E - (1.0 - m) * K) / (2.0 * m * (1.0 - m))
    dE = (E - K) / (2.0 * m)
    m_rho = 4.0 * a * (a * a - rf * rf + zf * zf) / (be2 * be2)
    m_z = -8.0 * a * rf * zf / (be2 * be2)
    al2_rho, al2_z = -2.0 * (a - rf), 2.0 * zf
    be_rho, be_z = (a + rf) / be, zf / be
    P_rho = -2.0 * rf * E + (a * a - r2) * dE * m_rho + al2_rho * K + al2 * dK * m_rho
    P_z = -2.0 * zf * E + (a * a - r2) * dE * m_z + al2_z * K + al2 * dK * m_z
    Q_rho = 2.0 * (al2_rho * be + al2 * be_rho)
    Q_z = 2.0 * (al2_z * be + al2 * be_z)
    return C * (P_rho * Q - P * Q_rho) / (Q * Q), C * (P_z * Q - P * Q_z) / (Q * Q)


def _off_axis(a: float, rf: np.ndarray, zf: np.ndarray, c: float, want_jac: bool) -> dict[str, np.ndarray]:
    """:func:`_local` at points off the axis (elliptic integrals; elementwise, so the same
    values whether evaluated on all points or on a subset)."""
    out = {}
    C = c / np.pi
    r2 = rf * rf + zf * zf
    al2 = (a - rf) ** 2 + zf * zf
    be2 = (a + rf) ** 2 + zf * zf
    be = np.sqrt(be2)
    m = 4.0 * a * rf / be2
    K, E = ellipk(m), ellipe(m)
    P = (a * a - r2) * E + al2 * K  # B_z = C P / Q
    Q = 2.0 * al2 * be
    S = be2 * _g(m, K, E)  # = (a^2 + r^2) E - alpha^2 K; B_rho = C z S / (Q rho)
    out["bz"] = C * P / Q
    out["brho_r"] = C * zf * S / (Q * rf * rf)
    if want_jac:
        bz_rho, bz_z = _bz_gradient(a, rf, zf, C, r2, al2, be, be2, m, K, E, P, Q)
        out["bz_rho_r"] = bz_rho / rf
        out["bz_z"] = bz_z
        brho_rho = -out["brho_r"] - bz_z  # div B = 0
        out["w"] = (brho_rho - out["brho_r"]) / (rf * rf)
    return out


def _field_of(q: dict, rl: np.ndarray, U: np.ndarray) -> np.ndarray:
    """B (N, 3) in D from the local quantities q of :func:`_local` at rl (N, 3)."""
    b_local = np.column_stack([q["brho_r"] * rl[:, 0], q["brho_r"] * rl[:, 1], q["bz"]])
    return b_local @ U.T


def _jacobian_of(q: dict, rl: np.ndarray, U: np.ndarray) -> np.ndarray:
    """dB/dr (N, 3, 3) in D from q (with the partials) at rl (N, 3)."""
    n = len(rl)
    xy = rl[:, :2]
    # top-left block = (dBrho/drho - Brho/rho) u u^T + Brho/rho I, with rho^2 u u^T = xy xy^T
    J = np.zeros((n, 3, 3))
    J[:, :2, :2] = q["w"][:, None, None] * xy[:, :, None] * xy[:, None, :]
    J[:, 0, 0] += q["brho_r"]
    J[:, 1, 1] += q["brho_r"]
    J[:, :2, 2] = q["bz_rho_r"][:, None] * xy  # dB_rho/dz u = dB_z/drho u (curl B = 0)
    J[:, 2, :2] = q["bz_rho_r"][:, None] * xy
    J[:, 2, 2] = q["bz_z"]
    return np.einsum("ia,nab,jb->nij", U, J, U)


def loop_field(
    r: np.ndarray, axis: np.ndarray, radius_m: float, current_turns_a: float, mu_r: float = 1.0
) -> np.ndarray:
    """Field (N, 3) [T] at points r (N, 3) [m] of a loop of radius ``radius_m`` [m]
    carrying ``current_turns_a`` = N I [A], centred at the origin with normal ``axis``."""
    U, rl, rho, z = _cylindrical(r, axis)
    q = _local(float(radius_m), rho, z, MU0 * mu_r * current_turns_a, want_jac=False)
    return _field_of(q, rl, U)


def loop_jacobian(
    r: np.ndarray, axis: np.ndarray, radius_m: float, current_turns_a: float, mu_r: float = 1.0
) -> np.ndarray:
    """dB_a/dr_b (N, 3, 3) [T/m] of :func:`loop_field` (analytic)."""
    U, rl, rho, z = _cylindrical(r, axis)
    q = _local(float(radius_m), rho, z, MU0 * mu_r * current_turns_a, want_jac=True)
    return _jacobian_of(q, rl, U)


def loop_field_jacobian(r: np.ndarray, U: np.ndarray, radius_m: float, c: float,
                        jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """(:func:`loop_field`, :func:`loop_jacobian` or None) at r (N, 3) [m] from one
    evaluation of the elliptic integrals; U = the loop's basis (:func:`_basis` of its axis),
    c = mu N I [T m] (mu0 mu_r times the ampere-turns). The same values as the two calls."""
    rl = r @ U
    rho = np.hypot(rl[:, 0], rl[:, 1])
    if len(rl) == 1:
        rf, zf = float(rho[0]), float(rl[0, 2])
        if not rf < _SERIES_RHO * math.sqrt(radius_m * radius_m + zf * zf):
            return _one_point(radius_m, rf, zf, c, jac, rl, U)
    q = _local(radius_m, rho, rl[:, 2], c, want_jac=jac)
    return _field_of(q, rl, U), (_jacobian_of(q, rl, U) if jac else None)


def _one_point(a: float, rf: float, zf: float, c: float, jac: bool, rl: np.ndarray,
               U: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`loop_field_jacobian` at one point off the axis, rl (1, 3) local: the operations
    of :func:`_off_axis` on Python floats (IEEE double, the same results as on arrays of
    one: x * x for the squares, sqrt correctly rounded, the series of :func:`_g` by the same
    Horner steps as numpy's polyval), then the same matrix products as :func:`_field_of`
    and :func:`_jacobian_of`."""
    C = c / math.pi
    r2 = rf * rf + zf * zf
    am = a - rf
    ap = a + rf
    al2 = am * am + zf * zf
    be2 = ap * ap + zf * zf
    be = math.sqrt(be2)
    m = 4.0 * a * rf / be2
    K, E = float(ellipk(m)), float(ellipe(m))
    P = (a * a - r2) * E + al2 * K
    Q = 2.0 * al2 * be
    if m < _SERIES_M:
        g = _G[-1] + m * 0.0
        for gi in _G_REV:
            g = gi + g * m
    else:
        g = (1.0 - 0.5 * m) * E - (1.0 - m) * K
    S = be2 * g
    bz = C * P / Q
    brho_r = C * zf * S / (Q * rf * rf)
    x, y = float(rl[0, 0]), float(rl[0, 1])
    B = np.array([[brho_r * x, brho_r * y, bz]]) @ U.T
    if not jac:
        return B, None
    bz_rho, bz_z = _bz_gradient(a, rf, zf, C, r2, al2, be, be2, m, K, E, P, Q)
    bz_rho_r = bz_rho / rf
    w = (-brho_r - bz_z - brho_r) / (rf * rf)
    wx, wy = w * x, w * y
    J = np.array([[[wx * x + brho_r, wx * y, bz_rho_r * x],
                   [wy * x, wy * y + brho_r, bz_rho_r * y],
                   [bz_rho_r * x, bz_rho_r * y, bz_z]]])
    return B, np.einsum("ia,nab,jb->nij", U, J, U)
