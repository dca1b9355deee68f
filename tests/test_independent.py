"""The independent bench: magpylib coils against the project's field models, the scenario
draw, determinism per seed, the range-bin evaluation and errorstate's per-axis saturation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from emfusion.calibration import bound_report as br
from emfusion.calibration import errorstate as es
from emfusion.config import config_from_dict, load_config
from emfusion.evaluation import RANGE_BINS_M, range_bin_nees, range_bin_stats
from emfusion.geometry import so3_exp
from emfusion.io.estimates import PoseEstimates
from emfusion.physics.beacon import coil_field_jacobians, coil_fields
from emfusion.simulation import independent as ind
from emfusion.simulation.finite_coils import CoilGeometry, coil_sources, finite_coil_fields
from emfusion.simulation.truth import PHASES, Truth

CFG = load_config()


def _unit_points(n: int, radius: float, seed: int) -> np.ndarray:
    r = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * r / np.linalg.norm(r, axis=1, keepdims=True)


# ------------------------------------------------------------------ magpylib truth
def test_one_flat_loop_is_the_projects_loop_model():
    """Wiring (axis, ampere-turns, diameter) of the magpylib coils: a flat loop is the same
    physics as emfusion.physics.loop (two implementations; mu0 differs by 1e-10)."""
    r = _unit_points(200, 1.0, 1)
    B = finite_coil_fields(r, coil_sources(CFG.beacon, CoilGeometry(0.0, 1)))
    ref = coil_fields(r, CFG.beacon, "loop")
    assert np.max(np.linalg.norm(B - ref, axis=2) / np.linalg.norm(ref, axis=2)) < 1e-6


@pytest.mark.parametrize("length, loops", [(0.0, 1), (0.1, 5), (0.12, 3)])
def test_solenoid_on_axis_differs_from_the_dipole_by_its_finite_size(length, loops):
    """On a coil's axis at z >> size, a loop at axial offset o gives the dipole field times
    1 + 3 o / z + (6 o^2 - 1.5 a^2) / z^2 + O(z^-3); symmetric offsets cancel the odd terms,
    so B / B_dipole - 1 = (6 <o^2> - 1.5 a^2) / z^2 + O(z^-4)."""
    a = CFG.beacon.coils[0].core_diameter_m / 2
    o = (np.arange(loops) + 0.5) / loops * length - 0.5 * length
    z = np.array([1.5, 2.0, 3.0])
    src = coil_sources(CFG.beacon, CoilGeometry(length, loops))
    for i, c in enumerate(CFG.beacon.coils):
        pts = z[:, None] * np.asarray(c.axis)[None, :]
        got = finite_coil_fields(pts, src)[:, i] @ np.asarray(c.axis)
        dip = coil_fields(pts, CFG.beacon, "dipole")[:, i] @ np.asarray(c.axis)
        want = (6 * np.mean(o**2) - 1.5 * a * a) / z**2
        # the next order is ~ 2 ((a^2 + max o^2) / z^2)^2 (1.875 a^4 / z^4 for a flat loop)
        nxt = 10.0 * ((a * a + np.max(o**2)) / z**2) ** 2
        assert np.all(np.abs(got / dip - 1.0 - want) < nxt)
    assert abs(want[0]) > 1e-4 or length == 0.1  # not identity (0.1 m / 5 loops nearly cancels)


def test_finite_coil_far_field_and_core_gain():
    r = _unit_points(300, 1.5, 2)
    geo = CoilGeometry(0.12, 4, core_gain=1.3)
    B = finite_coil_fields(r, coil_sources(CFG.beacon, geo, np.array([1.1, 0.9, 1.0])))
    dip = coil_fields(r, CFG.beacon, "dipole") * (1.3 * np.array([1.1, 0.9, 1.0]))[None, :, None]
    rel = np.linalg.norm(B - dip, axis=2) / np.linalg.norm(dip, axis=2)
    size2 = (0.06**2 + 0.06**2)
    assert rel.max() < 3.0 * size2 / 1.5**2  # the quadrupole-free O((size / r)^2) residue
    assert rel.max() > 1e-5  # a finite coil, not the dipole


# ------------------------------------------------------------------ scenario draw
def test_scenario_draw_ranges():
    draws = [ind.draw_scenario(s) for s in range(200)]
    for d in draws:
        assert 1.0 <= d.handshake_range_m <= 1.5 and 6.0 <= d.hold_s <= 10.0
        assert 0.02 - 1e-12 <= sum(d.heave_amplitudes_m) <= 0.10 + 1e-12
        assert 2 <= len(d.heave_amplitudes_m) <= 3
        assert max(map(abs, d.frequency_error)) <= 0.005
        assert max(map(abs, d.moment_error)) <= 0.10
        assert np.linalg.norm(d.misalignment_rotvec_rad) <= math.radians(5.0) + 1e-12
        assert 0.10 <= d.contact_range_m <= 0.14
        assert len(d.markers) in (4, 6)
    assert {d.depth for d in draws} == {True, False}
    assert {len(d.markers) for d in draws} == {4, 6}
    assert max(max(map(abs, d.frequency_error)) for d in draws) > 0.0049
    assert max(sum(d.heave_amplitudes_m) for d in draws) > 0.095


def test_variant_draw_ranges():
    nominal = CFG.beacon.frequencies_hz
    for seed in range(50):
        assert ind.draw_scenario(seed, "plain").extras == ind.Extras()
        g = np.asarray(ind.draw_scenario(seed, "gains").extras.mag_gain)
        assert np.allclose(g, g.T) and np.abs(g - np.eye(3)).max() <= 0.03
        d = np.abs(ind.draw_scenario(seed, "drift").extras.current_drift)
        assert np.all((d >= 0.01) & (d <= 0.02))
        th = ind.draw_scenario(seed, "thrusters").extras
        off = np.min(np.abs(np.subtract.outer(th.lines_hz, nominal)), axis=1)
        assert len(th.lines_hz) == 2 and np.all((off >= 0.5) & (off <= 2.0))
        amp = np.linalg.norm(th.lines_tesla, axis=1) / CFG.magnetometer.noise_std_tesla
        assert np.all((amp >= 1.0) & (amp <= 5.0))
        # the variant draws its extras only: the dive itself is the plain one
        assert dataclasses.replace(ind.draw_scenario(seed, "gains"), variant="plain",
                                   extras=ind.Extras()) == ind.draw_scenario(seed)
    with pytest.raises(Exception, match="unknown bench variant"):
        ind.draw_scenario(1, "storm")


@pytest.mark.parametrize("seed", [0, 3, 7, 11])
def test_scenario_trajectory(seed):
    """Into 0.1-0.14 m, relative speed <= 0.25 m/s, the heave crosses the beacon's plane
    during the hold at its depth, 35-75 s long."""
    sc = ind.draw_scenario(seed)
    tr = ind.trajectory(sc)
    t = np.arange(0.0, tr.duration_s, 0.01)
    st = tr.vehicle(t)
    p, R = tr.dock(t)
    r = np.einsum("nji,nj->ni", R, st.p - p)
    rng = np.linalg.norm(r, axis=1)
    assert rng.min() == pytest.approx(sc.contact_range_m, abs=0.01)
    assert rng.max() < math.hypot(1.5, 0.6) + 0.02  # the descent below the handshake point
    v = np.linalg.norm(np.gradient(r, t, axis=0), axis=1)
    assert v.max() <= ind.MAX_REL_SPEED
    hold = t < sc.hold_s
    assert np.allclose(st.p[hold, 2], 0.0) and np.ptp(r[hold, 2]) > 0.01
    assert 35.0 < tr.duration_s < 75.0


def test_nominal_config_carries_no_perturbation(tmp_path):
    sc = ind.draw_scenario(5, "gains")
    cfg = ind.nominal_config(sc)
    # the beacon as configured, with the winding as built (its length and sections)
    assert all(c.length_m == sc.coil_length_m and c.sections == sc.coil_loops
               for c in cfg.beacon.coils)
    assert cfg.beacon == dataclasses.replace(CFG.beacon, coils=tuple(
        dataclasses.replace(c, length_m=cn.length_m, sections=cn.sections)
        for c, cn in zip(CFG.beacon.coils, cfg.beacon.coils)))
    assert cfg.magnetometer == CFG.magnetometer
    assert cfg.depth.enabled == sc.depth and len(cfg.markers.markers) == len(sc.markers)
    assert cfg.camera.rpy_deg == sc.camera_rpy_deg
    assert not np.allclose(sc.extras.mag_gain, np.eye(3))
    import tomllib

    from emfusion.config import config_to_toml

    assert config_from_dict(tomllib.loads(config_to_toml(cfg))).beacon == cfg.beacon


def test_same_seed_same_dive():
    a_d, a_t, _ = ind.simulate_bench(ind.draw_scenario(4, "thrusters"), camera=False)
    b_d, b_t, _ = ind.simulate_bench(ind.draw_scenario(4, "thrusters"), camera=False)
    c_d, _, _ = ind.simulate_bench(ind.draw_scenario(5, "thrusters"), camera=False)
    assert np.array_equal(a_d.mag.field, b_d.mag.field) and np.array_equal(a_d.imu.accel, b_d.imu.accel)
    assert np.array_equal(a_t.r_D, b_t.r_D)
    assert a_d.mag.field.shape != c_d.mag.field.shape or not np.array_equal(a_d.mag.field, c_d.mag.field)
    # near the beacon the magnetometer clips at its range
    assert np.abs(a_d.mag.field).max() == pytest.approx(CFG.magnetometer.range_tesla)
    assert a_t.meta["saturated_samples"] > 0


def test_bench_field_is_magpylib_not_the_projects_model():
    """The bench's magnetometer (noise and quantisation off, no misalignment) reads magpylib's
    flat loops rotated into the body, not physics.beacon's dipole."""
    sc = dataclasses.replace(ind.draw_scenario(2), coil_length_m=0.0, coil_loops=1,
                             misalignment_rotvec_rad=(0.0, 0.0, 0.0))
    cfg = ind.nominal_config(sc).replace(magnetometer=dataclasses.replace(
        CFG.magnetometer, noise_std_tesla=0.0, resolution_tesla=0.0))
    tr = ind.trajectory(sc)
    t = np.array([0.0])
    b, _ = ind.magnetometer(cfg, sc, tr, t, np.full(3, np.pi / 2), np.random.default_rng(0))
    st = tr.vehicle(t)
    peak = finite_coil_fields(st.p, coil_sources(cfg.beacon, CoilGeometry(0.0, 1),
                                                 1.0 + np.asarray(sc.moment_error)))[0].sum(0)
    want = st.R_WB[0].T @ (peak + np.asarray(cfg.magnetometer.earth_field_tesla))
    np.testing.assert_allclose(b[0], want, rtol=1e-9, atol=1e-15)
    dip = coil_fields(st.p, cfg.beacon, "dipole")[0] * (1.0 + np.asarray(sc.moment_error))[:, None]
    assert np.linalg.norm(peak - dip.sum(0)) > 1e-4 * np.linalg.norm(peak)


