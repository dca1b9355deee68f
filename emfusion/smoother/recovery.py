"""Recovery of the online smoother: state read-back, divergence check, restart after a failed
update.

A failed iSAM2 update (IndeterminantLinearSystemException and friends) or a diverged one
(non-finite state, or a speed far above the configured limit) must not end the dive:
:func:`reset` restarts the fixed-lag smoother at the new keyframe from its IMU prediction
with broad priors (2 deg / 5 cm on the vehicle, 1-2 deg / 5-10 cm on the dock, 5 cm/s; from the last
finite estimates if the prediction is not finite),
keeping the global variables (origin depth O, dock mean depth M) at their last finite
estimates under 5 cm priors, and the calibration variables (if any) at their last
estimates under their last marginal covariance.
"""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np

from emfusion.factors.heave import make_heave_rate_prior, make_mean_depth_prior
from emfusion.factors.imu import bias_prior
from emfusion.smoother.graph import heave_value
from emfusion.smoother.keys import M_KEY, O_KEY, B, D, H, V, X, keyframe_keys

log = logging.getLogger(__name__)


def fetch_state(isam, k: int) -> dict:
    """Current estimates of keyframe k's variables from iSAM2 (x, d Pose3; v (3,) m/s; h
    heave rate m/s; b bias), one back-substitution each (~0.2 ms per Pose3)."""
    return {"x": isam.calculateEstimatePose3(X(k)), "d": isam.calculateEstimatePose3(D(k)),
            "v": np.asarray(isam.calculateEstimateVector(V(k))),
            "h": float((hv := np.asarray(isam.calculateEstimateVector(H(k))))[0]), "hv": hv,
            "b": isam.calculateEstimateConstantBias(B(k))}


def finite_state(st: dict) -> bool:
    """True if keyframe estimates ``st`` (x, d Pose3; v (3,); h; b bias) are all finite."""
    x, d = st["x"].matrix(), st["d"].matrix()
    # all finite iff the sum is (a NaN or inf propagates); the exact check only if it is not
    if math.isfinite(float(x.sum()) + float(d.sum()) + float(np.sum(st["v"])) + st["h"]
                     + float(st["b"].vector().sum())):
        return True
    return bool(np.isfinite(st["x"].matrix()).all() and np.isfinite(st["d"].matrix()).all()
                and np.isfinite(st["v"]).all() and math.isfinite(st["h"])
                and np.isfinite(st["b"].vector()).all())


def diverged(st: dict, max_speed: float) -> bool:
    """True if keyframe estimates ``st`` are not finite or |v| >= max_speed [m/s]."""
    return not (finite_state(st) and float(np.linalg.norm(st["v"])) < max_speed)


def _global(isam, key, fallback):
    try:
        val = np.asarray(isam.calculateEstimateVector(key))
    except RuntimeError:
        return fallback
    return val if np.isfinite(val).all() else fallback


def reset(sm, k: int, v: gtsam.Values, why: str) -> None:
    """Restart ``sm`` (an OnlineSmoother) at keyframe k from the values ``v`` of keyframe
    k's variables (the prediction from the last good state), or from the last good state
    itself when ``v`` is None or lacks them."""
    sm.counts["reset"] += 1
    log.warning("online smoother reset at keyframe %d (%s)", k, why)
    state = sm.state
    o = (_global(state.isam, O_KEY, state.origin_values.atVector(O_KEY)) if state.has_origin
         else None)
    m = _global(sm.state.isam, M_KEY, np.zeros(1)) if sm.builder.has_mean else None
    cal = sm.builder.calib
    cg, cv = cal.reset_priors(sm.state.isam) if cal is not None else (None, None)
    if sm.record:
        sm.recorder.store_live(sm)
    sm.new_smoother()
    sm.state.joint_k = -(10**9)  # the next estimate takes a fresh marginal (the broad reset priors)
    sm.state.pending = gtsam.NonlinearFactorGraph()
    sm.state.await_depth = []
    g = gtsam.NonlinearFactorGraph()
    if v is not None and v.exists(X(k)):
        pred = {"x": v.atPose3(X(k)), "d": v.atPose3(D(k)), "v": v.atVector(V(k)),
                "h": float(v.atVector(H(k))[0]), "hv": np.asarray(v.atVector(H(k))),
                "b": v.atConstantBias(B(k))}
    else:  # an update that added factors to existing keyframes failed: no prediction
        pred = None
    if pred is None or not finite_state(pred):  # restart from the last good state
        pred = sm.state.good
    vals = gtsam.Values()
    vals.insert(X(k), pred["x"])
    vals.insert(D(k), pred["d"])
    vals.insert(V(k), np.asarray(pred["v"], dtype=float))
    vals.insert(H(k), heave_value(sm.p.heave, pred))
    vals.insert(B(k), pred["b"])
    Dg = gtsam.noiseModel.Diagonal.Sigmas
    r2, r1 = math.radians(2.0), math.radians(1.0)
    g.add(gtsam.PriorFactorPose3(X(k), vals.atPose3(X(k)), Dg(np.r_[r2, r2, r2, 0.05, 0.05, 0.05])))
    g.add(gtsam.PriorFactorPose3(D(k), vals.atPose3(D(k)), Dg(np.r_[r1, r1, r2, 0.05, 0.05, 0.1])))
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.05)
    g.add(gtsam.PriorFactorVector(V(k), vals.atVector(V(k)), noise))
    g.add(bias_prior(B(k), sm.cfg.imu, vals.atConstantBias(B(k))))
    g.add(make_heave_rate_prior(H(k), sm.p.heave, value=vals.atVector(H(k))))
    stamp = sm.stamp(sm.times[k])
    stamps = {key: stamp for key in keyframe_keys(k)}
    if o is not None:
        vals.insert(O_KEY, o)
        g.add(gtsam.PriorFactorVector(O_KEY, o, gtsam.noiseModel.Isotropic.Sigma(1, 0.05)))
        stamps[O_KEY] = stamp
    if m is not None:
        vals.insert(M_KEY, m)
        g.add(make_mean_depth_prior(M_KEY, sm.p.heave, float(m[0]), sigma=0.05))
        stamps[M_KEY] = stamp
    if cal is not None:  # calibration: last estimate under its last marginal (or the prior)
        g.push_back(cg)
        vals.insert(cv)
        stamps.update({key: stamp for key in cal.keys})
    ts = gtsam.FixedLagSmootherKeyTimestampMap()
    for key, st in stamps.items():
        ts.insert((key, st))
    sm.smoother.update(g, vals, ts)
    sm.state.lp = sm.smoother.getLinearizationPoint()
