"""Field-window screening and re-acquisition of the online smoother.

Next to the beacon the fields are ~1000x the noise, so after seconds without fields the
drifted IMU-only state is hundreds of sigma off, and one Gauss-Newton step of iSAM2 from
there can land in another basin of the dipole field (measured: 1 m jumps at 0.2 m range).
:func:`window_position` solves one window alone for r (m, dock frame) with the attitude
held at its prediction (gyro drift over seconds is tiny). :class:`WindowGate` gates every
window on its fix's distance to the prediction (a signal fading out of range fits a
position further out perfectly and would drag the state there; the EKF peer gates too),
and after ``max_rejections`` in a row re-acquires from two consecutive fixes that agree
(emfusion.filter.reacquire's rule). :func:`screen` applies it in the online smoother: a
re-fix becomes the new keyframe's initial value and a soft prior D_k -> X_k."""

from __future__ import annotations

import logging
import math
from functools import lru_cache

import gtsam
import numpy as np
from scipy.linalg.lapack import dgesv

from emfusion.config import MU0, Beacon
from emfusion.frontend.measurements import axis_mask
from emfusion.smoother.keys import D, X

log = logging.getLogger(__name__)
# a window-only fix needs this many informative field components: 3 unknowns and 3 left to
# test the fit (inside the saturation radius a window can keep one axis per coil, whose 3
# numbers an exactly determined fix always fits: a wrong root then passes every test)
MIN_FIX_COMPONENTS = 6
from emfusion.smoother.output import make_estimate
from emfusion.smoother.predict import XD

_I3 = np.eye(3)


def _moments(beacon: Beacon) -> np.ndarray:
    """``beacon.moments`` (n, 3) [A m^2], built once per (hashable) beacon."""
    try:
        return _cached_moments(beacon)
    except TypeError:  # an unhashable beacon (not a frozen config)
        return beacon.moments


@lru_cache(maxsize=8)
def _cached_moments(beacon: Beacon) -> np.ndarray:
    m = beacon.moments
    m.setflags(write=False)
    return m


def _solve(A: np.ndarray, y: np.ndarray) -> np.ndarray | None:
    """A^-1 y by LAPACK's dgesv (LU with partial pivoting, as np.linalg.solve, without its
    wrapper's overhead: these systems are 3x3 to 9x9); None if A is singular."""
    x, info = dgesv(A, y)[2:]
    return x if info == 0 else None


def dipole_fields(r: np.ndarray, beacon: Beacon) -> tuple[np.ndarray, np.ndarray]:
    """(B (n, 3) [T], dB/dr (n, 3, 3) [T/m]) of every coil's dipole at one point r (3,) [m, D]:
    :func:`~emfusion.physics.beacon.coil_fields` and ``coil_field_jacobians`` (model
    "dipole") for a single point, in one pass."""
    return _dipoles(np.asarray(r, dtype=float), _moments(beacon), MU0 * beacon.mu_r / (4.0 * np.pi))


def _dipoles(r: np.ndarray, Mm: np.ndarray, k0: float) -> tuple[np.ndarray, np.ndarray]:
    r2 = float(r @ r)
    k = k0 * r2**-2.5
    mr = Mm @ r
    B = k * (3.0 * mr[:, None] * r - r2 * Mm)
    # J_i = k (3 (r m_i^T + m_i r^T + (m_i . r) I) - 15 / r2 (m_i . r) r r^T)
    rm = r[:, None] * Mm[:, None, :]  # r m_i^T
    J = rm + rm.transpose(0, 2, 1)
    J *= 3.0 * k
    J += (k * mr)[:, None, None] * (3.0 * _I3 - (15.0 / r2) * (r[:, None] * r))
    return B, J


