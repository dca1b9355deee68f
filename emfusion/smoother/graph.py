"""Factor-graph assembly shared by the online (iSAM2) and batch smoothers: :class:`GraphBuilder`
(keys: :mod:`emfusion.smoother.keys`; tuning: :mod:`emfusion.smoother.params`; keyframe
stamps: :mod:`emfusion.smoother.schedule`).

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

import gtsam
import numpy as np

from emfusion.config import Config
from emfusion.factors.dipole import choose_model, coil_model, make_dipole_factor
from emfusion.factors.heave import (
    HeaveParams,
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
from emfusion.factors.window import CoilTerm, make_window_factor, make_window_slope_factor
from emfusion.frontend.measurements import axis_mask
from emfusion.geometry import rpy_to_matrix
from emfusion.io.estimates import ros_cov_to_gtsam
from emfusion.smoother.calibration import Q_KEY, OnlineCalibration, S
from emfusion.smoother.keys import M_KEY, O_KEY, B, D, H, V, X
from emfusion.smoother.params import SmootherParams, resolve

log = logging.getLogger(__name__)

ARUCO_HUBER_K = 10.0  # Huber threshold of marker sightings, whitened norm of the 6-D error
SIGHTING_ACCEL = 0.5  # m/s^2: acceleration left out when a sighting is moved to its keyframe
SIGHTING_RATE = 0.1  # rad/s: turn rate left out likewise


def pose_prior_gtsam(r_D: np.ndarray, R_DB: np.ndarray,
                     cov_ros: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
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
            cfg.imu,
            accel_noise_density=math.hypot(cfg.imu.accel_noise_density, params.gap_accel_sigma)))
        g2 = cfg.imu.gyro_noise_density**2
        self.coast_params.setGyroscopeCovariance(np.diag(
            [g2 + params.gap_gyro_sigma**2, g2 + params.gap_gyro_sigma**2,
             g2 + params.gap_yaw_sigma**2]))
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
        sv = self.p.velocity_prior_sigma or (
            self.p.hover_sigma if self.p.hover_s > 0 else self.vmax)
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
        # by keyword: pybind finds the overload 3x faster
        vals.insert(j=B(k), constant_bias=prev["b"])
        vals.insert(D(k), prev["d"])
        vals.insert(H(k), heave_value(hp, prev))
        return g, vals

    # ------------------------------------------------------------- measurements
    def field_factors(self, k: int, b: np.ndarray, cov: np.ndarray, valid: np.ndarray,
                      r_hint: np.ndarray, frame: str = "M") -> tuple[list, int]:
        """(factors, coils measured) of one window (b (n, 3), cov (n, 3, 3), valid (n,)) on
        keyframe k: one window factor (:mod:`emfusion.factors.window`) for the coils of a
        magnetometer-frame window, one dipole factor per coil for a world-frame one."""
        out, terms = [], []
        beacon = self.cfg.beacon
        cache: dict = {}  # the dipole's error at r_hint, the same for every coil
        world = frame in ("W", "H")
        for i in range(len(beacon.coils)):
            if not valid[i] or not np.isfinite(b[i]).all():
                continue
            # model-error floor: near the beacon the fields are ~1000x the noise, so 0.1 %
            # model errors (dipole vs coil, window averaging, dock tilt) are sigmas
            ci = np.asarray(cov[i], dtype=float)
            ax = axis_mask(ci)
            if not ax.any():  # (every axis lost to saturation: nothing to add)
                continue
            if self.p.field_rel_floor > 0:  # on the informative axes' field
                bi = b[i][ax]
                ci = ci + (self.p.field_rel_floor**2 * float(bi @ bi)) * np.diag(ax.astype(float))
            # the configured model is the truth; with "loop", use the dipole where it is
            # indistinguishable (10x cheaper)
            model = ("dipole" if beacon.model == "dipole"
                     else choose_model(r_hint, beacon, ci, self.p.loop_ratio, cache))
            self.models_used[model] += 1
            if world:  # (fields the front end rotated into W: no misalignment in them)
                out.append(make_dipole_factor(X(k), D(k), i, b[i], ci, beacon, model=model,
                                              robust=self.p.robust, k=self.p.robust_k, frame="W",
                                              key_scale=self._scale_key(i)))
            else:
                terms.append(CoilTerm(coil_model(beacon, i, model), b[i], ci, self._scale_key(i),
                                      coil=i))
        if terms:
            out.append(make_window_factor(X(k), D(k), terms, self.p.robust, self.p.robust_k,
                                          **self._misalignment()))
        return out, len(out) if world else len(terms)

    def slope_factors(self, ka: int, kb: int, span: float, slope: np.ndarray, cov: np.ndarray,
                      valid: np.ndarray, r_hint: np.ndarray) -> tuple[list, int]:
        """([the window-slope factor], coils in it) (slope (n, 3) [T], cov (n, 3, 3) [T^2], valid (n,); frame
        M) of the valid coils between keyframes ka and kb, ``span`` half windows apart; with
        calibration on the calibration variables too, as the field factors. ([], 0) if no coil."""
        terms = []
        beacon = self.cfg.beacon
        cache: dict = {}
        for i in range(len(beacon.coils)):
            if not valid[i] or not np.isfinite(slope[i]).all():
                continue
            ci = np.asarray(cov[i], dtype=float)
            if self.p.slope_rel_floor > 0:
                ci = ci + (self.p.slope_rel_floor**2 * float(slope[i] @ slope[i])) * np.eye(3)
            model = ("dipole" if beacon.model == "dipole"
                     else choose_model(r_hint, beacon, ci, self.p.loop_ratio, cache))
            terms.append(CoilTerm(coil_model(beacon, i, model), slope[i], ci, self._scale_key(i),
                                  span=span, coil=i))
        if not terms:
            return [], 0
        return [make_window_slope_factor(X(ka), D(ka), X(kb), D(kb), terms, self.p.robust,
                                         self.p.robust_k, **self._misalignment())], len(terms)

    def _scale_key(self, i: int) -> int | None:
        """Coil i's moment-scale key under online calibration, else None."""
        return S(i) if self.calib is not None and i in self.calib.coils else None

    def _misalignment(self) -> dict:
        """The window factors' misalignment: the variable Q under calibration with it, else
        the configured R_BM (the calibration's prior mean when Q is held fixed)."""
        if self.calib is None:
            return {"R_BM": self.R_BM}
        if self.calib.has_q:
            return {"key_misalignment": Q_KEY}
        return {"R_BM": self.calib.R_BM0}

    def depth_factor(self, k: int, depth_m: float, sigma_m: float | None = None):
        return make_depth_factor(X(k), float(depth_m), sigma_m or self.depth_sigma,
                                 key_origin_depth=O_KEY)

    def origin_prior(self, depth_m: float, z_WB: float):
        """Weak prior on O: the first depth plus the vehicle's height in W at that keyframe."""
        noise = gtsam.noiseModel.Isotropic.Sigma(1, self.p.origin_depth_sigma)
        return gtsam.PriorFactorVector(O_KEY, np.array([depth_m + z_WB]), noise)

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
