"""Tuning of the online and batch smoothers (:class:`SmootherParams`, SI units)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gtsam
import numpy as np

from emfusion.config import Config
from emfusion.errors import ArgumentError
from emfusion.factors.heave import HeaveParams, heave_from_config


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
    Raises :class:`~emfusion.errors.ArgumentError` (a ValueError) for a value out of range.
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
    # iSAM2 relinearises a variable once its update passes this (rad, m, m/s, ...), and the
    # positions of X and D once theirs passes relinearize_position_m [m]: near the beacon the
    # field bends within millimetres (3 % per mm at 0.1 m, more beside a winding), and with
    # 0.05 m a state 1-3 cm off its linearisation point drifted away in contact while still
    # accepting windows (independent bench seed 14: online inside 0.3 m 31.6 -> 3.5 mm)
    relinearize_threshold: float = 0.05
    relinearize_position_m: float | None = 0.005  # None: relinearize_threshold for all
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
    # field's curvature biases that one: online 0.3-0.6 m 4.5 -> 5.9 mm, seed 1); with
    # calibrate, on the calibration variables (independent bench seeds 9 / 12, loop model,
    # online 0-0.3 m 10.4 -> 8.3 / 7.2 -> 5.0 mm)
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
    # a keyframe or estimate at stamp s is made when the IMU reaches s + stamp_wait_s, with
    # the inputs stamped <= s (later ones are held until their stamp is processed): the
    # magnetometer sample at s that completes a field window can arrive just after the IMU's
    # (it does in the simulator's recordings), and without the wait its window took a
    # second iSAM2 update 1 output step later (120 s docking, `run`: 720 -> 480 updates;
    # 600 s: 27.2 -> 23.5 s CPU with the near iteration below). 20 ms covers magnetometers
    # of 50 Hz and faster; every estimate comes that much later.
    stamp_wait_s: float = 0.02
    # a keyframe update that brings field windows with the vehicle predicted within this
    # range of the beacon [m] gets a second iSAM2 (Gauss-Newton) step: the field bends within
    # millimetres there, and one step per window fell short when the window stopped coming
    # in an update of its own (own docking seeds 1-4, `run`, 0-0.3 m mean 2.00 -> 2.28 mm
    # with one step, 1.97 with the second; 45-55 of 600 keyframes per 150 s dive); 0: never
    near_iteration_m: float = 0.6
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
    # moment scales + R_BM as global variables (smoother.calibration); None: wherever the
    # config gives them a prior (Coil.moment_sigma, Magnetometer.misalignment_sigma_deg).
    # Independent bench, 20 seeds, medians per range bin 0-0.3/0.3-0.6/0.6-1.0/1.0-1.5 m
    # (benchmarks/independent.md): online 4.3/9.5/20.0/44.7 -> 4.1/6.4/19.9/36.1 mm, batch
    # 3.2/8.7/14.1/19.8 -> 0.9/3.1/7.1/13.4 mm
    calibrate: bool | None = None

    def __post_init__(self) -> None:
        for name in ("cov_every", "batch_cov_every", "max_rejections"):
            n = getattr(self, name)
            if not (isinstance(n, int) and n >= 1):
                raise ArgumentError(f"SmootherParams.{name} must be an int >= 1, got {n}")
        for name in ("keyframe_dt_s", "online_keyframe_dt_s", "lag_s", "speed_sigma",
                     "origin_depth_sigma",
                     "attach_tol_s", "field_timeout_s", "valid_max_std_m", "marginalise_every_s",
                     "batch_lag_s", "batch_keyframe_dt_s"):
            if not getattr(self, name) > 0:
                raise ArgumentError(f"SmootherParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("stamp_wait_s", "near_iteration_m"):
            if not getattr(self, name) >= 0:
                raise ArgumentError(f"SmootherParams.{name} must be >= 0, got {getattr(self, name)}")
        if self.relinearize_position_m is not None and not self.relinearize_position_m > 0:
            raise ArgumentError(f"SmootherParams.relinearize_position_m must be > 0 or None, "
                                f"got {self.relinearize_position_m}")


def has_priors(cfg: Config) -> bool:
    """True if the config leaves some hardware to calibrate (a moment or misalignment prior)."""
    return (any(c.moment_sigma > 0 for c in cfg.beacon.coils)
            or any(s > 0 for s in cfg.magnetometer.misalignment_sigma_deg))


def resolve(params: SmootherParams | None, cfg: Config) -> SmootherParams:
    """``params`` (default: SmootherParams()) with what it leaves to the config filled in:
    the dock model from ``cfg.dock`` and ``calibrate`` from :func:`has_priors`."""
    p = params or SmootherParams()
    if p.heave is None:
        p = dataclasses.replace(p, heave=heave_from_config(cfg.dock))
    if p.calibrate is None:
        p = dataclasses.replace(p, calibrate=has_priors(cfg))
    return p


def isam2_params(p: SmootherParams) -> gtsam.ISAM2Params:
    """The online smoother's iSAM2 parameters: relinearisation thresholds per variable type
    (``relinearize_threshold``, the positions of X and D at ``relinearize_position_m``),
    ``relinearize_skip`` and Gauss-Newton with ``wildfire_threshold``."""
    ip = gtsam.ISAM2Params()
    th, tp = p.relinearize_threshold, p.relinearize_position_m
    if tp is None or tp == th:
        ip.setRelinearizeThreshold(th)
    else:
        m = gtsam.ISAM2ThresholdMap()
        pose = np.array([th] * 3 + [tp] * 3)  # Pose3 tangent: rotation, then translation
        m.insert(("x", pose))
        m.insert(("d", pose))
        dims = {"v": 3, "b": 6, "h": p.heave.state_dim, "o": 1, "m": 1, "q": 3, "s": 1}
        for c, n in dims.items():
            m.insert((c, np.full(n, th)))
        ip.setRelinearizeThreshold(m)
    ip.relinearizeSkip = p.relinearize_skip
    gn = gtsam.ISAM2GaussNewtonParams()
    # biases (1e-3 m/s^2) are below the default wildfire threshold (1e-3): without this,
    # their updates stop propagating and consecutive biases jump (50 sigma)
    gn.setWildfireThreshold(p.wildfire_threshold)
    ip.setOptimizationParams(gn)
    return ip
