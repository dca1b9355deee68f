"""Sensor models of the simulator, vectorised over samples; times are dive-relative seconds.

- Magnetometer (frame M, tesla): the beacon model of :mod:`emfusion.physics` evaluated at
  the true sampling instants, coil i's field scaled by its true moment factor and driven at
  its true frequency and phase, plus the Earth field, then white noise
  N(0, noise_std_tesla) per axis, quantised to the resolution and clipped to the range.
- IMU (frame B): gyro = omega_B + b_g + n_g; accel = R_WB^T (a_W - g_W) + b_a + n_a with
  g_W = (0, 0, -9.81) (a level vehicle at rest reads +9.81 on z). White noise std =
  density * sqrt(rate); biases = N(0, bias_init) at turn-on plus a random walk.
- Depth (Pa, absolute, at B's origin): p_atm + rho g (dock_depth - z_WB) + N(0, noise_std_pa),
  where dock_depth is the depth of W's origin (the dock at dive start) below the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emfusion.config import Config
from emfusion.physics.beacon import coil_fields
from emfusion.physics.magnetometer import digitise, excitation, ideal_field_body
from emfusion.simulation.trajectory import Trajectory

GRAVITY_W = np.array([0.0, 0.0, -9.81])


@dataclass
class MagTruth:
    """What the magnetometer model needs beyond the config: the true beacon and sensor."""

    phases_rad: np.ndarray  # (n,) coil phases phi_i
    frequencies_hz: np.ndarray  # (n,) true frequencies
    moment_scale: np.ndarray  # (n,) true moment / configured moment
    R_BM: np.ndarray  # (3, 3) true misalignment
    model: str  # "dipole" or "loop"


def relative_position(p_WB: np.ndarray, p_WD: np.ndarray, R_WD: np.ndarray) -> np.ndarray:
    """r_D = R_WD^T (p_WB - p_WD), (N, 3) [m]."""
    return np.einsum("nji,nj->ni", R_WD, p_WB - p_WD)


def magnetometer(cfg: Config, traj: Trajectory, t: np.ndarray, truth: MagTruth,
                 rng: np.random.Generator, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Field samples (N, 3) [T] in M at true instants t [s], and the saturation mask (N,)."""
    state = traj.vehicle(t)
    p_WD, R_WD = traj.dock(t)
    r = relative_position(state.p, p_WD, R_WD)
    peak = coil_fields(r, cfg.beacon, truth.model) * truth.moment_scale[None, :, None]
    exc = excitation(t, 2.0 * np.pi * truth.frequencies_hz, truth.phases_rad)
    b = ideal_field_body(peak, exc, R_WD, state.R_WB, truth.R_BM,
                         np.asarray(cfg.magnetometer.earth_field_tesla))
    m = cfg.magnetometer
    if noise and m.noise_std_tesla > 0:
        b = b + rng.normal(0.0, m.noise_std_tesla, b.shape)
    return digitise(b, m.resolution_tesla, m.range_tesla)


def _bias(rng: np.random.Generator, n: int, init_std: float, rw: float, dt: float) -> np.ndarray:
    b0 = rng.normal(0.0, init_std, 3)
    steps = rng.normal(0.0, rw * np.sqrt(dt), (n, 3))
    steps[0] = 0.0
    return b0 + np.cumsum(steps, axis=0)


def imu(cfg: Config, traj: Trajectory, t: np.ndarray, rng: np.random.Generator,
        noise: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
    """Gyro (N, 3) [rad/s] and accel (N, 3) [m/s^2] in B at times t [s], and the true biases."""
    state = traj.vehicle(t)
    gyro = state.omega_B.copy()
    accel = np.einsum("nji,nj->ni", state.R_WB, state.a - GRAVITY_W)
    biases = {"gyro_bias": np.zeros((len(t), 3)), "accel_bias": np.zeros((len(t), 3))}
    if noise:
        c = cfg.imu
        dt = 1.0 / c.rate_hz
        bg = _bias(rng, len(t), c.gyro_bias_init, c.gyro_bias_random_walk, dt)
        ba = _bias(rng, len(t), c.accel_bias_init, c.accel_bias_random_walk, dt)
        gyro += bg + rng.normal(0.0, c.gyro_noise_density * np.sqrt(c.rate_hz), gyro.shape)
        accel += ba + rng.normal(0.0, c.accel_noise_density * np.sqrt(c.rate_hz), accel.shape)
        biases = {"gyro_bias": bg, "accel_bias": ba}
    return gyro, accel, biases


def pressure(cfg: Config, traj: Trajectory, t: np.ndarray, rng: np.random.Generator,
             dock_depth_m: float, noise: bool = True) -> np.ndarray:
    """Absolute pressure (N,) [Pa] at B's origin at times t [s]."""
    d = cfg.depth
    z = traj.vehicle(t).p[:, 2]
    p = d.atmospheric_pressure_pa + d.water_density * d.gravity * (dock_depth_m - z)
    if noise and d.noise_std_pa > 0:
        p = p + rng.normal(0.0, d.noise_std_pa, len(t))
    return p
