"""Dock motion model: the dock hangs on a wire from the surface platform.

Roll and pitch are small (tight prior towards zero), yaw and x/y drift slowly (random
walks), and the depth z_WD heaves with the waves. Choice for z (``HeaveParams.model``):

* "oscillator" (default): a damped oscillator driven by white noise on (z, zdot),
  zddot = -w^2 z - 2 zeta w zdot + q xi, the usual second-order wave-motion shaping
  filter. It needs a dock heave-rate variable (Vector1, m/s, in W) per dock state. It is
  discretised exactly (Van Loan): x_{k+1} = Phi x_k + w_k, w_k ~ N(0, Q(dt)); q is set so
  the stationary std of z is ``amplitude_m`` (q^2 = 4 zeta w^3 amplitude^2).
  With ``components`` ((period, damping, std), K >= 2), the heave is a sum of K such
  independent oscillators, h = sum h_i; the heave variable H then has 2K - 1 entries,
  (sum v_i, h_1..h_K-1, v_1..v_K-1) (H[0] is still the heave rate; h_K = z - m - sum h_i),
  and the factor's error is the full state's s_k+1 - Phi s_k, block-diagonal Phi and Q
  (:func:`sum_transition`, :func:`state_map`). The batch smoother can fit the components
  to a first pass (:mod:`emfusion.calibration.sea`).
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
    # sum of K >= 2 oscillators, ((period_s, damping, std_m), ...); () = the single one above
    components: tuple[tuple[float, float, float], ...] = ()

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
        for c in self.components:
            if len(c) != 3 or not all(math.isfinite(x) and x > 0 for x in c):
                raise EstimationError(f"HeaveParams.components: each must be (period_s, damping, std_m), "
                                      f"all > 0, got {c}")

    @property
    def omega(self) -> float:
        return 2.0 * math.pi / self.wave_period_s

    @property
    def oscillators(self) -> tuple[tuple[float, float, float], ...]:
        """((omega rad/s, damping, std m), ...) of the heave's oscillators (K >= 1)."""
        if not self.components:
            return ((self.omega, self.damping, self.amplitude_m),)
        return tuple((2.0 * math.pi / T, z, s) for T, z, s in self.components)

    @property
    def heave_std(self) -> float:
        """Stationary std [m] of the whole heave about its mean."""
        return math.sqrt(sum(s * s for _, _, s in self.oscillators))

    @property
    def state_dim(self) -> int:
        """Dimension of the heave variable H: 2K - 1 (H[0] is the heave rate; 1 for random_walk)."""
        return 2 * len(self.oscillators) - 1 if self.model == "oscillator" else 1


FIXED_DOCK = HeaveParams(amplitude_m=1e-4, xy_sigma_m=1e-4, roll_pitch_sigma=1e-4,
                         roll_pitch_random_walk=1e-5, yaw_random_walk=1e-5)
"""A rigidly mounted dock ([dock] mount = "fixed"): it stays at the handshake pose."""


