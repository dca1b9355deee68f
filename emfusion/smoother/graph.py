"""Factor-graph assembly shared by the online (iSAM2) and batch smoothers.

Variables per keyframe k (stamp t_k, int64 ns): X_k = T_WB (Pose3), V_k world velocity of
B (Vector3, m/s), B_k IMU bias (ConstantBias), D_k = T_WD (Pose3) and H_k the dock's heave
rate (Vector1, m/s, oscillator model). One global O (Vector1, m): the depth of W's origin
below the surface (the dock's depth at the handshake), created with the first depth factor;
with the oscillator heave model and ``HeaveParams.mean_depth``, one global M (Vector1, m):
the dock's mean depth in W (z_WD = M + heave; W is the dock at the handshake, so M is minus
the heave at that instant).
W is the dock frame at the handshake, so keyframe 0 sits at the handshake stamp and D_0 is
anchored to the identity.

Factors: keyframe 0 gets the dock anchor, a heave-rate prior, the ArUco handshake prior
(BetweenFactorPose3 D_0 -> X_0), a velocity prior (hovering, std = the speed limit) and the
turn-on bias prior. Each new keyframe gets a CombinedImuFactor from the previous one, the
dock model (attitude random walk + level prior, x/y Gauss-Markov about the handshake
position or a random walk, heave oscillator about M), and the world speed limit. Field
windows are attached to the keyframe at the stamp they represent (the window centre):
the keyframe schedule contains the measurement grid, so nothing inherits a delay. Depth is
the pressure interpolated to the keyframe stamp. Later marker sightings give ArUco priors.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from emfusion.config import Config
from emfusion.errors import EstimationError
from emfusion.factors.dipole import choose_model, make_dipole_factor
from emfusion.factors.field_slope import make_slope_factor
from emfusion.factors.heave import (
    HeaveParams,
    heave_from_config,
    make_dock_anchor,
    make_dock_between,
    make_dock_level_prior,
    make_dock_xy_factor,
    make_heave_factor,
    make_heave_rate_prior,
    make_mean_depth_prior,
)
from emfusion.factors.imu import bias_prior, imu_params, make_imu_factor
from emfusion.factors.motion import (
    depth_sigma,
    make_aruco_factor,
    make_depth_factor,
    make_speed_limit_factor,
)
from emfusion.factors.sighting import make_sighting_factor
from emfusion.geometry import rpy_to_matrix
from emfusion.io.estimates import ros_cov_to_gtsam
from emfusion.smoother.calibration import OnlineCalibration

log = logging.getLogger(__name__)

O_KEY = gtsam.symbol("o", 0)
M_KEY = gtsam.symbol("m", 0)  # the dock's mean depth in W (heave oscillator about it)
ARUCO_HUBER_K = 10.0  # Huber threshold of marker sightings, whitened norm of the 6-D error
SIGHTING_ACCEL = 0.5  # m/s^2: acceleration left out when a sighting is moved to its keyframe
SIGHTING_RATE = 0.1  # rad/s: turn rate left out likewise


def X(k: int) -> int:
    return gtsam.symbol("x", k)


def V(k: int) -> int:
    return gtsam.symbol("v", k)


def B(k: int) -> int:
    return gtsam.symbol("b", k)


def D(k: int) -> int:
    return gtsam.symbol("d", k)


def H(k: int) -> int:
    return gtsam.symbol("h", k)


def keyframe_keys(k: int) -> tuple[int, ...]:
    return X(k), V(k), B(k), D(k), H(k)


@dataclass(frozen=True)
class SmootherParams:
    """Smoother tuning (SI). Defaults are the ones the benchmarks use.

    keyframe_dt_s: spacing of the estimates (field-window centres are added to it);
    online_keyframe_dt_s / batch_keyframe_dt_s: keyframe spacing of the online / batch graph;
    lag_s: fixed lag of the online smoother (variables older are marginalised; inf =
    never); robust/robust_k: loss on field factors; loop_ratio: :func:`choose_model`
    threshold; attach_tol_s: a measurement further than this from every keyframe is
    attached to the nearest one with a warning; field_timeout_s: no field factor for this
    long -> health flag IMU_ONLY; valid_max_std_m: position std above this -> not valid.
    The batch smoother's initialisation pass uses min(lag_s, batch_lag_s).
    ``heave`` (the dock model) None: :func:`resolve` takes it from the config's ``[dock]``.
    """

    keyframe_dt_s: float = 0.1
    # keyframe spacing of the online graph (plus the window centres); its estimates keep
    # keyframe_dt_s by IMU prediction from the newest keyframe (smoother.predict). 0.25 s:
    # the window centres and ends, so a window's factors join the update of the keyframe at
    # its end (0.5 s, centres only, needs an extra update per window: about the same CPU,
    # docking seeds 1 / 3 RMSE 45.0 / 43.1 mm vs 45.2 / 42.0; 0.1 s: 1.6x the CPU, 45.1 / 42.0)
    online_keyframe_dt_s: float = 0.25
    lag_s: float = 5.0
    robust: str | None = "huber"
    robust_k: float | None = None
    loop_ratio: float = 0.1
    # std of the speed-limit hinge [m/s]; 0.02 was so stiff that a velocity knocked off by an
    # IMU outage at 1.4 m could not be pulled back through the hinge's kink (docking, online:
    # never recovered, 24 cm RMSE -> back in 5 s, 12 cm); no effect on clean dives (inactive)
    speed_sigma: float = 0.1
    velocity_prior_sigma: float | None = None  # None: the configured speed limit
    origin_depth_sigma: float = 1.0
    attach_tol_s: float = 0.002
    field_timeout_s: float = 2.0
    valid_max_std_m: float = 0.1
    relinearize_threshold: float = 0.05
    relinearize_skip: int = 1
    marginalise_every_s: float = 5.0  # block: 1 s cost 33 ms each second, 2 s 10 ms, 5 s p99 8 ms
    wildfire_threshold: float = 1e-6
    field_rel_floor: float = 0.01  # model-error floor: cov += (rel |b_i|)^2 I per coil
    # window-slope factors where [frontend] slope_factors is on: in this smoother
    # (slope_factors) and in the batch smoother's graph (batch_slope_factors; docking seeds
    # 1-4, benchmarks/window_slope.md: online 0-0.3 m 5.5 -> 2.9 mm, 0.3-0.6 m 6.8 -> 5.8;
    # batch unchanged at 1.6x its CPU); floor relative to the slope, cov += (rel |X'_i|)^2 I
    # (the field model's error is mostly common to the window's keyframes; 0.005-0.05 gave
    # the same RMSE); the keyframes tied: window start to end (True) or centre to end (the
    # field's curvature biases that one: online 0.3-0.6 m 4.5 -> 5.9 mm, seed 1)
    slope_factors: bool = True
    batch_slope_factors: bool = False
    slope_rel_floor: float = 0.02
    slope_from_start: bool = True
    residual_windows: bool = True  # use windows flagged only for a high fit residual
    reacquire_gap_s: float = 1.0  # a field window after a longer gap gets extra iterations
    reacquire_iterations: int = 4
    reacquire_sigma_m: float = 0.01  # std of the re-acquisition position prior
    reacquire_min_rms: float = 10.0  # ... only if the prediction is this far off (whitened RMS)
    reacquire_max_rms: float = 30.0  # whitened RMS for accepting a window-only re-fix
    gate_prob: float = 1 - 1e-6  # online: chi-square gate on each window's NIS at the prediction
    max_rejections: int = 2  # ... after this many in a row, confirmed window-only re-fixes
    reacquire_confirm_m: float = 0.1  # two consecutive fixes agree within 3 sigma + this
    imu_gap_s: float = 0.05  # an IMU sample is held at most this long; beyond: coasting
    gap_accel_sigma: float = 0.1  # coasting: vehicle acceleration as white noise [m/s^2/sqrt(Hz)]
    gap_gyro_sigma: float = 0.1  # coasting: roll/pitch rate as white noise [rad/s/sqrt(Hz)]
    gap_yaw_sigma: float = 0.01  # coasting: yaw rate (body z) as white noise [rad/s/sqrt(Hz)]
    diverge_speed_factor: float = 5.0  # online: |V| above this x the speed limit -> reset
    hover_s: float = 1.0  # keyframes this close to the handshake get a hover velocity prior
    hover_sigma: float = 0.01  # m/s, std of that prior (levels roll/pitch via gravity)
    cov_every: int = 5  # online: joint (X, D) marginal every n keyframes (and after fields)
    batch_lag_s: float = 2.0  # lag of the batch smoother's fixed-lag initialisation pass
    # keyframe spacing of the batch graph; its output keeps keyframe_dt_s by IMU prediction
    # (smoother.interpolate): 10-minute docking 37.9 -> 20.8 s CPU, RMSE equal (11.1 mm)
    batch_keyframe_dt_s: float = 0.25
    batch_cov_every: int = 5  # batch: joint marginal every n keyframes (reused in between;
    # 10-min dive: marginals 23.5 -> 11.9 s, dynamic batch NEES 0.61 -> 0.57)
    heave: HeaveParams | None = None  # dock model; None: from the config's [dock] section
    calibrate: bool = False  # moment scales + R_BM as global variables (smoother.calibration)

    def __post_init__(self) -> None:
        for name in ("cov_every", "batch_cov_every", "max_rejections"):
            n = getattr(self, name)
            if not (isinstance(n, int) and n >= 1):
                raise EstimationError(f"SmootherParams.{name} must be an int >= 1, got {n}")
        for name in ("keyframe_dt_s", "online_keyframe_dt_s", "lag_s", "speed_sigma", "origin_depth_sigma",
                     "attach_tol_s", "field_timeout_s", "valid_max_std_m", "marginalise_every_s",
                     "batch_lag_s", "batch_keyframe_dt_s"):
            if not getattr(self, name) > 0:
                raise EstimationError(f"SmootherParams.{name} must be > 0, got {getattr(self, name)}")


def resolve(params: SmootherParams | None, cfg: Config) -> SmootherParams:
    """``params`` (default: SmootherParams()) with the dock model from ``cfg.dock`` if unset."""
    p = params or SmootherParams()
    return p if p.heave is not None else dataclasses.replace(p, heave=heave_from_config(cfg.dock))


class Schedule:
    """Keyframe stamps: t_start, then the union of a regular grid and measurement grids.

    Grids are (origin_ns, period_ns); ``after(t)`` returns the first scheduled stamp > t.
    Deterministic, so the online engine knows in advance where windows will be centred.
    """

    def __init__(self, t_start_ns: int, grids: list[tuple[int, int]]) -> None:
        self.t_start = int(t_start_ns)
        self.grids = [(int(o), int(p)) for o, p in grids if p > 0]
        if not self.grids:
            raise EstimationError("keyframe schedule needs at least one grid with period > 0")

    @classmethod
    def keyframes(cls, t0_ns: int, dt_ns: int, measurement_grid: tuple[int, int] | None) -> Schedule:
        """Keyframes every dt_ns from t0 plus the window centres (origin_ns, period_ns)
        (one grid when the centres lie on the regular one)."""
        if measurement_grid is None:
            return cls(t0_ns, [(t0_ns, dt_ns)])
        if int(measurement_grid[1]) % dt_ns == 0:  # window centres lie on the regular grid
            return cls(t0_ns, [(int(measurement_grid[0]), dt_ns)])
        return cls(t0_ns, [(t0_ns, dt_ns), (int(measurement_grid[0]), int(measurement_grid[1]))])

    def after(self, t_ns: int) -> int:
        best = None
        for o, p in self.grids:
            n = (int(t_ns) - o) // p + 1
            c = o + n * p
            best = c if best is None or c < best else best
        return int(best)

    def times(self, t_end_ns: int) -> np.ndarray:
        out = [self.t_start]
        while True:
            t = self.after(out[-1])
            if t > t_end_ns:
                break
            out.append(t)
        return np.array(out, dtype=np.int64)


def pose_prior_gtsam(r_D: np.ndarray, R_DB: np.ndarray, cov_ros: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
    """(T_DB, covariance in GTSAM's tangent (rotation, translation; body frame))."""
    R = np.asarray(R_DB, dtype=float)
    T = gtsam.Pose3(gtsam.Rot3(R), np.asarray(r_D, dtype=float))
    c = ros_cov_to_gtsam(np.asarray(cov_ros, dtype=float), R)
    return T, 0.5 * (c + c.T)


class GraphBuilder:
    """Creates the factors and initial values of keyframes; holds no optimiser state."""

    def __init__(self, cfg: Config, params: SmootherParams) -> None:
        self.cfg = cfg
        self.p = params = resolve(params, cfg)
        self.pim_params = imu_params(cfg.imu)
        # over an IMU outage: the vehicle's acceleration and turn rate as white noise; roll and
        # pitch (gravity makes them observable again) freer than the heading, which a hovering
        # vehicle holds and which the fields at 1.4 m barely see (with the heading as free as
        # roll, a 1 s outage let the batch optimum slip 10 deg in yaw there: 3.5 -> 9.8 cm)
        self.coast_params = imu_params(dataclasses.replace(
            cfg.imu, accel_noise_density=math.hypot(cfg.imu.accel_noise_density, params.gap_accel_sigma)))
        g2 = cfg.imu.gyro_noise_density**2
        self.coast_params.setGyroscopeCovariance(np.diag(
            [g2 + params.gap_gyro_sigma**2, g2 + params.gap_gyro_sigma**2, g2 + params.gap_yaw_sigma**2]))
        R_BM = rpy_to_matrix(*np.deg2rad(cfg.magnetometer.misalignment_rpy_deg))
        self.R_BM = None if np.allclose(R_BM, np.eye(3)) else gtsam.Rot3(R_BM)
        self.depth_sigma = depth_sigma(cfg.depth)
        self.vmax = cfg.limits.max_speed_m_s
        self.models_used: dict[str, int] = {"dipole": 0, "loop": 0}
        self.has_mean = params.heave.model == "oscillator" and params.heave.mean_depth
        self.calib = OnlineCalibration(cfg) if params.calibrate else None

    # ---------------------------------------------------------------- keyframes
    def first(self, handshake) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Factors and values of keyframe 0 at the handshake (W = D_0)."""
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        T_DB, cov = pose_prior_gtsam(handshake.r_D, handshake.R_DB, handshake.cov)
        hp = self.p.heave
        g.add(make_dock_anchor(D(0), hp))
        g.add(make_heave_rate_prior(H(0), hp))
        if self.has_mean:
            g.add(make_mean_depth_prior(M_KEY, hp))
            v.insert(M_KEY, np.zeros(1))
        g.add(make_aruco_factor(D(0), X(0), T_DB, cov))
        sv = self.p.velocity_prior_sigma or (self.p.hover_sigma if self.p.hover_s > 0 else self.vmax)
        g.add(gtsam.PriorFactorVector(V(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sv)))
        g.add(bias_prior(B(0), self.cfg.imu))
        g.add(make_speed_limit_factor(V(0), self.vmax, self.p.speed_sigma))
        if self.calib is not None:
            self.calib.add_priors(g, v)
        v.insert(X(0), T_DB)
        v.insert(V(0), np.zeros(3))
        v.insert(B(0), gtsam.imuBias.ConstantBias())
        v.insert(D(0), gtsam.Pose3())
        v.insert(H(0), np.zeros(hp.state_dim))
        return g, v

    def next(self, k: int, dt_s: float, pim, prev: dict, since_start_s: float = math.inf
             ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Factors linking keyframe k-1 -> k over dt_s and k's predicted initial values.

        ``prev`` holds the current estimates of keyframe k-1: x (Pose3), v (3,), b
        (ConstantBias), d (Pose3), h (float). ``since_start_s`` (keyframe time minus the
        handshake) <= ``hover_s`` adds the hover prior V_k = 0 (std ``hover_sigma``): the
        vehicle hovers at the handshake, so the accelerometer levels roll and pitch (the
        ArUco handshake attitude is only good to ~2 deg, i.e. 0.3 m/s^2 of gravity leak).
        """
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        hp = self.p.heave
        g.add(make_imu_factor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), pim, B(k)))
        g.add(make_dock_between(D(k - 1), D(k), dt_s, hp))
        g.add(make_dock_level_prior(D(k), hp))
        if hp.xy_model == "stationary":
            g.add(make_dock_xy_factor(D(k - 1), D(k), dt_s, hp))
        if hp.model == "oscillator":
            g.add(make_heave_factor(D(k - 1), H(k - 1), D(k), H(k), dt_s, hp,
                                    M_KEY if self.has_mean else None))
        else:
            g.add(gtsam.BetweenFactorVector(H(k - 1), H(k), np.zeros(1),
                                            gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
        g.add(make_speed_limit_factor(V(k), self.vmax, self.p.speed_sigma))
        if since_start_s <= self.p.hover_s:
            g.add(gtsam.PriorFactorVector(V(k), np.zeros(3),
                                          gtsam.noiseModel.Isotropic.Sigma(3, self.p.hover_sigma)))
        nav = pim.predict(gtsam.NavState(prev["x"], prev["v"]), prev["b"])
        vals.insert(X(k), nav.pose())
        vals.insert(V(k), np.asarray(nav.velocity()))
        vals.insert(j=B(k), constant_bias=prev["b"])  # by keyword: pybind finds the overload 3x faster
        vals.insert(D(k), prev["d"])
        vals.insert(H(k), heave_value(hp, prev))
        return g, vals

    # ------------------------------------------------------------- measurements
    def field_factors(self, k: int, b: np.ndarray, cov: np.ndarray, valid: np.ndarray,
                      r_hint: np.ndarray, frame: str = "M") -> list:
        """Dipole-field factors of one window (b (n, 3), cov (n, 3, 3), valid (n,)) on keyframe k."""
        out = []
        beacon = self.cfg.beacon
        for i in range(len(beacon.coils)):
            if not valid[i] or not np.isfinite(b[i]).all():
                continue
            # model-error floor: near the beacon the fields are ~1000x the noise, so 0.1 %
            # model errors (dipole vs coil, window averaging, dock tilt) are sigmas
            ci = np.asarray(cov[i], dtype=float)
            if self.p.field_rel_floor > 0:
                ci = ci + (self.p.field_rel_floor**2 * float(b[i] @ b[i])) * np.eye(3)
            # the configured model is the truth; with "loop", use the dipole where it is
            # indistinguishable (10x cheaper)
            model = ("dipole" if beacon.model == "dipole"
                     else choose_model(r_hint, beacon, ci, self.p.loop_ratio))
            self.models_used[model] += 1
            if self.calib is not None:
                out.append(self.calib.factor(X(k), D(k), i, b[i], ci, model, self.p.robust,
                                             self.p.robust_k, "W" if frame in ("W", "H") else "M"))
                continue
            out.append(make_dipole_factor(X(k), D(k), i, b[i], ci, beacon, model=model,
                                          robust=self.p.robust, k=self.p.robust_k,
                                          R_BM=self.R_BM, frame="W" if frame in ("W", "H") else "M"))
        return out

    def slope_factors(self, ka: int, kb: int, span: float, slope: np.ndarray, cov: np.ndarray,
                      valid: np.ndarray, r_hint: np.ndarray) -> list:
        """Window-slope factors (slope (n, 3) [T], cov (n, 3, 3) [T^2], valid (n,)) between
        keyframes ka and kb, ``span`` half windows apart (frame M)."""
        out = []
        beacon = self.cfg.beacon
        for i in range(len(beacon.coils)):
            if not valid[i] or not np.isfinite(slope[i]).all():
                continue
            ci = np.asarray(cov[i], dtype=float)
            if self.p.slope_rel_floor > 0:
                ci = ci + (self.p.slope_rel_floor**2 * float(slope[i] @ slope[i])) * np.eye(3)
            model = ("dipole" if beacon.model == "dipole"
                     else choose_model(r_hint, beacon, ci, self.p.loop_ratio))
            out.append(make_slope_factor(X(ka), D(ka), X(kb), D(kb), i, slope[i], ci, beacon,
                                         span=span, model=model, robust=self.p.robust,
                                         k=self.p.robust_k, R_BM=self.R_BM))
        return out

    def depth_factor(self, k: int, depth_m: float, sigma_m: float | None = None):
        return make_depth_factor(X(k), float(depth_m), sigma_m or self.depth_sigma, key_origin_depth=O_KEY)

    def origin_prior(self, depth_m: float, z_WB: float):
        """Weak prior on O: the first depth plus the vehicle's height in W at that keyframe."""
        return gtsam.PriorFactorVector(O_KEY, np.array([depth_m + z_WB]),
                                       gtsam.noiseModel.Isotropic.Sigma(1, self.p.origin_depth_sigma))

    def aruco_factor(self, k: int, r_D: np.ndarray, R_DB: np.ndarray, cov_ros: np.ndarray,
                     offset_s: float = 0.0):
        """ArUco prior D_k -> X_k. A sighting ``offset_s`` (sighting minus keyframe time)
        away is moved to its stamp by keyframe k's velocities (:mod:`emfusion.factors.sighting`):
        covariance + (0.5 a dt^2)^2 per axis for the unmodelled acceleration (a = 0.5 m/s^2)
        and + (w dt)^2 per rotation axis for the turn rate (w = 0.1 rad/s)."""
        T_DB, cov = pose_prior_gtsam(r_D, R_DB, cov_ros)
        # Huber on the norm of the whole whitened 6-D error (GTSAM's Robust model): the
        # scalar 95 %-efficiency k = 1.345 downweighted every consistent sighting (its norm is
        # ~2.4); k = 10 keeps full weight up to 10 sigma and still caps a flipped pose
        # (docking, online: 49.3 / 35.5 / 34.2 -> 42.4 / 29.9 / 26.9 mm on seeds 1 / 3 / 6)
        if not offset_s:
            return make_aruco_factor(D(k), X(k), T_DB, cov, robust="huber", k=ARUCO_HUBER_K)
        cov = cov.copy()
        cov[:3, :3] += np.eye(3) * (SIGHTING_RATE * offset_s) ** 2
        cov[3:, 3:] += np.eye(3) * (0.5 * SIGHTING_ACCEL * offset_s**2) ** 2
        return make_sighting_factor(D(k), X(k), V(k), H(k), T_DB, cov, offset_s, robust="huber",
                                    k=ARUCO_HUBER_K)


def heave_value(hp: HeaveParams, st: dict) -> np.ndarray:
    """Heave variable H (``hp.state_dim``,) of keyframe estimates ``st``: its "hv" (the whole
    vector) if it has the right size, else (h, 0, ...)."""
    hv = st.get("hv")
    if hv is not None and len(hv) == hp.state_dim:
        return np.asarray(hv, dtype=float)
    out = np.zeros(hp.state_dim)
    out[0] = st["h"]
    return out


def relative_pose(x: gtsam.Pose3, d: gtsam.Pose3) -> gtsam.Pose3:
    """T_DB = T_WD^-1 T_WB."""
    return d.between(x)


def relative_cov(x: gtsam.Pose3, d: gtsam.Pose3, joint: np.ndarray) -> np.ndarray:
    """Covariance of T_DB = D^-1 X (GTSAM tangent) from the joint (12, 12) of (X, D).

    xi_T = xi_X - Ad(T^-1) xi_D (right perturbations).
    """
    T = d.between(x)
    J = np.hstack([np.eye(6), -T.inverse().AdjointMap()])
    c = J @ joint @ J.T
    return 0.5 * (c + c.T)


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


def is_finite_pose(p: gtsam.Pose3) -> bool:
    return bool(np.isfinite(p.matrix()).all())


def angle_deg(R: np.ndarray) -> float:
    c = (np.trace(R) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
