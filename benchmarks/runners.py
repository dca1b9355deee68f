"""The three causal/non-causal estimators of the benchmarks, on one dive's field windows."""

from __future__ import annotations

import numpy as np

from emfusion.filter.dive import filter_dive
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.online import OnlineSmoother


def estimator_runs(dive, cfg, hs, fm) -> dict:
    """{"filter" | "online" | "batch": () -> PoseEstimates} with default settings, all fed
    the same windows ``fm`` (the online smoother on their grid)."""

    def online():
        sm = OnlineSmoother(cfg, hs, measurement_grid=(int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns)))))
        replay(sm, dive, fm)
        return sm.estimates("online")

    return {"filter": lambda: filter_dive(dive, cfg, hs, fm).estimates, "online": online,
            "batch": lambda: smooth(dive, cfg, hs, fm).estimates("batch")}
