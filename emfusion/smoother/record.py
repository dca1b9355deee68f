"""Recording of the online smoother's factors and best values (for batch polishing).

Each keyframe's latest fixed-lag estimate is stored just before it leaves the lag window
(the best linearisation point the batch Gauss-Newton can start from).
"""

from __future__ import annotations

import bisect
import math

import gtsam
import numpy as np

from emfusion.smoother.keys import M_KEY, O_KEY, B, D, H, V, X


class Recorder:
    """Every factor and keyframe value an OnlineSmoother ``sm`` handed to iSAM2."""

    def __init__(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.stored = 0

    def add(self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values) -> None:
        self.graph.push_back(g)
        self.values.insert(v)

    def snapshot_old(self, sm) -> None:
        """Store the latest estimates of keyframes about to leave the lag window."""
        if not math.isfinite(sm.p.lag_s):
            return  # nothing is marginalised; finish() reads every keyframe at the end
        horizon = sm.times[-1] - round((sm.p.lag_s - 2 * sm.kf_dt_s) * 1e9)
        k_hi = bisect.bisect_left(sm.times, horizon)
        for k in range(self.stored, min(k_hi, len(sm.times))):
            if sm.state.isam.valueExists(X(k)):
                self.store(sm, k)
        self.stored = max(self.stored, k_hi)

    def store_live(self, sm) -> None:
        """Before a reset discards the smoother: store every live keyframe's finite, not
        diverged estimates (otherwise their initial predictions start the batch Gauss-Newton)."""
        from emfusion.smoother.recovery import diverged, fetch_state

        for k in range(self.stored, len(sm.times)):
            try:
                if not sm.state.isam.valueExists(X(k)):
                    continue
                if diverged(fetch_state(sm.state.isam, k), sm.p.diverge_speed_factor * sm.vmax):
                    continue  # the update that diverged: its predictions are the better start
                self.store(sm, k, finite_only=True)
            except RuntimeError:  # the failed iSAM2 cannot back-substitute: keep what we have
                continue

    def store(self, sm, k: int, finite_only: bool = False) -> None:
        isam = sm.state.isam
        for key, get in ((X(k), isam.calculateEstimatePose3), (D(k), isam.calculateEstimatePose3),
                         (V(k), isam.calculateEstimateVector), (H(k), isam.calculateEstimateVector),
                         (B(k), isam.calculateEstimateConstantBias)):
            val = get(key)
            if finite_only and not np.all(np.isfinite(_array(val))):
                continue
            self.values.update(key, val)

    def finish(self, sm) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """(all factors, best values): live keyframes and the global variables updated."""
        for k in range(len(sm.times)):
            if sm.state.isam.valueExists(X(k)):
                self.store(sm, k)
        for key in (O_KEY, M_KEY):
            if sm.state.isam.valueExists(key) and self.values.exists(key):
                self.values.update(key, sm.state.isam.calculateEstimateVector(key))
        return self.graph, self.values


def _array(val) -> np.ndarray:
    """A Pose3, bias or vector value as a flat array (for the finiteness check)."""
    if isinstance(val, gtsam.Pose3):
        return val.matrix().ravel()
    if isinstance(val, gtsam.imuBias.ConstantBias):
        return val.vector()
    return np.asarray(val, dtype=float).ravel()
