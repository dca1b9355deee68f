"""The benchmarks' shared set-up: the handshake from the truth and the three estimators."""

from __future__ import annotations

import numpy as np

from emfusion.filter.dive import filter_dive
from emfusion.frontend.handshake import manual_handshake
from emfusion.geometry import quat_to_matrix, so3_exp
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.online import OnlineSmoother


def handshake(truth, seed: int):
    """Handshake at the truth's first pose plus a draw (seed + 100) from its own covariance."""
    rng = np.random.default_rng(seed + 100)
    hs = manual_handshake(truth.r_D[0], int(truth.t_ns[0]), R_DB=quat_to_matrix(truth.q_DB[0]))
    d = rng.multivariate_normal(np.zeros(6), hs.cov)
    hs.r_D = hs.r_D + d[:3]
    hs.R_DB = so3_exp(d[3:]) @ hs.R_DB
    return hs


def estimator_runs(dive, cfg, hs, fm) -> dict:
    """{"filter" | "online" | "batch": () -> PoseEstimates} with default settings, all fed
    the same windows ``fm`` (the online smoother on their grid)."""

    def online():
        sm = OnlineSmoother(cfg, hs, measurement_grid=(int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns)))))
        replay(sm, dive, fm)
        return sm.estimates("online")

    return {"filter": lambda: filter_dive(dive, cfg, hs, fm).estimates, "online": online,
            "batch": lambda: smooth(dive, cfg, hs, fm).estimates("batch")}