def heave_from_config(dock) -> HeaveParams:
    """The dock model of a config's ``[dock]`` section (:class:`emfusion.config.Dock`).

    ``wave_periods_s`` with two or more periods: a sum of oscillators (``heave_stds_m`` and
    ``heave_dampings`` one per period or one for all; default heave_std_m / sqrt(K) and
    heave_damping); one period: the single oscillator at that period; none: wave_period_s."""
    if dock.mount == "fixed":
        return FIXED_DOCK
    periods = tuple(dock.wave_periods_s)
    n = max(len(periods), 1)

    def per(values, default):
        v = tuple(values) or (default,)
        return v * n if len(v) == 1 else v

    stds = per(dock.heave_stds_m, dock.heave_std_m / math.sqrt(n))
    damps = per(dock.heave_dampings, dock.heave_damping)
    if len(stds) != n or len(damps) != n:
        raise EstimationError(f"[dock] heave_stds_m / heave_dampings need {n} values (one per "
                              f"wave period) or one, got {len(stds)} / {len(damps)}")
    comps = tuple((float(T), float(z), float(s)) for T, z, s in zip(periods, damps, stds)) if n > 1 else ()
    # the single-oscillator fields (the EKF's model): with a sum, the variance-weighted mean
    # period, heave_damping and the total std (the strongest line at its fitted 0.02 damping
    # made the EKF overconfident: docking NEES 2.7 -> 11.9)
    w = np.square(stds)
    period = float(w @ np.asarray(periods) / w.sum()) if n > 1 else (float(periods[0]) if periods else dock.wave_period_s)
    return HeaveParams(wave_period_s=period, damping=float(damps[0]) if n == 1 else dock.heave_damping,
                       amplitude_m=float(math.sqrt(sum(x * x for x in stds))),
                       components=comps, xy_sigma_m=dock.sway_std_m,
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
    return gtsam.PriorFactorPose3(key_dock, gtsam.Pose3(), _diagonal((s, s, _FREE, _FREE, _FREE, _FREE)))


@lru_cache(maxsize=256)
def _diagonal(sigmas: tuple) -> gtsam.noiseModel.Diagonal:
    """Diagonal noise model of ``sigmas`` (immutable, so shared by the factors that use it)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array(sigmas, dtype=float))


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
    return gtsam.BetweenFactorPose3(key_d0, key_d1, gtsam.Pose3(), _diagonal((rp, rp, yaw, xy, xy, z)))


@lru_cache(maxsize=256)
def sum_transition(oscillators: tuple, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Block-diagonal (Phi, Q) (2K, 2K) over dt [s] of the full state (h_1, v_1, ..., h_K,
    v_K) of independent oscillators ((omega, damping, std), ...)."""
    K = len(oscillators)
    Phi, Q = np.zeros((2 * K, 2 * K)), np.zeros((2 * K, 2 * K))
    for i, (w, z, s) in enumerate(oscillators):
        Phi[2 * i:2 * i + 2, 2 * i:2 * i + 2], Q[2 * i:2 * i + 2, 2 * i:2 * i + 2] = \
            oscillator_transition(w, z, s, dt)
    Phi.setflags(write=False)
    Q.setflags(write=False)
    return Phi, Q


@lru_cache(maxsize=16)
def state_map(K: int) -> np.ndarray:
    """(2K, 2K) A with full state s = A (z - m, H), H = (sum v_i, h_1..h_K-1, v_1..v_K-1):
    h_K = (z - m) - sum h_i, v_K = H[0] - sum v_i (K = 1: the identity, H = (v))."""
    A = np.zeros((2 * K, 2 * K))  # columns: z - m, H[0] = sum v_i, h_1..h_K-1, v_1..v_K-1
    for i in range(K - 1):
        A[2 * i, 2 + i] = 1.0
        A[2 * i + 1, K + 1 + i] = 1.0
    A[2 * K - 2, 0] = 1.0
    A[2 * K - 2, 2:K + 1] = -1.0
    A[2 * K - 1, 1] = 1.0
    A[2 * K - 1, K + 1:] = -1.0
    A.setflags(write=False)
    return A


def stationary_state_cov(params: HeaveParams) -> np.ndarray:
    """(2K, 2K) stationary covariance of the full oscillator state (h_i, v_i)."""
    return np.diag([x for w, _, s in params.oscillators for x in (s * s, (w * s) ** 2)])


def heave_state(params: HeaveParams, h: np.ndarray) -> np.ndarray:
    """The heave variable H (2K - 1,) of full oscillator states h (2K,): (sum v_i, h_1..h_K-1,
    v_1..v_K-1)."""
    h = np.asarray(h, dtype=float)
    return np.concatenate([[h[1::2].sum()], h[0:-2:2], h[1:-2:2]])


def _heave_error(parts, kd0, kw0, kd1, kw1, km, this, values, jacobians):
    """A (z1 - m, H1) - Phi A (z0 - m, H0); ``parts`` from :func:`_heave_parts`."""
    cz0, cz1, jw0, jw1, jm = parts
    T0 = values.atPose3(kd0).matrix()
    T1 = values.atPose3(kd1).matrix()
    m = values.atVector(km)[0] if km is not None else 0.0
    e = (jw1 @ values.atVector(kw1) + jw0 @ values.atVector(kw0)
         + cz1 * (T1[2, 3] - m) - cz0 * (T0[2, 3] - m))
    if jacobians is not None:
        H0 = np.zeros((len(e), 6))
        H0[:, 3:] = -cz0[:, None] * T0[2, :3]  # d z / d v = row z of R_WD
        H1 = np.zeros((len(e), 6))
        H1[:, 3:] = cz1[:, None] * T1[2, :3]
        jacobians[0] = H0
        jacobians[1] = jw0
        jacobians[2] = H1
        jacobians[3] = jw1
        if km is not None:
            jacobians[4] = jm
    return e


def make_heave_factor(key_d0: int, key_w0: int, key_d1: int, key_w1: int, dt: float,
                      params: HeaveParams = HeaveParams(), key_mean: int | None = None
                      ) -> gtsam.CustomFactor:
    """Oscillator-sum factor on (z_WD - m, H) of consecutive dock states.

    Keys: dock poses D_k, D_k+1 (Pose3), heave variables H_k, H_k+1 (Vector of
    ``params.state_dim``; one oscillator: the heave rate, m/s) and, if given, the dock's
    mean depth m in W (Vector1, m; else m = 0). Error s_{k+1} - Phi s_k of the full
    oscillator state s = A (z_WD - m, H) (:func:`state_map`), covariance Q(dt).
    """
    if not dt > 0:
        raise EstimationError(f"heave factor needs dt > 0, got {dt}")
    *parts, noise = _heave_parts(params.oscillators, float(dt))
    fn = partial(_heave_error, parts, key_d0, key_w0, key_d1, key_w1, key_mean)
    keys = [key_d0, key_w0, key_d1, key_w1] + ([key_mean] if key_mean is not None else [])
    return gtsam.CustomFactor(noise, keys, fn)


@lru_cache(maxsize=256)
def _heave_parts(osc: tuple, dt: float) -> tuple:
    """(the z columns of Phi A and A, the constant Jacobians w.r.t. H_0, H_1 and m, the
    noise model of Q) of the heave factor over dt [s] (read-only, shared by its factors)."""
    Phi, Q = sum_transition(osc, dt)
    A = state_map(len(osc))
    PA = Phi @ A
    out = [PA[:, 0].copy(), A[:, 0].copy(), -PA[:, 1:], A[:, 1:].copy(), PA[:, :1] - A[:, :1]]
    for a in out:
        a.setflags(write=False)
    return (*out, gtsam.noiseModel.Gaussian.Covariance(np.array(Q), False))  # keep correlations


def make_mean_depth_prior(key_mean: int, params: HeaveParams = HeaveParams(), mean: float = 0.0,
                          sigma: float | None = None):
    """Prior on the dock's mean depth m in W (Vector1, m): N(0, heave std) at the start,
    the stationary prior of the handshake heave h(0) = -m."""
    s = params.heave_std if sigma is None else sigma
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
    return gtsam.CustomFactor(_isotropic(2, sig), [key_d0, key_d1], partial(_xy_error, a, key_d0, key_d1))


@lru_cache(maxsize=256)
def _isotropic(n: int, sigma: float) -> gtsam.noiseModel.Isotropic:
    """Isotropic noise model (immutable, so shared by the factors that use it)."""
    return gtsam.noiseModel.Isotropic.Sigma(n, sigma)


def make_heave_rate_prior(key_w: int, params: HeaveParams = HeaveParams(), rate: float = 0.0,
                          value: np.ndarray | None = None):
    """Stationary prior on a heave variable H (:func:`heave_state` of the stationary state
    covariance; one oscillator: the rate's std omega * amplitude [m/s]) at mean ``value``
    (default: (rate, 0, ...))."""
    n = params.state_dim
    mean = np.zeros(n) if value is None else np.asarray(value, dtype=float).reshape(n)
    if value is None:
        mean[0] = rate
    if n == 1:
        sigma = params.omega * params.amplitude_m
        return gtsam.PriorFactorVector(key_w, mean, gtsam.noiseModel.Isotropic.Sigma(1, sigma))
    K = len(params.oscillators)
    B = np.linalg.inv(state_map(K))[1:]  # H = rows 1.. of A^-1 s
    C = B @ stationary_state_cov(params) @ B.T
    return gtsam.PriorFactorVector(key_w, mean, gtsam.noiseModel.Gaussian.Covariance(0.5 * (C + C.T)))
