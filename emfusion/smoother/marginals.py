"""Per-keyframe marginal covariances of the batch graph by block-tridiagonal selected inversion.

The smoother's graph is a chain: every factor touches the variables of one keyframe k
(X, V, B, D, H: 22 tangent dimensions), of two consecutive keyframes, and/or the global
variables (origin depth O, dock mean depth M, and under calibration the coil-moment scales
S and the misalignment Q). Its information matrix Lambda = A^T A (A the
whitened Jacobian at the solution, robust weights included, as ``gtsam.Marginals`` uses)
is then block-tridiagonal plus a thin border for the globals:

    Lambda = [[T, U], [U^T, G]],  T block-tridiagonal (n blocks of 22), G (g, g).

The diagonal blocks of Lambda^-1 follow from the recursive Green's function algorithm on
T (left-connected inverses g_k = (T_kk - T_k,k-1 g_k-1 T_k-1,k)^-1, then
Sigma_kk = g_k + g_k T_k,k+1 Sigma_k+1 T_k+1,k g_k) and the Schur complement of the
globals (Sigma_TT = T^-1 + W S^-1 W^T, W = T^-1 U, S = G - U^T W; Sigma_GG = S^-1): O(n)
small dense operations instead of one Bayes-tree joint query per keyframe (10-minute dive:
~0.5 s for every keyframe instead of ~8 s for every fifth). :func:`chain_marginals` returns
None when the graph is not of that form (the caller then uses ``gtsam.Marginals``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy import sparse

log = logging.getLogger(__name__)

# tangent layout of one keyframe block: X (Pose3), V (3), B (bias 6), D (Pose3), H (1)
_LAYOUT = (("x", 6), ("v", 3), ("b", 6), ("d", 6), ("h", 1))
_OFF = {}
_o = 0
for _c, _n in _LAYOUT:
    _OFF[_c] = _o
    _o += _n
NB = _o  # 22 (with a 1-dimensional H)
# global variables (never per keyframe): O, M, the coil-moment scales S(i), the misalignment Q
_GLOBAL_DIM = {"o": 1, "m": 1, "s": 1, "q": 3}
XD_INDEX = np.r_[_OFF["x"]:_OFF["x"] + 6, _OFF["d"]:_OFF["d"] + 6]


def _column_map(keys: list[int], n: int, h_dim: int = 1) -> tuple[np.ndarray, dict] | None:
    """(new column of every old column, {global key: its slice of the global block}) for the
    natural (sorted-key) column order of ``sparseJacobian_``, or None for an unknown
    variable. ``h_dim``: the dimension of H (the last block of a keyframe)."""
    dims = {**dict(_LAYOUT), **_GLOBAL_DIM, "h": h_dim}
    nb = NB - 1 + h_dim
    new = []
    glob = {}
    g = 0
    for key in sorted(keys):
        s = gtsam.Symbol(key)
        c, k = chr(s.chr()), int(s.index())
        if c in _OFF and 0 <= k < n:
            new.append(k * nb + _OFF[c] + np.arange(dims[c]))
        elif c in _GLOBAL_DIM:
            new.append(n * nb + g + np.arange(dims[c]))
            glob[key] = slice(g, g + dims[c])
            g += dims[c]
        else:
            return None
    return np.concatenate(new), glob


def _information(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int, h_dim: int = 1):
    """Lambda permuted to keyframe-block order (scipy COO), and the global variables' slices
    of the global block (:func:`_column_map`); None for an unknown variable."""
    gfg = graph.linearize(values)
    cmap = _column_map(list(gfg.keys()), n, h_dim)
    if cmap is None:
        return None
    perm, glob = cmap
    g = sum(sl.stop - sl.start for sl in glob.values())
    S = gfg.sparseJacobian_()
    i, j, s = S[0].astype(np.int64) - 1, S[1].astype(np.int64) - 1, S[2]
    keep = j < len(perm)  # the last column is the right-hand side
    N = n * (NB - 1 + h_dim) + g
    A = sparse.csr_matrix((s[keep], (i[keep], perm[j[keep]])), shape=(int(i.max()) + 1, N))
    return (A.T @ A).tocoo(), glob


@dataclass(frozen=True)
class ChainMarginals:
    """Marginals of a keyframe-chain graph: ``keyframes`` (n, 21 + h_dim, 21 + h_dim), each
    keyframe's (X, V, B, D, H) tangent covariance (GTSAM order), and the joint covariance
    ``global_cov`` of the global variables, ``global_slices`` their rows. The global part
    answers as ``gtsam.Marginals`` does (:meth:`marginalCovariance`,
    :meth:`jointMarginalCovariance` ``.at(i, j)``)."""

    keyframes: np.ndarray
    global_cov: np.ndarray
    global_slices: dict

    def marginalCovariance(self, key: int) -> np.ndarray:
        sl = self._slice(key)
        return self.global_cov[sl, sl].copy()

    def jointMarginalCovariance(self, keys) -> _GlobalJoint:
        for key in keys:
            self._slice(key)
        return _GlobalJoint(self)

    def _slice(self, key: int) -> slice:
        if key not in self.global_slices:
            raise KeyError(f"{gtsam.DefaultKeyFormatter(key)} is not a global variable of this graph")
        return self.global_slices[key]


@dataclass(frozen=True)
class _GlobalJoint:
    marginals: ChainMarginals

    def at(self, ki: int, kj: int) -> np.ndarray:
        m = self.marginals
        return m.global_cov[m._slice(ki), m._slice(kj)].copy()


def chain_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int,
                    h_dim: int = 1) -> ChainMarginals | None:
    """The :class:`ChainMarginals` of ``graph`` at ``values`` (its n keyframes, H of dimension
    ``h_dim``; the whitened Jacobian with robust weights, as ``gtsam.Marginals``); None if
    the graph is not a keyframe chain (a factor spanning non-consecutive keyframes, unknown
    variables) or a block is singular."""
    info = _information(graph, values, n, h_dim)
    if info is None:
        return None
    L, glob = info
    g = sum(sl.stop - sl.start for sl in glob.values())
    NB = _OFF["h"] + h_dim  # this graph's keyframe block size
    r, c, v = L.row, L.col, L.data
    nT = n * NB
    kr, kc = r // NB, c // NB
    inT = (r < nT) & (c < nT)
    if np.any(inT & (np.abs(kr - kc) > 1)):
        log.info("batch marginals: factors span non-consecutive keyframes; using gtsam.Marginals")
        return None
    D = np.zeros((n, NB, NB))
    Up = np.zeros((max(n - 1, 0), NB, NB))  # T_k,k+1
    U = np.zeros((n, NB, g))
    G = np.zeros((g, g))
    m = inT & (kr == kc)
    D[kr[m], r[m] % NB, c[m] % NB] = v[m]
    m = inT & (kc == kr + 1)
    Up[kr[m], r[m] % NB, c[m] % NB] = v[m]
    m = (r < nT) & (c >= nT)
    U[kr[m], r[m] % NB, c[m] - nT] = v[m]
    m = (r >= nT) & (c >= nT)
    G[r[m] - nT, c[m] - nT] = v[m]
    try:
        gl = np.empty((n, NB, NB))  # left-connected inverses
        gl[0] = np.linalg.inv(D[0])
        for k in range(1, n):
            gl[k] = np.linalg.inv(D[k] - Up[k - 1].T @ gl[k - 1] @ Up[k - 1])
        sig = np.empty((n, NB, NB))
        sig[-1] = gl[-1]
        for k in range(n - 2, -1, -1):
            a = gl[k] @ Up[k]
            sig[k] = gl[k] + a @ sig[k + 1] @ a.T
        if g:
            # W = T^-1 U by block Thomas (forward with the g_k, then back-substitution)
            rp = np.empty((n, NB, g))
            rp[0] = U[0]
            for k in range(1, n):
                rp[k] = U[k] - Up[k - 1].T @ (gl[k - 1] @ rp[k - 1])
            W = np.empty((n, NB, g))
            W[-1] = gl[-1] @ rp[-1]
            for k in range(n - 2, -1, -1):
                W[k] = gl[k] @ (rp[k] - Up[k] @ W[k + 1])
            Sg = G - np.einsum("kia,kib->ab", U, W)
            gcov = np.linalg.inv(Sg)
            sig += np.einsum("kia,ab,kjb->kij", W, gcov, W)
        else:
            gcov = np.zeros((0, 0))
    except np.linalg.LinAlgError as exc:
        log.info("batch marginals: singular block (%s); using gtsam.Marginals", exc)
        return None
    sig = 0.5 * (sig + np.transpose(sig, (0, 2, 1)))
    d = np.einsum("kii->ki", sig)
    gcov = 0.5 * (gcov + gcov.T)
    if not (np.all(np.isfinite(sig)) and np.all(d > 0)
            and np.all(np.isfinite(gcov)) and np.all(np.diag(gcov) > 0)):
        log.info("batch marginals: non-positive variances; using gtsam.Marginals")
        return None
    return ChainMarginals(sig, gcov, glob)


def joint_xd_blocks(sig: np.ndarray) -> np.ndarray:
    """(n, 12, 12) joint (X, D) covariances (that order) from :attr:`ChainMarginals.keyframes`."""
    return sig[:, XD_INDEX][:, :, XD_INDEX]


def joint_xd(marginals, kx: int, kd: int) -> np.ndarray:
    """(12, 12) joint covariance of (X, D) in that order from an iSAM2 / Marginals object.

    JointMarginal.fullMatrix() orders blocks by its own key order, so read blocks by key.
    """
    jm = marginals.jointMarginalCovariance(gtsam.KeyVector([kx, kd]))
    out = np.empty((12, 12))
    out[:6, :6] = jm.at(kx, kx)
    out[:6, 6:] = jm.at(kx, kd)
    out[6:, :6] = out[:6, 6:].T
    out[6:, 6:] = jm.at(kd, kd)
    return out
