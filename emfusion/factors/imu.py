"""IMU preintegration: GTSAM parameters from :class:`emfusion.config.Imu`, keyframe integration.

Frames: specific force and angular rate in B (a level vehicle at rest reads +9.81 m/s^2
on z), navigation frame W with z up, so gravity is (0, 0, -g) (``MakeSharedU``). Noise
densities are continuous-time (GTSAM divides by dt): accelerometer (m/s^2)^2/Hz, gyro
(rad/s)^2/Hz, bias random walks (m/s^3)^2/Hz and (rad/s^2)^2/Hz. Stamps are int64 ns.
"""

from __future__ import annotations

import gtsam
import numpy as np

from emfusion.config import Imu
from emfusion.errors import EstimationError

GRAVITY = 9.81  # m/s^2, as in docs/data-contract.md


def imu_params(imu: Imu, combined: bool = True, gravity: float = GRAVITY,
               integration_sigma: float = 1e-4):
    """PreintegrationCombinedParams (bias random walk included) or PreintegrationParams."""
    cls = gtsam.PreintegrationCombinedParams if combined else gtsam.PreintegrationParams
    p = cls.MakeSharedU(gravity)
    I3 = np.eye(3)
    p.setAccelerometerCovariance(imu.accel_noise_density**2 * I3)
    p.setGyroscopeCovariance(imu.gyro_noise_density**2 * I3)
    p.setIntegrationCovariance(integration_sigma**2 * I3)  # position integration error
    if combined:
        p.setBiasAccCovariance(imu.accel_bias_random_walk**2 * I3)
        p.setBiasOmegaCovariance(imu.gyro_bias_random_walk**2 * I3)
    return p


def make_preintegrated(params, bias: gtsam.imuBias.ConstantBias | None = None):
    """Empty preintegrator for ``params`` (combined or not) at the bias estimate ``bias``."""
    bias = bias if bias is not None else gtsam.imuBias.ConstantBias()
    if isinstance(params, gtsam.PreintegrationCombinedParams):
        return gtsam.PreintegratedCombinedMeasurements(params, bias)
    return gtsam.PreintegratedImuMeasurements(params, bias)


def bias_prior(key_bias: int, imu: Imu, bias: gtsam.imuBias.ConstantBias | None = None):
    """Prior on the turn-on bias (accel sigmas first, then gyro, as in ConstantBias)."""
    sig = np.r_[np.full(3, imu.accel_bias_init), np.full(3, imu.gyro_bias_init)]
    return gtsam.PriorFactorConstantBias(
        key_bias, bias if bias is not None else gtsam.imuBias.ConstantBias(),
        gtsam.noiseModel.Diagonal.Sigmas(sig))


def imu_gap(t_ns: np.ndarray, t0_ns: int, t1_ns: int, gap_ns: int) -> bool:
    """True if some instant of [t0_ns, t1_ns] is more than gap_ns after the sample in force."""
    t = np.asarray(t_ns, dtype=np.int64)
    inside = t[(t > t0_ns) & (t < t1_ns)]
    i = int(np.searchsorted(t, t0_ns, side="right")) - 1
    start = t[i] if i >= 0 else t0_ns
    ends = np.concatenate((inside, [t1_ns]))
    starts = np.concatenate(([start], inside))
    return bool(np.any(ends - starts > gap_ns))


def integrate_imu(pim, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                  t0_ns: int, t1_ns: int, gap_ns: int | None = None, coast=None) -> int:
    """Integrate samples into ``pim`` over exactly [t0_ns, t1_ns] (zero-order hold).

    Each sample (gyro rad/s, accel m/s^2, both (N, 3) in B) holds from its stamp until the
    next; the piece of [t0, t1] before the first sample uses the first sample. Pieces are
    cut at t0 and t1, so consecutive keyframe intervals add up exactly. With ``gap_ns`` and
    ``coast`` = (accel (3,), gyro (3,)): a sample holds for at most gap_ns; beyond (an IMU
    outage) the coast measurement is integrated instead (the caller's choice: the
    bias-corrected reading of constant velocity and attitude). Returns the number
    of integration steps. Raises EstimationError if t1 <= t0 or there are no samples.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    t0_ns, t1_ns = int(t0_ns), int(t1_ns)
    if t1_ns <= t0_ns:
        raise EstimationError(f"IMU interval [{t0_ns}, {t1_ns}] ns is empty")
    if len(t_ns) == 0:
        raise EstimationError(f"no IMU samples for interval [{t0_ns}, {t1_ns}] ns")
    lo = int(np.searchsorted(t_ns, t0_ns, side="right"))
    hi = int(np.searchsorted(t_ns, t1_ns, side="left"))
    edges = np.concatenate(([t0_ns], t_ns[lo:hi], [t1_ns]))  # strictly increasing
    if gap_ns is not None and coast is not None:  # a piece ends where its sample expires
        seg = t_ns[max(lo - 1, 0):hi]  # the samples in force somewhere on [t0, t1)
        hold = seg + int(gap_ns)
        nxt = np.concatenate((seg[1:], [t1_ns]))
        cut = hold[(hold < nxt) & (hold > t0_ns) & (hold < t1_ns)]
        if len(cut):
            edges = np.unique(np.concatenate((edges, cut)))
    # sample in force on each piece: the last stamp <= piece start (or the first sample)
    raw = np.searchsorted(t_ns, edges[:-1], side="right") - 1
    idx = np.clip(raw, 0, len(t_ns) - 1)
    dts = np.diff(edges) * 1e-9
    g = np.asarray(gyro, dtype=float)[idx]
    a = np.asarray(accel, dtype=float)[idx]
    if gap_ns is not None and coast is not None:
        stale = (raw >= 0) & (edges[:-1] >= t_ns[idx] + int(gap_ns))
        a[stale] = np.asarray(coast[0], dtype=float)
        g[stale] = np.asarray(coast[1], dtype=float)
    integrate = pim.integrateMeasurement
    for ak, gk, dk in zip(a, g, dts.tolist(), strict=True):
        integrate(ak, gk, dk)
    return len(dts)


def make_imu_factor(key_x0: int, key_v0: int, key_x1: int, key_v1: int,
                    key_b0: int, pim, key_b1: int | None = None):
    """CombinedImuFactor (X0, V0, X1, V1, B0, B1) or ImuFactor (X0, V0, X1, V1, B0)."""
    if isinstance(pim, gtsam.PreintegratedCombinedMeasurements):
        if key_b1 is None:
            raise EstimationError("CombinedImuFactor needs key_b1 (bias at the next keyframe)")
        return gtsam.CombinedImuFactor(key_x0, key_v0, key_x1, key_v1, key_b0, key_b1, pim)
    return gtsam.ImuFactor(key_x0, key_v0, key_x1, key_v1, key_b0, pim)
