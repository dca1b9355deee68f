"""Estimates of the online smoother: keyframe anchors and IMU-predicted outputs.

The online graph has sparse keyframes (``online_keyframe_dt_s`` plus the window centres);
estimates come at the output schedule (``keyframe_dt_s`` plus the window centres). After
every iSAM2 update the newest keyframe's estimate becomes the anchor of
a :class:`~emfusion.smoother.predict.Predictor`, with its (X, V, B, D, H) joint marginal
when it is fresh (field factors since the last one, an IMU outage, or ``cov_every``
keyframes since), else the previous anchor's covariance propagated to it (the IMU and dock
models are the factors the update added; the depth factor's information is left out,
which is conservative). An output at t is the anchor predicted with the IMU samples
stamped <= t: strictly causal, with the covariance grown by the preintegration noise.
"""

from __future__ import annotations

import bisect
import time

import numpy as np

from emfusion.smoother import recovery
from emfusion.smoother.graph import heave_value
from emfusion.smoother.keys import M_KEY
from emfusion.smoother.output import make_estimate
from emfusion.smoother.predict import Anchor, anchor_cov


def refresh(sm, k: int, st: dict | None = None, fresh: bool = False) -> None:
    """Anchor ``sm``'s predictor at keyframe k (the newest) from its iSAM2 estimate ``st``
    (fetched if None); ``fresh`` forces a new joint marginal."""
    st = st if st is not None else sm.fetch(k)
    if recovery.finite_state(st):
        sm.cur = sm.state.good = st
    else:  # never predict (or emit) from a non-finite state: keep the last good one
        sm.counts["nonfinite_estimate"] += 1
        st = sm.cur = sm.state.good
    tk = sm.times[k]
    old = sm.pred.anchor
    state = sm.state
    if old is None or (sm.covariances and (fresh or state.fields_new
                                            or k - state.joint_k >= sm.p.cov_every)):
        cov = anchor_cov(sm.state.isam, k)
        sm.state.joint_k = k
        sm.state.fields_new = False
    elif not sm.covariances or old.t_ns == tk:
        cov = old.cov
    else:  # propagate the previous anchor to this keyframe (same IMU and dock models)
        cov = sm.pred.predict(tk, *sm.state.imu.arrays()).cov
    m = 0.0
    if sm.builder.has_mean and sm.state.isam.valueExists(M_KEY):
        m = float(sm.state.isam.calculateEstimateVector(M_KEY)[0])
    sm.pred.set_anchor(Anchor(tk, st["x"], np.asarray(st["v"], float), st["b"], st["d"],
                               heave_value(sm.p.heave, st), m, cov))


def output(sm, t_ns: int) -> None:
    """Append the estimate at t_ns (>= the anchor's stamp) to ``sm.log``."""
    start, cpu = time.perf_counter(), time.process_time()
    t = int(t_ns)
    p = sm.pred.predict(t, *sm.state.imu.arrays())
    last = sm.state.last_field_t
    stale = last is None or (t - last) * 1e-9 > sm.p.field_timeout_s
    i = bisect.bisect_right(sm.state.sat, t)  # samples up to t only
    sat = i > 0 and (t - sm.state.sat[i - 1]) < 10**9
    sm.log.append(make_estimate(t, p.x, p.d, p.v, float(p.h[0]), p.joint_xd, sm.p.valid_max_std_m,
                                field_stale=stale, saturated=sat))
    sm.output_cpu_s.append(time.process_time() - cpu)
    sm.output_latency_s.append(time.perf_counter() - start)
