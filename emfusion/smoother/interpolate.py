"""Batch estimates between keyframes: IMU prediction from the smoothed keyframe before.

The batch graph may use sparser keyframes (``SmootherParams.batch_keyframe_dt_s``) than the
output schedule (``keyframe_dt_s``, 10 Hz, plus the window centres, as online). An output
stamp t in [t_k, t_k+1) gets the vehicle pose and velocity by preintegrating the IMU from
t_k with the smoothed bias B_k, starting at the smoothed (X_k, V_k); the dock pose and the
heave rate interpolated between keyframes k and k+1 (the dock moves slowly); the joint
(X, D) covariance interpolated linearly between the two keyframes' (a convex combination
of positive semi-definite matrices). At a keyframe stamp the keyframe itself is used;
after the last keyframe (the dive's final < ``batch_keyframe_dt_s``) the IMU prediction
with the last keyframe's covariance.
"""

from __future__ import annotations

import bisect

import gtsam
import numpy as np

from emfusion.factors.imu import GRAVITY, integrate_imu, make_preintegrated
from emfusion.smoother.graph import B, D, H, Schedule, V, X
from emfusion.smoother.output import Estimate, make_estimate


def output_rows(times: list[int], vals: gtsam.Values, joints: list[np.ndarray], imu,
                pim_params, schedule: Schedule, gap_ns: int, valid_max_std_m: float) -> list[Estimate]:
    """Estimates at every stamp of ``schedule`` up to the last IMU sample (keyframe stamps
    ``times`` [ns], smoothed ``vals``, (12, 12) joints per keyframe, the dive's ImuSamples)."""
    t_imu, gyr, acc = _usable_imu(imu)
    out_t = schedule.times(max(int(times[-1]), int(t_imu[-1]) if len(t_imu) else int(times[-1])))
    rows: list[Estimate] = []
    k_cur, pim, t_pim = -1, None, 0
    for t in (int(x) for x in out_t):
        k = bisect.bisect_right(times, t) - 1
        x_k, d_k = vals.atPose3(X(k)), vals.atPose3(D(k))
        if times[k] == t or not len(t_imu):
            rows.append(make_estimate(t, x_k, d_k, vals.atVector(V(k)), float(vals.atVector(H(k))[0]),
                                      joints[k], valid_max_std_m))
            continue
        b = vals.atConstantBias(B(k))
        if k != k_cur:  # a fresh preintegration from keyframe k
            k_cur, pim, t_pim = k, make_preintegrated(pim_params, b), times[k]
        coast = (x_k.rotation().unrotate(np.array([0.0, 0.0, GRAVITY])) + b.accelerometer(), b.gyroscope())
        lo = max(int(np.searchsorted(t_imu, t_pim, side="right")) - 1, 0)  # the sample in force
        hi = int(np.searchsorted(t_imu, t, side="left")) + 1
        integrate_imu(pim, t_imu[lo:hi], gyr[lo:hi], acc[lo:hi], t_pim, t, gap_ns, coast)
        t_pim = t
        nav = pim.predict(gtsam.NavState(x_k, vals.atVector(V(k))), b)
        if k + 1 < len(times):
            s = (t - times[k]) / (times[k + 1] - times[k])
            d = d_k.slerp(s, vals.atPose3(D(k + 1)))
            h = (1 - s) * float(vals.atVector(H(k))[0]) + s * float(vals.atVector(H(k + 1))[0])
            joint = (1 - s) * joints[k] + s * joints[k + 1]
        else:  # after the last keyframe (< one keyframe spacing): the IMU alone
            d, h, joint = d_k, float(vals.atVector(H(k))[0]), joints[k]
        rows.append(make_estimate(t, nav.pose(), d, np.asarray(nav.velocity()), h, joint, valid_max_std_m))
    return rows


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
