"""Dock motion model: the dock hangs on a wire from the surface platform.

Roll and pitch are small (tight prior towards zero), yaw and x/y drift slowly (random
walks), and the depth z_WD heaves with the waves. Choice for z (``HeaveParams.model``):

* "oscillator" (default): a damped oscillator driven by white noise on (z, zdot),
  zddot = -w^2 z - 2 zeta w zdot + q xi, the usual second-order wave-motion shaping
  filter. It needs a dock heave-rate variable (Vector1, m/s, in W) per dock state. It is
  discretised exactly (Van Loan): x_{k+1} = Phi x_k + w_k, w_k ~ N(0, Q(dt)); q is set so
  the stationary std of z is ``amplitude_m`` (q^2 = 4 zeta w^3 amplitude^2).
* "random_walk": z is a random walk of ``z_random_walk`` m/sqrt(s) inside the dock's
  BetweenFactorPose3, no extra variable (robust to unknown wave periods, less informative).

The oscillator acts on the heave about the dock's mean depth: z_WD = m + h. W is the dock
frame at the handshake, so in W the mean depth is m = -h(t_handshake), unknown (up to the
heave amplitude; 7 cm seen in simulated dives): with ``mean_depth`` a single Vector1
variable m (prior N(0, amplitude_m), which is the stationary prior of h(0) = -m) joins
every heave factor. Horizontally (``xy_model``) the dock either random-walks
(``xy_random_walk``) or, "stationary" (a dock hanging from a fixed point), follows a
first-order Gauss-Markov process about the handshake position x = y = 0 with stationary
std ``xy_sigma_m`` and correlation time ``xy_tau_s``.

Tuning defaults: 6 s wave period, zeta 0.15 (5-7 s swell), 0.05 m heave std (the
simulator's sea: 5 + 3 cm sinusoids at 7 and 5 s, std 4.1 cm; docking seed 3, batch:
zeta 0.3 / 0.1 m gave 22 mm position, 18 mm heave; 0.15 / 0.05 m: 18 / 12 mm); roll/pitch
prior 1 deg; yaw 0.1 deg/sqrt(s); x/y 5 mm/sqrt(s) (a hanging dock sways little).
W is the dock frame at the handshake: anchor D_0 with :func:`make_dock_anchor`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache, partial

import gtsam
import numpy as np
from scipy.linalg import expm

from emfusion.errors import EstimationError

_FREE = 1e3  # sigma for a component a factor leaves unconstrained


@dataclass(frozen=True)
class HeaveParams:
    """Dock motion model parameters (SI: m, s, rad)."""

    model: str = "oscillator"  # "oscillator" or "random_walk"
    wave_period_s: float = 6.0
    damping: float = 0.15
    amplitude_m: float = 0.05  # stationary std of z_WD about its mean (oscillator)
    z_random_walk: float = 0.05  # m/sqrt(s) (random_walk model)
    roll_pitch_sigma: float = math.radians(1.0)  # prior towards level, rad
    roll_pitch_random_walk: float = math.radians(0.5)  # rad/sqrt(s)
    yaw_random_walk: float = math.radians(0.1)  # rad/sqrt(s)
    xy_random_walk: float = 0.005  # m/sqrt(s)
    anchor_sigma: float = 1e-6  # D_0 = identity (definition of W)
    mean_depth: bool = True  # oscillator about an unknown constant mean depth m (in W)
    xy_model: str = "stationary"  # "stationary" (Gauss-Markov about x = y = 0) or "random_walk"
    xy_sigma_m: float = 0.01  # stationary std of the dock's x/y (stationary model)
    xy_tau_s: float = 30.0  # correlation time of the dock's x/y (stationary model)

    def __post_init__(self) -> None:
        if self.model not in ("oscillator", "random_walk"):
            raise EstimationError(f"heave model must be 'oscillator' or 'random_walk', got {self.model!r}")
        if self.xy_model not in ("stationary", "random_walk"):
            raise EstimationError(f"dock xy_model must be 'stationary' or 'random_walk', got {self.xy_model!r}")
        for name in ("wave_period_s", "damping", "amplitude_m", "z_random_walk", "roll_pitch_sigma",
                     "roll_pitch_random_walk", "yaw_random_walk", "xy_random_walk", "anchor_sigma",
                     "xy_sigma_m", "xy_tau_s"):
            if not getattr(self, name) > 0:
                raise EstimationError(f"HeaveParams.{name} must be > 0, got {getattr(self, name)}")

    @property
    def omega(self) -> float:
        return 2.0 * math.pi / self.wave_period_s


FIXED_DOCK = HeaveParams(amplitude_m=1e-4, xy_sigma_m=1e-4, roll_pitch_sigma=1e-4,
                         roll_pitch_random_walk=1e-5, yaw_random_walk=1e-5)
"""A rigidly mounted dock ([dock] mount = "fixed"): it stays at the handshake pose."""


def heave_from_config(dock) -> HeaveParams:
    """The dock model of a config's ``[dock]`` section (:class:`emfusion.config.Dock`)."""
    if dock.mount == "fixed":
        return FIXED_DOCK
    return HeaveParams(wave_period_s=dock.wave_period_s, damping=dock.heave_damping,
                       amplitude_m=dock.heave_std_m, xy_sigma_m=dock.sway_std_m,
                       xy_tau_s=dock.sway_time_s, yaw_random_walk=math.radians(dock.yaw_walk_deg_rt_s))


