"""The field-window update of the error-state EKF (:class:`emfusion.filter.ekf.ErrorStateEKF`).

One window: the valid coils' fields b_i (3,) [T] in M with the front end's covariance
cov_i [T^2], stacked; an axis lost to saturation (``CLIPPED_VAR``) is left out of the
stack (a reduced-dimension update of the informative components). In order:

1. model-error floor: cov_i += (``field_rel_floor`` |b_i|)^2 I (the smoother's
   ``field_rel_floor``: near the beacon the fields are ~1000x the noise, so 0.1 % model
   errors are sigmas);
2. the window alone is solved for the position (:func:`emfusion.filter.reacquire.window_fix`);
   a window no position fits (whitened RMS > ``reacquire_max_rms``) is rejected as a gross
   error (a sign slip, a disturbed window);
3. R is scaled by the median a-posteriori variance factor s = max(1, SSR / (m - 3)) of the
   window-only fits of the last ``variance_factor_windows`` consistent windows: a wrong
   hardware model (coil moments, misalignment) inflates every window's own residual, so
   the filter weighs the fields by what the model can actually explain instead of gating
   them all out (the smoother's Huber loss over a window of windows plays this role);
   s is ~1 when the model and the front end's covariance are right, and is reported;
4. re-acquisition (:func:`emfusion.filter.reacquire.try_reacquire`) after
   ``max_rejections`` windows in a row or above ``reacquire_std_m`` of position std;
5. chi-square gate on the NIS at the prediction, Huber down-weighting per coil;
6. iterated EKF: Gauss-Newton on prior + window, relinearised at each iterate
   (``iterations``; the dipole field changes by ~3 dr/r over a step dr), then the gate once
   more on the iterated cost (prior term + residual; equal to the NIS for a linear model),
   and the final Joseph-form update at the last linearisation.
"""

from __future__ import annotations

import math

import numpy as np

from emfusion.errors import EstimationError
from emfusion.filter.reacquire import try_reacquire, window_fix
from emfusion.filter.state import DIM, P_, chi2_gate
from emfusion.frontend.measurements import axis_mask, split_coils


