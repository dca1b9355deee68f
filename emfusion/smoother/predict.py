"""IMU prediction of a keyframe's state to a later stamp, with its covariance.

Shared by the online smoother (estimates between its sparse keyframes, strictly causal:
the newest keyframe's estimate plus the IMU samples up to the output stamp) and the batch
output (:mod:`emfusion.smoother.interpolate`: the smoothed keyframe before each stamp).

State of an anchor (keyframe k at t_k): X = T_WB (Pose3), V (m/s, W), B (bias, accel then
gyro), D = T_WD (Pose3), H (the heave variable of :mod:`emfusion.factors.heave`, nh =
``HeaveParams.state_dim`` entries, H[0] the heave rate, m/s, W), with a (21 + nh, 21 + nh)
covariance in GTSAM's tangent layout (X rot, X trans (body), V, B acc, B gyro, D rot,
D trans (dock body), H),
the layout of :mod:`emfusion.smoother.marginals`. The dock's mean depth m (W) is taken as
known (its uncertainty enters through (Phi_zz - 1) sigma_m, < 10 % of sigma_m over 0.5 s).

Vehicle (preintegration Delta R, Delta p, Delta v over dt at the anchor's bias):
R_j = R_i dR, p_j = p_i + v_i dt + g dt^2 / 2 + R_i dp, v_j = v_i + g dt + R_i dv
(``PreintegratedCombinedMeasurements.predict``). First-order propagation (right
perturbations): th_j = dR^T th_i - dt bg, p_j = dR^T (p_i - [dp]x th_i - dt^2/2 ba
+ dt^3/6 [f]x bg) + dt R_j^T v, v_j = v - R_i [dv]x th_i - R_i (dt ba - dt^2/2 [f]x bg)
(f = dv / dt, the mean specific force in frame i; bias Jacobians to leading order in dt),
plus the preintegration noise (``preintMeasCov``: th, p, v, ba, bg in frame i).
Dock: attitude held, x/y Gauss-Markov (or random walk), (z - m, H) through the heave
oscillators' transition T = A^-1 Phi(dt) A (A: :func:`~emfusion.factors.heave.state_map`,
Phi block-diagonal, the heave factor's model; or a z random walk), process noise
A^-1 Q A^-T from the dock model (:mod:`emfusion.factors.heave`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from emfusion.errors import EstimationError
from emfusion.factors.heave import HeaveParams, state_map, sum_transition
from emfusion.factors.imu import GRAVITY, integrate_imu, make_preintegrated

XR, XT, VV, BA, BG, DR, DT = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                              slice(12, 15), slice(15, 18), slice(18, 21))
H0 = 21  # first column of H
XD = np.r_[0:6, 15:21]  # (X, D) inside the anchor layout
_G = np.array([0.0, 0.0, GRAVITY])
_I3 = np.eye(3)
_G0 = np.eye(15)


def skews(p: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
    """(3, 9): [p]x | [v]x | [v / dt]x (one array build for the three)."""
    x, y, z = p.tolist()
    a, b, c = v.tolist()
    u, w, q = a / dt, b / dt, c / dt
    return np.array([[0.0, -z, y, 0.0, -c, b, 0.0, -q, w],
                     [z, 0.0, -x, c, 0.0, -a, q, 0.0, -u],
                     [-y, x, 0.0, -b, a, 0.0, -w, u, 0.0]])


@dataclass
class Anchor:
    """A keyframe's estimate: t_ns, x (Pose3), v (3,), b (ConstantBias), d (Pose3), h (nh,)
    (the heave variable H; h[0] the heave rate [m/s]), m (dock mean depth in W [m]), cov
    (21 + nh, 21 + nh) (module layout) or None."""

    t_ns: int
    x: gtsam.Pose3
    v: np.ndarray
    b: gtsam.imuBias.ConstantBias
    d: gtsam.Pose3
    h: np.ndarray
    m: float
    cov: np.ndarray | None


@dataclass
class Prediction:
    """Predicted state at t_ns: x, v, d, h as in :class:`Anchor`; cov (21 + nh, 21 + nh), and
    noise (same shape): its part from the process noise since the anchor (IMU, dock model)."""

    t_ns: int
    x: gtsam.Pose3
    v: np.ndarray
    d: gtsam.Pose3
    h: np.ndarray
    cov: np.ndarray
    noise: np.ndarray | None = None

    @property
    def joint_xd(self) -> np.ndarray:
        """(12, 12) joint covariance of (X, D), the order of :func:`make_estimate`."""
        return self.cov.take(XD, 0).take(XD, 1)


class DockModel:
    """Mean and first-order transition of the dock (D, H) over dt, from :class:`HeaveParams`."""

    def __init__(self, hp: HeaveParams) -> None:
        self.hp = hp
        self.nh = hp.state_dim
        self._cache: dict[int, tuple] = {}
        self._d = None  # the last dock pose predicted from, and its (Rot3, R, t)
        self._d_parts: tuple = ()

    def terms(self, dt_ns: int) -> tuple:
        """(T, Qx) (1 + nh, 1 + nh): transition and noise of (z - m, H) in W; translation
        transition diag(a, a, T_zz) and noise diag(Q_xy, Q_xy, Qx_zz) in W [m^2]; rotation
        noise (3, 3) [rad^2], over dt_ns."""
        c = self._cache.get(dt_ns)
        if c is None:
            hp, dt = self.hp, dt_ns * 1e-9
            if hp.xy_model == "stationary":
                a = math.exp(-dt / hp.xy_tau_s)
                qxy = hp.xy_sigma_m**2 * (1.0 - a * a)
            else:
                a, qxy = 1.0, hp.xy_random_walk**2 * dt
            if hp.model == "oscillator":
                Phi, Q = sum_transition(hp.oscillators, dt)
                A = state_map(len(hp.oscillators))
                Ai = np.linalg.inv(A)
                T, Qx = Ai @ Phi @ A, Ai @ Q @ Ai.T
            else:  # z random walk; H is not a dock state then (held)
                T, Qx = np.eye(2), np.diag([hp.z_random_walk**2 * dt, 0.0])
            rot = np.diag(np.array([hp.roll_pitch_random_walk**2, hp.roll_pitch_random_walk**2,
                                    hp.yaw_random_walk**2]) * dt)
            c = self._cache[dt_ns] = (T, 0.5 * (Qx + Qx.T), np.diag([a, a, T[0, 0]]),
                                      np.diag([qxy, qxy, Qx[0, 0]]), rot)
        return c

    def predict(self, d: gtsam.Pose3, h: np.ndarray, m: float, dt_ns: int, F: np.ndarray,
                Qn: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
        """Predicted (D, H); fills the dock rows of F and Qn (21 + nh square; the attitude
        block of F is expected to be the identity already)."""
        T, Qx, A, QW, rot = self.terms(dt_ns)
        if d is not self._d:  # constant per anchor: convert once
            R = d.rotation().matrix()
            self._d = d
            self._d_parts = (d.rotation(), R, d.translation().tolist(), R.T, R[2], R[2][:, None])
        # rz = e_z^T R (d z_W / d dock body translation)
        rot3, R, (tx, ty, tz), Rt, rz, rzc = self._d_parts
        x = np.concatenate(([tz - m], h))
        x_new = T @ x
        t_new = np.array([A[0, 0] * tx, A[1, 1] * ty, m + x_new[0]])
        F[18:21, 18:21] = Rt @ A @ R
        # outer products by broadcasting (= np.outer, without its wrapper)
        F[18:21, H0:] = rzc * T[0, 1:]
        F[H0:, 18:21] = T[1:, 0, None] * rz
        F[H0:, H0:] = T[1:, 1:]
        Qn[15:18, 15:18] = rot
        Qn[18:21, 18:21] = Rt @ QW @ R
        Qn[18:21, H0:] = q = rzc * Qx[0, 1:]
        Qn[H0:, 18:21] = q.T
        Qn[H0:, H0:] = Qx[1:, 1:]
        return gtsam.Pose3(rot3, t_new), x_new[1:]


class Predictor:
    """IMU (and dock model) prediction from an :class:`Anchor` to later stamps.

    ``pim_params`` / ``coast_params``: preintegration parameters of normal IMU data and of
    an outage (a sample held longer than ``gap_ns``: the coast reading, bias-corrected
    constant velocity and attitude, integrated with the wider coast noise). Stamps passed
    to :meth:`predict` must not decrease for one anchor; IMU arrays are (N,) int64 ns and
    (N, 3) gyro [rad/s], accel [m/s^2] in B, and must cover [t_anchor, t] (the sample in
    force at t_anchor first).
    """

    def __init__(self, pim_params, coast_params, heave: HeaveParams, gap_ns: int) -> None:
        self.pim_params = pim_params
        self.coast_params = coast_params
        self.dock = DockModel(heave)
        self.ns = H0 + self.dock.nh  # state dimension
        self._F0 = np.eye(self.ns)  # template of the transition (V, B, dock attitude: identity)
        self.gap_ns = int(gap_ns)
        self.anchor: Anchor | None = None
        self._pim = None
        self._t_pim = 0
        self._coasting = False

    def set_anchor(self, a: Anchor) -> None:
        """Predict from ``a`` from now on (a new preintegration if its stamp changed; a new
        bias estimate at the same stamp is applied by GTSAM's first-order bias correction)."""
        old = self.anchor
        self.anchor = a
        if old is None or old.t_ns != a.t_ns:
            self._pim = None
        # constant per anchor (the hot path of :meth:`predict` converts them once)
        self._nav_i = gtsam.NavState(a.x, a.v)
        self._Ri = a.x.rotation().matrix()

    def preintegrated(self, t_ns: int, imu_t, imu_g, imu_a):
        """The anchor's preintegration over [t_anchor, t_ns] (integrated incrementally)."""
        a = self.anchor
        t = int(t_ns)
        if not len(imu_t):
            raise EstimationError(f"no IMU samples to predict to {t} ns")
        if self._pim is None or t < self._t_pim:
            self._pim = make_preintegrated(self.pim_params, a.b)
            self._t_pim, self._coasting = a.t_ns, False
        if t > self._t_pim:
            tp = self._t_pim
            lo = max(int(imu_t.searchsorted(tp, side="right")) - 1, 0)  # the sample in force
            hi = int(imu_t.searchsorted(t, side="left"))
            ts = imu_t[lo:hi].tolist()  # (Python ints: a few samples, no small-array overhead)
            first = 1 if ts and ts[0] <= tp else 0  # (else the first sample holds back to tp)
            ends = ts[first:] + [t]
            # as imu_gap
            holds = [e - s for e, s in zip(ends, [ts[0] if first else tp] + ends[:-1])]
            if not self._coasting and max(holds) > self.gap_ns:
                # an outage: the whole interval with the coast noise (as the keyframe factor)
                self._pim = make_preintegrated(self.coast_params, a.b)
                tp, self._coasting = a.t_ns, True
                lo = max(int(imu_t.searchsorted(tp, side="right")) - 1, 0)
            if self._coasting:
                b = a.b
                coast = (a.x.rotation().unrotate(_G) + b.accelerometer(), b.gyroscope())
                integrate_imu(self._pim, imu_t[lo:hi + 1], imu_g[lo:hi + 1], imu_a[lo:hi + 1],
                              tp, t, self.gap_ns, coast)
            else:  # zero-order hold of each sample (integrate_imu without a gap, inlined)
                dts = [h * 1e-9 for h in holds]
                dts[0] = (ends[0] - tp) * 1e-9
                # rows as Python lists: the binding converts them faster than array rows
                acc, gyr = imu_a[lo:hi].tolist(), imu_g[lo:hi].tolist()
                if not first:  # the sample in force at tp also holds back to tp
                    acc.insert(0, imu_a[lo].tolist())
                    gyr.insert(0, imu_g[lo].tolist())
                integrate = self._pim.integrateMeasurement
                for ak, gk, dt in zip(acc, gyr, dts, strict=True):
                    integrate(ak, gk, dt)
            self._t_pim = t
        return self._pim

    @property
    def coasting(self) -> bool:
        """True if the current preintegration uses the coast parameters (an IMU outage)."""
        return self._coasting

    def predict(self, t_ns: int, imu_t, imu_g, imu_a, b: gtsam.imuBias.ConstantBias | None = None
                ) -> Prediction:
        """State and (21 + nh, 21 + nh) covariance at t_ns (>= the anchor's stamp); ``b``: bias to
        predict with (default the anchor's; first-order corrected by GTSAM)."""
        a = self.anchor
        t = int(t_ns)
        cov = a.cov if a.cov is not None else np.zeros((self.ns, self.ns))
        if t == a.t_ns:
            return Prediction(t, a.x, np.asarray(a.v, float), a.d, a.h, cov)
        pim = self.preintegrated(t, imu_t, imu_g, imu_a)
        nav = pim.predict(self._nav_i, a.b if b is None else b)
        dt = pim.deltaTij()
        dRt = pim.deltaRij().matrix().T
        Ri = self._Ri
        x_j = nav.pose()
        Rj = x_j.rotation().matrix()
        # [dp]x | [dv]x | [f]x (f = dv / dt, the mean specific force over the interval, frame
        # i) side by side, each product with dR^T and R_i in one matmul
        S = skews(pim.deltaPij(), pim.deltaVij(), dt)
        dS, iS = dRt @ S, Ri @ S[:, 3:]
        F = self._F0.copy()  # identity blocks: V, B, D attitude
        F[0:3, 0:3] = dRt
        F[0, 12] = F[1, 13] = F[2, 14] = -dt
        F[3:6, 0:3] = -dS[:, 0:3]
        F[3:6, 3:6] = dRt
        F[3:6, 6:9] = dt * Rj.T
        F[3:6, 9:12] = (-0.5 * dt * dt) * dRt
        F[3:6, 12:15] = (dt**3 / 6.0) * dS[:, 6:9]
        F[6:9, 0:3] = -iS[:, 0:3]
        F[6:9, 9:12] = -dt * Ri
        F[6:9, 12:15] = (0.5 * dt * dt) * iS[:, 3:6]
        # preintegration noise (th, p, v, ba, bg in frame i) into (X rot, X trans, V, B)
        G = _G0.copy()
        G[3:6, 3:6] = dRt
        G[6:9, 6:9] = Ri
        Qn = np.zeros((self.ns, self.ns))
        Qn[:15, :15] = G @ pim.preintMeasCov() @ G.T
        d_j, h_j = self.dock.predict(a.d, a.h, a.m, t - a.t_ns, F, Qn)
        P = F @ cov @ F.T + Qn
        return Prediction(t, x_j, np.asarray(nav.velocity(), float), d_j, h_j, 0.5 * (P + P.T), Qn)


def anchor_cov(marginals, k: int) -> np.ndarray:
    """(21 + nh, 21 + nh) joint covariance of keyframe k's (X, V, B, D, H) in the module
    layout from an iSAM2 / Marginals object (JointMarginal blocks read by key)."""
    from emfusion.smoother.keys import B, D, H, V, X

    keys = (X(k), V(k), B(k), D(k), H(k))
    jm = marginals.jointMarginalCovariance(gtsam.KeyVector(list(keys)))
    hh = jm.at(keys[4], keys[4])
    nh = hh.shape[0]
    full = jm.fullMatrix()  # blocks in the order of the keys asked for (checked: else by key)
    if full.shape == (H0 + nh, H0 + nh) and np.array_equal(full[H0:, H0:], hh) \
            and np.array_equal(full[9:15, 15:21], jm.at(keys[2], keys[3])):
        return full
    sl = (slice(0, 6), VV, slice(9, 15), slice(15, H0), slice(H0, H0 + nh))
    out = np.empty((H0 + nh, H0 + nh))
    for i, ki in enumerate(keys):
        for j in range(i, len(keys)):
            blk = jm.at(ki, keys[j])
            out[sl[i], sl[j]] = blk
            if j != i:
                out[sl[j], sl[i]] = blk.T
    return out