def _model_corrected(b: np.ndarray, R_AD: np.ndarray, r: np.ndarray, beacon: Beacon) -> np.ndarray:
    """b (n, 3) [T, frame A] minus the configured model's departure from the dipole at r (3,)
    [m, D], R_AD (B_model(r) - B_dipole(r)): the gate's and the window fit's analytic
    dipoles then stand for the configured model near r. With ``model = "loop"`` next to the
    beacon the difference is 10-30 % of the field at 0.1-0.15 m (far above the 1 % model
    floor), so a dipole-only gate shut the near field out."""
    if beacon.model == "dipole":
        return b
    from emfusion.physics.beacon import coil_fields, loop_fields

    rr = np.asarray(r, dtype=float).reshape(1, 3)
    model = loop_fields(rr[0], beacon) if beacon.model == "loop" else coil_fields(rr, beacon, beacon.model)[0]
    diff = model - coil_fields(rr, beacon, "dipole")[0]
    return np.asarray(b, dtype=float) - diff @ R_AD.T


def _whitened(b, cov, valid, R_AD):
    """(coil indices, whitened design W_i = L_i R_AD (m, 3, 3), whitened data L_i b_i (m, 3))."""
    idx = np.flatnonzero(np.asarray(valid) & np.all(np.isfinite(b), axis=1))
    L = np.linalg.inv(np.linalg.cholesky(np.asarray(cov, dtype=float)[idx]))  # whitening
    return idx, L @ R_AD, np.einsum("nij,nj->ni", L, np.asarray(b, dtype=float)[idx])


def window_position(b: np.ndarray, cov: np.ndarray, valid: np.ndarray, R_AD: np.ndarray,
                    r0: np.ndarray, beacon: Beacon, max_iter: int = 50) -> tuple[np.ndarray, float, float]:
    """(r (3,) [m, D], whitened RMS residual at r, at r0) fitting the window's coil fields b (n, 3) in
    frame A (R_AD: D -> A) with covariance cov (n, 3, 3), from the start r0 (3,).

    Levenberg-Marquardt in NumPy with the analytic dipole Jacobians (warm-started at the
    prediction: 2-3 steps; from far off, damped steps as MINPACK's): stops when the step
    is below 1e-9 m (1e-6 of the window noise next to the beacon) or the cost stops
    falling (relative 1e-14). A configured model other than the dipole enters as its
    departure from the dipole at r0 (:func:`_model_corrected`)."""
    return _fit(_model_corrected(b, R_AD, r0, beacon), cov, valid, R_AD, r0, beacon, max_iter)[:3]


def _fit(b, cov, valid, R_AD, r0, beacon: Beacon, max_iter: int = 50, at_r0=None):
    """:func:`window_position` (b already model-corrected), also returning the whitened
    Jacobian (3 m, 3) at the returned r and the number m of coils used (for :func:`_gn_cov`,
    without refitting). ``at_r0``: (idx, B, J) of :func:`_dipoles` at r0 for the coils idx,
    if already computed."""
    idx, W, zw = _whitened(b, cov, valid, R_AD)
    r = np.asarray(r0, dtype=float).copy()
    Mm, k0 = _moments(beacon)[idx], MU0 * beacon.mu_r / (4.0 * np.pi)
    # the per-coil whitening as one block-diagonal (3 m, 3 m) matrix: two products per step
    m = len(idx)
    Wb = np.zeros((m, 3, m, 3))
    Wb[np.arange(m), :, np.arange(m), :] = W
    Wb = Wb.reshape(3 * m, 3 * m)
    zw = zw.ravel()

    def evaluate(r, BJ=None):
        B, J = _dipoles(r, Mm, k0) if BJ is None else BJ
        return Wb @ B.ravel() - zw, Wb @ J.reshape(-1, 3)

    e, Jw = evaluate(r, None if at_r0 is None else at_r0[1:])
    cost = float(e @ e)
    dof = max(int(axis_mask(np.asarray(cov, dtype=float)[idx]).sum()), 1)  # informative axes
    rms0 = math.sqrt(cost / dof)
    lam = 0.0  # Gauss-Newton first (warm start); damped as Levenberg-Marquardt if a step fails
    for _ in range(max_iter):
        if not math.isfinite(cost):
            break
        A = Jw.T @ Jw
        g = Jw.T @ e
        dA = A.diagonal().copy()
        while True:
            Al = A.copy()
            if lam:
                Al.flat[::4] += lam * dA  # A + lam diag(A)
            step = _solve(Al, g)
            step = -step if step is not None else np.full(3, np.nan)
            if np.isfinite(step).all():
                en, Jn = evaluate(r + step)
                cn = float(en @ en)
            else:
                cn = math.inf
            if cn <= cost or lam > 1e12:
                break
            lam = max(10.0 * lam, 1e-3)
        if not cn <= cost:
            break
        lam /= 10.0
        # converged: the step is below 1e-4 of the fix's std (Mahalanobis), or no decrease
        small = float(step @ A @ step) < 1e-8 or cost - cn <= 1e-14 * cost
        r, e, Jw, cost = r + step, en, Jn, cn
        if small:
            break
    return r, math.sqrt(cost / dof), rms0, Jw, len(idx)