def _stack(ekf, x, idx: list[int], rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Predicted fields and Jacobians of the coils idx, stacked (3 len(idx),), and rows
    ``rows`` of them (the informative axes, :func:`_rows`) if given."""
    pred, Hall = ekf.field_model(x)
    h, H = np.concatenate([pred[i] for i in idx]), np.concatenate([Hall[i] for i in idx])
    return (h, H) if rows is None else (h[rows], H[rows])


def _rows(cov: np.ndarray, idx: list[int]) -> np.ndarray:
    """Indices into the stacked 3 len(idx) components of the axes that carry information
    (an axis lost to saturation is left out: a reduced-dimension update)."""
    return np.flatnonzero(np.concatenate([axis_mask(cov[i]) for i in idx]))


def _block(cov: np.ndarray, idx: list[int]) -> np.ndarray:
    """Block-diagonal (3 len(idx), 3 len(idx)) covariance of the coils idx [T^2]."""
    m = 3 * len(idx)
    R = np.zeros((m, m))
    for j, i in enumerate(idx):
        R[3 * j:3 * j + 3, 3 * j:3 * j + 3] = cov[i]
    return R


def floored_cov(b: np.ndarray, cov: np.ndarray, rel: float) -> np.ndarray:
    """(n, 3, 3) [T^2]: the front end's covariance plus the model-error floor (rel |b_i|)^2 I."""
    b = np.where(np.isfinite(b), b, 0.0)
    f2 = rel**2 * np.einsum("ni,ni->n", b, b)
    return np.asarray(cov, float) + f2[:, None, None] * np.eye(3)


def _weak_consistent(ekf, b: np.ndarray, cov: np.ndarray, weak: np.ndarray) -> list[int]:
    """The weak coils (indices) if their NIS at the prediction passes the gate, else []."""
    idx = [int(i) for i in weak]
    rows = _rows(cov, idx)
    h, H = _stack(ekf, ekf.x, idx, rows)
    y = np.concatenate([b[i] for i in idx])[rows] - h
    S = H @ ekf.ekf.P @ H.T + _block(cov, idx)[np.ix_(rows, rows)]
    try:
        ok = float(y @ np.linalg.solve(S, y)) <= chi2_gate(ekf.p.gate_prob, len(y))
    except np.linalg.LinAlgError:
        ok = False
    if not ok:
        ekf.counts["weak_coils_gated"] += 1
    return idx if ok else []


def field_update(ekf, b: np.ndarray, cov: np.ndarray, valid: np.ndarray) -> bool:
    """Apply one window to ``ekf`` (see the module docstring); True if it was used."""
    p = ekf.p
    # decisions on the strong coils; a weak one joins where it agrees with the prediction
    strong, weak = split_coils(b, cov, valid)
    idx = [int(i) for i in np.flatnonzero(strong)]
    if not idx:
        return False
    ekf.flush()
    cov = floored_cov(b, cov, p.field_rel_floor)
    fix = window_fix(ekf, b, cov, strong)  # None with fewer than 2 coils
    if fix is not None and not fix[2] <= p.reacquire_max_rms:
        ekf.rejections += 1  # no position fits the window: a gross error
        ekf.counts["field_inconsistent"] += 1
        return False
    if fix is not None and p.variance_factor_windows > 0:
        # model error is a property of the hardware, not of one window: the median over
        # the last windows (a single faded or disturbed window does not widen its own gate)
        ekf.variance_factors.append(fix[3])
        ekf.scale = float(np.median(ekf.variance_factors[-p.variance_factor_windows:]))
    cov = cov * ekf.scale
    forced = ekf.rejections >= p.max_rejections
    pos_std = math.sqrt(max(float(np.max(np.linalg.eigvalsh(ekf.ekf.P[P_, P_]))), 0.0))
    # the gate has shut the field out, or the IMU-only state is too uncertain for a
    # linearisation at its prediction: try the window alone
    if (forced or pos_std > p.reacquire_std_m) and try_reacquire(ekf, fix, forced):
        ekf.rejections = 0
        ekf.last_nis = float("nan")
        return True
    P = ekf.ekf.P
    if weak.any():
        idx += _weak_consistent(ekf, b, cov, np.flatnonzero(weak))
    rows = _rows(cov, idx)
    m = len(rows)
    gate = chi2_gate(p.gate_prob, m)
    z = np.concatenate([b[i] for i in idx])[rows]
    h, H = _stack(ekf, ekf.x, idx, rows)
    Rm = _block(cov, idx)[np.ix_(rows, rows)]
    y = z - h
    S = H @ P @ H.T + Rm
    try:
        nis = float(y @ np.linalg.solve(S, y))
    except np.linalg.LinAlgError:
        raise EstimationError("field update: singular innovation covariance") from None
    ekf.last_nis = nis
    if not nis <= gate:
        ekf.rejections += 1
        ekf.counts["field_rejected"] += 1
        return False
    coil_of = np.repeat(np.arange(len(idx)), 3)[rows]
    for j in range(len(idx)):  # Huber: inflate R of coils with a large innovation
        s = np.flatnonzero(coil_of == j)
        if not len(s):
            continue
        ss = np.ix_(s, s)
        d = math.sqrt(max(float(y[s] @ np.linalg.solve(S[ss], y[s])), 0.0))
        if d > p.huber_k:
            Rm[ss] *= d / p.huber_k
            ekf.counts["coils_downweighted"] += 1
    # IEKF: dx = P H^T u, u = S^-1 (z - h + H dx_prev), relinearised at each iterate
    dx, prior_cost = np.zeros(DIM), 0.0
    for _ in range(p.iterations - 1):
        PHt = P @ H.T
        u = np.linalg.solve(H @ PHt + Rm, z - h + H @ dx)
        dx_new = PHt @ u
        prior_cost = float(u @ (H @ dx_new))  # dx^T P^-1 dx without inverting P
        ekf.counts["iekf_iterations"] += 1
        step = float(np.linalg.norm(dx_new[P_] - dx[P_]))
        dx = dx_new
        h, H = _stack(ekf, ekf.boxplus(ekf.x, dx), idx, rows)
        if step < 1e-5:  # 10 um: converged
            break
    if p.iterations > 1:
        # the gate once more on the iterated cost: a linearisation at an uncertain
        # prediction can understate how far the window pulls the state
        yj = z - h
        if not prior_cost + float(yj @ np.linalg.solve(Rm, yj)) <= gate:
            ekf.rejections += 1
            ekf.counts["field_rejected_iterated"] += 1
            return False
    ekf.rejections = 0
    ekf.pending_fix = None
    # final (Joseph-form) update at the last linearisation: x = K (z - (h - H dx))
    ekf.update(z, h - H @ dx, H, Rm)
    ekf.counts["field_updates"] += 1
    return True