# ------------------------------------------------------------------ range bins
def _line_truth(r: np.ndarray, t_ns: np.ndarray) -> Truth:
    n = len(t_ns)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return Truth(t_ns, r, q, np.zeros((n, 3)), np.zeros((n, 3)), q, r, q,
                 np.full(n, -1, np.int32), np.full(n, PHASES.index("approach"), np.int8))


def test_range_bin_rmse_by_hand():
    t = np.arange(8, dtype=np.int64) * 10**8
    r = np.column_stack([[0.1, 0.2, 0.4, 0.5, 0.7, 1.2, 1.4, 2.0], np.zeros(8), np.zeros(8)])
    err = np.array([[0.01, 0, 0], [0, 0.03, 0], [0.002, 0, 0], [0, 0, 0.004],
                    [0.05, 0, 0], [0, 0.01, 0], [0, 0.02, 0], [9.0, 0, 0]])
    cov = np.tile(np.diag([1e-4, 1e-4, 1e-4, 1.0, 1.0, 1.0]), (8, 1, 1))
    est = PoseEstimates(t, r + err, np.tile([0.0, 0.0, 0.0, 1.0], (8, 1)), cov)
    st = range_bin_stats(est, _line_truth(r, t))
    assert list(st) == list(RANGE_BINS_M)
    assert st[(0.0, 0.3)].rmse_m == pytest.approx(math.sqrt((0.01**2 + 0.03**2) / 2))
    assert st[(0.3, 0.6)].rmse_m == pytest.approx(math.sqrt((0.002**2 + 0.004**2) / 2))
    assert st[(0.6, 1.0)].rmse_m == pytest.approx(0.05) and st[(0.6, 1.0)].n == 1
    assert st[(1.0, 1.5)].rmse_m == pytest.approx(math.sqrt((0.01**2 + 0.02**2) / 2))
    nees = range_bin_nees(est, _line_truth(r, t))
    assert nees[(0.0, 0.3)] == pytest.approx((1.0 + 9.0) / 2)
    assert range_bin_stats(est, _line_truth(r, t), exclude_phases=("approach",))[(0.0, 0.3)].n == 0