def frame_from_dock(x, d, R_BM) -> np.ndarray:
    """R_AD (3, 3): dock frame D -> the window's frame A (body B, or the magnetometer M with
    ``R_BM``, gtsam.Rot3 or None) at poses x = T_WB, d = T_WD."""
    R_AD = x.rotation().matrix().T @ d.rotation().matrix()
    return R_AD if R_BM is None else R_BM.matrix().T @ R_AD


def window_fix(x, d, b, cov, valid, r_pred: np.ndarray, beacon: Beacon, R_BM, params):
    """Window-only position r (3,) [m, D] at a keyframe with poses x = T_WB, d = T_WD
    (gtsam.Pose3, attitude held), or None when it should not be used: not finite, a poor
    fit (whitened RMS >= ``params.reacquire_max_rms``) or a prediction already consistent
    with the window (RMS at r_pred <= ``params.reacquire_min_rms``; far from the beacon one
    window is too coarse for a 1 cm prior). ``R_BM`` (gtsam.Rot3 or None) for frame M."""
    R_AD = frame_from_dock(x, d, R_BM)
    r, rms, rms0 = window_position(b, cov, valid, R_AD, r_pred, beacon)
    if not (np.isfinite(r).all() and rms < params.reacquire_max_rms and rms0 > params.reacquire_min_rms):
        return None
    return r


def window_nis(b: np.ndarray, cov: np.ndarray, valid: np.ndarray, R_AD: np.ndarray,
               r: np.ndarray, P_r: np.ndarray, beacon: Beacon) -> tuple[float, int]:
    """(NIS, dof) of a window (b (n, 3) [T] in A, cov (n, 3, 3) [T^2] incl. the model floor)
    at the predicted r (3,) [m, D] with position covariance P_r (3, 3) [m^2, D]; dof counts
    the axes that carry information (:func:`~emfusion.frontend.measurements.axis_mask`)."""
    return _nis(_model_corrected(b, R_AD, r, beacon), cov, valid, R_AD, r, P_r, beacon)[:2]


def _nis(b, cov, valid, R_AD, r, P_r, beacon: Beacon):
    """:func:`window_nis` (b already model-corrected), also returning (idx, B, J):
    :func:`_dipoles` at r for the coils idx used (the gate's fit starts there)."""
    b = np.asarray(b, dtype=float)
    idx = np.flatnonzero(np.asarray(valid) & np.isfinite(b).all(axis=1))
    m = len(idx)
    Bd, Jd = _dipoles(np.asarray(r, dtype=float), _moments(beacon)[idx], MU0 * beacon.mu_r / (4.0 * np.pi))
    Jm = (R_AD @ Jd).reshape(-1, 3)
    y = (b[idx] - Bd @ R_AD.T).ravel()
    S = Jm @ P_r @ Jm.T
    S.reshape(m, 3, m, 3)[np.arange(m), :, np.arange(m), :] += np.asarray(cov, dtype=float)[idx]
    x = _solve(S, y)
    dof = int(axis_mask(np.asarray(cov, dtype=float)[idx]).sum())
    return (float(y @ x) if x is not None else float("inf")), dof, (idx, Bd, Jd)


