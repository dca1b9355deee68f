"""Simulator: determinism, sensor consistency with the truth, impairments, scenarios, files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from emfusion.config import load_config
from emfusion.geometry import quat_to_matrix
from emfusion.physics.beacon import coil_fields
from emfusion.simulation import sensors
from emfusion.simulation.impairments import Impairments
from emfusion.simulation.simulate import SimOptions, simulate, write_simulation
from emfusion.simulation.trajectory import NO_WAVES, Attitude, ScenarioOptions, VehicleState
from emfusion.simulation.truth import PHASES, Truth

CFG = load_config()
STILL = Attitude(amplitudes_deg=(0.0, 0.0, 0.0))


def _mats(q: np.ndarray) -> np.ndarray:
    return np.array([quat_to_matrix(x) for x in q])


def _no_quantisation(cfg=CFG):
    return cfg.replace(magnetometer=dataclasses.replace(cfg.magnetometer, resolution_tesla=0.0))


def _fit(field: np.ndarray, t: np.ndarray, freqs, phases):
    """Least squares field = sum_i b_i sin(w_i t + phi_i) + c: (b (n, 3), c (3,), (X^T X)^-1)."""
    X = np.column_stack([np.sin(2 * np.pi * f * t + p) for f, p in zip(freqs, phases)]
                        + [np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(X, field, rcond=None)
    return coef[:-1], coef[-1], np.linalg.inv(X.T @ X)


def _ideal_peaks_M(truth: Truth, rows: slice, scale=None, model=None):
    """Expected per-coil peak field in M at truth rows (vehicle and dock still there)."""
    r = truth.r_D[rows].mean(axis=0)
    peaks_D = coil_fields(r[None], CFG.beacon, model)[0] * (1 if scale is None else scale[:, None])
    R_WB = quat_to_matrix(truth.q_WB[rows][0])
    R_WD = quat_to_matrix(truth.q_WD[rows][0])
    return peaks_D @ R_WD.T @ R_WB  # rows: R_WB^T R_WD b_i (R_BM = I)


def test_same_seed_same_dive_and_different_seeds_differ():
    opt = SimOptions(duration_s=1.0)
    a, ta = simulate("docking", CFG, 5, options=opt)
    b, tb = simulate("docking", CFG, 5, options=opt)
    c, _ = simulate("docking", CFG, 6, options=opt)
    assert a.mag.field.tobytes() == b.mag.field.tobytes()
    assert a.imu.accel.tobytes() == b.imu.accel.tobytes()
    assert a.pressure.pressure_pa.tobytes() == b.pressure.pressure_pa.tobytes()
    assert len(a.images) == 11 and [f.data for f in a.images] == [f.data for f in b.images]
    assert ta.meta == tb.meta
    assert not np.array_equal(a.mag.field, c.mag.field)
    assert not np.array_equal(a.imu.gyro, c.imu.gyro)


def test_truth_relative_position_and_frames():
    _, tr = simulate("docking", CFG, 1, options=SimOptions(camera=False, duration_s=70.0))
    R_WD, R_WB = _mats(tr.q_WD), _mats(tr.q_WB)
    r = np.einsum("nji,nj->ni", R_WD, tr.p_WB - tr.p_WD)
    np.testing.assert_allclose(tr.r_D, r, atol=1e-12)
    np.testing.assert_allclose(_mats(tr.q_DB), np.einsum("nji,njk->nik", R_WD, R_WB), atol=1e-9)
    # W is the dock frame at the handshake (dive start); the dock heaves afterwards.
    np.testing.assert_allclose(tr.p_WD[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(R_WD[0], np.eye(3), atol=1e-12)
    assert 0.03 < np.ptp(tr.p_WD[:, 2]) < 0.2
    np.testing.assert_allclose(tr.interp_r(tr.t_ns[::7]), tr.r_D[::7], atol=1e-15)
    mid = (tr.t_ns[:-1] + tr.t_ns[1:]) // 2
    np.testing.assert_allclose(tr.interp_r(mid[:50]), 0.5 * (tr.r_D[:50] + tr.r_D[1:51]), atol=1e-12)


def test_imu_consistent_with_truth():
    """Noiseless gyro integrates to the true attitude; accel + gravity to the true position."""
    dive, tr = simulate("docking", CFG, 2, options=SimOptions(camera=False, noise=False,
                                                               duration_s=40.0))
    assert np.array_equal(dive.imu.t_ns, tr.t_ns)  # both 200 Hz on the same grid
    dt = 1.0 / CFG.imu.rate_hz
    R_true = _mats(tr.q_WB)
    from scipy.spatial.transform import Rotation

    steps = Rotation.from_rotvec(0.5 * (dive.imu.gyro[1:] + dive.imu.gyro[:-1]) * dt)
    R = Rotation.from_matrix(R_true[0])
    worst = 0.0
    for k, s in enumerate(steps):  # trapezoidal rates: O(dt^2) per step, far below 1e-5 rad
        R = R * s
        if k % 100 == 0:
            worst = max(worst, (R.inv() * Rotation.from_matrix(R_true[k + 1])).magnitude())
    assert worst < 1e-5
    a_W = np.einsum("nij,nj->ni", R_true, dive.imu.accel) + sensors.GRAVITY_W
    v = tr.v_WB[0] + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (a_W[1:] + a_W[:-1]) * dt, 0)])
    p = tr.p_WB[0] + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt, 0)])
    # Trapezoid error over 40 s with |da/dt| ~ 0.1 m/s^3: T dt^2 max|a''| / 12 ~ 1e-5 m/s.
    assert np.abs(v - tr.v_WB).max() < 1e-4
    assert np.abs(p - tr.p_WB).max() < 2e-3


def test_level_vehicle_at_rest_reads_plus_g_and_depth():
    opts = SimOptions(noise=False, duration_s=3.0, scenario=ScenarioOptions(attitude=STILL))
    dive, tr = simulate("static", CFG, 0, options=opts)
    R = _mats(tr.q_WB[:1])[0]
    np.testing.assert_allclose(dive.imu.accel, np.tile(R.T @ [0, 0, 9.81], (len(tr), 1)), atol=1e-12)
    np.testing.assert_allclose(dive.imu.gyro, 0.0, atol=1e-15)
    np.testing.assert_allclose(R[2], [0, 0, 1], atol=1e-12)  # level: accel z = +9.81
    d = CFG.depth
    expect = d.atmospheric_pressure_pa + d.water_density * d.gravity * (1.5 - tr.p_WB[0, 2])
    np.testing.assert_allclose(dive.pressure.pressure_pa, expect, rtol=1e-12)


def test_magnetometer_matches_physics_within_noise():
    """At a dwell point, LS at the true frequencies/phases recovers R_BM^T R_WB^T R_WD B_i(r)."""
    opts = SimOptions(duration_s=12.0, scenario=ScenarioOptions(attitude=STILL))
    dive, tr = simulate("static", CFG, 3, options=opts)
    rows = slice(*tr.segments()[0][1:])
    t = tr.t_s[rows]
    b, c, cov = _fit(dive.mag.field[rows], t, tr.meta["true_frequencies_hz"], tr.meta["coil_phases_rad"])
    expect = _ideal_peaks_M(tr, rows)
    m = CFG.magnetometer
    sigma = np.sqrt(m.noise_std_tesla**2 + m.resolution_tesla**2 / 12)  # noise + quantisation
    std = sigma * np.sqrt(np.diag(cov)[:-1])[:, None]
    assert np.all(np.abs(b - expect) < 4.5 * std)
    R_WB = quat_to_matrix(tr.q_WB[rows][0])
    np.testing.assert_array_less(np.abs(c - R_WB.T @ m.earth_field_tesla), 4.5 * sigma * np.sqrt(cov[-1, -1]))
    assert std.max() < 1e-8 < np.abs(expect).min()  # the test has teeth: 10 nT vs >1 uT


class _Fixed:
    """Vehicle still at p (level, yaw 0); dock at the origin."""

    def __init__(self, p):
        self.p = np.asarray(p, float)

    def vehicle(self, t):
        n = len(t)
        return VehicleState(np.tile(self.p, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3)),
                                    np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)))

    def dock(self, t):
        return np.zeros((len(t), 3)), np.tile(np.eye(3), (len(t), 1, 1))


def test_saturation_near_the_beacon():
    mt = sensors.MagTruth(np.zeros(3), CFG.beacon.frequencies_hz, np.ones(3), np.eye(3), "dipole")
    t = np.arange(400) / 200.0
    rng = np.random.default_rng(0)
    full = CFG.magnetometer.range_tesla
    for axis in range(3):
        near, far = np.zeros(3), np.zeros(3)
        near[axis], far[axis] = 0.14, 0.20
        b, sat = sensors.magnetometer(CFG, _Fixed(near), t, mt, rng)
        assert sat.any() and np.abs(b).max() == full
        b, sat = sensors.magnetometer(CFG, _Fixed(far), t, mt, rng)
        assert not sat.any() and np.abs(b).max() < full


def _noiseless_static(imp, cfg=None):
    opts = SimOptions(duration_s=12.0, noise=False, scenario=ScenarioOptions(attitude=STILL))
    return simulate("static", cfg or _no_quantisation(), 4, imp, opts)


def test_moment_and_misalignment_impairments_change_the_truth_only():
    base, tr0 = _noiseless_static(Impairments(seed=9))
    mom, tr1 = _noiseless_static(Impairments(moment_error=0.1, seed=9))
    scale = np.array(tr1.meta["moment_scale"])
    assert set(np.round(scale, 12)) <= {0.9, 1.1}
    rows = slice(*tr0.segments()[0][1:])
    f, ph = tr0.meta["true_frequencies_hz"], tr0.meta["coil_phases_rad"]
    b0, _, _ = _fit(base.mag.field[rows], tr0.t_s[rows], f, ph)
    b1, _, _ = _fit(mom.mag.field[rows], tr0.t_s[rows], f, ph)
    np.testing.assert_allclose(b1, b0 * scale[:, None], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(b0, _ideal_peaks_M(tr0, rows), rtol=1e-9, atol=1e-15)
    assert tr1.meta["coil_phases_rad"] == tr0.meta["coil_phases_rad"]

    mis, tr2 = _noiseless_static(Impairments(misalignment_deg=5.0, seed=9))
    assert np.allclose(np.abs(tr2.meta["misalignment_rpy_deg"]), 5.0)
    R_BM = np.array(tr2.meta["R_BM"])
    np.testing.assert_allclose(mis.mag.field, base.mag.field @ R_BM, atol=1e-18)
    assert np.degrees(np.arccos((np.trace(R_BM) - 1) / 2)) > 5.0
    explicit = Impairments(misalignment_deg=(1.0, -2.0, 3.0)).misalignment_rpy_deg()
    np.testing.assert_array_equal(explicit, [1.0, -2.0, 3.0])


def test_frequency_error_and_jitter():
    base, tr0 = _noiseless_static(Impairments(seed=2))
    fe, tr1 = _noiseless_static(Impairments(frequency_error=0.006, seed=2))
    nominal, true = np.array(tr1.meta["nominal_frequencies_hz"]), np.array(tr1.meta["true_frequencies_hz"])
    np.testing.assert_allclose(np.abs(true / nominal - 1), 0.006, rtol=1e-12)
    assert tr0.meta["true_frequencies_hz"] == tr0.meta["nominal_frequencies_hz"]
    rows = slice(*tr1.segments()[0][1:])
    b, _, _ = _fit(fe.mag.field[rows], tr1.t_s[rows], true, tr1.meta["coil_phases_rad"])
    np.testing.assert_allclose(b, _ideal_peaks_M(tr1, rows), rtol=1e-9, atol=1e-15)
    off = Impairments(jitter_s=1e-3, seed=2).sample_offsets_s(20000)
    assert abs(off.std() - 1e-3) < 5 * 1e-3 / np.sqrt(2 * 20000)
    jit, _ = _noiseless_static(Impairments(jitter_s=1e-3, seed=2))
    assert np.array_equal(jit.mag.t_ns, base.mag.t_ns) and not np.array_equal(jit.mag.field, base.mag.field)
    both = Impairments(moment_error=0.1, jitter_s=1e-3, seed=2)
    assert np.array_equal(both.moment_scale(3), Impairments(moment_error=0.1, seed=2).moment_scale(3))


def test_static_scenario_has_16_dwells_on_a_10cm_grid():
    _, tr = simulate("static", CFG, 0, options=SimOptions())
    segs = tr.segments()
    assert [s[0] for s in segs] == list(range(16))
    pts = np.array([tr.r_D[a:b].mean(axis=0) for _, a, b in segs])
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1), 0.1, atol=1e-9)
    np.testing.assert_allclose(pts[:, 2], 0.35, atol=1e-12)  # one horizontal plane
    for _, a, b in segs:
        assert np.ptp(tr.r_D[a:b], axis=0).max() < 1e-12  # truly still while dwelling
        assert (b - a) / CFG.magnetometer.rate_hz >= 8.0 - 1e-9  # settle + 600 solutions
    d = np.linalg.norm(pts, axis=1)
    assert 0.45 < d.min() and d.max() < 0.85 and 0.6 < d.mean() < 0.7
    assert np.linalg.norm(tr.v_WB, axis=1).max() <= 0.1


def test_range_and_dynamic_scenarios():
    _, tr = simulate("range", CFG, 0, options=SimOptions(scenario=ScenarioOptions(dwell_s=3.0)))
    d = np.array([np.linalg.norm(tr.r_D[a]) for _, a, _ in tr.segments()])
    np.testing.assert_allclose(d, np.arange(1.5, 0.25, -0.1), atol=1e-9)
    _, tr = simulate("dynamic", CFG, 0, options=SimOptions())
    speed = np.linalg.norm(tr.v_WB, axis=1)
    assert abs(speed.max() - 0.1) < 1e-9 and np.sum(np.isclose(speed, 0.1)) / 200 > 7.5
    r = np.linalg.norm(tr.r_D, axis=1)
    assert 0.4 < r.min() and r.max() < 0.9


def test_docking_phases_and_geometry():
    _, tr = simulate("docking", CFG, 0, options=SimOptions(camera=False))
    codes = tr.phase[np.r_[True, np.diff(tr.phase) != 0]]
    assert [PHASES[c] for c in codes] == ["handshake", "descent", "approach", "rise"]
    hs = tr.phase == PHASES.index("handshake")
    np.testing.assert_allclose(np.linalg.norm(tr.p_WB[hs], axis=1), 1.4, atol=1e-12)  # holds in W
    assert np.abs(np.linalg.norm(tr.r_D[hs], axis=1) - 1.4).max() < 0.02  # the dock heaves
    R_DB = _mats(tr.q_DB[:1])[0]  # body x points at the beacon (within the attitude wobble)
    assert R_DB[:, 0] @ (-tr.r_D[0] / np.linalg.norm(tr.r_D[0])) > np.cos(np.radians(4))
    ap = tr.phase == PHASES.index("approach")
    assert np.linalg.norm(tr.v_WB[ap, :2], axis=1).max() <= 0.1
    np.testing.assert_allclose(tr.p_WB[ap, 2], -0.5, atol=1e-12)
    end = tr.r_D[-1]
    # In contact the vehicle follows the dock's heave (not its 0.5 deg tilt, which moves
    # r_D by <= 0.1 m * sin(0.5 deg) ~ 0.9 mm at the 0.1 m horizontal offset).
    assert np.linalg.norm(end[:2]) <= 0.15 and abs(end[2] + 0.2) < 1.5e-3
    _, tr600 = simulate("docking", CFG, 0, options=SimOptions(camera=False, duration_s=300.0))
    assert abs(tr600.meta["duration_s"] - 300.0) < 1e-9
    assert PHASES[tr600.phase[-1]] == "rise" and abs(tr600.r_D[-1, 2] + 0.2) < 1.5e-3


def test_written_dive_reads_back(tmp_path):
    from emfusion.io.dive_mcap import read_dive

    dive, tr = simulate("docking", CFG, 7, options=SimOptions(duration_s=1.5))
    write_simulation(tmp_path / "a", dive, tr, CFG)
    back = read_dive(tmp_path / "a" / "dive.mcap", CFG.topics)
    assert np.array_equal(back.mag.t_ns, dive.mag.t_ns) and np.array_equal(back.mag.field, dive.mag.field)
    assert np.array_equal(back.imu.gyro, dive.imu.gyro) and np.array_equal(back.imu.accel, dive.imu.accel)
    assert np.array_equal(back.pressure.pressure_pa, dive.pressure.pressure_pa)
    assert [f.data for f in back.images] == [f.data for f in dive.images] and len(dive.images) == 16
    assert back.camera_info.width == CFG.camera.width
    t2 = Truth.load(tmp_path / "a")
    for k in ("t_ns", "r_D", "q_DB", "segment", "phase"):
        assert np.array_equal(getattr(t2, k), getattr(tr, k))
    assert t2.meta == json.loads(json.dumps(tr.meta))
    rows = (tmp_path / "a" / "truth.tum").read_text().splitlines()
    assert len(rows) == len(tr) and all(len(r.split()) == 8 for r in rows)
    assert float(rows[0].split()[0]) == pytest.approx(tr.t_ns[0] * 1e-9, abs=1e-6)
    write_simulation(tmp_path / "b", *simulate("docking", CFG, 7, options=SimOptions(duration_s=1.5)), CFG)
    for name in ("dive.mcap", "truth.npz", "truth.tum", "truth_dock.tum", "meta.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_cli(tmp_path, capsys):
    from emfusion.cli import main

    out = tmp_path / "dyn"
    assert main(["simulate", "dynamic", "-o", str(out), "--duration", "2", "--seed", "3",
                 "--moment-error", "0.1,-0.1,0.05", "--model", "loop", "--no-depth"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["field_model"] == "loop" and meta["pressure_samples"] == 0
    assert Truth.load(out).meta["moment_scale"] == [1.1, 0.9, 1.05]
    assert main(["simulate", "static", "-o", str(tmp_path / "x"), "--duration", "-1"]) == 1
    assert "--duration must be > 0" in capsys.readouterr().err
    assert main(["simulate", "static", "-o", str(tmp_path / "x"), "--moment-error", "0.1,0.2"]) == 1


def test_waves_option_tracks_the_grid():
    opts = SimOptions(duration_s=10.0, scenario=ScenarioOptions(waves=dataclasses.replace(
        NO_WAVES, heave_amplitudes_m=(0.05,), heave_periods_s=(6.0,))))
    _, tr = simulate("static", CFG, 0, options=opts)
    _, a, b = tr.segments()[0]
    assert np.ptp(tr.p_WD[a:b, 2]) > 0.05 and np.ptp(tr.r_D[a:b], axis=0).max() < 1e-9


def test_field_model_flag_uses_the_finite_loop():
    cfg = _no_quantisation()
    opts = SimOptions(duration_s=9.0, noise=False, model="loop",
                      scenario=ScenarioOptions(attitude=STILL))
    dive, tr = simulate("static", cfg, 4, options=opts)
    dip, _ = simulate("static", cfg, 4, options=dataclasses.replace(opts, model="dipole"))
    rows = slice(*tr.segments()[0][1:])
    f, ph = tr.meta["true_frequencies_hz"], tr.meta["coil_phases_rad"]
    b, _, _ = _fit(dive.mag.field[rows], tr.t_s[rows], f, ph)
    np.testing.assert_allclose(b, _ideal_peaks_M(tr, rows, model="loop"), rtol=1e-9, atol=1e-15)
    assert tr.meta["field_model"] == "loop" and not np.allclose(dive.mag.field, dip.mag.field)
