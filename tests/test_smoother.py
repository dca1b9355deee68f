"""Tests of the smoother (emfusion/smoother): accuracy, no delay, causality, bounded memory,
online/batch agreement, saturation handling, CLI end to end. The dive: tests/smoother_dive.py
(fixtures ``dyn`` and ``batch`` in conftest.py); recovery from faults: test_smoother_recovery.py.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from smoother_dive import CFG, WIN, handshake_from_truth, online_replay

from emfusion.frontend.measurements import FieldMeasurements
from emfusion.geometry import quat_to_matrix
from emfusion.physics.beacon import coil_field_jacobians
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams
from emfusion.smoother.schedule import Schedule
from emfusion.smoother.synthetic import default_sigma, synthetic_measurements


def _cruise(truth, t_ns):
    """Mask of stamps on the constant-velocity part and the unit direction of motion."""
    i = np.searchsorted(truth.t_ns, t_ns)
    v = truth.v_WB[i]
    speed = np.linalg.norm(v, axis=1)
    return np.abs(speed - 0.1) < 0.002, v / np.maximum(speed, 1e-9)[:, None]


def test_schedule_contains_window_centres():
    s = Schedule(1_000_000_000, [(250_000_000, 100_000_000)])
    t = s.times(4_000_000_000)
    assert t[0] == 1_000_000_000 and t[1] == 1_050_000_000
    assert set(range(1_250_000_000, 4_000_000_000, WIN)) <= set(t.tolist())
    assert np.all(np.diff(t) > 0)


def test_batch_dynamic_accuracy_and_no_trailing(dyn, batch):
    _dive, truth, _fm, _hs = dyn
    est = batch.estimates()
    e = est.position - truth.interp_r(est.t_ns)
    rmse = np.sqrt(np.mean(np.sum(e**2, axis=1)))
    assert rmse < 0.01  # target: 1 cm on the 0.1 m/s path (paper: 13 cm)
    m, u = _cruise(truth, est.t_ns)
    assert m.sum() > 50
    along = np.sum(e[m] * u[m], axis=1)
    # a 1 s measurement delay would trail by 0.1 m/s x 1 s = 10 cm; allow a tenth of that
    # minus nothing else: the mean along-track error is the lag signature
    assert abs(along.mean()) < 0.01 * 0.3, along.mean()


def test_delayed_stamps_would_trail(dyn, batch):
    """Control: stamping each window 1 s late (the lock-in's lag, uncompensated) trails."""
    dive, truth, fm, hs = dyn
    late = FieldMeasurements(fm.t_ns + 1_000_000_000, fm.b, fm.cov, fm.valid, fm.flags, fm.frame, fm.source)
    res = smooth(dive, CFG, hs, late.select(np.flatnonzero(late.t_ns < truth.t_ns[-1])))
    est = res.estimates()
    e = est.position - truth.interp_r(est.t_ns)
    m, u = _cruise(truth, est.t_ns)
    along = np.sum(e[m] * u[m], axis=1).mean()
    assert -0.13 < along < -0.07  # ~ -0.1 m: the test above can see a delay


def test_sparse_batch_keyframes_keep_the_output_schedule(dyn, batch):
    """The batch graph at 0.25 s keyframes (the default) outputs at the online schedule
    (0.1 s + window centres) by IMU prediction between keyframes: same stamps as a 0.1 s
    graph, positions within a fraction of their reported std, covariances close."""
    dive, truth, fm, hs = dyn
    dense = smooth(dive, CFG, hs, fm, SmootherParams(batch_keyframe_dt_s=0.1), fit_sea=False).estimates()
    sparse = batch.estimates()
    assert len(batch.online.times) < 0.5 * len(sparse.t_ns)  # fewer keyframes than outputs
    np.testing.assert_array_equal(sparse.t_ns, dense.t_ns)
    std = np.sqrt(np.trace(dense.cov[:, :3, :3], axis1=1, axis2=2))
    d = np.linalg.norm(sparse.position - dense.position, axis=1)
    assert np.all(d < 0.5 * std), (d / std).max()
    e_s = np.linalg.norm(sparse.position - truth.interp_r(sparse.t_ns), axis=1)
    e_d = np.linalg.norm(dense.position - truth.interp_r(dense.t_ns), axis=1)
    assert np.sqrt(np.mean(e_s**2)) < 1.1 * np.sqrt(np.mean(e_d**2))
    ratio = np.trace(sparse.cov[:, :3, :3], axis1=1, axis2=2) / std**2
    assert np.all((ratio > 0.5) & (ratio < 2.0))


def test_batch_without_windows_runs_the_front_end(dyn):
    """smooth(dive, cfg, hs) with no windows and no streaming front end runs the whole-dive
    front end itself (it used to smooth the IMU alone: metres off, or an indeterminate
    system). Same accuracy target as with windows: 1 cm on the 0.1 m/s path."""
    dive, truth, _fm, hs = dyn
    res = smooth(dive, CFG, hs)
    assert "frontend" in res.time_s and res.fallback is None
    assert res.online.counts["field_factors"] > 100  # 2 windows/s x 3 coils over 20 s
    est = res.estimates()
    e = est.position - truth.interp_r(est.t_ns)
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.01


def test_static_better_than_single_window(dyn, batch):
    _dive, truth, _fm, _hs = dyn
    est = batch.estimates()
    t = (est.t_ns - truth.t_ns[0]) * 1e-9
    hold = (t > 0.5) & (t < 4.5)  # the 5 s hold before the run
    e = est.position[hold] - truth.interp_r(est.t_ns[hold])
    rmse = np.sqrt(np.mean(np.sum(e**2, axis=1)))
    # single-window Cramer-Rao bound of the position (3 coils, known attitude)
    J = coil_field_jacobians(truth.r_D[:1], CFG.beacon)[0].reshape(9, 3)
    crb = np.sqrt(np.trace(np.linalg.inv(J.T @ J / default_sigma(CFG) ** 2)))
    assert rmse < crb, (rmse, crb)


def test_online_accuracy_and_no_future_data(dyn):
    _dive, truth, _fm, _hs = dyn
    T = int(truth.t_ns[0]) + 15_000_000_000
    full = online_replay(dyn)
    part = online_replay(dyn, t_end=T)
    a, b = full.estimates(), part.estimates()
    n = int(np.sum(b.t_ns <= T))
    assert n > 100
    np.testing.assert_array_equal(a.t_ns[:n], b.t_ns[:n])
    np.testing.assert_array_equal(a.position[:n], b.position[:n])
    np.testing.assert_array_equal(a.cov[:n], b.cov[:n])
    # filtered accuracy after the first 5 s (the handshake transient) and no trailing
    e = a.position - truth.interp_r(a.t_ns)
    late = (a.t_ns - a.t_ns[0]) > 5e9
    assert np.sqrt(np.mean(np.sum(e[late] ** 2, axis=1))) < 0.015
    m, u = _cruise(truth, a.t_ns)
    assert abs(np.sum(e[m] * u[m], axis=1).mean()) < 0.01
    # estimates come at every keyframe (10 Hz) with covariance
    assert np.all(np.diff(a.t_ns[1:]) == 100_000_000)
    assert np.all(np.linalg.eigvalsh(a.cov) > 0)


def test_online_equals_batch_with_full_lag(dyn, batch):
    """Lag covering the run and every variable relinearised: iSAM2 is Gauss-Newton on the
    same graph as the batch, so the last keyframe agrees to a small fraction of its std
    (the residual is GN's stopping rule, relative error change 1e-4). With the default
    relinearisation thresholds iSAM2 stops short (error 208 vs 200.7 on this dive:
    measured ~0.25 sigma) -- that is the online engine's approximation, not a bug."""
    import gtsam

    from emfusion.smoother.keys import D, X

    # the online graph on the batch graph's keyframes (the batch outputs in between are
    # IMU predictions; compare at the last keyframe)
    sm = online_replay(dyn, lag_s=float("inf"), relinearize_threshold=1e-9,
                       relinearize_position_m=None,
                       online_keyframe_dt_s=SmootherParams().batch_keyframe_dt_s)
    for _ in range(3):  # no new data: let iSAM2 iterate to convergence
        sm._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
    assert sm.times == batch.online.times
    rows = {e.t_ns: e for e in batch.rows}
    k = max(j for j, t in enumerate(sm.times) if t in rows)  # the last keyframe output as itself
    assert k >= len(sm.times) - 2
    x = sm.state.isam.calculateEstimatePose3(X(k))
    d = sm.state.isam.calculateEstimatePose3(D(k))
    r_online = np.asarray(d.transformTo(x.translation()))
    last = rows[sm.times[k]]
    sigma = last.position_std
    assert np.all(np.abs(r_online - last.r_D) < 0.05 * sigma), (r_online - last.r_D, sigma)


def test_bounded_memory_and_flat_update_time():
    dive, truth = simulate("dynamic", CFG, seed=4, options=SimOptions(duration_s=70.0, camera=False))
    fm = synthetic_measurements(truth, CFG, seed=5)
    hs = handshake_from_truth(truth, 1)
    # one replay over the whole dive, sampling the size as it goes
    sm = OnlineSmoother(CFG, hs, SmootherParams(lag_s=3.0), measurement_grid=(int(fm.t_ns[0]), WIN))
    seen = []
    orig = sm._emit

    def emit(k):
        orig(k)
        if k % 10 == 0:
            seen.append(sm.smoother.getISAM2().size())

    sm._emit = emit
    replay(sm, dive, fm)
    # lag 3 s + marginalisation block + 2 keyframes, 1 / kf_dt_s keyframes/s, 5 variables
    # each, + O, M
    bound = int((3.0 + sm.p.marginalise_every_s + 2 * sm.kf_dt_s) / sm.kf_dt_s) * 5 + 2
    assert max(seen) <= bound and len(seen) > 10
    lat = np.array(sm.latency_s)
    q = len(lat) // 3
    assert np.median(lat[-q:]) < 1.5 * np.median(lat[q:2 * q]) + 2e-4  # no growth


def test_saturated_window_gives_no_factor(dyn):
    dive, _truth, fm, hs = dyn
    sm = OnlineSmoother(CFG, hs, measurement_grid=(int(fm.t_ns[0]), WIN))
    t_c = int(fm.t_ns[2])
    sm.push_mag(t_c - 100_000_000, np.array([3e-4, 0.0, 0.0]))  # beyond the 2.5 G range
    for i in range(np.searchsorted(dive.imu.t_ns, t_c + WIN)):
        sm.push_imu(dive.imu.t_ns[i], dive.imu.gyro[i], dive.imu.accel[i])
    sm.push_field(fm.select(np.array([1, 2])))
    assert sm.counts["window_saturated"] == 1
    assert sm.counts["field_factors"] == 3
    assert sm.poll().health & 2  # SATURATED health bit


def test_residual_flagged_windows_used_only_when_repairable(dyn):
    """A window flagged for a high fit residual is used (with the relative floor), also with
    clipped samples (the front end drops them per axis: its covariance covers what is
    left); one flagged short is not."""
    import dataclasses

    from emfusion.frontend.windows import FLAG_FEW, FLAG_RESIDUAL, FLAG_SATURATED

    dive, _truth, fm, hs = dyn
    sel = fm.select(np.array([1, 2, 3]))
    flags = np.array([FLAG_RESIDUAL, FLAG_RESIDUAL | FLAG_SATURATED, FLAG_FEW | FLAG_RESIDUAL], np.uint16)
    bad = dataclasses.replace(sel, valid=np.zeros_like(sel.valid), flags=flags)
    sm = OnlineSmoother(CFG, hs, measurement_grid=(int(fm.t_ns[0]), WIN))
    for i in range(np.searchsorted(dive.imu.t_ns, int(fm.t_ns[3]) + WIN)):
        sm.push_imu(dive.imu.t_ns[i], dive.imu.gyro[i], dive.imu.accel[i])
    sm.push_field(bad)
    assert sm.counts["window_residual_used"] == 2
    assert sm.counts["window_invalid"] == 1
    assert sm.counts["field_factors"] == 6
    off = OnlineSmoother(CFG, hs, SmootherParams(residual_windows=False), measurement_grid=(int(fm.t_ns[0]), WIN))
    off.push_field(bad)
    assert off.counts["window_invalid"] == 3


@pytest.mark.parametrize("command", ["run", "smooth"])
def test_cli_end_to_end(tmp_path, command):
    from emfusion.cli import main
    from emfusion.geometry import matrix_to_rpy
    from emfusion.io.estimates import read_estimates
    from emfusion.io.tum import read_tum
    from emfusion.simulation.simulate import write_simulation

    dive, truth = simulate("dynamic", CFG, seed=7, options=SimOptions(duration_s=15.0, camera=False))
    sim = write_simulation(tmp_path / "sim", dive, truth, CFG)
    yaw = np.degrees(matrix_to_rpy(quat_to_matrix(truth.q_DB[0]))[2])
    pos = ",".join(f"{x:.4f}" for x in truth.r_D[0])
    out = tmp_path / "out"
    rc = main([command, str(sim / "dive.mcap"), "-o", str(out), "--truth", str(sim),
               "--init-position", pos, "--init-yaw", f"{yaw:.3f}"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    est = read_estimates(out / "estimates.mcap", f"/emfusion/{'online' if command == 'run' else 'batch'}/pose")
    t, _p, _q = read_tum(out / "estimates.tum")
    assert len(est.t_ns) == len(t) == s["valid"] > 100
    assert est.dock_z is not None and est.velocity is not None
    assert s["input"]["notes"] == [] and s["input"]["stamps"]["mag"]["gaps"] == 0
    # the real front end (sign tracking, demodulation) in the loop: looser than synthetic
    assert s["rmse_m"] < (0.04 if command == "run" else 0.02), s["rmse_m"]


def test_bad_keyframe_dt_is_an_error(tmp_path):
    from emfusion.cli import main

    rc = main(["run", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "o"), "--keyframe-dt", "0"])
    assert rc == 1


def test_gauss_newton_step_halving_path():
    """GN converges from a far start on a nonlinear graph (exercises the step scaling)."""
    import gtsam

    from emfusion.smoother.batch import _scaled, gauss_newton

    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(1, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    g.add(gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(gtsam.Rot3.Rz(1.0), np.array([1.0, 0, 0])),
                                   gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(gtsam.Rot3.Rx(2.5), np.array([3.0, -2, 1])))
    v.insert(2, gtsam.Pose3(gtsam.Rot3.Ry(-2.5), np.array([-3.0, 2, 1])))
    _out, it, e0, e1 = gauss_newton(g, v, 50, 1e-12)
    assert e1 < 1e-9 * e0 and it >= 2
    d = gtsam.VectorValues()
    d.insert(1, np.ones(6))
    np.testing.assert_array_equal(_scaled(d, 0.25).at(1), np.full(6, 0.25))


def test_per_sample_pushes_equal_the_chunked_replay(dyn):
    """A navigation stack pushing one sample at a time (push_imu, push_pressure, push_field
    in arrival order) gets exactly the estimates of replay's chunked array pushes."""
    _dive, _truth, _fm, hs = dyn
    T = int(hs.t_ns) + 8_000_000_000
    ea, eb = online_replay(dyn, t_end=T).estimates(), _push_records(dyn, SmootherParams(), T).estimates()
    assert len(ea.t_ns) > 70
    np.testing.assert_array_equal(ea.t_ns, eb.t_ns)
    np.testing.assert_array_equal(ea.position, eb.position)
    np.testing.assert_array_equal(ea.cov, eb.cov)


def _push_records(dyn, params, T, late_fields=False, extra_pressure=None, field_offset=None):
    """OnlineSmoother(params) fed one record at a time up to T: IMU, pressure and windows
    in stamp order, ties as replay orders them (a window at its end stamp, before the IMU
    sample there, as a front end running ahead would give it; ``late_fields``: after it, as the magnetometer sample
    completing it usually arrives). ``extra_pressure``: (stamp, Pa) of one more pressure
    sample; ``field_offset``: (end stamp, T) added to the window ending there."""
    dive, _truth, fm, hs = dyn
    sm = OnlineSmoother(CFG, hs, params, measurement_grid=(int(fm.t_ns[0]), WIN))
    half = round(CFG.frontend.window_s * 1e9) // 2
    ev = [(int(t), 1, "imu", i) for i, t in enumerate(dive.imu.t_ns)]
    ev += [(int(t), 2, "pressure", float(p)) for t, p in zip(dive.pressure.t_ns, dive.pressure.pressure_pa,
                                                                 strict=True)]
    if extra_pressure is not None:
        ev.append((int(extra_pressure[0]), 2, "pressure", float(extra_pressure[1])))
    ev += [(int(t) + half, 1.5 if late_fields else 0, "field", i) for i, t in enumerate(fm.t_ns)]
    for t, _rank, kind, x in sorted(ev):
        if t > T:
            break
        if kind == "imu" and t >= sm.t0 - 10**9:
            sm.push_imu(t, dive.imu.gyro[x], dive.imu.accel[x])
        elif kind == "pressure":
            sm.push_pressure(t, x)
        elif kind == "field":
            w = fm.select(np.array([x]))
            if field_offset and field_offset[0] == t:
                w = dataclasses.replace(w, b=w.b + field_offset[1])
            sm.push_field(w)
    sm.finish()
    return sm


def test_window_arriving_after_the_imu_sample_at_its_end_joins_that_keyframe(dyn):
    """The magnetometer sample that completes a window (at its end, a keyframe stamp) usually
    arrives just after the IMU's sample there. The keyframe waits ``stamp_wait_s`` of IMU
    time for it: one iSAM2 update per keyframe and the same estimates as when the window
    comes first; without the wait every window cost a second update."""
    _dive, _truth, _fm, hs = dyn
    T = int(hs.t_ns) + 8_000_000_000
    first = _push_records(dyn, SmootherParams(), T)
    late = _push_records(dyn, SmootherParams(), T, late_fields=True)
    late_nowait = _push_records(dyn, SmootherParams(stamp_wait_s=0.0), T, late_fields=True)
    ea, eb = first.estimates(), late.estimates()
    assert len(ea.t_ns) > 70
    np.testing.assert_array_equal(ea.t_ns, eb.t_ns)
    np.testing.assert_array_equal(ea.position, eb.position)
    n_windows = first.counts["field_factors"] // len(CFG.beacon.coils)
    assert n_windows > 10
    assert len(late.cpu_s) == len(first.cpu_s) == len(first.times)  # one update per keyframe
    assert len(late_nowait.cpu_s) >= len(first.cpu_s) + n_windows - 2


def test_near_iteration_steps_again_only_updates_with_fields_in_range(dyn):
    """A keyframe update bringing windows with the vehicle predicted inside
    near_iteration_m takes a second Gauss-Newton step: none with 0, one per keyframe with
    windows (one window per 0.5 s: every second keyframe) with a range covering the dive."""
    _dive, _truth, _fm, hs = dyn
    T = int(hs.t_ns) + 8_000_000_000
    off = online_replay(dyn, t_end=T, near_iteration_m=0.0)
    on = online_replay(dyn, t_end=T, near_iteration_m=100.0)
    assert off.counts["near_iterations"] == 0
    n_windows = on.counts["field_factors"] // len(CFG.beacon.coils)
    assert abs(on.counts["near_iterations"] - n_windows) <= 2 and n_windows > 10
    assert len(on.cpu_s) == len(off.cpu_s)  # the step is inside the keyframe's update
    a, b = off.estimates(), on.estimates()
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    assert 0 < np.abs(a.position - b.position).max() < 0.01


@pytest.mark.parametrize("what", ["pressure", "field"])
def test_an_input_reaches_no_estimate_stamped_before_it(dyn, what):
    """With the wait, inputs stamped up to stamp_wait_s after a stamp have arrived when its
    estimate is made; they are held until then: an input changes no estimate stamped before
    it, and does change later ones. A pressure sample 10 ms after a keyframe with an
    estimate (between the regular samples: that keyframe's depth interpolates); a window
    (by its end) with 0.2 s keyframes and a 60 ms wait, where the 0.5 s windows end 50 ms
    after an output stamp."""
    dive, _truth, fm, hs = dyn
    T = int(hs.t_ns) + 8_000_000_000
    if what == "pressure":
        p, wait = SmootherParams(), 20_000_000
        sm0 = _push_records(dyn, p, T)
        kf = np.intersect1d(sm0.times, sm0.estimates().t_ns)  # keyframes that are output stamps
        s = int(kf[np.searchsorted(kf, int(hs.t_ns) + 5_000_000_000)])  # one after 5 s
        t_in = s + 10_000_000
        depth_pa = float(np.interp(s, dive.pressure.t_ns, dive.pressure.pressure_pa))
        a = sm0.estimates()
        b = _push_records(dyn, p, T, extra_pressure=(t_in, depth_pa + 2000.0)).estimates()  # 0.2 m
    else:
        p, wait = SmootherParams(stamp_wait_s=0.06, online_keyframe_dt_s=0.2), 60_000_000
        ends = fm.t_ns + round(CFG.frontend.window_s * 1e9) // 2
        t_in = int(ends[np.searchsorted(ends, int(hs.t_ns) + 5_000_000_000)])
        a = _push_records(dyn, p, T).estimates()
        b = _push_records(dyn, p, T, field_offset=(t_in, 3e-7)).estimates()  # 10 sigma per component
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    before = a.t_ns < t_in
    assert before.sum() > 40 and (~before).sum() > 10
    assert np.any(a.t_ns[before] >= t_in - wait)  # an estimate made after the input arrived
    np.testing.assert_array_equal(a.position[before], b.position[before])
    assert np.abs(a.position[~before] - b.position[~before]).max() > 1e-4