def fix_cov(b, cov, valid, R_AD, r, rms, beacon: Beacon) -> np.ndarray | None:
    """Gauss-Newton covariance (3, 3) [m^2, D] of a window-only fix at r, scaled by the
    window's variance factor max(1, SSR / (m - 3)); None with fewer than two coils."""
    idx = np.flatnonzero(np.asarray(valid) & np.all(np.isfinite(b), axis=1))
    if len(idx) < 2:  # one coil vector: a 1-D family of positions
        return None
    J = dipole_fields(r, beacon)[1][idx]
    _idx, W, _zw = _whitened(b, cov, valid, R_AD)
    m = int(axis_mask(np.asarray(cov, dtype=float)[idx]).sum())
    return _gn_cov(np.einsum("nij,njk->nik", W, J).reshape(-1, 3), len(idx), rms, m)


def _gn_cov(Jw: np.ndarray, n: int, rms: float, m: int | None = None) -> np.ndarray | None:
    """:func:`fix_cov` from the whitened Jacobian Jw (3 n, 3) of n coils at the fix; m:
    the informative components (default 3 n; fewer with axes lost to saturation)."""
    try:
        c = np.linalg.inv(Jw.T @ Jw)
    except np.linalg.LinAlgError:
        return None
    m = 3 * n if m is None else m
    return 0.5 * (c + c.T) * (max(1.0, rms**2 * m / (m - 3)) if m > 3 else 1.0)


