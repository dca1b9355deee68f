"""Simulate a dive: sensor streams (:class:`~emfusion.dive.Dive`) and ground truth.

``simulate(scenario, cfg, seed, impairments, options) -> (Dive, Truth)``. Stamps are int64
ns from ``EPOCH_NS``; every phase and sinusoid is computed from dive-relative time
t = k / rate (never from absolute seconds). The magnetometer's nominal stamps are the truth
grid. Same seed (and options), same dive: the seed is split into independent streams for
the trajectory, coil phases, magnetometer noise, IMU, depth and camera; impairments draw
from their own seed. Camera frames are rendered only during the docking handshake hold,
where the markers are in view. ``write_simulation`` stores dive.mcap, truth.npz,
truth.tum, truth_dock.tum and meta.json in a directory.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emfusion.config import Config, load_config
from emfusion.dive import Dive, ImageFrame, ImuSamples, MagSamples, PressureSamples
from emfusion.errors import ConfigError
from emfusion.geometry import rpy_to_matrix
from emfusion.simulation import sensors
from emfusion.simulation.impairments import Impairments
from emfusion.simulation.trajectory import SCENARIOS, ScenarioOptions, build_trajectory
from emfusion.simulation.truth import PHASES, Truth

logger = logging.getLogger(__name__)

EPOCH_NS = 1_700_000_000 * 1_000_000_000
_STREAMS = ("trajectory", "phases", "mag", "imu", "depth", "camera")


@dataclass(frozen=True)
class SimOptions:
    """Simulation switches. ``None`` means: take the config's value."""

    model: str | None = None  # field model of the truth: "dipole" | "loop"
    depth: bool | None = None  # FluidPressure stream
    camera: bool = True  # render handshake frames (docking only)
    noise: bool = True  # sensor noise and IMU biases (off: ideal sensors, for tests)
    duration_s: float | None = None  # None: the scenario's natural length
    dock_depth_m: float = 1.5  # W origin (dock at dive start) below the surface
    jpeg_quality: int = 80
    truth_rate_hz: float | None = None  # truth grid rate; None: the magnetometer's stamps
    progress: bool = False  # tqdm bar over camera frames (stderr)
    scenario: ScenarioOptions = field(default_factory=ScenarioOptions)


