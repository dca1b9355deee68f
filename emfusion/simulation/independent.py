"""The independent bench: docking dives drawn at random per seed, fields from magpylib.

``draw_scenario(seed, variant)`` draws one dive's manoeuvre, sea, hardware and
perturbations; ``simulate_bench(scenario)`` returns (Dive, Truth, nominal Config);
``write_bench_dive(directory, scenario)`` stores dive.mcap, truth files, meta.json,
config.toml (NOMINAL hardware only: what a user would write; the estimators are never told
the perturbations) and scenario.json (the draw, for the record). ``manoeuvre="grid"``
flies the same draw's hardware on a static calibration grid instead (:func:`grid_trajectory`).

The magnetometer's field comes from finite coils in magpylib
(:mod:`emfusion.simulation.finite_coils`), never from :mod:`emfusion.physics`; the
trajectory, IMU, depth, camera rendering and MCAP writing are the simulator's own
(:mod:`emfusion.simulation`). Frames as there: W = the dock at the handshake (t = 0), z up.

Draw (uniform unless stated; same seed and variant, same dive):
- manoeuvre: camera hold of 6-10 s at 1.0-1.5 m at the beacon's depth (z_W = 0, so the
  heave moves the beacon's z = 0 plane across the vehicle), any bearing; descent 0.3-0.6 m;
  horizontal approach to 3-7 cm off the axis; 0-3 s dwell; rise on the dock's heave into
  0.10-0.14 m of the beacon; 3-6 s in contact. Move speeds up to 0.25 m/s relative to the
  dock (vehicle peak speed + peak heave rate <= 0.25 m/s).
- sea: 2-3 heave components (periods 4-9 s) of total amplitude 2-10 cm (hanging dock),
  dock tilt 0-1 deg, yaw drift 0-0.05 deg/s.
- hardware errors of the truth: coil frequencies +-0.5 %, moments +-10 %, magnetometer
  misalignment 0-5 deg about a random axis.
- coil windings: 0-0.12 m long (1-5 loops, each at the middle of its share of the length);
  the config states the winding as built (``length_m`` = L, ``sections`` = n: whoever wound
  the coil knows it).
- nominal hardware (in the config): 4 or 6 markers of 8-12 cm on a 8-12 cm ring at
  -5..+15 cm, ring rotated at random; camera 0.25-0.40 m ahead, +-5 cm, +-3 deg; depth
  sensor on or off (p = 0.5). The magnetometer clips at its range (+-2.5 G).
- static grid (``manoeuvre="grid"``, the calibration workflow of docs/calibration.md): the
  dock rigidly mounted (no heave, tilt or yaw drift; the config says ``[dock] mount =
  "fixed"``), the vehicle on a 4 x 4 grid at :data:`GRID_SPACING_M` in the plane
  :data:`GRID_DEPTH_M` below the beacon, centred on its axis (range 0.46-0.55 m), visited
  in snake order: :data:`GRID_FIRST_HOLD_S` at the first point, then a minimum-jerk hop
  (peak :data:`GRID_SPEED_M_S`) and :data:`GRID_DWELL_S` of zero velocity at each point;
  body yaw constant (the drawn bearing + 180 deg) with the simulator's small attitude
  wobble. Hardware errors, coil windings, marker layout, camera and depth sensor as drawn;
  the sea and the docking manoeuvre of the draw are not used.
- variants (reported without a target): ``gains`` per-axis magnetometer gains and soft
  iron up to 3 %; ``drift`` coil currents drifting up to 2 % over the dive; ``thrusters``
  two interference lines 0.5-2 Hz from two of the paper's coil frequencies, fixed in the
  magnetometer frame, 1-5 sample noise std (0.2-1 uT) each.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emfusion.config import Camera, Config, Marker, Markers, config_to_toml, load_config
from emfusion.dive import Dive, ImuSamples, MagSamples, PressureSamples
from emfusion.errors import ConfigError
from emfusion.geometry import so3_exp
from emfusion.simulation import sensors
from emfusion.simulation.finite_coils import CoilGeometry, coil_sources, finite_coil_fields
from emfusion.simulation.simulate import (
    EPOCH_NS,
    SimOptions,
    quat_xyzw,
    render_camera,
    sample_stamps,
)
from emfusion.simulation.trajectory import (
    NO_WAVES,
    Attitude,
    ScenarioOptions,
    Trajectory,
    Waves,
    _Builder,
)
from emfusion.simulation.truth import PHASES, Truth
from emfusion.types import DockMount

VARIANTS = ("plain", "gains", "drift", "thrusters")
MANOEUVRES = ("docking", "grid")
GRID_SPACING_M = 0.15  # between neighbouring grid points
GRID_DEPTH_M = 0.45  # the grid's plane below the beacon (z_D = -0.45 m)
GRID_DWELL_S = 4.0  # zero velocity at each point (the calibration's dwells need >= 2 s)
GRID_FIRST_HOLD_S = 6.0  # at the first point, the handshake
GRID_SPEED_M_S = 0.05  # peak speed of a hop (0.15 m in 5.7 s)
MAX_REL_SPEED = 0.25  # m/s, vehicle relative to the dock
_DRAW = {"manoeuvre": 1, "sea": 2, "hardware": 3, "nominal": 4, "variant": 5, "sensors": 6}


@dataclass(frozen=True)
class Extras:
    """What real hardware does beyond the nominal model (``variant`` draws), SI."""

    mag_gain: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    current_drift: tuple[float, ...] = (0.0, 0.0, 0.0)  # fractional change per coil over the dive
    lines_hz: tuple[float, ...] = ()  # interference frequencies
    lines_tesla: tuple[tuple[float, float, float], ...] = ()  # their amplitude vectors in M


@dataclass(frozen=True)
class BenchScenario:
    """One drawn dive (see the module docstring for the ranges). Lengths m, times s."""

    seed: int
    variant: str
    handshake_range_m: float
    azimuth_deg: float
    hold_s: float
    descent_m: float
    offset_m: float
    dwell_s: float
    contact_range_m: float
    contact_s: float
    speed_m_s: float
    rise_speed_m_s: float
    heave_amplitudes_m: tuple[float, ...]
    heave_periods_s: tuple[float, ...]
    tilt_deg: float
    tilt_period_s: float
    yaw_rate_deg_s: float
    frequency_error: tuple[float, ...]
    moment_error: tuple[float, ...]
    misalignment_rotvec_rad: tuple[float, float, float]
    coil_length_m: float
    coil_loops: int
    markers: tuple[tuple[int, tuple[float, float, float], tuple[float, float, float]], ...]
    marker_size_m: float
    camera_position_m: tuple[float, float, float]
    camera_rpy_deg: tuple[float, float, float]
    depth: bool
    extras: Extras = field(default_factory=Extras)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _heave_rate_max(amps, periods) -> float:
    return float(sum(a * 2 * math.pi / p for a, p in zip(amps, periods)))


def draw_scenario(seed: int, variant: str = "plain") -> BenchScenario:
    """The bench dive of ``seed`` (``variant`` in :data:`VARIANTS`); deterministic."""
    if variant not in VARIANTS:
        raise ConfigError(f"unknown bench variant {variant!r}; use one of {', '.join(VARIANTS)}")
    g = {k: np.random.default_rng([seed, v]) for k, v in _DRAW.items()}
    s = g["sea"]
    k = int(s.integers(2, 4))
    w = s.uniform(0.3, 1.0, k)
    amps = tuple(float(x) for x in w / w.sum() * _u(s, 0.02, 0.10))
    periods = tuple(float(x) for x in s.uniform(4.0, 9.0, k))
    sea = {"heave_amplitudes_m": amps, "heave_periods_s": periods, "tilt_deg": _u(s, 0.0, 1.0),
           "tilt_period_s": _u(s, 5.0, 8.0), "yaw_rate_deg_s": _u(s, 0.0, 0.05)}
    m = g["manoeuvre"]
    v_max = max(MAX_REL_SPEED - _heave_rate_max(amps, periods), 0.05)
    man = {"handshake_range_m": _u(m, 1.0, 1.5), "azimuth_deg": _u(m, -180.0, 180.0),
           "hold_s": _u(m, 6.0, 10.0), "descent_m": _u(m, 0.3, 0.6), "offset_m": _u(m, 0.03, 0.07),
           "dwell_s": _u(m, 0.0, 3.0), "contact_range_m": _u(m, 0.10, 0.14),
           "contact_s": _u(m, 3.0, 6.0), "speed_m_s": _u(m, 0.6, 1.0) * v_max,
           "rise_speed_m_s": min(_u(m, 0.03, 0.08), v_max)}
    h = g["hardware"]
    axis = h.normal(size=3)
    tilt = axis / np.linalg.norm(axis) * math.radians(_u(h, 0.0, 5.0))
    hw = {"frequency_error": tuple(h.uniform(-0.005, 0.005, 3).tolist()),
          "moment_error": tuple(h.uniform(-0.10, 0.10, 3).tolist()),
          "misalignment_rotvec_rad": tuple(tilt.tolist()),
          "coil_length_m": _u(h, 0.0, 0.12), "coil_loops": int(h.integers(1, 6))}
    n = g["nominal"]
    count = int(n.choice([4, 6]))
    ring, z0, rot = _u(n, 0.08, 0.12), _u(n, -0.05, 0.15), _u(n, -180.0, 180.0)
    mk = []
    for i in range(count):
        th = rot + 360.0 * i / count
        c, sn = math.cos(math.radians(th)), math.sin(math.radians(th))
        yaw = (th + 270.0) % 360.0 - 180.0  # faces outward (the paper's +x marker at th = 0)
        mk.append((i, (ring * c, ring * sn, z0), (90.0, 0.0, yaw)))
    nom = {"markers": tuple(mk), "marker_size_m": _u(n, 0.08, 0.12),
           "camera_position_m": (_u(n, 0.25, 0.40), _u(n, -0.05, 0.05), _u(n, -0.05, 0.05)),
           "camera_rpy_deg": (-90.0 + _u(n, -3, 3), _u(n, -3, 3), -90.0 + _u(n, -3, 3)),
           "depth": bool(n.random() < 0.5)}
    return BenchScenario(seed=seed, variant=variant, **man, **sea, **hw, **nom,
                         extras=_extras(variant, g["variant"], hw["frequency_error"]))


def _extras(variant: str, rng: np.random.Generator, freq_err) -> Extras:
    if variant == "gains":
        G = np.eye(3) + np.diag(rng.uniform(-0.03, 0.03, 3))
        off = rng.uniform(-0.03, 0.03, 3)  # symmetric soft-iron couplings xy, xz, yz
        G[0, 1] = G[1, 0] = off[0]
        G[0, 2] = G[2, 0] = off[1]
        G[1, 2] = G[2, 1] = off[2]
        return Extras(mag_gain=tuple(map(tuple, G.tolist())))
    if variant == "drift":
        return Extras(current_drift=tuple((rng.choice([-1.0, 1.0], 3)
                                           * rng.uniform(0.01, 0.02, 3)).tolist()))
    if variant == "thrusters":
        nominal = load_config().beacon.frequencies_hz
        coils = rng.choice(len(nominal), 2, replace=False)
        f = [float(nominal[c] + rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 2.0)) for c in coils]
        noise = load_config().magnetometer.noise_std_tesla
        amps = []
        for _ in f:
            d = rng.normal(size=3)
            amps.append(tuple((d / np.linalg.norm(d) * rng.uniform(1, 5) * noise).tolist()))
        return Extras(lines_hz=tuple(f), lines_tesla=tuple(amps))
    return Extras()


def nominal_config(sc: BenchScenario, base: Config | None = None) -> Config:
    """The config a user would write for this hardware: nominal beacon and sensors, the
    coils' winding length, the dive's marker layout, camera mount and depth sensor; no
    perturbation."""
    cfg = base or load_config()
    markers = Markers(cfg.markers.dictionary, sc.marker_size_m,
                      tuple(Marker(i, p, r) for i, p, r in sc.markers))
    cam: Camera = dataclasses.replace(cfg.camera, position_m=sc.camera_position_m,
                                      rpy_deg=sc.camera_rpy_deg)
    beacon = dataclasses.replace(cfg.beacon, coils=tuple(
        dataclasses.replace(c, length_m=sc.coil_length_m, sections=sc.coil_loops)
        for c in cfg.beacon.coils))
    return cfg.replace(beacon=beacon, markers=markers, camera=cam,
                       depth=dataclasses.replace(cfg.depth, enabled=sc.depth))


def trajectory(sc: BenchScenario) -> Trajectory:
    """The drawn manoeuvre and sea as the simulator's analytic :class:`Trajectory`."""
    az = math.radians(sc.azimuth_deg)
    u = np.array([math.cos(az), math.sin(az), 0.0])
    hs = sc.handshake_range_m * u
    below = hs - [0.0, 0.0, sc.descent_m]
    final = sc.offset_m * u - [0.0, 0.0, sc.descent_m]
    contact = sc.offset_m * u - [0.0, 0.0, math.sqrt(sc.contact_range_m**2 - sc.offset_m**2)]
    b = _Builder(hs, sc.speed_m_s)
    b.hold(sc.hold_s, "handshake")
    b.move(below, "descent")
    b.move(final, "approach")
    b.hold(sc.dwell_s, "approach")
    b.move(contact, "rise", vmax=sc.rise_speed_m_s, track=1)
    b.hold(sc.contact_s, "rise", track=2)
    waves = Waves(heave_amplitudes_m=sc.heave_amplitudes_m, heave_periods_s=sc.heave_periods_s,
                  tilt_deg=sc.tilt_deg, tilt_period_s=sc.tilt_period_s,
                  yaw_rate_deg_s=sc.yaw_rate_deg_s)
    opts = ScenarioOptions(speed_m_s=sc.speed_m_s, handshake_s=sc.hold_s, waves=waves,
                           attitude=Attitude())
    rng = np.random.default_rng([sc.seed, _DRAW["sensors"], 0])
    return Trajectory(b, float(az + math.pi), opts, waves, rng,
                      {"scenario": "independent", "handshake_W": hs.tolist(),
                       "contact_W": contact.tolist(), "azimuth_deg": sc.azimuth_deg})


