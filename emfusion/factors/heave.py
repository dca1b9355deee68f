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

Tuning defaults: 6 s wave period, zeta 0.3 (broad-band sea), 0.1 m heave std; roll/pitch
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
    damping: float = 0.3
    amplitude_m: float = 0.1  # stationary std of z_WD (oscillator)
    z_random_walk: float = 0.05  # m/sqrt(s) (random_walk model)
    roll_pitch_sigma: float = math.radians(1.0)  # prior towards level, rad
    roll_pitch_random_walk: float = math.radians(0.5)  # rad/sqrt(s)
    yaw_random_walk: float = math.radians(0.1)  # rad/sqrt(s)
    xy_random_walk: float = 0.005  # m/sqrt(s)
    anchor_sigma: float = 1e-6  # D_0 = identity (definition of W)

    def __post_init__(self) -> None:
        if self.model not in ("oscillator", "random_walk"):
            raise EstimationError(f"heave model must be 'oscillator' or 'random_walk', got {self.model!r}")
        for name in ("wave_period_s", "damping", "amplitude_m", "z_random_walk", "roll_pitch_sigma",
                     "roll_pitch_random_walk", "yaw_random_walk", "xy_random_walk", "anchor_sigma"):
            if not getattr(self, name) > 0:
                raise EstimationError(f"HeaveParams.{name} must be > 0, got {getattr(self, name)}")

    @property
    def omega(self) -> float:
        return 2.0 * math.pi / self.wave_period_s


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
    oscillator model leaves z to :func:`make_heave_factor`.
    """
    if not dt > 0:
        raise EstimationError(f"dock between factor needs dt > 0, got {dt}")
    sq = math.sqrt(dt)
    z = params.z_random_walk * sq if params.model == "random_walk" else _FREE
    rp, yaw, xy = params.roll_pitch_random_walk * sq, params.yaw_random_walk * sq, params.xy_random_walk * sq
    sig = np.array([rp, rp, yaw, xy, xy, z])
    return gtsam.BetweenFactorPose3(key_d0, key_d1, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig))


def _heave_error(Phi, kd0, kw0, kd1, kw1, this, values, jacobians):
    T0 = values.atPose3(kd0).matrix()
    T1 = values.atPose3(kd1).matrix()
    x0 = np.array([T0[2, 3], values.atVector(kw0)[0]])
    x1 = np.array([T1[2, 3], values.atVector(kw1)[0]])
    if jacobians is not None:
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
                      params: HeaveParams = HeaveParams()) -> gtsam.CustomFactor:
    """Damped-oscillator factor on (z_WD, zdot) of consecutive dock states.

    Keys: dock poses D_k, D_k+1 (Pose3) and heave rates w_k, w_k+1 (Vector1, m/s).
    Error x_{k+1} - Phi x_k with x = (z_WD, w), covariance Q(dt).
    """
    if not dt > 0:
        raise EstimationError(f"heave factor needs dt > 0, got {dt}")
    Phi, Q = oscillator_transition(params.omega, params.damping, params.amplitude_m, float(dt))
    noise = gtsam.noiseModel.Gaussian.Covariance(np.array(Q), False)  # keep correlations
    fn = partial(_heave_error, np.array(Phi), key_d0, key_w0, key_d1, key_w1)
    return gtsam.CustomFactor(noise, [key_d0, key_w0, key_d1, key_w1], fn)


def make_heave_rate_prior(key_w: int, params: HeaveParams = HeaveParams(), rate: float = 0.0):
    """Prior on a heave rate w (Vector1) at its stationary std omega * amplitude [m/s]."""
    sigma = params.omega * params.amplitude_m
    return gtsam.PriorFactorVector(key_w, np.array([rate]), gtsam.noiseModel.Isotropic.Sigma(1, sigma))