class WindowGate:
    """Chi-square gate on each field window at the prediction, and confirmed re-acquisition.

    A window whose NIS at the predicted position (covariance: the last emitted one) exceeds
    the ``gate_prob`` quantile gives no factor: a fading signal (leaving the range) fits a
    position further out perfectly and would otherwise drag the state there. After
    ``max_rejections`` rejections in a row the prediction is not trusted: a window-only fix
    (two or more coils, whitened RMS < ``reacquire_max_rms``) is taken once the fix of the
    previous rejected window, moved by the IMU's displacement since, agrees with it within
    3 sigma + ``reacquire_confirm_m`` (the EKF peer's rule, emfusion.filter.reacquire).
    """

    def __init__(self, params, beacon: Beacon) -> None:
        from scipy.stats import chi2

        self.p = params
        self.beacon = beacon
        self._scaled = None  # (cfg, coil scales) of a beacon not built yet (set_scales)
        self._q = {m: float(chi2.ppf(params.gate_prob, m)) for m in (3, 6, 9, 12)}
        self.rejected = 0
        self.rms0 = 0.0  # whitened RMS of the last window at the prediction
        self.pending = None  # (fix in W, vehicle position in W, fix cov in W)

    @property
    def beacon(self) -> Beacon:
        """The beacon the gate predicts with (built on first use after :meth:`set_scales`)."""
        if self._scaled is not None:
            from emfusion.smoother.calibration import scaled_beacon

            self._beacon = scaled_beacon(*self._scaled)
            self._scaled = None
        return self._beacon

    @beacon.setter
    def beacon(self, beacon: Beacon) -> None:
        self._beacon, self._scaled = beacon, None

    def set_scales(self, cfg, scales: np.ndarray) -> None:
        """Predict with ``cfg.beacon``'s coil moments times ``scales`` (n,) from now on
        (the beacon is built when next used: the estimates change at every update, the
        gate is asked at every window)."""
        self._scaled = (cfg, np.array(scales, dtype=float))

    def screen(self, x, d, b, cov, valid, r_pred, P_r, R_BM, counts, after_gap: bool = False):
        """("accept" | "reject" | "reacquire", window-only fix r (3,) [m, D] or None, its
        covariance (3, 3) or None) for a window at a keyframe with poses x = T_WB, d = T_WD;
        cov must include the model-error floor. Accepted: the fix's Mahalanobis distance to
        the prediction passes the chi-square gate (a faded window fits a position tens of
        cm further out); without a fix (one coil), the NIS at the prediction. ``after_gap``
        (no field for ``reacquire_gap_s``): both, since a partly faded window on the
        returning ramp can pass the fix test alone. (The NIS ignores the attitude
        uncertainty, so it is too strict early in a dive: 2 deg is 3.5 % of the field.)"""
        R_AD = frame_from_dock(x, d, R_BM)
        b = _model_corrected(b, R_AD, r_pred, self.beacon)
        nis, m, at_pred = _nis(b, cov, valid, R_AD, r_pred, P_r, self.beacon)
        r, rms, self.rms0, Jw, n = _fit(b, cov, valid, R_AD, r_pred, self.beacon, at_r0=at_pred)
        # = fix_cov(b, cov, valid, R_AD, r, rms, beacon), from the fit's last Jacobian at r
        # (no window-only fix from fewer than MIN_FIX_COMPONENTS informative components)
        c = (_gn_cov(Jw, n, rms, m) if n >= 2 and m >= MIN_FIX_COMPONENTS and np.isfinite(r).all()
             else None)
        if c is not None and not rms < self.p.reacquire_max_rms:
            c = None
        d2 = 0.0
        if c is not None:
            e = r - r_pred
            try:
                d2 = float(e @ np.linalg.solve(P_r + c, e))
            except np.linalg.LinAlgError:
                d2 = float("inf")
        if log.isEnabledFor(logging.DEBUG):  # (its arguments cost more than the check)
            log.debug("window NIS %.1f (%d), fix %.1f cm off (d2 %.1f), std %.1f cm", nis, m,
                      100 * float(np.linalg.norm(r - r_pred)), d2, 100 * np.sqrt(np.trace(P_r)))
        nis_ok = nis <= self.threshold(m)
        if (d2 <= self._q[3] and (nis_ok or not after_gap)) if c is not None else nis_ok:
            self.rejected = 0
            return "accept", (r if c is not None else None), c
        counts["window_gated"] += 1
        self.rejected += 1
        if c is None:
            self.pending = None
            return "reject", None, None
        if self.confirm(x, d, r, c, counts) and self.rejected >= self.p.max_rejections:
            self.rejected = 0
            return "reacquire", r, c
        return "reject", None, None

    def threshold(self, m: int) -> float:
        """Chi-square gate of an m-dimensional NIS at ``gate_prob`` (m < 3 or not a multiple
        of 3: axes lost to saturation)."""
        q = self._q.get(m)
        if q is None:
            from scipy.stats import chi2

            q = self._q[m] = float(chi2.ppf(self.p.gate_prob, max(m, 1)))
        return q

    def confirm(self, x, d, r: np.ndarray, c: np.ndarray, counts) -> bool:
        """True if the previous fix (remembered by the last call), moved by the IMU's
        displacement since, agrees with this one (r, c in D at poses x, d)."""
        R_WD = d.rotation().matrix()
        now = (np.asarray(d.transformFrom(r)), np.asarray(x.translation()), R_WD @ c @ R_WD.T)
        pend, self.pending = self.pending, now
        if pend is None:
            return False
        dist = float(np.linalg.norm(now[0] - (pend[0] + now[1] - pend[1])))
        tol = 3.0 * float(np.sqrt(np.trace(now[2] + pend[2]))) + self.p.reacquire_confirm_m
        if dist > tol:
            counts["reacquire_unconfirmed"] += 1
            return False
        return True


def _prior(sm, k: int, x, d, r: np.ndarray, c: np.ndarray):
    """Soft prior D_k -> X_k at r (attitude free): translation covariance c (3, 3) [m^2, D]
    expressed in T_DB's tangent (body axes), floored at ``reacquire_sigma_m``."""
    T = gtsam.Pose3(d.between(x).rotation(), r)
    R = T.rotation().matrix()
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3)
    cov[3:, 3:] = R.T @ c @ R + np.eye(3) * sm.p.reacquire_sigma_m**2
    sm.state.pending.add(gtsam.BetweenFactorPose3(D(k), X(k), T, gtsam.noiseModel.Gaussian.Covariance(cov)))


