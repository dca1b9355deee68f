"""The smoother under faults: GTSAM failures (online reset, batch fallback), NaN steps and bad
IMU samples, leaving the range, IMU outages. The dive: tests/smoother_dive.py (fixtures
``dyn`` and ``batch`` in conftest.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from smoother_dive import CFG, WIN, online_replay

from emfusion.frontend.handshake import manual_handshake, truth_handshake
from emfusion.geometry import quat_to_matrix
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams


class _Flaky:
    """Fixed-lag smoother stand-in whose n-th update raises (as GTSAM's
    IndeterminantLinearSystemException reaches Python: a RuntimeError)."""

    def __init__(self, inner, n, when=None):
        self.inner, self.n, self.calls, self.when, self.failed = inner, n, 0, when, False

    def update(self, *args):
        self.calls += 1
        due = self.calls == self.n if self.when is None else (not self.failed and self.when())
        if due:
            self.failed = True
            raise RuntimeError("injected: indeterminant linear system")
        return self.inner.update(*args)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_batch_falls_back_to_online_when_gauss_newton_fails(dyn, monkeypatch):
    """A Gauss-Newton failure (GTSAM's indeterminate-system exception, raised here by a
    patched solver) does not lose the dive: the online smoother's estimates, with their
    covariances, come back and the result says why."""
    import emfusion.smoother.batch as batch_mod
    from emfusion.errors import EstimationError

    dive, _truth, fm, hs = dyn

    def fail(*_a, **_k):
        raise EstimationError("batch smoothing: linear system failed: Indeterminate linear system")

    monkeypatch.setattr(batch_mod, "gauss_newton", fail)
    res = smooth(dive, CFG, hs, fm)
    assert res.fallback is not None and "Indeterminate" in res.fallback
    online = online_replay(dyn).estimates()
    est = res.estimates()
    np.testing.assert_array_equal(est.t_ns, online.t_ns)
    np.testing.assert_allclose(est.position, online.position, atol=1e-9)
    assert np.all(np.isfinite(est.cov)) and np.all(np.linalg.eigvalsh(est.cov) > 0)


def _late_rmse(truth, est, after_s):
    e = est.position - truth.interp_r(est.t_ns)
    m = (est.t_ns - truth.t_ns[0]) * 1e-9 > after_s
    return float(np.sqrt(np.mean(np.sum(e[m] ** 2, axis=1))))


@pytest.mark.parametrize("fault", ["exception", "nan_once", "nan_persistent"])
def test_reset_path_recovers(dyn, fault):
    """A failed update (exception) or a diverged one (non-finite state; once, or also in
    the re-read after the reset, so the next prediction would be NaN) at the keyframe at
    10 s (moving) resets the smoother; the dive goes on with finite estimates and, once
    the field windows have re-anchored the broad reset priors (5 cm), the usual accuracy."""
    dive, truth, fm, hs = dyn
    sm = OnlineSmoother(CFG, hs, measurement_grid=(int(fm.t_ns[0]), WIN))
    k_fault = round(10.0 / sm.kf_dt_s)
    hits = []
    if fault == "exception":  # the first update at or after the keyframe at 10 s
        sm.smoother = _Flaky(sm.smoother, 0, lambda: len(sm.times) - 1 >= k_fault)
    else:
        orig = sm.fetch

        def fetch(k):
            st = orig(k)
            if k == k_fault and (fault == "nan_persistent" or not hits):
                hits.append(k)
                import gtsam

                st["x"] = gtsam.Pose3(gtsam.Rot3(), np.full(3, np.nan))
            return st

        sm.fetch = fetch
    replay(sm, dive, fm)
    assert sm.counts["reset"] == 1
    # a state still non-finite after the reset is neither emitted nor predicted from: every
    # read-back after the one that triggered the reset (the keyframe's, its window update's)
    assert len(hits) == (1 if fault == "nan_once" else 0 if fault == "exception" else len(hits))
    assert sm.counts["nonfinite_estimate"] == max(len(hits) - 1, 0)
    assert fault != "nan_persistent" or len(hits) >= 2
    est = sm.estimates()
    np.testing.assert_array_equal(est.t_ns, sm.out_schedule.times(int(dive.imu.t_ns[-1])))
    assert np.all(np.isfinite(est.position))
    assert np.all(np.isfinite(est.cov)) and np.all(np.linalg.eigvalsh(est.cov) > 0)
    # normal online RMSE after 5 s is ~6 mm (test above); 5 s after the reset, < 1.5 cm
    assert _late_rmse(truth, est, 15.0) < 0.015
    assert sm.num_variables() > 0


def test_reset_from_nonfinite_prediction_uses_last_good_state(dyn):
    import gtsam

    from emfusion.smoother.keys import B, D, H, V, X

    _dive, truth, _fm, _hs = dyn
    sm = online_replay(dyn, t_end=int(truth.t_ns[0]) + 10_000_000_000)
    k = len(sm.times) - 1
    v = gtsam.Values()
    v.insert(X(k), gtsam.Pose3(gtsam.Rot3(), np.full(3, np.nan)))
    v.insert(D(k), gtsam.Pose3())
    v.insert(V(k), np.full(3, np.nan))
    v.insert(H(k), np.zeros(1))
    v.insert(B(k), gtsam.imuBias.ConstantBias())
    good = sm.state.good["x"].translation()
    sm._reset(k, v, "test")
    assert sm.counts["reset"] == 1
    x = sm.state.isam.calculateEstimatePose3(X(k)).translation()
    np.testing.assert_allclose(x, good, atol=1e-6)  # restarted at the last finite estimate


def test_gauss_newton_never_accepts_a_nan_step():
    """Every halving of the step lands where the error is NaN: the step is rejected, the
    values and the reported error stay finite (it used to accept NaN: NaN < e is False);
    a NaN start is an EstimationError."""
    import gtsam

    from emfusion.errors import EstimationError
    from emfusion.smoother.batch import gauss_newton

    def err(_f, v, H):
        x = float(v.atVector(1)[0])
        if H is not None:
            H[0] = np.array([[1.0]])
        return np.array([np.nan if x >= 1e-4 else x - 5.0])  # minimum at 5, NaN beyond 1e-4

    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [1], err))
    v = gtsam.Values()
    v.insert(1, np.array([0.0]))
    out, _it, e0, e1 = gauss_newton(g, v, 5)
    assert np.isfinite(e1) and e1 <= e0 and float(out.atVector(1)[0]) < 1e-4
    bad = gtsam.Values()
    bad.insert(1, np.array([2.0]))
    with pytest.raises(EstimationError, match="initial error"):
        gauss_newton(g, bad, 5)


def test_batch_output_ignores_imu_samples_the_smoother_drops(dyn, batch):
    """A NaN and a repeated IMU stamp between two batch keyframes: the online pass drops
    them, and so does the IMU prediction that fills the output between keyframes."""
    from emfusion.dive import ImuSamples
    from emfusion.simulation import faults

    dive, _truth, fm, hs = dyn
    d = faults._copy(dive, "bad imu")
    i = int(np.searchsorted(d.imu.t_ns, int(hs.t_ns) + 10_100_000_000))  # inside (10.05, 10.15) s
    acc = d.imu.accel.copy()
    acc[i] = np.nan
    t = d.imu.t_ns.copy()
    t[i + 3] = t[i + 2]
    d.imu = ImuSamples(t, d.imu.gyro, acc, d.imu.orientation)
    est = smooth(d, CFG, hs, fm).estimates()
    ref = batch.estimates()
    np.testing.assert_array_equal(est.t_ns, ref.t_ns)
    assert np.all(np.isfinite(est.position)) and np.all(est.valid)
    assert np.abs(est.position - ref.position).max() < 0.01


# ------------------------------------------------------------- faults the EKF peer handles
def _fault_run(kind, slopes=True):
    """20 s dynamic dive (seed 3) with a fault, real front end, handshake from the truth;
    returns (t s, error m, reported position std m, counts). ``slopes``: window-slope
    factors ([frontend] slope_factors)."""
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.simulation import faults

    dive, truth = simulate("dynamic", CFG, seed=3, options=SimOptions(camera=False, duration_s=20.0))
    if kind == "leave_range":
        dive, _ = faults.leave_range(dive, truth, 3.0, 4.0, cfg=CFG)
    else:
        dive, _ = faults.dropout(dive, truth, 8.0, 1.0, stream="imu")
    hs = manual_handshake(truth.r_D[0], int(truth.t_ns[0]), R_DB=quat_to_matrix(truth.q_DB[0]))
    fm = smoother_measurements(dive, CFG, hs)
    cfg = CFG.replace(frontend=dataclasses.replace(CFG.frontend, slope_factors=slopes))
    sm = OnlineSmoother(cfg, hs, SmootherParams(),
                        measurement_grid=(int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns)))))
    replay(sm, dive, fm)
    est = sm.estimates("online")
    e = np.linalg.norm(est.position - truth.interp_r(est.t_ns), axis=1)
    std = np.sqrt(np.trace(est.cov[:, :3, :3], axis1=1, axis2=2))
    return (est.t_ns - truth.t_ns[0]) * 1e-9, e, std, sm.counts


def test_leave_range_reacquires_withouthandshake_from_truth():
    """Signal faded to its 3 m level over [3, 7) s (1 s ramps): the faded windows (which fit
    a position further out perfectly) are gated out, the state coasts on the IMU with a
    growing std, and a confirmed window-only fix re-acquires it after the return: the error
    is back below max(3x the pre-fault level, 2 cm) within 3 s of the return (EKF peer: 2.3
    cm over those 3 s; before the gate the smoother was at 55 cm)."""
    t, e, std, counts = _fault_run("leave_range")
    pre = float(np.sqrt(np.mean(e[(t >= 1.0) & (t < 3.0)] ** 2)))
    assert pre < 0.04
    assert counts["window_gated"] >= 2
    # the reported std grows while the signal is gone (IMU only), and covers the drift
    loss = (t >= 4.5) & (t < 7.0)
    assert std[loss].max() > 2.0 * std[(t >= 2.0) & (t < 3.0)].max()
    assert np.all(e[loss] < 3.0 * std[loss] + 0.01)
    late = (t >= 9.0) & (t < 10.0)  # 2-3 s after the return
    assert np.all(e[late] < max(3.0 * pre, 0.02))
    assert np.all(np.isfinite(e)) and np.sqrt(np.mean(e[t >= 9.0] ** 2)) < max(3.0 * pre, 0.02)


def test_imu_outage_coasts():
    """1 s IMU outage at 8 s: the keyframes inside coast (constant velocity, vehicle
    acceleration as 0.1 m/s^2/sqrt(Hz) white noise, so the position std grows by ~0.1
    sqrt(T^3/3) = 5.8 cm over T = 1 s without fields) instead of holding the last sample
    (6-21 cm before; EKF peer 1.3 cm). The field windows go on (every 0.5 s), so the std
    grows far less than that: error bounded by that growth, std grown, no exception. The
    growth is checked without the window-slope factors (which tie each window's end
    keyframe to its start, so the fields constrain the coasting keyframes more); the error
    bounds hold either way."""
    for slopes in (False, True):
        t, e, std, counts = _fault_run("imu", slopes)
        # every keyframe interval inside the 1 s outage coasts
        assert counts["coast_keyframes"] >= round(1.0 / SmootherParams().online_keyframe_dt_s)
        win = (t >= 8.0) & (t < 12.0)
        pre = float(std[(t >= 7.0) & (t < 8.0)].max())
        assert std[(t >= 8.0) & (t < 9.2)].max() > (1.0 if slopes else 1.3) * pre
        assert e[win].max() < 0.058
        assert np.sqrt(np.mean(e[(t >= 10.0) & (t < 12.0)] ** 2)) < 0.02


def test_integrate_imu_coasts_over_gap():
    """A sample holds for at most gap_ns; beyond it the coast measurement is integrated."""
    import gtsam

    from emfusion.factors.imu import imu_gap, imu_params, integrate_imu, make_preintegrated

    t = np.array([0, 10_000_000], dtype=np.int64)  # two samples, then nothing for 1 s
    acc = np.array([[1.0, 0.0, 9.81], [1.0, 0.0, 9.81]])
    gyr = np.zeros((2, 3))
    gap = 50_000_000
    assert imu_gap(t, 0, 1_000_000_000, gap) and not imu_gap(t, 0, 50_000_000, gap)
    pim = make_preintegrated(imu_params(CFG.imu))
    integrate_imu(pim, t, gyr, acc, 0, 1_000_000_000, gap, (np.array([0.0, 0.0, 9.81]), np.zeros(3)))
    nav = pim.predict(gtsam.NavState(gtsam.Pose3(), np.zeros(3)), gtsam.imuBias.ConstantBias())
    # 1 m/s^2 along x for 0.06 s (the last sample's stamp + the 50 ms hold), then coasting
    np.testing.assert_allclose(nav.velocity(), [0.06, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(nav.pose().translation()[0], 0.5 * 0.06**2 + 0.06 * 0.94, atol=1e-9)


def test_online_recovers_from_a_failed_update_without_a_new_keyframe():
    """2 ms rms magnetometer stamp jitter (seed 2) once made an iSAM2 update that only added
    field factors fail (indeterminate system; with 0.1 s keyframes); such a failure (injected
    here into the first field-only update after 10 s) restarts the smoother from its last
    good state and it runs on instead of raising. Without the stamp wait, so that windows
    (arriving after the IMU sample at their end) come in updates of their own, as any window
    arriving later than the wait still does."""
    from emfusion.simulation import faults

    dive, truth = simulate("dynamic", CFG, seed=2, options=SimOptions(duration_s=20.0, camera=False))
    jittered, _ = faults.jitter(dive, truth, 0.002, stream="mag", seed=2)
    sm = OnlineSmoother(CFG, truth_handshake(truth, 0.0, np.random.default_rng(2)),
                        SmootherParams(stamp_wait_s=0.0), frontend="auto")
    inner, failed = sm.smoother, []

    class _FailFieldUpdate:
        def update(self, *args):
            if (len(args) == 3 and args[1].size() == 0 and args[0].size() > 0 and not failed
                    and sm.times[-1] - sm.t0 > 10_000_000_000):
                failed.append(len(sm.times) - 1)
                raise RuntimeError("injected: indeterminant linear system")
            return inner.update(*args)

        def __getattr__(self, name):
            return getattr(inner, name)

    sm.smoother = _FailFieldUpdate()
    replay(sm, jittered)
    est = sm.estimates()
    assert len(failed) == 1 and sm.counts["reset"] >= 1
    assert np.all(np.isfinite(est.position)) and np.all(np.isfinite(est.cov))
    assert len(est.t_ns) > 150


def test_faded_windows_on_the_returning_ramp_are_gated():
    """The fault benchmark's leave-range dive (dynamic seed 2, 20 s, signal at its 3 m level
    over [8, 12) s): the NIS gate takes the prediction's covariance at the window's own
    keyframe. With the covariance of the newest emitted estimate (an IMU prediction up to
    0.35 s newer, grown since) partly faded windows on the returning ramp passed and pulled
    the estimate 67 cm off (reported std 3 cm). The first window after the gap, its fix off
    the prediction and not yet confirmed by the next one, is held out: 3.7 cm, 1.3 cm after
    14 s (attaching it unconfirmed: 7.1 cm, 12.6 cm with positions relinearised at 5 mm)."""
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.simulation import faults

    dive, truth = simulate("dynamic", CFG, seed=2, options=SimOptions(camera=False, duration_s=20.0))
    dive, _ = faults.leave_range(dive, truth, 8.0, 4.0, cfg=CFG)
    hs = manual_handshake(truth.r_D[0], int(truth.t_ns[0]), R_DB=quat_to_matrix(truth.q_DB[0]))
    fm = smoother_measurements(dive, CFG, hs)
    # the hardware held fixed (calibrating, the fade drags the moment scales: docs/faults.md)
    sm = OnlineSmoother(CFG, hs, SmootherParams(calibrate=False),
                        measurement_grid=(int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns)))))
    est = replay(sm, dive, fm).estimates()
    e = np.linalg.norm(est.position - truth.interp_r(est.t_ns), axis=1)
    t = (est.t_ns - truth.t_ns[0]) * 1e-9
    assert e.max() < 0.06, e.max()
    assert e[t > 14.0].max() < 0.03
    assert sm.counts["gate_prior_anchor"] > 0
    assert sm.counts["window_unconfirmed"] >= 1