def sample_stamps(duration_s: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Nominal stamps (int64 ns) and dive-relative times (s) at ``rate_hz`` over the dive."""
    k = np.arange(int(np.floor(duration_s * rate_hz + 1e-9)) + 1)
    t = k / rate_hz
    return EPOCH_NS + np.round(k * (1e9 / rate_hz)).astype(np.int64), t


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> quaternions (N, 4) xyzw with w >= 0 (vectorised)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    return q * np.where(q[:, 3:4] < 0, -1.0, 1.0)


def simulate(scenario: str, cfg: Config | None = None, seed: int = 0,
             impairments: Impairments | None = None,
             options: SimOptions | None = None) -> tuple[Dive, Truth]:
    """Simulate ``scenario`` (static | dynamic | range | docking); returns (dive, truth)."""
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; use one of {', '.join(SCENARIOS)}")
    cfg = cfg or load_config()
    imp = impairments or Impairments(seed=seed)
    opt = options or SimOptions()
    model = opt.model or cfg.beacon.model
    if model not in ("dipole", "loop"):
        raise ConfigError(f"field model must be 'dipole' or 'loop', got {model!r}")
    if opt.duration_s is not None and opt.duration_s <= 0:
        raise ConfigError(f"duration must be > 0 s, got {opt.duration_s}")
    rng = dict(zip(_STREAMS, (np.random.default_rng(s)
                              for s in np.random.SeedSequence(seed).spawn(len(_STREAMS)))))
    wall = time.perf_counter()

    traj = build_trajectory(scenario, opt.scenario, rng["trajectory"], opt.duration_s)
    duration = opt.duration_s if opt.duration_s is not None else traj.duration_s

    mag_ns, t = sample_stamps(duration, cfg.magnetometer.rate_hz)
    # Truth on the magnetometer's nominal stamps (or its own, coarser grid if asked).
    truth_ns, t_tr = (mag_ns, t) if opt.truth_rate_hz is None else sample_stamps(duration, opt.truth_rate_hz)
    st = traj.vehicle(t_tr)
    p_WD, R_WD = traj.dock(t_tr)
    r_D = sensors.relative_position(st.p, p_WD, R_WD)
    R_DB = np.einsum("nji,njk->nik", R_WD, st.R_WB)
    seg, phase = traj.labels(t_tr)

    n = len(cfg.beacon.coils)
    mtruth = sensors.MagTruth(
        phases_rad=rng["phases"].uniform(0.0, 2.0 * np.pi, n),
        frequencies_hz=imp.true_frequencies(cfg.beacon.frequencies_hz),
        moment_scale=imp.moment_scale(n),
        R_BM=imp.R_BM(cfg.magnetometer.misalignment_rpy_deg),
        model=model,
    )
    t_true = t + imp.sample_offsets_s(len(t))
    field_M, saturated = sensors.magnetometer(cfg, traj, t_true, mtruth, rng["mag"], opt.noise)

    imu_ns, t_imu = sample_stamps(duration, cfg.imu.rate_hz)
    gyro, accel, biases = sensors.imu(cfg, traj, t_imu, rng["imu"], opt.noise)

    use_depth = cfg.depth.enabled if opt.depth is None else opt.depth
    pressure = None
    if use_depth:
        p_ns, t_p = sample_stamps(duration, cfg.depth.rate_hz)
        pressure = PressureSamples(p_ns, sensors.pressure(cfg, traj, t_p, rng["depth"],
                                                          opt.dock_depth_m, opt.noise))

    images, info = [], None
    if opt.camera and scenario == "docking":
        images, info = render_camera(cfg, traj, duration, rng["camera"], opt)

    dive = Dive(
        mag=MagSamples(mag_ns, field_M),
        imu=ImuSamples(imu_ns, gyro, accel, None),
        images=images,
        camera_info=info,
        pressure=pressure,
        source=f"simulate:{scenario}:seed={seed}",
    )
    meta = dict(traj.meta)
    meta.update(
        seed=seed, field_model=model, t0_ns=int(EPOCH_NS), t_handshake_ns=int(EPOCH_NS),
        duration_s=round(float(duration), 9), dock_depth_m=opt.dock_depth_m, noise=opt.noise,
        coil_phases_rad=mtruth.phases_rad.tolist(),
        nominal_frequencies_hz=cfg.beacon.frequencies_hz.tolist(),
        true_frequencies_hz=mtruth.frequencies_hz.tolist(),
        R_BM=mtruth.R_BM.tolist(), saturated_samples=int(saturated.any(axis=1).sum()),
        gyro_bias0=biases["gyro_bias"][0].tolist(), accel_bias0=biases["accel_bias"][0].tolist(),
        camera_frames=len(images), phases=PHASES, phase_intervals=traj.phase_intervals(),
        **imp.describe(n),
    )
    truth = Truth(t_ns=truth_ns, p_WB=st.p, q_WB=quat_xyzw(st.R_WB), v_WB=st.v, p_WD=p_WD,
                  q_WD=quat_xyzw(R_WD), r_D=r_D, q_DB=quat_xyzw(R_DB), segment=seg, phase=phase,
                  meta=meta)
    logger.info("simulated %s: %.1f s, %d mag, %d imu, %d frames in %.2f s", scenario, duration,
                len(mag_ns), len(imu_ns), len(images), time.perf_counter() - wall)
    return dive, truth


def render_camera(cfg: Config, traj, duration: float, rng: np.random.Generator,
            opt: SimOptions) -> tuple[list[ImageFrame], object]:
    """JPEG frames at the camera rate during the handshake hold, and the CameraInfo."""
    import cv2

    from emfusion.simulation.camera import camera_info, render_frame

    cam_ns, t_c = sample_stamps(duration, cfg.camera.rate_hz)
    _, phase = traj.labels(t_c)
    keep = phase == PHASES.index("handshake")
    cam_ns, t_c = cam_ns[keep], t_c[keep]
    st = traj.vehicle(t_c)
    p_WD, R_WD = traj.dock(t_c)
    R_DB = np.einsum("nji,njk->nik", R_WD, st.R_WB)
    p_DB = sensors.relative_position(st.p, p_WD, R_WD)
    R_BC = rpy_to_matrix(*np.deg2rad(cfg.camera.rpy_deg))
    p_BC = np.asarray(cfg.camera.position_m)
    frames = []
    it = range(len(t_c))
    if opt.progress:
        from tqdm import tqdm

        it = tqdm(it, desc="camera frames", unit="frame", leave=False)
    for k in it:
        R_DC = R_DB[k] @ R_BC
        p_DC = p_DB[k] + R_DB[k] @ p_BC
        img = render_frame(cfg, R_DC, p_DC, rng)
        if img is None:
            continue
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(opt.jpeg_quality)])
        if not ok:  # pragma: no cover
            raise RuntimeError("OpenCV failed to encode a JPEG frame")
        frames.append(ImageFrame(t_ns=int(cam_ns[k]), format="jpeg", data=buf.tobytes()))
    return frames, camera_info(cfg, int(frames[0].t_ns if frames else EPOCH_NS))


def write_simulation(directory: str | Path, dive: Dive, truth: Truth, cfg: Config,
                     extra_meta: dict | None = None, progress: bool = False) -> Path:
    """Write dive.mcap, truth.npz, truth.tum, truth_dock.tum and meta.json to ``directory``."""
    from emfusion.io.dive_mcap import write_dive

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    write_dive(d / "dive.mcap", dive, cfg.topics,
               mag_noise_std=cfg.magnetometer.noise_std_tesla,
               gyro_noise_std=cfg.imu.gyro_noise_density * np.sqrt(cfg.imu.rate_hz),
               accel_noise_std=cfg.imu.accel_noise_density * np.sqrt(cfg.imu.rate_hz),
               pressure_noise_std=cfg.depth.noise_std_pa, progress=progress)
    truth.save(d)
    meta = {k: truth.meta[k] for k in ("scenario", "seed", "field_model", "duration_s",
                                       "t0_ns", "camera_frames", "saturated_samples")}
    meta.update(config=cfg.source, mag_samples=len(dive.mag.t_ns), imu_samples=len(dive.imu.t_ns),
                pressure_samples=0 if dive.pressure is None else len(dive.pressure.t_ns),
                files=["dive.mcap", "truth.npz", "truth.tum", "truth_dock.tum"])
    meta.update(extra_meta or {})
    (d / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return d