@lru_cache(maxsize=256)
def oscillator_transition(omega: float, zeta: float, amplitude: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation (Phi (2, 2), Q (2, 2)) of the driven damped oscillator over dt [s]."""
    A = np.array([[0.0, 1.0], [-omega**2, -2.0 * zeta * omega]])
    q2 = 4.0 * zeta * omega**3 * amplitude**2
    M = np.zeros((4, 4))  # Van Loan: expm([[-A, G G^T], [0, A^T]] dt)
    M[:2, :2] = -A
    M[:2, 2:] = np.diag([0.0, q2])
    M[2:, 2:] = A.T
    E = expm(M * dt)
    Phi = E[2:, 2:].T
    Q = Phi @ E[:2, 2:]
    Phi.setflags(write=False)
    Q = 0.5 * (Q + Q.T)
    Q.setflags(write=False)
    return Phi, Q


def make_dock_anchor(key_dock: int, params: HeaveParams = HeaveParams()) -> gtsam.PriorFactorPose3:
    """Tight prior D_0 = identity: W is the dock frame at the handshake."""
    return gtsam.PriorFactorPose3(key_dock, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, params.anchor_sigma))


def make_dock_level_prior(key_dock: int, params: HeaveParams = HeaveParams()) -> gtsam.PriorFactorPose3:
    """Tight prior of the dock's roll and pitch towards zero; yaw and position left free."""
    s = params.roll_pitch_sigma
    sig = np.array([s, s, _FREE, _FREE, _FREE, _FREE])
    return gtsam.PriorFactorPose3(key_dock, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig))


def make_dock_between(key_d0: int, key_d1: int, dt: float, params: HeaveParams = HeaveParams()):
    """Random walk of the dock pose between consecutive states (C++ BetweenFactorPose3).

    Sigmas grow with sqrt(dt): roll/pitch, yaw, x/y; z too for "random_walk", whereas the
    oscillator model leaves z to :func:`make_heave_factor` (and the stationary x/y model
    leaves x/y to :func:`make_dock_xy_factor`).
    """
    if not dt > 0:
        raise EstimationError(f"dock between factor needs dt > 0, got {dt}")
    sq = math.sqrt(dt)
    z = params.z_random_walk * sq if params.model == "random_walk" else _FREE
    xy = params.xy_random_walk * sq if params.xy_model == "random_walk" else _FREE
    rp, yaw = params.roll_pitch_random_walk * sq, params.yaw_random_walk * sq
    sig = np.array([rp, rp, yaw, xy, xy, z])
    return gtsam.BetweenFactorPose3(key_d0, key_d1, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig))