# ------------------------------------------------------------------ errorstate
def _one_window(r, R, rng_t=math.inf, earth=(0.0, 0.0, 0.0)):
    s = dataclasses.replace(es.Sensors.from_config(CFG, np.eye(6), np.array([])), accel_nd=0.0,
                            gyro_nd=0.0, accel_rw=0.0, gyro_rw=0.0, accel_b0=0.0, gyro_b0=0.0,
                            flat=10.0, range_tesla=rng_t, earth_W=earth)
    path = es.TruthPath(np.array([0.0, s.window_s / 2]), np.tile(r, (2, 1)), np.tile(R, (2, 1, 1)),
                        np.tile([0, 0, es.G], (2, 1)))
    P0 = np.diag(np.r_[np.full(3, 100.0), np.zeros(3), np.full(3, 1e-20), np.zeros(6), 1.0])
    res = es.run(path, s, CFG, use=frozenset({"field"}), smooth=False, P0=P0)
    return br.pos_std(path, res["Pf"], s)[-1], s


def _fisher_bound(r, R, sigma, axes) -> float:
    """sqrt(trace) of (J + prior)^-1 with the magnetometer axes ``axes`` only (by hand)."""
    J = coil_field_jacobians(r[None], CFG.beacon)[0]
    H = np.vstack([(R.T @ Ji)[axes] for Ji in J]) / sigma
    return math.sqrt(np.trace(np.linalg.inv(H.T @ H + np.eye(3) / 100.0)))


