"""The smoother tests' dive: 25 s dynamic (5 s hold, then 0.1 m/s along a line), the
simulator's noisy IMU and depth sensor, field windows synthesised from the truth (the
windowed demodulator's product: 0.5 s windows, 2.8e-8 T per component), so the tests
isolate the smoother from the front end."""

from __future__ import annotations

import numpy as np

from emfusion.config import load_config
from emfusion.frontend.handshake import truth_handshake
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams
from emfusion.smoother.synthetic import synthetic_measurements

CFG = load_config()
WIN = 500_000_000  # window spacing [ns]


def handshake_from_truth(truth, seed=0):
    """Handshake at t0 from truth plus a draw from its own covariance (1 cm, 2 deg)."""
    return truth_handshake(truth, 0.0, np.random.default_rng(seed))


def dynamic_dive():
    """(dive, truth, windows, handshake) of the dynamic dive, seed 1."""
    dive, truth = simulate("dynamic", CFG, seed=1, options=SimOptions(duration_s=25.0, camera=False))
    fm = synthetic_measurements(truth, CFG, seed=2)
    return dive, truth, fm, handshake_from_truth(truth)


def online_replay(dyn, t_end=None, **kw):
    """The online smoother (SmootherParams(**kw)) replayed over ``dyn``'s dive and windows."""
    dive, _truth, fm, hs = dyn
    sm = OnlineSmoother(CFG, hs, SmootherParams(**kw), measurement_grid=(int(fm.t_ns[0]), WIN))
    return replay(sm, dive, fm, t_end_ns=t_end)
