"""Linear-Gaussian error-state model of the vehicle along a known (true) trajectory: the
posterior Cramér-Rao bounds of the magnetometer position r for causal estimation (Kalman
filter covariance, data <= t) and for smoothing (RTS covariance, all data).

Independent of the smoother and of GTSAM. Frames: W = the dock at the handshake, z up,
gravity -9.81 z; B = IMU body (the magnetometer sits at its origin, R_BM = I); D = dock.
Units SI (m, s, rad, T, Pa).

Error state x (16, + dock states): dp (3, W), dv (3, W), dtheta (3, world-frame small angle,
R_WB = Exp(dtheta) R_hat), dba (3, B, m/s^2), dbg (3, B, rad/s), O (1: depth of W's origin
below the surface, m); with heave M (the dock's mean height in W) and (h, h') per heave
oscillator (z_WD = M + sum h), then (a, a') per dock tilt oscillator about W x, y (rad), then
one state per first-order dock process (``Sensors.dock_gm``: sway x, y [m], roll, pitch, yaw
[rad]; Gauss-Markov or random walk), then optionally the static hardware (off by default):
one moment-scale error per coil (``Sensors.scale_sigma``, relative) and the magnetometer
misalignment angles (``Sensors.misalignment_sigma``, rad), constants under their priors
(zero process noise; a coil or axis of sigma 0 gets no state). :func:`dock_model` gives the
dock model the estimators use (``[dock]``: heave oscillators, stationary sway, yaw walk,
roll/pitch held level); :func:`hardware_priors` the hardware priors of the online
calibration (``SmootherParams.calibrate``).
Dynamics: dp' = dv, dv' = -[f_W]x dtheta - R_WB dba + w_a, dtheta' = -R_WB dbg + w_g, bias
random walks, oscillators h'' = -w^2 h - 2 zeta w h' + noise (zeta 0.02 unless given),
x' = -x / tau + noise; discretised exactly (Van Loan) on the path's grid with R_WB
(mid-step) and f_W = a_W + 9.81 z.

Measurements (:func:`measurements`): field windows every window_s (centres window_s / 2 +
k window_s after the handshake), b_i = R_BM^T s_i R_WB^T R_WD B_i(r) (9 numbers, std per
component) with s_i = 1 and R_BM = I on the path; with the hardware states d b_i / d s_i =
b_i and, R_BM = Exp(w) (right perturbation, measurement in M), d b_i / d w = [b_i]x
(:mod:`emfusion.calibration.factors`);
per-axis saturation (``Sensors.range_tesla``, :func:`field_weights`): a clipped axis carries
nothing, the other axes still do. With the coils' true frequencies and phases
(``Sensors.excitation``) clipping is judged per sample of the window (axis j of a sample clips
where |sum_i b_ij sin(w_i t + phi_i) + (R_WB^T B_E)_j| reaches the range) and row (i, j) keeps
the fraction sum_kept sin^2 / sum_all sin^2 of its information; without, a whole window's axis
clips when its peak sum_i |b_ij| + |(R_WB^T B_E)_j| reaches the range;
depth O - z_WB at the depth rate; camera sightings of the body pose in D (6x6 covariance in
ROS order, rotation perturbation in D) at given times; W pinned to the dock at t = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from emfusion.calibration.crlb import EpochNoise
from emfusion.config import Config
from emfusion.geometry import quat_to_matrix, skew, so3_exp, so3_log
from emfusion.physics.beacon import coil_field_jacobians, coil_fields

G = 9.81
NB = 16  # base state size
P, V, TH, BA, BG, O = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), 15
SEGMENTS = (("hold 0-10 s", 0.0, 10.0), ("descent 10-27 s", 10.0, 27.0),
            ("approach 27-33 s", 27.0, 33.0), ("near field 33 s+", 33.0, 1e9))


@dataclass(frozen=True)
class Sensors:
    """Noise and priors (SI). IMU densities per sqrt(Hz); bias walks per sqrt(s)."""

    accel_nd: float
    gyro_nd: float
    accel_rw: float
    gyro_rw: float
    accel_b0: float
    gyro_b0: float
    field_sigma: float  # T per component per window
    window_s: float
    depth_sigma: float  # m per sample
    depth_dt: float
    cam_cov: np.ndarray  # (6, 6) ROS order, per sighting
    cam_times: np.ndarray  # s after the handshake
    vel0: float = 0.01
    flat: float = 1.0  # prior std of position [m] / attitude [rad] / depth origin [m]: flat
    heave: tuple = ()  # ((amplitude m, period s[, damping]), ...): damped oscillators (0.02)
    tilt: tuple = ()  # ((amplitude rad, period s[, damping]) about W x, (.. about W y)): the same
    field_rel_floor: float = 0.0  # extra field std per coil: floor * |B_i| (the smoother's model floor)
    dock_gm: tuple = ()  # ((dof, std, tau s), ...), dof x|y|roll|pitch|yaw; tau inf: walk, std/rt s
    range_tesla: float = math.inf  # magnetometer range per axis (clipped axes carry nothing)
    earth_W: tuple = (0.0, 0.0, 0.0)  # Earth field in W [T] (counts towards the clipping)
    excitation: tuple = ()  # ((frequency Hz, phase rad), ...) per coil: clipping per sample
    sample_rate_hz: float = 200.0  # magnetometer rate (per-sample clipping)
    phase_t0_s: float = 0.0  # the handshake's time on the excitation's clock [s]
    scale_sigma: tuple = ()  # per coil: prior std of the moment scale (relative; 0 = known)
    misalignment_sigma: tuple = ()  # (3,) prior std of the R_BM angles [rad] (0 = known)

    @classmethod
    def from_config(cls, cfg: Config, cam_cov: np.ndarray, cam_times: np.ndarray) -> Sensors:
        i, d, m = cfg.imu, cfg.depth, cfg.magnetometer
        return cls(i.accel_noise_density, i.gyro_noise_density, i.accel_bias_random_walk,
                   i.gyro_bias_random_walk, i.accel_bias_init, i.gyro_bias_init,
                   EpochNoise.from_config(cfg).window_sigma, cfg.frontend.window_s,
                   d.noise_std_pa / (d.water_density * d.gravity), 1.0 / d.rate_hz,
                   np.asarray(cam_cov, float), np.asarray(cam_times, float),
                   range_tesla=m.range_tesla, earth_W=tuple(m.earth_field_tesla))


@dataclass
class TruthPath:
    """Truth on the filter grid: t [s from the handshake], p (N,3) r in D [m], R (N,3,3) R_WB,
    f (N,3) specific force in W [m/s^2]."""

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    f: np.ndarray
    meta: dict = field(default_factory=dict)


def path_from_truth(truth, dt: float = 0.05) -> TruthPath:
    """Resample the truth every ``dt`` s from the handshake; f_W = dv/dt + 9.81 z."""
    t = truth.t_s
    t0 = (int(truth.meta.get("t_handshake_ns", truth.t_ns[0])) - int(truth.t_ns[0])) * 1e-9
    a = np.gradient(truth.v_WB, t, axis=0)
    tg = np.arange(t0, t[-1] + 1e-9, dt)
    idx = np.clip(np.searchsorted(t, tg - 1e-9), 0, len(t) - 1)
    R = np.array([quat_to_matrix(q) for q in truth.q_WB[idx]])
    return TruthPath(tg - t0, truth.r_D[idx].copy(), R, a[idx] + [0.0, 0.0, G], dict(truth.meta))


def hold_extended(path: TruthPath, extra_s: float) -> TruthPath:
    """The same path with the handshake hold ``extra_s`` longer (the first sample repeated)."""
    dt = path.t[1] - path.t[0]
    n = round(extra_s / dt)
    rep = lambda a: np.concatenate([np.repeat(a[:1], n, axis=0), a])
    return TruthPath(np.arange(len(path.t) + n) * dt, rep(path.p), rep(path.R), rep(path.f), path.meta)


def scaled_horizontal(path: TruthPath, k: float) -> TruthPath:
    """The path with x, y (and horizontal accelerations) scaled by k: handshake at k * 1.4 m."""
    s = np.array([k, k, 1.0])
    return TruthPath(path.t, path.p * s, path.R, (path.f - [0, 0, G]) * s + [0, 0, G], path.meta)


_OSC_DAMPING = 0.02
_DOFS = {"x": 0, "y": 1, "roll": 3, "pitch": 4, "yaw": 5}


def oscillators(s: Sensors) -> list[tuple[int, float, float, float]]:
    """(first state index, stationary std, period s, damping) of every dock oscillator: heave
    (m) then tilt about W x, y (rad); each has states (value, rate)."""
    i = NB + (1 if s.heave else 0)
    out = []
    for amp, period, *damping in (*s.heave, *s.tilt):
        out.append((i, amp / math.sqrt(2.0), period, damping[0] if damping else _OSC_DAMPING))
        i += 2
    return out


def gm_states(s: Sensors) -> list[tuple[int, int, float, float]]:
    """(state index, dof code of _DOFS, std, tau s) of the first-order dock processes."""
    i0 = NB + (1 if s.heave else 0) + 2 * (len(s.heave) + len(s.tilt))
    return [(i0 + k, _DOFS[d], std, tau) for k, (d, std, tau) in enumerate(s.dock_gm)]


def _dock_size(s: Sensors) -> int:
    return NB + (1 if s.heave else 0) + 2 * (len(s.heave) + len(s.tilt)) + len(s.dock_gm)


def hardware_states(s: Sensors) -> tuple[list[tuple[int, int, float]], list[tuple[int, int, float]]]:
    """([(state index, coil, std)], [(state index, axis, std [rad])]) of the static hardware
    states: moment scales of the coils with sigma > 0, then misalignment axes with sigma > 0."""
    i = _dock_size(s)
    sc = [(c, float(sd)) for c, sd in enumerate(s.scale_sigma) if sd > 0]
    mis = [(a, float(sd)) for a, sd in enumerate(s.misalignment_sigma) if sd > 0]
    return ([(i + k, c, sd) for k, (c, sd) in enumerate(sc)],
            [(i + len(sc) + k, a, sd) for k, (a, sd) in enumerate(mis)])


def state_size(s: Sensors) -> int:
    sc, mis = hardware_states(s)
    return _dock_size(s) + len(sc) + len(mis)


def hardware_priors(cfg: Config) -> dict:
    """Sensors fields (scale_sigma, misalignment_sigma) of the online calibration's priors
    (:mod:`emfusion.smoother.calibration`): ``Coil.moment_sigma`` per coil and
    ``Magnetometer.misalignment_sigma_deg`` (to rad) per axis."""
    return {"scale_sigma": tuple(float(c.moment_sigma) for c in cfg.beacon.coils),
            "misalignment_sigma": tuple(math.radians(float(d))
                                        for d in cfg.magnetometer.misalignment_sigma_deg)}


def dock_model(dock) -> dict:
    """Sensors fields (heave, dock_gm) of the estimators' dock model for a config's ``[dock]``
    (:func:`emfusion.factors.heave.heave_from_config`): heave oscillators at their periods,
    dampings and stds; sway x, y Gauss-Markov (xy_sigma_m, xy_tau_s); yaw a random walk;
    roll and pitch held level (prior roll_pitch_sigma, walk roll_pitch_random_walk: a
    Gauss-Markov process of that std and tau = 2 sigma^2 / walk^2). "fixed": no dock states."""
    if dock.mount == "fixed":
        return {"heave": (), "tilt": (), "dock_gm": ()}
    from emfusion.factors.heave import heave_from_config

    hp = heave_from_config(dock)
    heave = tuple((std * math.sqrt(2.0), 2 * math.pi / w, z) for w, z, std in hp.oscillators)
    rp_tau = 2.0 * hp.roll_pitch_sigma**2 / hp.roll_pitch_random_walk**2
    gm = (("x", hp.xy_sigma_m, hp.xy_tau_s), ("y", hp.xy_sigma_m, hp.xy_tau_s),
          ("roll", hp.roll_pitch_sigma, rp_tau), ("pitch", hp.roll_pitch_sigma, rp_tau),
          ("yaw", hp.yaw_random_walk, math.inf))
    return {"heave": heave, "tilt": (), "dock_gm": gm}


def rel_maps(s: Sensors, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d r / d x and d phi / d x (3, n each): r = R_WD^T (p - p_WD) in D with z_WD = M + sum h,
    R_WD = Exp(alpha) (alpha = the tilt oscillators, about W x and y, small); phi is the
    relative attitude error in D, R_DB = Exp(phi) R_DB_hat, phi = dtheta - alpha."""
    n = state_size(s)
    Ar, Ath = np.zeros((3, n)), np.zeros((3, n))
    Ar[:, P] = np.eye(3)
    Ath[:, TH] = np.eye(3)
    osc = oscillators(s)
    if s.heave:
        Ar[2, NB] = -1.0
        for i, *_ in osc[:len(s.heave)]:
            Ar[2, i] = -1.0
    for ax, (i, *_) in enumerate(osc[len(s.heave):]):
        Ar[:, i] = skew(r)[:, ax]  # -alpha x r = r x alpha
        Ath[ax, i] = -1.0
    for i, dof, _, _ in gm_states(s):
        if dof < 3:  # dock position
            Ar[dof, i] = -1.0
        else:  # dock rotation about W axis dof - 3
            Ar[:, i] = skew(r)[:, dof - 3]
            Ath[dof - 3, i] = -1.0
    return Ar, Ath