def test_clipped_axis_carries_nothing_the_others_do():
    r, R = np.array([0.18, 0.05, -0.1]), so3_exp([0.05, -0.1, 0.3])
    b = (coil_fields(r[None], CFG.beacon)[0] @ R).reshape(-1)
    earth = np.array([2e-5, 1.3e-5, -3.5e-5])
    peak = np.abs(b.reshape(-1, 3)).sum(0) + np.abs(R.T @ earth)
    j = int(np.argmax(peak))
    rng_t = 0.5 * (peak[j] + np.sort(peak)[-2])  # clips axis j only
    full, s = _one_window(r, R)
    clipped, s = _one_window(r, R, rng_t, tuple(earth))
    assert list(es.clipped_axes(b, R, s)) == [k == j for k in range(3)]
    keep = [k for k in range(3) if k != j]
    assert np.linalg.norm(full) == pytest.approx(_fisher_bound(r, R, s.field_sigma, [0, 1, 2]), rel=1e-6)
    assert np.linalg.norm(clipped) == pytest.approx(_fisher_bound(r, R, s.field_sigma, keep), rel=1e-6)
    assert np.linalg.norm(clipped) > 1.05 * np.linalg.norm(full)
    none, _ = _one_window(r, R, 1e-9, tuple(earth))  # every axis clipped: the prior
    np.testing.assert_allclose(none, np.full(3, 10.0), rtol=1e-9)


def test_dock_model_is_the_estimators():
    from emfusion.factors.heave import heave_from_config

    assert es.dock_model(dataclasses.replace(CFG.dock, mount="fixed"))["dock_gm"] == ()
    m = es.dock_model(CFG.dock)
    hp = heave_from_config(CFG.dock)
    (amp, period, zeta), = m["heave"]
    assert amp / math.sqrt(2) == pytest.approx(hp.amplitude_m) and zeta == hp.damping
    assert period == pytest.approx(CFG.dock.wave_period_s)
    assert [d for d, _, _ in m["dock_gm"]] == ["x", "y", "roll", "pitch", "yaw"]
    # the stationary processes hold their std over time (IMU off, no measurements)
    s = dataclasses.replace(es.Sensors.from_config(CFG, np.eye(6), np.array([])), **m)
    path = es.TruthPath(np.arange(0, 20.0, 0.5), np.tile([0.5, 0.0, -0.3], (40, 1)),
                        np.tile(np.eye(3), (40, 1, 1)), np.tile([0, 0, es.G], (40, 1)))
    res = es.run(path, s, CFG, use=frozenset(), smooth=False)
    for i, _, std, tau in es.gm_states(s):
        if math.isfinite(tau):
            assert math.sqrt(res["Pf"][-1][i, i]) == pytest.approx(std, rel=1e-6)


