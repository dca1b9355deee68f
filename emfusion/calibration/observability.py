"""Observability of the calibration parameters along a trajectory: Fisher information,
its eigenvalues and rank, and the Cramér-Rao std of each parameter with given priors.

Model (one windowed-LS epoch every ``epoch_s``, noise std sigma per component):

    b_i(t) = Q^T R_DB(t)^T R_delta^T s_i B_i(r(t)),   r(t) = R_delta^T (r0 + Delta(t))

with the 12 parameters theta = (s_1..3 coil moment scales, q = 3 misalignment angles of
Q = R_BM (right perturbation), delta = 3 angles of a constant dock rotation R_delta
(roll/pitch = dock tilt, yaw = the dock yaw the handshake fixes), r0 = 3 position of the
first epoch in D). Delta(t) = r_true(t) - r_true(0) and R_DB(t) are the IMU's relative
motion, taken as exact ("rigid"); with ``positions="free"`` every epoch's position is an
unknown instead (no IMU translation information) and the 9 calibration parameters are
kept after marginalising the positions (Schur complement). Derivatives by central
differences of the vectorised field model (this is an analysis tool, not a factor).

Priors (``Priors``): the handshake/initial/latch position fixes, the dock level prior and
the handshake yaw; they are what pins the directions the data cannot see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from emfusion.config import Config
from emfusion.geometry import so3_exp
from emfusion.physics.beacon import coil_fields

NAMES = ("s1", "s2", "s3", "q_roll", "q_pitch", "q_yaw", "dock_roll", "dock_pitch", "dock_yaw",
         "r0_x", "r0_y", "r0_z")


@dataclass(frozen=True)
class Priors:
    """Prior stds (inf = none): position fix at the first / last epoch [m], dock tilt and
    yaw [rad], moment scales and misalignment [fraction, rad]."""

    r_first: float = math.inf
    r_last: float = math.inf
    dock_tilt: float = math.inf
    dock_yaw: float = math.inf
    scale: float = math.inf
    misalignment: float = math.inf


def _predict(theta: np.ndarray, r_rel: np.ndarray, R_DB: np.ndarray, cfg: Config,
             r_free: np.ndarray | None = None) -> np.ndarray:
    """Predicted fields (N, n, 3) [T] in M for parameters theta (12,)."""
    s, q, dl, r0 = theta[:3], theta[3:6], theta[6:9], theta[9:12]
    Q = so3_exp(q)
    Rd = so3_exp(dl)
    p = (r0 + r_rel) if r_free is None else r_free
    r = p @ Rd  # R_delta^T p
    B = coil_fields(r, cfg.beacon) * s[None, :, None]
    # b = Q^T R_DB^T R_delta^T B
    A = np.einsum("ij,njk,lk->nil", Q.T, np.transpose(R_DB, (0, 2, 1)), Rd.T)
    return np.einsum("nij,ncj->nci", A, B)


def information(r_D: np.ndarray, R_DB: np.ndarray, cfg: Config, sigma: float,
                positions: str = "rigid", eps: float = 1e-6) -> np.ndarray:
    """Fisher information (12, 12) of theta (rigid) or (9, 9) of theta[:9] (free positions,
    marginalised) from epochs at r_D (N, 3) [m] with attitudes R_DB (N, 3, 3)."""
    r_D = np.asarray(r_D, float)
    th0 = np.r_[np.ones(3), np.zeros(6), r_D[0]]
    rel = r_D - r_D[0]
    N = len(r_D)
    cols = []
    for j in range(12 if positions == "rigid" else 9):
        d = np.zeros(12)
        d[j] = eps
        free = None if positions == "rigid" else r_D
        cols.append(((_predict(th0 + d, rel, R_DB, cfg, free) - _predict(th0 - d, rel, R_DB, cfg, free))
                     / (2 * eps)).reshape(N, -1))
    Jc = np.stack(cols, axis=-1) / sigma  # (N, 3n, p)
    F = np.einsum("nki,nkj->ij", Jc, Jc)
    if positions == "rigid":
        return F
    # free positions: per-epoch 3x3 blocks, Schur-complemented out
    out = F.copy()
    for k in range(N):
        Jp = np.empty((Jc.shape[1], 3))
        for a in range(3):
            d = np.zeros((N, 3))
            d[k, a] = eps
            Jp[:, a] = ((_predict(th0, rel, R_DB, cfg, r_D + d)[k] - _predict(th0, rel, R_DB, cfg, r_D - d)[k])
                        .reshape(-1) / (2 * eps) / sigma)
        Fpp = Jp.T @ Jp
        Fcp = Jc[k].T @ Jp
        out -= Fcp @ np.linalg.solve(Fpp, Fcp.T)
    return out


def prior_information(p: Priors, size: int, n_epochs_last: bool = True) -> np.ndarray:
    """Diagonal prior information (size, size); the last-position fix (rigid model only) is
    applied to r0 as well (Delta(t_last) is known), so it adds to the same block."""
    d = np.zeros(size)

    def inv2(s):
        return 0.0 if not math.isfinite(s) else 1.0 / s**2

    d[:3] = inv2(p.scale)
    d[3:6] = inv2(p.misalignment)
    d[6:8] = inv2(p.dock_tilt)
    d[8] = inv2(p.dock_yaw)
    if size == 12:
        d[9:12] = inv2(p.r_first) + inv2(p.r_last)
    return np.diag(d)


@dataclass
class Observability:
    """Eigenvalues (ascending, of the whitened information), numerical rank and CRLB stds."""

    eigenvalues: np.ndarray
    rank: int
    weakest: np.ndarray  # eigenvector of the smallest eigenvalue (parameter-scaled)
    std: dict[str, float]
    common_scale_std: float
    relative_scale_std: float

    def weakest_text(self, names=NAMES) -> str:
        w = self.weakest / np.abs(self.weakest).max()
        return " ".join(f"{w[i]:+.2f}·{names[i]}" for i in np.argsort(-np.abs(w))[:4] if abs(w[i]) > 0.05)


def analyse(F: np.ndarray, prior: np.ndarray | None = None, rtol: float = 1e-9) -> Observability:
    """Rank and eigen-spectrum of F (scaled to unit diagonal) and CRLB stds of F + prior."""
    p = len(F)
    d = np.sqrt(np.maximum(np.diag(F), 1e-300))
    Fs = F / np.outer(d, d)
    w, V = np.linalg.eigh(Fs)
    rank = int(np.sum(w > rtol * w[-1]))
    weakest = V[:, 0] / d
    Ft = F + (prior if prior is not None else 0.0)
    try:
        C = np.linalg.inv(Ft)
        dd = np.sqrt(np.maximum(np.diag(Ft), 1e-300))
        if not np.all(np.isfinite(C)) or np.linalg.cond(Ft / np.outer(dd, dd)) > 1e12:
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        C = np.full((p, p), np.inf)
    names = NAMES[:p]
    std = {n: float(math.sqrt(C[i, i])) if np.isfinite(C[i, i]) and C[i, i] >= 0 else math.inf
           for i, n in enumerate(names)}
    a = np.zeros(p)
    a[:3] = 1.0 / 3.0
    b = np.zeros(p)
    b[0], b[1:3] = 1.0, -0.5  # s1 relative to the mean of the others
    cs = float(math.sqrt(max(a @ C @ a, 0.0))) if np.all(np.isfinite(C)) else math.inf
    rs = float(math.sqrt(max(b @ C @ b, 0.0))) if np.all(np.isfinite(C)) else math.inf
    return Observability(w, rank, weakest, std, cs, rs)


def epochs_from_truth(truth, epoch_s: float = 0.5, t_start_s: float = 0.0,
                      attitude: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(r_D (N, 3), R_DB (N, 3, 3)) every ``epoch_s`` of a simulated truth; ``attitude``
    False replaces the attitude by the first epoch's (heading and tilt held)."""
    from emfusion.geometry import quat_to_matrix

    t = (truth.t_ns - truth.t_ns[0]) * 1e-9
    idx = np.searchsorted(t, np.arange(t_start_s, t[-1], epoch_s))
    idx = idx[idx < len(t)]
    R = np.stack([quat_to_matrix(q) for q in truth.q_DB[idx]])
    if not attitude:
        R = np.broadcast_to(R[0], R.shape).copy()
    return truth.r_D[idx], R