def _heave_error(Phi, kd0, kw0, kd1, kw1, km, this, values, jacobians):
    T0 = values.atPose3(kd0).matrix()
    T1 = values.atPose3(kd1).matrix()
    m = values.atVector(km)[0] if km is not None else 0.0
    x0 = np.array([T0[2, 3] - m, values.atVector(kw0)[0]])
    x1 = np.array([T1[2, 3] - m, values.atVector(kw1)[0]])
    if jacobians is not None:
        if km is not None:
            jacobians[4] = Phi[:, :1] - np.array([[1.0], [0.0]])
        H0 = np.zeros((2, 6))
        H0[:, 3:] = -Phi[:, :1] * T0[2, :3]  # d z / d v = row z of R_WD
        H1 = np.zeros((2, 6))
        H1[0, 3:] = T1[2, :3]
        jacobians[0] = H0
        jacobians[1] = -Phi[:, 1:2].copy()
        jacobians[2] = H1
        jacobians[3] = np.array([[0.0], [1.0]])
    return x1 - Phi @ x0


def make_heave_factor(key_d0: int, key_w0: int, key_d1: int, key_w1: int, dt: float,
                      params: HeaveParams = HeaveParams(), key_mean: int | None = None
                      ) -> gtsam.CustomFactor:
    """Damped-oscillator factor on (z_WD - m, zdot) of consecutive dock states.

    Keys: dock poses D_k, D_k+1 (Pose3), heave rates w_k, w_k+1 (Vector1, m/s) and, if
    given, the dock's mean depth m in W (Vector1, m; else m = 0). Error x_{k+1} - Phi x_k
    with x = (z_WD - m, w), covariance Q(dt).
    """
    if not dt > 0:
        raise EstimationError(f"heave factor needs dt > 0, got {dt}")
    Phi, Q = oscillator_transition(params.omega, params.damping, params.amplitude_m, float(dt))
    noise = gtsam.noiseModel.Gaussian.Covariance(np.array(Q), False)  # keep correlations
    fn = partial(_heave_error, np.array(Phi), key_d0, key_w0, key_d1, key_w1, key_mean)
    keys = [key_d0, key_w0, key_d1, key_w1] + ([key_mean] if key_mean is not None else [])
    return gtsam.CustomFactor(noise, keys, fn)


def make_mean_depth_prior(key_mean: int, params: HeaveParams = HeaveParams(), mean: float = 0.0,
                          sigma: float | None = None):
    """Prior on the dock's mean depth m in W (Vector1, m): N(0, amplitude_m) at the start,
    the stationary prior of the handshake heave h(0) = -m."""
    s = params.amplitude_m if sigma is None else sigma
    return gtsam.PriorFactorVector(key_mean, np.array([mean]), gtsam.noiseModel.Isotropic.Sigma(1, s))


def _xy_error(a, kd0, kd1, this, values, jacobians):
    T0 = values.atPose3(kd0).matrix()
    T1 = values.atPose3(kd1).matrix()
    if jacobians is not None:
        H0 = np.zeros((2, 6))
        H0[:, 3:] = -a * T0[:2, :3]  # d t / d v = R_WD (right perturbation)
        H1 = np.zeros((2, 6))
        H1[:, 3:] = T1[:2, :3]
        jacobians[0] = H0
        jacobians[1] = H1
    return T1[:2, 3] - a * T0[:2, 3]


def make_dock_xy_factor(key_d0: int, key_d1: int, dt: float, params: HeaveParams = HeaveParams()):
    """Stationary dock x/y (first-order Gauss-Markov about 0): error xy_1 - a xy_0,
    a = exp(-dt / tau), std xy_sigma_m sqrt(1 - a^2) per axis (m, in W)."""
    if not dt > 0:
        raise EstimationError(f"dock xy factor needs dt > 0, got {dt}")
    a = math.exp(-dt / params.xy_tau_s)
    sig = params.xy_sigma_m * math.sqrt(1.0 - a * a)
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(2, sig), [key_d0, key_d1],
                              partial(_xy_error, a, key_d0, key_d1))


def make_heave_rate_prior(key_w: int, params: HeaveParams = HeaveParams(), rate: float = 0.0):
    """Prior on a heave rate w (Vector1) at its stationary std omega * amplitude [m/s]."""
    sigma = params.omega * params.amplitude_m
    return gtsam.PriorFactorVector(key_w, np.array([rate]), gtsam.noiseModel.Isotropic.Sigma(1, sigma))