def grid_points() -> np.ndarray:
    """The static grid's 16 points (16, 3) [m] in D, in the order visited (snake rows)."""
    off = GRID_SPACING_M * (np.arange(4) - 1.5)
    return np.array([[off[ix], off[iy if ix % 2 == 0 else 3 - iy], -GRID_DEPTH_M]
                     for ix in range(4) for iy in range(4)])


def grid_trajectory(sc: BenchScenario) -> Trajectory:
    """The static calibration grid (module docstring) as an analytic :class:`Trajectory`:
    dock still, ``handshake`` hold at point 0, then per point a ``transit`` hop and a hold
    labelled with the point's index as its segment."""
    pts = grid_points()
    b = _Builder(pts[0], GRID_SPEED_M_S)
    b.hold(GRID_FIRST_HOLD_S, "handshake")
    for k, q in enumerate(pts):
        b.move(q, "transit")
        b.hold(GRID_DWELL_S, "transit", seg=k)
    yaw0 = float(math.radians(sc.azimuth_deg) + math.pi)
    opts = ScenarioOptions(speed_m_s=GRID_SPEED_M_S, dwell_s=GRID_DWELL_S,
                           handshake_s=GRID_FIRST_HOLD_S, waves=NO_WAVES, attitude=Attitude())
    rng = np.random.default_rng([sc.seed, _DRAW["sensors"], 0])
    return Trajectory(b, yaw0, opts, NO_WAVES, rng,
                      {"scenario": "independent-grid", "points_D": pts.tolist(),
                       "handshake_W": pts[0].tolist()})


