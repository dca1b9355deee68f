"""The baseline on a whole dive: the paper's front end, Algorithm 2, estimates for output.

Three rows: ``baseline`` as printed, stamped at the lock-in output time (so it trails a
moving vehicle by the low-pass group delay); ``baseline_lagcomp``, the same solutions with
stamps shifted back by that delay (1.04 s for the paper's filter), to separate lag from
noise; and ``baseline_tracked``, the same LM (lag-compensated) on outputs signed by this
project's carrier-phase tracker, to separate the sign logic from the fusion. Orientation R_DB = Rz(psi)^T R_HB with R_HB from the gyro.
"""

from __future__ import annotations

import numpy as np

from emfusion.baseline.positioning import BaselineOptions, BaselineResult, run_baseline
from emfusion.config import Config
from emfusion.dive import Dive
from emfusion.errors import EstimationError
from emfusion.frontend.attitude import integrate_gyro, interpolate_rotations, usable_imu
from emfusion.frontend.handshake import Handshake
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.frontend.pipeline import baseline_measurements
from emfusion.frontend.theory import group_delay_s
from emfusion.geometry import matrix_to_quat, rot_z
from emfusion.io.estimates import PoseEstimates


def lockin_delay_s(cfg: Config) -> float:
    """Group delay [s] at DC of the configured lock-in low-pass."""
    from emfusion.frontend.bandpass import design_lowpass

    fs = cfg.magnetometer.rate_hz
    return group_delay_s(design_lowpass(cfg.frontend, fs), fs, 0.0)


def to_estimates(res: BaselineResult, dive: Dive, hs: Handshake, label: str,
                 shift_ns: int = 0) -> PoseEstimates:
    """Baseline solutions -> PoseEstimates (ROS covariance order, dock frame)."""
    n = len(res.t_ns)
    t_sol = res.t_ns + shift_ns  # the stamps the solutions were computed at
    ok = usable_imu(dive.imu.t_ns, dive.imu.gyro)
    t_imu = dive.imu.t_ns[ok]
    R_HB_imu = integrate_gyro(t_imu, dive.imu.gyro[ok], hs.R_DB, int(hs.t_ns))
    R_HB = interpolate_rotations(t_imu, R_HB_imu, t_sol) if n else np.zeros((0, 3, 3))
    R_DB = np.einsum("nji,njk->nik", np.array([rot_z(y) for y in res.yaw]).reshape(n, 3, 3), R_HB)
    cov = np.zeros((n, 6, 6))
    cov[:, :3, :3] = res.cov[:, :3, :3]
    cov[:, 3, 3] = cov[:, 4, 4] = hs.cov[3, 3] + hs.cov[4, 4]
    cov[:, 5, 5] = res.cov[:, 3, 3] + hs.cov[5, 5]
    q = matrix_to_quat(R_DB) if n else np.zeros((0, 4))
    return PoseEstimates(res.t_ns, res.r, q, cov, label=label)


def _solve(dive: Dive, cfg: Config, hs: Handshake, fm: FieldMeasurements,
           options: BaselineOptions | None, progress: bool) -> BaselineResult:
    if len(fm) == 0:
        raise EstimationError(f"{dive.source}: no magnetometer samples after the handshake")
    b = np.where(fm.valid[:, :, None], fm.b, np.nan)  # invalid coil -> inactive output
    return run_baseline(cfg, fm.t_ns, b, fm.sigma, hs.r_D, options or BaselineOptions(),
                        progress=progress)


def _lag_compensated(res: BaselineResult, dive: Dive, cfg: Config, hs: Handshake,
                     label: str) -> PoseEstimates:
    shift = round(lockin_delay_s(cfg) * 1e9)
    return to_estimates(
        BaselineResult(res.t_ns - shift, res.r, res.r_raw, res.yaw, res.cov, res.accepted,
                       res.n_rejected, res.n_inactive), dive, hs, label, shift)


def run_baseline_dive(dive: Dive, cfg: Config, hs: Handshake,
                      options: BaselineOptions | None = None,
                      measurements: FieldMeasurements | None = None,
                      progress: bool = False) -> tuple[PoseEstimates, PoseEstimates, BaselineResult]:
    """Both baseline rows on a dive: (as printed, lag-compensated, raw result)."""
    fm = measurements if measurements is not None else baseline_measurements(dive, cfg, hs)
    res = _solve(dive, cfg, hs, fm, options, progress)
    printed = to_estimates(res, dive, hs, "baseline")
    return printed, _lag_compensated(res, dive, cfg, hs, "baseline_lagcomp"), res


def run_tracked_baseline(dive: Dive, cfg: Config, hs: Handshake,
                         options: BaselineOptions | None = None,
                         progress: bool = False) -> tuple[PoseEstimates, BaselineResult]:
    """The paper's LM fed by this project's sign logic (``baseline_tracked``): the same
    lock-in with frequency tracking, signed by the carrier-phase tracker instead of the
    paper's per-component phase logic, lag-compensated. Beside ``baseline_lagcomp`` it shows
    what the paper's sign logic costs; beside the smoothers, what the fusion gains."""
    fm = baseline_measurements(dive, cfg, hs, track=True, carrier_signs=True)
    res = _solve(dive, cfg, hs, fm, options, progress)
    return _lag_compensated(res, dive, cfg, hs, "baseline_tracked"), res