def _prior_cov(sm, k: int) -> np.ndarray:
    """Covariance (3, 3) [m^2, D] of the predicted r at keyframe k before its window: the
    predictor's anchor when that is keyframe k (the newest emitted estimate may be an IMU
    prediction up to a keyframe spacing newer, its covariance grown since, which made the
    gate accept faded windows), else the newest estimate's, grown by the coast noise."""
    a = sm.pred.anchor
    if a is not None and a.t_ns == sm.times[k] and a.cov is not None:
        sm.counts["gate_prior_anchor"] += 1
        e = make_estimate(a.t_ns, a.x, a.d, a.v, float(a.h[0]), a.cov.take(XD, 0).take(XD, 1), math.inf)
        return e.cov[:3, :3]
    last = sm.log.last
    P_r = last.cov[:3, :3] if last is not None else np.eye(3) * 1e-4
    dt = (sm.times[k] - last.t_ns) * 1e-9 if last is not None else 0.0
    return P_r + np.eye(3) * (sm.p.gap_accel_sigma**2 * max(dt, 0.0) ** 3 / 3.0)


def _floored(sm, b: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """cov (n, 3, 3) [T^2] plus the model-error floor (field_rel_floor |b_i|)^2 I per coil."""
    floor = sm.p.field_rel_floor**2 * (b * b).sum(axis=1)
    return cov + np.where(np.isfinite(b).all(axis=1), floor, 0.0)[:, None, None] * _I3


def weak_consistent(sm, k: int, x, d, b, cov, weak: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``weak`` (n,) if those coils' NIS at r (3,) [m, D] passes the gate (the position
    covariance at keyframe k), else all False: a weak coil adds information only where it
    agrees with what the strong coils and the IMU say."""
    R_AD = frame_from_dock(x, d, sm.builder.R_BM)
    nis, m = window_nis(b, _floored(sm, b, cov), weak, R_AD, r, _prior_cov(sm, k), sm.gate.beacon)
    if nis <= sm.gate.threshold(m):
        return weak
    sm.counts["weak_coils_gated"] += 1
    return np.zeros_like(weak)


def screen(sm, k: int, x, d, b, cov, valid, r_pred: np.ndarray, v=None):
    """Screen one window (frame M) at keyframe k of the online smoother ``sm``: r (3,) [m, D]
    to attach its factors at, or None (gated out). ``v``: the new keyframe's values (not in
    iSAM2 yet; a re-fix moves X_k there). Gate, then (after a field gap) :func:`window_fix`."""
    b, cov = np.asarray(b, dtype=float), np.asarray(cov, dtype=float)
    ci = _floored(sm, b, cov)
    P_r = _prior_cov(sm, k)
    lt = sm.state.last_field_t
    gap = lt is not None and (sm.times[k] - lt) * 1e-9 > sm.p.reacquire_gap_s
    verdict, r, c = sm.gate.screen(x, d, b, ci, valid, r_pred, P_r, sm.builder.R_BM, sm.counts, gap)
    if verdict == "reject":
        return None
    if verdict == "accept":
        if (r is None or not gap or sm.gate.rms0 <= sm.p.reacquire_min_rms):  # prediction consistent: no re-fix
            sm.gate.pending = None
            return r_pred
        if not sm.gate.confirm(x, d, r, c, sm.counts):  # a window on the returning ramp
            # may be partly faded: held out until the next window's fix agrees with its own
            sm.counts["window_unconfirmed"] += 1
            return None
        sm.counts["refix"] += 1
    else:
        sm.counts["reacquired"] += 1
        sm.state.reacquire_next = True
    log.info("%s at keyframe %d: %.1f mm from the prediction", verdict, k, 1e3 * float(np.linalg.norm(r - r_pred)))
    if v is not None:
        sm.counts["reinit"] += 1
        v.update(X(k), gtsam.Pose3(x.rotation(), d.transformFrom(r)))
    _prior(sm, k, x, d, r, c)
    return r