def magnetometer(cfg: Config, sc: BenchScenario, traj: Trajectory, t: np.ndarray,
                 phases: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Field samples (N, 3) [T] in M at times t [s] from magpylib's coils, and the clip mask.

    b_M = G R_BM^T R_WB^T (R_WD sum_i s_i(t) B_i(r) sin(w_i t + phi_i) + B_E) + lines + noise,
    with s_i(t) = 1 + drift_i t / T; quantised and clipped as the configured magnetometer."""
    st = traj.vehicle(t)
    p_WD, R_WD = traj.dock(t)
    r = sensors.relative_position(st.p, p_WD, R_WD)
    geo = CoilGeometry(sc.coil_length_m, sc.coil_loops)
    peak = finite_coil_fields(r, coil_sources(cfg.beacon, geo, 1.0 + np.asarray(sc.moment_error)))
    drift = 1.0 + np.outer(t / max(float(t[-1]), 1e-9), sc.extras.current_drift)
    f = cfg.beacon.frequencies_hz * (1.0 + np.asarray(sc.frequency_error))
    beacon_D = np.einsum("nij,ni->nj", peak, drift * np.sin(2 * np.pi * t[:, None] * f + phases))
    earth_W = np.asarray(cfg.magnetometer.earth_field_tesla)
    total_W = np.einsum("nab,nb->na", R_WD, beacon_D) + earth_W
    b_B = np.einsum("nba,nb->na", st.R_WB, total_W)
    R_BM = so3_exp(np.asarray(sc.misalignment_rotvec_rad))
    b = b_B @ R_BM @ np.asarray(sc.extras.mag_gain).T
    for fl, a in zip(sc.extras.lines_hz, sc.extras.lines_tesla):
        b = b + np.outer(np.sin(2 * np.pi * fl * t + rng.uniform(0, 2 * np.pi)), a)
    mc = cfg.magnetometer
    b = b + rng.normal(0.0, mc.noise_std_tesla, b.shape)
    q = np.round(b / mc.resolution_tesla) * mc.resolution_tesla if mc.resolution_tesla > 0 else b
    return np.clip(q, -mc.range_tesla, mc.range_tesla), np.abs(b) >= mc.range_tesla


def simulate_bench(sc: BenchScenario, base: Config | None = None, camera: bool = True,
                   manoeuvre: str = "docking") -> tuple[Dive, Truth, Config]:
    """(dive, truth, nominal config) of the drawn scenario ``sc`` flown as ``manoeuvre``
    (:data:`MANOEUVRES`): the drawn docking dive, or the static grid on a fixed dock (the
    config then says ``[dock] mount = "fixed"``)."""
    if manoeuvre not in MANOEUVRES:
        raise ConfigError(f"unknown bench manoeuvre {manoeuvre!r}; use one of "
                          f"{', '.join(MANOEUVRES)}")
    cfg = nominal_config(sc, base)
    if manoeuvre == "grid":
        cfg = cfg.replace(dock=dataclasses.replace(cfg.dock, mount=DockMount.FIXED))
    traj = grid_trajectory(sc) if manoeuvre == "grid" else trajectory(sc)
    duration = traj.duration_s
    rng = {k: np.random.default_rng(s) for k, s in zip(
        ("phases", "mag", "imu", "depth", "camera"),
        np.random.SeedSequence([sc.seed, _DRAW["sensors"]]).spawn(5))}
    mag_ns, t = sample_stamps(duration, cfg.magnetometer.rate_hz)
    phases = rng["phases"].uniform(0.0, 2 * np.pi, len(cfg.beacon.coils))
    field_M, clipped = magnetometer(cfg, sc, traj, t, phases, rng["mag"])
    imu_ns, t_imu = sample_stamps(duration, cfg.imu.rate_hz)
    gyro, accel, _ = sensors.imu(cfg, traj, t_imu, rng["imu"])
    pressure = None
    if sc.depth:
        p_ns, t_p = sample_stamps(duration, cfg.depth.rate_hz)
        pressure = PressureSamples(p_ns, sensors.pressure(cfg, traj, t_p, rng["depth"], 1.5))
    images, info = ([], None)
    if camera:
        images, info = render_camera(cfg, traj, duration, rng["camera"], SimOptions())
    dive = Dive(mag=MagSamples(mag_ns, field_M), imu=ImuSamples(imu_ns, gyro, accel, None),
                images=images, camera_info=info, pressure=pressure,
                source=f"independent:{sc.variant}:seed={sc.seed}")
    st = traj.vehicle(t)
    p_WD, R_WD = traj.dock(t)
    seg, phase = traj.labels(t)
    meta = dict(traj.meta, seed=sc.seed, field_model="magpylib finite coils", t0_ns=int(EPOCH_NS),
                t_handshake_ns=int(EPOCH_NS), duration_s=round(float(duration), 9),
                noise=True, coil_phases_rad=phases.tolist(), camera_frames=len(images),
                nominal_frequencies_hz=cfg.beacon.frequencies_hz.tolist(),
                true_frequencies_hz=(cfg.beacon.frequencies_hz
                                     * (1.0 + np.asarray(sc.frequency_error))).tolist(),
                saturated_samples=int(clipped.any(axis=1).sum()), phases=PHASES,
                phase_intervals=traj.phase_intervals(), bench=sc.as_dict(), manoeuvre=manoeuvre)
    truth = Truth(t_ns=mag_ns, p_WB=st.p, q_WB=quat_xyzw(st.R_WB), v_WB=st.v, p_WD=p_WD,
                  q_WD=quat_xyzw(R_WD), r_D=sensors.relative_position(st.p, p_WD, R_WD),
                  q_DB=quat_xyzw(np.einsum("nji,njk->nik", R_WD, st.R_WB)), segment=seg,
                  phase=phase, meta=meta)
    return dive, truth, cfg


def write_bench_dive(directory: str | Path, sc: BenchScenario, base: Config | None = None,
                     manoeuvre: str = "docking") -> Path:
    """Write dive.mcap, truth.npz/.tum, meta.json, config.toml (nominal) and scenario.json
    (the draw and the ``manoeuvre``, see :func:`simulate_bench`)."""
    from emfusion.simulation.simulate import write_simulation

    dive, truth, cfg = simulate_bench(sc, base, manoeuvre=manoeuvre)
    d = write_simulation(directory, dive, truth, cfg)
    (d / "config.toml").write_text(config_to_toml(cfg) + "\n", encoding="utf-8")
    (d / "scenario.json").write_text(json.dumps(dict(sc.as_dict(), manoeuvre=manoeuvre), indent=2)
                                     + "\n", encoding="utf-8")
    return d
