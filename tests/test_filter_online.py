"""The EKF's push/poll interface (:class:`emfusion.filter.online.OnlineFilter`): the replay
:func:`emfusion.filter.dive.filter_dive` reproduces the whole-dive event loop it replaced
(tests/filter_reference.py) to the bit; driven sample by sample like the online smoother."""

from __future__ import annotations

import numpy as np
import pytest
from filter_reference import reference_filter_dive

from emfusion.config import load_config
from emfusion.filter.dive import filter_dive, measurement_grid
from emfusion.filter.online import OnlineFilter
from emfusion.frontend.handshake import truth_handshake
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.synthetic import synthetic_measurements
from emfusion.types import RecordKind

CFG = load_config()


@pytest.fixture(scope="module")
def dive():
    d, truth = simulate("dynamic", CFG, seed=3, options=SimOptions(duration_s=12.0, camera=False))
    fm = synthetic_measurements(truth, CFG, seed=4)
    hs = truth_handshake(truth, 0.0, np.random.default_rng(5))
    return d, truth, fm, hs


def _same(a, b):
    for name in ("t_ns", "position", "quat_DB", "cov", "velocity", "dock_z", "valid"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_replay_equals_the_event_loop_it_replaced(dive):
    d, _, fm, hs = dive
    new = filter_dive(d, CFG, hs, fm)
    old = reference_filter_dive(d, CFG, hs, fm)
    assert len(new.estimates.t_ns) > 100 and new.counts["field_updates"] > 10
    _same(new.estimates, old.estimates)
    np.testing.assert_array_equal(new.nis, old.nis)
    for k, v in old.counts.items():
        assert new.counts[k] == v or (np.isnan(v) and np.isnan(new.counts[k])), k


def test_pushed_sample_by_sample_with_polling(dive):
    """A driver's loop: records pushed one by one through push(kind, record), windows when
    they have ended, estimates polled as they appear: the replay's estimates, in order."""
    d, _, fm, hs = dive
    ref = filter_dive(d, CFG, hs, fm).estimates
    flt = OnlineFilter(CFG, hs, measurement_grid=measurement_grid(fm))
    half = round(CFG.frontend.window_s * 1e9) // 2
    arrive = fm.t_ns + half
    events = sorted([(int(t), 0, "field", w) for w, t in enumerate(arrive)]
                    + [(int(t), 1, "mag", i) for i, t in enumerate(d.mag.t_ns)]
                    + [(int(t), 2, "imu", i) for i, t in enumerate(d.imu.t_ns)]
                    + [(int(t), 3, "pressure", i) for i, t in enumerate(d.pressure.t_ns)])
    polled = []
    t_end = int(d.imu.t_ns[-1])
    for t, _, kind, i in events:
        if t > t_end:
            break
        if kind == "field":
            flt.push_field(fm.select(np.array([i])))
        elif kind == "mag":
            flt.push(RecordKind.MAG, _Rec(t_ns=t, field=d.mag.field[i]))
        elif kind == "imu":
            flt.push("imu", _Rec(t_ns=t, gyro=d.imu.gyro[i], accel=d.imu.accel[i]))
        else:
            flt.push(RecordKind.PRESSURE, _Rec(t_ns=t, pressure_pa=d.pressure.pressure_pa[i]))
        e = flt.poll()
        if e is not None and (not polled or e.t_ns != polled[-1]):
            assert e.t_ns <= t  # causal: never ahead of the data
            polled.append(e.t_ns)
    flt.finish()
    _same(flt.estimates(), ref)
    # every 10 Hz stamp was seen by polling after each push (window centres too)
    assert set(ref.t_ns[:-1]) <= set(polled) | {int(ref.t_ns[-1])}


def test_bad_arguments_raise_value_error(dive):
    hs = dive[3]
    flt = OnlineFilter(CFG, hs)
    with pytest.raises(ValueError, match="unknown|not a valid"):
        flt.push("sonar", None)
    with pytest.raises(ValueError, match="push_mag_batch"):
        flt.push_mag_batch(np.zeros(2, np.int64), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="field_delay_s"):
        OnlineFilter(CFG, hs, field_delay_s=-1.0)


class _Rec:
    def __init__(self, **kw):
        self.__dict__.update(kw)