def test_per_sample_clipping_keeps_the_unclipped_samples():
    """With the coils' frequencies and phases, clipping is judged per sample: an axis below the
    range keeps all its information, an axis clipped throughout none, a partly clipped axis a
    fraction; the dominant coil's row loses most (its peaks are the clipped samples)."""
    s0 = es.Sensors.from_config(CFG, np.eye(6), np.array([]))
    s = dataclasses.replace(s0, excitation=((16.0, 0.3), (20.0, 1.1), (25.0, 2.0)),
                            earth_W=(0.0, 0.0, 0.0))
    b = np.array([[1.0, 0.0, 0.1], [0.2, 0.0, 0.1], [0.1, 0.0, 0.1]]).reshape(-1) * 1e-4
    R = np.eye(3)
    w = es.field_weights(b, R, dataclasses.replace(s, range_tesla=0.99e-4 * 0.7), 3.0).reshape(3, 3)
    assert np.all(w[:, 1] == 1.0)  # y sees nothing from the coils: never clips
    assert np.all(w[:, 2] == 1.0)  # z peaks at 0.3e-4 < 0.69e-4
    assert 0.0 < w[0, 0] < w[1, 0] < 1.0 and 0.0 < w[2, 0] < 1.0
    clip_all = dataclasses.replace(s, range_tesla=1e-9)
    w = es.field_weights(b, R, clip_all, 3.0).reshape(3, 3)
    assert np.all(w[:, [0, 2]] == 0.0) and np.all(w[:, 1] == 1.0)  # y reads ~0: never clips
    assert np.all(es.field_weights(b, R, dataclasses.replace(s, range_tesla=1.0), 3.0) == 1.0)


# ------------------------------------------------------------------ static grid
def test_grid_dive_is_static_where_it_should_be():
    """Dock still throughout, 16 points 0.15 m apart at 0.45 m below the beacon, zero
    velocity in every hold, each hold long enough for the calibration's dwell detection."""
    from emfusion.calibration.calibrate import RestParams, rest_keyframes

    sc = ind.draw_scenario(3)
    tr = ind.grid_trajectory(sc)
    t = np.arange(0.0, tr.duration_s, 0.01)
    st = tr.vehicle(t)
    p_WD, R_WD = tr.dock(t)
    assert np.all(p_WD == 0.0) and np.allclose(R_WD, np.eye(3), atol=0.0)
    seg, phase = tr.labels(t)
    pts = ind.grid_points()
    assert len(np.unique(np.round(pts, 9), axis=0)) == 16
    assert np.allclose(pts[:, 2], -0.45) and np.ptp(pts[:, 0]) == pytest.approx(0.45)
    hops = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(hops, ind.GRID_SPACING_M)
    assert sorted(set(seg[seg >= 0])) == list(range(16))
    first = phase == PHASES.index("handshake")
    assert np.all(st.p[first] == pts[0]) and t[first][-1] >= ind.GRID_FIRST_HOLD_S - 0.011
    rest = rest_keyframes(np.round(t * 1e9).astype(np.int64), st.v, RestParams())
    for k in range(16):
        m = seg == k
        assert np.all(st.v[m] == 0.0) and np.allclose(st.p[m], pts[k], rtol=0, atol=1e-12)
        assert np.ptp(t[m]) == pytest.approx(ind.GRID_DWELL_S, abs=0.011)
        assert rest[m].mean() > 0.7  # the calibration's zero-velocity prior covers the hold
    moving = (seg < 0) & ~first
    speed = np.linalg.norm(st.v, axis=1)
    assert speed.max() <= ind.GRID_SPEED_M_S + 1e-9 and speed[moving].max() > 0.9 * ind.GRID_SPEED_M_S
    assert not rest[moving & (speed > 0.01)].any()


def test_grid_dive_deterministic_and_fixed_in_config():
    sc = ind.draw_scenario(6)
    a_d, a_t, a_cfg = ind.simulate_bench(sc, camera=False, manoeuvre="grid")
    b_d, b_t, _ = ind.simulate_bench(ind.draw_scenario(6), camera=False, manoeuvre="grid")
    c_d, _, _ = ind.simulate_bench(ind.draw_scenario(7), camera=False, manoeuvre="grid")
    assert np.array_equal(a_d.mag.field, b_d.mag.field) and np.array_equal(a_d.imu.gyro, b_d.imu.gyro)
    assert np.array_equal(a_t.r_D, b_t.r_D)
    assert a_d.mag.field.shape == c_d.mag.field.shape  # the same grid, other hardware and noise
    assert not np.allclose(a_d.mag.field, c_d.mag.field, atol=1e-6)
    assert a_cfg.dock.mount == "fixed" and a_t.meta["manoeuvre"] == "grid"
    assert np.all(a_t.p_WD == 0.0) and np.allclose(a_t.q_WD, [0.0, 0.0, 0.0, 1.0])
    # the hardware of the draw, the nominal config otherwise
    assert a_cfg.replace(dock=CFG.dock) == ind.nominal_config(sc).replace(dock=CFG.dock)
    with pytest.raises(Exception, match="unknown bench manoeuvre"):
        ind.simulate_bench(sc, camera=False, manoeuvre="circle")
