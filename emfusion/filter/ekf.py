"""Error-state EKF on the smoother's inputs: the conventional-fusion peer of the smoother.

Nominal state (SI, docs/data-contract.md frames, W = dock frame at the handshake): vehicle position
p = p_WB and world velocity v = v_WB (m, m/s), attitude R = R_WB, accelerometer and gyro
biases b_a (m/s^2), b_g (rad/s) in B, dock position p_WD (z is the heave, m), dock heave
rate (m/s), dock yaw psi_D (rad; the dock's roll and pitch are taken as zero) and the
depth O of W's origin below the surface (m, initialised on the first depth).

Error state (21): dp, dv, dtheta (right perturbation R = R_hat Exp(dtheta), in B), db_a,
db_g, dp_WD, dheave_rate, dpsi_D, dO. Its covariance lives in a
``filterpy.kalman.ExtendedKalmanFilter`` (prediction with F and Q, Joseph-form updates);
the error is injected into the nominal state and reset to zero after every update.

Process model: IMU strapdown with zero-order hold (each sample holds until the next, as in
the smoother's preintegration), gravity (0, 0, -9.81); continuous noise densities from
:class:`emfusion.config.Imu`; the dock's x/y and yaw random walks and the heave oscillator
(:func:`emfusion.factors.heave.oscillator_transition`) from
:class:`emfusion.factors.heave.HeaveParams`. Field update: the smoother's measurement
b_M,i = R_BM^T R_WB^T R_WD B_i(r), r = R_WD^T (p_WB - p_WD), B_i and dB_i/dr from
:mod:`emfusion.physics.beacon`, all valid coils of a window stacked, with a relative
model-error floor, a window variance factor, gating, Huber weights, re-acquisition and an
iterated (IEKF) update: :mod:`emfusion.filter.field` and :mod:`emfusion.filter.reacquire`.
Over IMU gaps longer than ``imu_gap_s`` the state coasts (:meth:`ErrorStateEKF.coast`:
constant velocity and attitude, grown covariance) instead of holding the last sample.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from emfusion.config import Config
from emfusion.errors import ArgumentError
from emfusion.factors.heave import HeaveParams, heave_from_config, oscillator_transition
from emfusion.factors.imu import GRAVITY
from emfusion.factors.motion import depth_sigma
from emfusion.filter.field import field_update
from emfusion.filter.state import BA, BG, DH, DIM, DO, DP, DY, DZ, EZ, P_, TH, V_, chi2_gate
from emfusion.geometry import matrix_to_quat, rot_z, skew, so3_exp
from emfusion.physics.beacon import coil_field_jacobians, coil_fields

log = logging.getLogger(__name__)

G_W = np.array([0.0, 0.0, -GRAVITY])


def _exp_small(v: np.ndarray) -> np.ndarray:
    """SO(3) exponential (Rodrigues) with Python scalars: the per-sample hot path."""
    x, y, z = v.tolist()
    t2 = x * x + y * y + z * z
    if t2 < 1e-12:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    return np.array([[1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
                     [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
                     [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)]])


@dataclass(frozen=True)
class FilterParams:
    """Filter tuning (SI). Defaults mirror :class:`emfusion.smoother.params.SmootherParams`.

    gate_prob: a window whose NIS (and, with ``iterations`` > 1, whose iterated cost)
    exceeds the chi-square quantile at this probability (dof = 3 x valid coils) is
    rejected; a window no position fits alone (whitened RMS > ``reacquire_max_rms``) too.
    Re-acquisition (:mod:`emfusion.filter.reacquire`): after ``max_rejections`` rejected
    windows in a row, or while the position std exceeds ``reacquire_std_m`` (then only if
    the fix is at least twice as precise), the position is reset to the window-only fix
    once two consecutive fixes agree within 3 sigma + ``reacquire_confirm_m``.
    field_rel_floor: relative model-error floor, cov_i += (floor |b_i|)^2 I (the smoother's
    ``field_rel_floor``); variance_factor_windows: R is scaled by the median a-posteriori
    variance factor of the window-only fits of the last this many consistent windows
    (0: off); iterations: IEKF iterations per field window (1 = plain EKF); imu_gap_s: an
    IMU sample older than this is not held: the state coasts with the vehicle's
    acceleration std ``gap_accel_sigma`` (m/s^2) and turn-rate std ``gap_gyro_sigma``
    (rad/s) as white noise; huber_k: per-coil innovation norm (whitened by
    its innovation covariance) above which that coil's R is inflated by (d / k); 3.37 is
    the 99 % point of a 3-dof chi; speed_limit: soft |v| <= v_max pseudo-measurement
    (std ``speed_sigma``) at every output stamp; valid_max_std_m: outputs with a larger
    position std are flagged not valid; field_timeout_s: no field update for this long ->
    health flag IMU_ONLY (as the smoother's); cov_step_s: longest covariance step; level_s:
    the mean specific force over the first ``level_s`` after the handshake (the vehicle
    hovers there) levels roll and pitch (std ``level_sigma`` m/s^2); 0 switches it off.
    Raises :class:`~emfusion.errors.ArgumentError` (a ValueError) for a value out of range.
    """

    keyframe_dt_s: float = 0.1
    gate_prob: float = 0.9999
    huber_k: float = 3.37
    max_rejections: int = 3
    reacquire_max_rms: float = 10.0
    reacquire_std_m: float = 0.25
    reacquire_confirm_m: float = 0.1
    field_rel_floor: float = 0.01
    variance_factor_windows: int = 5
    iterations: int = 3
    imu_gap_s: float = 0.05
    gap_accel_sigma: float = 0.1
    gap_gyro_sigma: float = 0.1
    level_s: float = 0.5  # 0: no levelling update after the handshake hover
    level_sigma: float = 0.02
    speed_limit: bool = True
    speed_sigma: float = 0.02
    velocity_prior_sigma: float | None = None  # None: the configured speed limit
    origin_depth_sigma: float = 1.0
    depth_gate_prob: float = 0.9999
    valid_max_std_m: float = 0.1
    field_timeout_s: float = 2.0
    cov_step_s: float = 0.05
    heave: HeaveParams | None = None  # dock model; None: from the config's [dock] section

    def __post_init__(self) -> None:
        for name in ("keyframe_dt_s", "huber_k", "speed_sigma", "origin_depth_sigma",
                     "valid_max_std_m", "cov_step_s", "reacquire_max_rms", "reacquire_std_m",
                     "imu_gap_s", "gap_accel_sigma", "gap_gyro_sigma", "field_timeout_s"):
            if not getattr(self, name) > 0:
                raise ArgumentError(f"FilterParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("gate_prob", "depth_gate_prob"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ArgumentError(f"FilterParams.{name} must be in (0, 1), "
                                    f"got {getattr(self, name)}")
        if (self.iterations < 1 or self.max_rejections < 1 or self.field_rel_floor < 0
                or self.variance_factor_windows < 0):
            raise ArgumentError("FilterParams: iterations and max_rejections must be >= 1, "
                                  "field_rel_floor and variance_factor_windows >= 0")


@dataclass
class Nominal:
    """The nominal (full) state; see the module docstring for frames and units."""

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    ba: np.ndarray
    bg: np.ndarray
    pD: np.ndarray
    heave_rate: float = 0.0
    yaw_D: float = 0.0
    origin_depth: float = float("nan")

    def copy(self) -> Nominal:
        return Nominal(self.p.copy(), self.v.copy(), self.R.copy(), self.ba.copy(),
                       self.bg.copy(), self.pD.copy(), self.heave_rate, self.yaw_D,
                       self.origin_depth)

    @property
    def R_WD(self) -> np.ndarray:
        return rot_z(self.yaw_D)

    @property
    def r_D(self) -> np.ndarray:
        """Magnetometer position in D, m."""
        return self.R_WD.T @ (self.p - self.pD)


class ErrorStateEKF:
    """Error-state EKF of one dive from the handshake ``hs`` (W = D at ``hs.t_ns``)."""

    def __init__(self, cfg: Config, hs, params: FilterParams | None = None,
                 R_BM: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.p = params or FilterParams()
        if self.p.heave is None:
            self.p = replace(self.p, heave=heave_from_config(cfg.dock))
        self.R_MB = np.eye(3) if R_BM is None else np.asarray(R_BM, float).T
        self.beacon = cfg.beacon
        self.vmax = cfg.limits.max_speed_m_s
        self.depth_sigma = depth_sigma(cfg.depth)
        self.ekf = ExtendedKalmanFilter(dim_x=DIM, dim_z=1)
        imu, hp = cfg.imu, self.p.heave
        self._qc = np.zeros(DIM)  # continuous white-noise PSDs per error component
        self._qc[V_] = imu.accel_noise_density**2
        self._qc[TH] = imu.gyro_noise_density**2
        self._qc[BA] = imu.accel_bias_random_walk**2
        self._qc[BG] = imu.gyro_bias_random_walk**2
        self._qc[15:17] = hp.xy_random_walk**2
        self._qc[DY] = hp.yaw_random_walk**2
        R_DB = np.asarray(hs.R_DB, float)
        self.x = Nominal(np.asarray(hs.r_D, float).copy(), np.zeros(3), R_DB.copy(), np.zeros(3),
                         np.zeros(3), np.zeros(3))
        P = np.zeros((DIM, DIM))
        cov = np.asarray(hs.cov, float)  # ROS order: position in D, rotation dphi in D
        T = np.zeros((6, 6))
        T[:3, :3] = np.eye(3)
        T[3:, 3:] = R_DB.T  # dtheta_B = R_BD dphi_D
        c = T @ cov @ T.T
        P[0:3, 0:3], P[0:3, 6:9] = c[:3, :3], c[:3, 3:]
        P[6:9, 0:3], P[6:9, 6:9] = c[3:, :3], c[3:, 3:]
        sv = self.p.velocity_prior_sigma or self.vmax
        P[V_, V_] = np.eye(3) * sv**2
        P[BA, BA] = np.eye(3) * imu.accel_bias_init**2
        P[BG, BG] = np.eye(3) * imu.gyro_bias_init**2
        P[DP, DP] = np.eye(3) * hp.anchor_sigma**2
        P[DH, DH] = (hp.omega * hp.amplitude_m) ** 2
        P[DY, DY] = hp.anchor_sigma**2
        P[DO, DO] = 1.0  # replaced on the first depth
        self.ekf.P = P
        self.ekf.x = np.zeros(DIM)
        self._blk = self._new_block()
        self.counts = {"predict": 0, "cov_steps": 0, "field_updates": 0, "field_rejected": 0,
                       "coils_downweighted": 0, "reacquired": 0, "reacquire_failed": 0,
                       "field_inconsistent": 0, "reacquire_unconfirmed": 0,
                       "field_rejected_iterated": 0, "iekf_iterations": 0,
                       "coast_steps": 0, "weak_coils_gated": 0,
                       "depth_updates": 0, "depth_rejected": 0, "speed_updates": 0,
                       "gravity_updates": 0}
        self.last_nis = float("nan")
        self.rejections = 0  # consecutive rejected windows (re-acquisition after max_rejections)
        self.variance_factors: list[float] = []  # per consistent window with >= 2 coils
        self.scale = 1.0  # the R scale in force (median of the last variance factors)
        self.pending_fix = None  # the last unconfirmed re-acquisition fix

    # ---------------------------------------------------------------- state I/O
    def snapshot(self) -> tuple[Nominal, np.ndarray]:
        self.flush()
        return self.x.copy(), self.ekf.P.copy()

    def restore(self, snap: tuple[Nominal, np.ndarray]) -> None:
        self.x = snap[0].copy()
        self.ekf.P = snap[1].copy()
        self._blk = self._new_block()
        self.ekf.x = np.zeros(DIM)

    # --------------------------------------------------------------- prediction
    def propagate(self, dt: float, gyro: np.ndarray, accel: np.ndarray) -> None:
        """Strapdown over dt [s] with the held IMU sample (rad/s, m/s^2, frame B).

        The nominal state is integrated at the IMU rate (sub-steps of at most 10 ms); the
        covariance in blocks of up to ``cov_step_s`` from the block's summed Jacobians
        (flushed before every update and output), which costs a fraction of a per-sample
        21 x 21 propagation and changes F only by the rotation within one block.
        """
        n = max(1, math.ceil(dt / 0.01 - 1e-9))
        g = np.asarray(gyro, float)
        a = np.asarray(accel, float)
        for _ in range(n):
            self._step(dt / n, g, a)
        if self._blk[0] >= self.p.cov_step_s:
            self.flush()

    def _step(self, dt: float, gyro: np.ndarray, accel: np.ndarray) -> None:
        x = self.x
        w = gyro - x.bg
        a = accel - x.ba
        R = x.R
        aW = R @ a + G_W
        blk = self._blk
        blk[0] += dt
        blk[1] += a * dt
        blk[2] += R * dt
        dR = _exp_small(w * dt)
        blk[3] = blk[3] @ dR
        x.p = x.p + x.v * dt + 0.5 * aW * dt * dt
        x.v = x.v + aW * dt
        x.R = R @ dR
        self.counts["predict"] += 1

    def _new_block(self) -> list:
        return [0.0, np.zeros(3), np.zeros((3, 3)), np.eye(3)]

    def flush(self) -> None:
        """Propagate the covariance (and the dock heave) over the accumulated block."""
        T, a_sum, Rs, dR = self._blk
        if T <= 0.0:
            return
        A = Rs @ skew(a_sum / T)  # sum of R [a]x dt, R and a taken as mean over the block
        self._blk = self._new_block()
        I3 = np.eye(3)
        F = np.eye(DIM)
        F[P_, V_] = I3 * T
        F[P_, TH] = -0.5 * T * A
        F[P_, BA] = -0.5 * T * Rs
        F[V_, TH] = -A
        F[V_, BA] = -Rs
        F[TH, TH] = dR.T
        F[TH, BG] = -I3 * T
        self._predict_cov(T, F, self._qc[3], self._qc[6])

    def _predict_cov(self, T: float, F: np.ndarray, qa: float, qg: float) -> None:
        """Covariance step over T [s] with the IMU block of F given; qa, qg: the PSDs of
        the velocity and attitude noise [m^2/s^3, rad^2/s]; the dock heave is propagated."""
        x, hp, I3 = self.x, self.p.heave, np.eye(3)
        Phi, Qh = oscillator_transition(hp.omega, hp.damping, hp.amplitude_m, round(T, 6))
        F[DZ:DH + 1, DZ:DH + 1] = Phi
        Q = np.diag(self._qc * T)
        Q[P_, P_] = I3 * qa * T**3 / 3.0
        Q[P_, V_] = Q[V_, P_] = I3 * qa * T**2 / 2.0
        Q[V_, V_] = I3 * qa * T
        Q[TH, TH] = I3 * qg * T
        Q[DZ:DH + 1, DZ:DH + 1] = Qh
        zh = Phi @ np.array([x.pD[2], x.heave_rate])
        x.pD = np.array([x.pD[0], x.pD[1], zh[0]])
        x.heave_rate = float(zh[1])
        self.ekf.F, self.ekf.Q = F, Q
        self.ekf.predict()
        self.counts["cov_steps"] += 1

    def coast(self, dt: float) -> None:
        """Bridge an IMU gap of dt [s]: constant velocity and attitude (no stale sample is
        integrated), the vehicle's acceleration and turn rate as white noise of std
        ``gap_accel_sigma`` and ``gap_gyro_sigma`` (added to the sensor PSDs)."""
        self.flush()
        n = max(1, math.ceil(dt / self.p.cov_step_s - 1e-9))
        h = dt / n
        for _ in range(n):
            self.x.p = self.x.p + self.x.v * h
            F = np.eye(DIM)
            F[P_, V_] = np.eye(3) * h
            self._predict_cov(h, F, self._qc[3] + self.p.gap_accel_sigma**2,
                              self._qc[6] + self.p.gap_gyro_sigma**2)
            self.counts["coast_steps"] += 1

    # ------------------------------------------------------------------ updates
    @staticmethod
    def boxplus(x: Nominal, d: np.ndarray) -> Nominal:
        """The nominal state x with the error d (DIM,) injected (a new object)."""
        y = x.copy()
        y.p = x.p + d[P_]
        y.v = x.v + d[V_]
        y.R = x.R @ so3_exp(d[TH])
        y.ba = x.ba + d[BA]
        y.bg = x.bg + d[BG]
        y.pD = x.pD + d[DP]
        y.heave_rate += float(d[DH])
        y.yaw_D += float(d[DY])
        if math.isfinite(x.origin_depth):
            y.origin_depth += float(d[DO])
        return y

    def _inject(self) -> None:
        self.x = self.boxplus(self.x, self.ekf.x)
        self.ekf.x = np.zeros(DIM)

    def update(self, z: np.ndarray, h: np.ndarray, H: np.ndarray, Rm: np.ndarray) -> None:
        """Joseph-form update with measurement z (m,), prediction h (m,), Jacobian H (m, DIM)
        and noise Rm (m, m), then the error injected into the nominal state."""
        self.ekf.update(z, lambda _x: H, lambda _x: h, R=Rm)
        self._inject()

    def field_model(self, x: Nominal | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted coil fields (n, 3) [T] in M and their Jacobians (n, 3, DIM)."""
        x = x or self.x
        R_WD = x.R_WD
        r = x.r_D
        B = coil_fields(r[None], self.beacon)[0]  # (n, 3) in D
        J = coil_field_jacobians(r[None], self.beacon)[0]  # (n, 3, 3)
        R_MD = self.R_MB @ x.R.T @ R_WD
        pred = B @ R_MD.T
        H = np.zeros((len(B), 3, DIM))
        for i in range(len(B)):
            Hp = R_MD @ J[i] @ R_WD.T
            H[i, :, P_] = Hp
            H[i, :, DP] = -Hp
            H[i, :, TH] = self.R_MB @ skew(x.R.T @ R_WD @ B[i])
            H[i, :, DY] = R_MD @ (np.cross(EZ, B[i]) + J[i] @ np.cross(r, EZ))
        return pred, H

    def update_field(self, b: np.ndarray, cov: np.ndarray, valid: np.ndarray) -> bool:
        """One window: b (n, 3) [T] in M, cov (n, 3, 3) [T^2], valid (n,). True if used
        (applied as an update or as a re-acquisition); see :mod:`emfusion.filter.field`."""
        return field_update(self, b, cov, valid)

    def update_depth(self, depth_m: float) -> bool:
        """Depth below the surface [m] at B's origin: depth = O - p_z."""
        self.flush()
        x = self.x
        if not math.isfinite(x.origin_depth):  # weak prior on O from the first depth
            x.origin_depth = float(depth_m) + float(x.p[2])
            P = self.ekf.P
            P[DO, :] = 0.0
            P[:, DO] = 0.0
            P[DO, DO] = self.p.origin_depth_sigma**2
        H = np.zeros((1, DIM))
        H[0, DO], H[0, 2] = 1.0, -1.0
        h = np.array([x.origin_depth - x.p[2]])
        Rm = np.array([[self.depth_sigma**2]])
        y = float(depth_m) - h[0]
        s = float((H @ self.ekf.P @ H.T)[0, 0]) + Rm[0, 0]
        if y * y / s > chi2_gate(self.p.depth_gate_prob, 1):
            self.counts["depth_rejected"] += 1
            return False
        self.update(np.array([float(depth_m)]), h, H, Rm)
        self.counts["depth_updates"] += 1
        return True

    def update_gravity(self, f_B: np.ndarray, sigma: float) -> None:
        """Levelling: mean specific force f_B (3,) [m/s^2] of a hovering vehicle = R^T g_up + b_a.

        sigma [m/s^2] covers the noise of the mean and the vehicle's own acceleration.
        """
        self.flush()
        x = self.x
        h = x.R.T @ np.array([0.0, 0.0, GRAVITY]) + x.ba
        H = np.zeros((3, DIM))
        H[:, TH] = skew(h - x.ba)
        H[:, BA] = np.eye(3)
        self.update(np.asarray(f_B, float), h, H, np.eye(3) * sigma**2)
        self.counts["gravity_updates"] += 1

    def update_speed_limit(self) -> bool:
        """Soft one-sided |v_WB| <= v_max (applied only while the estimate exceeds it)."""
        self.flush()
        v = self.x.v
        s = float(np.linalg.norm(v))
        if not self.p.speed_limit or s <= self.vmax:
            return False
        H = np.zeros((1, DIM))
        H[0, V_] = v / s
        # only when the estimate is confidently above the limit: a hard clamp of an
        # uncertain velocity would cut its correlation with the tilt error
        if s - self.vmax < 3.0 * math.sqrt(float((H @ self.ekf.P @ H.T)[0, 0])):
            return False
        self.update(np.array([self.vmax]), np.array([s]), H, np.array([[self.p.speed_sigma**2]]))
        self.counts["speed_updates"] += 1
        return True

    # ------------------------------------------------------------------- output
    def relative(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r_D (3,), q_DB (4,) xyzw, cov (6, 6) ROS order in D) of the current state.

        dr = R_DW (dp - dp_WD) + [r]x e_z dpsi; dphi_D = R_DB dtheta - e_z dpsi.
        """
        self.flush()
        x = self.x
        R_DW = x.R_WD.T
        r = x.r_D
        R_DB = R_DW @ x.R
        G = np.zeros((6, DIM))
        G[0:3, P_] = R_DW
        G[0:3, DP] = -R_DW
        G[0:3, DY] = np.cross(r, EZ)
        G[3:6, TH] = R_DB
        G[3:6, DY] = -EZ
        c = G @ self.ekf.P @ G.T
        return r, matrix_to_quat(R_DB), 0.5 * (c + c.T)
