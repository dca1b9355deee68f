"""Batch estimates between keyframes: IMU prediction from the smoothed keyframe before.

The batch graph may use sparser keyframes (``SmootherParams.batch_keyframe_dt_s``) than the
output schedule (``keyframe_dt_s``, 10 Hz, plus the window centres, as online). An output
stamp t in [t_k, t_k+1) is keyframe k's smoothed estimate predicted to t with the IMU
samples in between and the dock model (:class:`~emfusion.smoother.predict.Predictor`, the
one the online smoother emits with): the vehicle by preintegration with the smoothed bias
B_k, the dock pose and heave rate by the heave oscillator about the smoothed mean depth.
Covariance: the smoothed state between two keyframes is pinned by both, so the
keyframes' (X, D) marginals are interpolated, (1 - s) P_k + s P_k+1 (s the fraction of
the interval), plus the IMU and dock process noise of the bridge between them,
s (1 - s) Q_k,k+1 ~ (1 - s) Q(t_k, t) (the noise grows about linearly over the
interval). (The forward prediction's own covariance, F P_k F^T + Q, which ignores
keyframe k+1, was measured up to 2.5x the variance of a dense 0.1 s batch graph's at the
same stamps, whose errors are those of the keyframes; this one: within 1.4x.)
After the last keyframe, the forward prediction with its covariance. At a keyframe
stamp the keyframe itself is used.
"""

from __future__ import annotations

import bisect

import gtsam
import numpy as np

from emfusion.smoother.keys import M_KEY, B, D, H, V, X
from emfusion.smoother.output import Estimate, make_estimate
from emfusion.smoother.predict import XD, Anchor, Predictor
from emfusion.smoother.schedule import Schedule


def output_rows(times: list[int], vals: gtsam.Values, covs: list[np.ndarray], imu,
                predictor: Predictor, schedule: Schedule, valid_max_std_m: float) -> list[Estimate]:
    """Estimates at every stamp of ``schedule`` up to the last IMU sample (keyframe stamps
    ``times`` [ns], smoothed ``vals``, (21 + nh, 21 + nh) marginal of each keyframe's
    (X, V, B, D, H) in :mod:`emfusion.smoother.predict`'s layout, the dive's ImuSamples)."""
    t_imu, gyr, acc = _usable_imu(imu)
    out_t = schedule.times(max(int(times[-1]), int(t_imu[-1]) if len(t_imu) else int(times[-1])))
    m = float(vals.atVector(M_KEY)[0]) if vals.exists(M_KEY) else 0.0
    rows: list[Estimate] = []
    k_cur = -1
    for t in (int(x) for x in out_t):
        k = bisect.bisect_right(times, t) - 1
        if times[k] == t or not len(t_imu):
            rows.append(make_estimate(t, vals.atPose3(X(k)), vals.atPose3(D(k)),
                                      vals.atVector(V(k)), float(vals.atVector(H(k))[0]),
                                      _xd(covs[k]), valid_max_std_m))
            continue
        if k != k_cur:
            k_cur = k
            predictor.set_anchor(Anchor(times[k], vals.atPose3(X(k)),
                                        np.asarray(vals.atVector(V(k))),
                                        vals.atConstantBias(B(k)), vals.atPose3(D(k)),
                                        np.asarray(vals.atVector(H(k)), float), m, covs[k]))
        p = predictor.predict(t, t_imu, gyr, acc)
        if k + 1 < len(times):  # smoothed: both keyframes' marginals, plus the bridge's noise
            s = (t - times[k]) / (times[k + 1] - times[k])
            joint = (1 - s) * _xd(covs[k]) + s * _xd(covs[k + 1]) + (1 - s) * _xd(p.noise)
        else:  # after the last keyframe (< one keyframe spacing): the forward prediction
            joint = p.joint_xd
        rows.append(make_estimate(t, p.x, p.d, p.v, float(p.h[0]), joint, valid_max_std_m))
    return rows


def _xd(cov: np.ndarray) -> np.ndarray:
    return cov.take(XD, 0).take(XD, 1)


def _usable_imu(imu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The IMU samples the online smoother uses: finite, stamps strictly increasing."""
    t = np.asarray(imu.t_ns, dtype=np.int64)
    g, a = np.asarray(imu.gyro, dtype=float), np.asarray(imu.accel, dtype=float)
    ok = np.all(np.isfinite(g), axis=1) & np.all(np.isfinite(a), axis=1)
    t, g, a = t[ok], g[ok], a[ok]
    if len(t):
        prev = np.maximum.accumulate(np.r_[np.iinfo(np.int64).min, t[:-1]])
        keep = t > prev
        t, g, a = t[keep], g[keep], a[keep]
    return t, g, a