def continuous(R: np.ndarray, f: np.ndarray, s: Sensors) -> tuple[np.ndarray, np.ndarray]:
    """Continuous error dynamics F (n,n) and noise spectral density Qc (n,n) at one instant."""
    n = state_size(s)
    F = np.zeros((n, n))
    Qc = np.zeros((n, n))
    F[P, V] = np.eye(3)
    F[V, TH] = -skew(f)
    F[V, BA] = -R
    F[TH, BG] = -R
    Qc[V, V] = s.accel_nd**2 * np.eye(3)  # R Q R^T = Q (isotropic)
    Qc[TH, TH] = s.gyro_nd**2 * np.eye(3)
    Qc[BA, BA] = s.accel_rw**2 * np.eye(3)
    Qc[BG, BG] = s.gyro_rw**2 * np.eye(3)
    for i, std, period, zeta in oscillators(s):
        w = 2 * math.pi / period
        F[i, i + 1] = 1.0
        F[i + 1, i] = -w * w
        F[i + 1, i + 1] = -2 * zeta * w
        Qc[i + 1, i + 1] = 4 * zeta * w**3 * std**2  # stationary var = std^2
    for i, _, std, tau in gm_states(s):
        F[i, i] = 0.0 if math.isinf(tau) else -1.0 / tau
        Qc[i, i] = std**2 if math.isinf(tau) else 2.0 * std**2 / tau  # stationary var = std^2
    return F, Qc


def _expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a 12-term Taylor series (|A| / 2^s < 0.25:
    truncation < 1e-16); much faster than scipy's Pade for these small, well-scaled blocks."""
    nrm = float(np.max(np.sum(np.abs(A), axis=1)))
    sq = max(0, math.ceil(math.log2(nrm / 0.25))) if nrm > 0 else 0
    X = A / 2.0**sq
    E = np.eye(len(A))
    term = np.eye(len(A))
    for j in range(1, 13):
        term = term @ X / j
        E = E + term
    for _ in range(sq):
        E = E @ E
    return E


def discretise(F: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Van Loan: Phi = exp(F dt), Qd = int Phi Qc Phi^T."""
    n = len(F)
    A = np.zeros((2 * n, 2 * n))
    A[:n, :n] = -F
    A[:n, n:] = Qc
    A[n:, n:] = F.T
    E = _expm(A * dt)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, 0.5 * (Qd + Qd.T)


def field_jacobian(r: np.ndarray, R: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Fields b_i = R^T B_i(r) (9,) [T] and d b / d [dp, dtheta] (9, 6) (coil-major rows)."""
    B = coil_fields(r[None], cfg.beacon)[0]
    J = coil_field_jacobians(r[None], cfg.beacon)[0]
    n = len(B)
    H = np.zeros((3 * n, 6))
    for i in range(n):  # R = Exp(th) R_hat: b = R_hat^T (B - th x B) = R_hat^T (B + [B]x th)
        H[3 * i:3 * i + 3, :3] = R.T @ J[i]
        H[3 * i:3 * i + 3, 3:] = R.T @ skew(B[i])
    return (B @ R).reshape(-1), H


def hardware_jacobian(b: np.ndarray, s: Sensors) -> np.ndarray:
    """d b / d (hardware states) (3 n, n_hw) of the fields b (3 n,) [T] (coil-major, in M =
    B on the path): coil i's scale -> b_i; misalignment axis a -> column a of [b_i]x."""
    sc, mis = hardware_states(s)
    bb = b.reshape(-1, 3)
    H = np.zeros((len(b), len(sc) + len(mis)))
    for k, (_, c, _) in enumerate(sc):
        H[3 * c:3 * c + 3, k] = bb[c]
    for k, (_, a, _) in enumerate(mis):
        H[:, len(sc) + k] = np.concatenate([skew(v)[:, a] for v in bb])
    return H


def initial_cov(s: Sensors) -> np.ndarray:
    """Flat position, attitude and depth origin (and dock mean height); hover velocity prior;
    biases from the turn-on stds; oscillators stationary; hardware at its priors."""
    n = state_size(s)
    d = np.zeros(n)
    d[P] = d[TH] = s.flat**2
    d[V] = s.vel0**2
    d[BA] = s.accel_b0**2
    d[BG] = s.gyro_b0**2
    d[O] = s.flat**2
    if s.heave:
        d[NB] = s.flat**2
    for i, std, period, _ in oscillators(s):
        d[i], d[i + 1] = std**2, (2 * math.pi / period * std) ** 2
    for i, _, std, tau in gm_states(s):
        d[i] = s.flat**2 if math.isinf(tau) else std**2  # pinned at the handshake (dock0)
    for states in hardware_states(s):
        for i, _, std in states:
            d[i] = std**2
    return np.diag(d)


def _update(Pm: np.ndarray, H: np.ndarray, Rn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joseph-form update; returns (P+, I - K H) (the error transition of the update)."""
    S = H @ Pm @ H.T + Rn
    K = np.linalg.solve(S, H @ Pm).T
    IKH = np.eye(len(Pm)) - K @ H
    Pn = IKH @ Pm @ IKH.T + K @ Rn @ K.T
    return 0.5 * (Pn + Pn.T), IKH


def schedule(path: TruthPath, s: Sensors) -> dict[str, set]:
    """Grid steps carrying each measurement kind (the grid step must divide the periods)."""
    dt, N = path.t[1] - path.t[0], len(path.t)
    nd, nw = max(round(s.depth_dt / dt), 1), max(round(s.window_s / dt), 1)
    half = round(s.window_s / 2 / dt)
    cam = {round(c / dt) for c in s.cam_times if 0 <= round(c / dt) < N}
    return {"cam": cam, "depth": set(range(0, N, nd)), "field": set(range(half, N, nw)),
            "dock0": {0}}


def measurements(path: TruthPath, s: Sensors, cfg: Config, k: int, kinds: set):
    """(H, Rn) blocks applying at grid step k for the measurement ``kinds`` due there."""
    n = state_size(s)
    Ar, Ath = rel_maps(s, path.p[k])
    out = []
    if "dock0" in kinds and _dock_size(s) > NB:  # W is the dock at the handshake: pin it
        rows = []
        if s.heave:
            rows.append(-Ar[2] + np.eye(n)[2])  # z_WD(0) = M + sum h(0) = 0
        rows += [np.eye(n)[i] for i, *_ in oscillators(s)[len(s.heave):]]  # alpha(0) = 0
        rows += [np.eye(n)[i] for i, *_ in gm_states(s)]  # the dock at the handshake
        out.append((np.array(rows), 1e-14 * np.eye(len(rows))))
    if "cam" in kinds:  # body pose in D: [r; phi], ROS order
        out.append((np.vstack([Ar, Ath]), s.cam_cov))
    if "depth" in kinds:  # depth = O - z_WB (vehicle only)
        H = np.zeros((1, n))
        H[0, 2], H[0, O] = -1.0, 1.0
        out.append((H, np.array([[s.depth_sigma**2]])))
    if "field" in kinds:  # b = R_WB^T R_WD B(r): through r and through phi
        b, Hf = field_jacobian(path.p[k], path.R[k], cfg)
        var = s.field_sigma**2 + s.field_rel_floor**2 * np.repeat(np.sum(b.reshape(-1, 3) ** 2, 1), 3)
        w = field_weights(b, path.R[k], s, float(path.t[k]))
        keep = w > 1e-9
        if keep.any():
            H = Hf[:, :3] @ Ar + Hf[:, 3:] @ Ath
            Hh = hardware_jacobian(b, s)
            if Hh.shape[1]:
                H[:, n - Hh.shape[1]:] = Hh
            out.append((H[keep], np.diag(var[keep] / w[keep])))
    return out


def field_weights(b: np.ndarray, R: np.ndarray, s: Sensors, t: float) -> np.ndarray:
    """(3 n,) information fraction in [0, 1] of each field row (coil-major) of the window
    centred at t [s after the handshake]: 1 unclipped, 0 clipped (module docstring)."""
    n = len(b) // 3
    if not s.excitation or not math.isfinite(s.range_tesla):
        return np.tile(~clipped_axes(b, R, s), n).astype(float)
    f, phi = np.asarray(s.excitation, float).T
    ts = s.phase_t0_s + t + (np.arange(round(s.window_s * s.sample_rate_hz)) + 0.5
                             - 0.5 * s.window_s * s.sample_rate_hz) / s.sample_rate_hz
    sn = np.sin(2 * np.pi * ts[:, None] * f + phi)  # (m, n)
    y = sn @ b.reshape(n, 3) + R.T @ np.asarray(s.earth_W, float)  # (m, 3) per axis
    kept = np.abs(y) < s.range_tesla
    w = (sn**2).T @ kept / np.sum(sn**2, axis=0)[:, None]  # (n, 3)
    return w.reshape(-1)


def clipped_axes(b: np.ndarray, R: np.ndarray, s: Sensors) -> np.ndarray:
    """(3,) bool: magnetometer axes clipped in a window with coil fields b (9,, coil-major,
    body frame) [T] at attitude R (R_WB): sum_i |b_ij| + |(R^T B_E)_j| >= range."""
    peak = np.abs(b.reshape(-1, 3)).sum(axis=0) + np.abs(R.T @ np.asarray(s.earth_W, float))
    return peak >= s.range_tesla


ALL = frozenset({"cam", "depth", "field", "dock0"})


def run(path: TruthPath, s: Sensors, cfg: Config, use: frozenset = ALL, smooth: bool = True,
        P0: np.ndarray | None = None) -> dict:
    """Kalman filter (causal) and RTS (smoothing) covariances along the path.

    Returns t (N,), Pf (N,n,n) filtered (data <= t), Ps (N,n,n) smoothed (all data) or None,
    and A (N,n,n): the filter's error transition e_k = A_k e_{k-1} + noise (A_0 unused)."""
    N, n = len(path.t), state_size(s)
    dt = path.t[1] - path.t[0]
    Pf = np.empty((N, n, n))
    Pp = np.empty((N, n, n))
    Phis = np.empty((N, n, n))
    A = np.empty((N, n, n))
    Pk = initial_cov(s) if P0 is None else P0
    sched = schedule(path, s)
    for k in range(N):
        if k:
            Rm = path.R[k - 1] @ so3_exp(so3_log(path.R[k - 1].T @ path.R[k]) / 2)
            F, Qc = continuous(Rm, 0.5 * (path.f[k - 1] + path.f[k]), s)
            Phi, Qd = discretise(F, Qc, dt)
            Phis[k] = Phi
            Pk = Phi @ Pk @ Phi.T + Qd
        Pp[k] = Pk
        A[k] = Phis[k] if k else np.eye(n)
        kinds = {u for u in use if k in sched[u]}
        for H, Rn in measurements(path, s, cfg, k, kinds):
            Pk, IKH = _update(Pk, H, Rn)
            A[k] = IKH @ A[k]
        Pf[k] = Pk
    Ps = None
    if smooth:
        Ps = np.empty_like(Pf)
        Ps[-1] = Pf[-1]
        for k in range(N - 2, -1, -1):
            C = np.linalg.solve(Pp[k + 1], Phis[k + 1] @ Pf[k]).T
            Pk = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
            Ps[k] = 0.5 * (Pk + Pk.T)
    return {"t": path.t, "Pf": Pf, "Ps": Ps, "A": A}
