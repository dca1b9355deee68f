"""Signed coil fields from lock-in outputs: the paper's phase-sign logic and a carrier tracker.

Input per sample: complex lock-in outputs Z (n_coils, 3) [T] in the handshake frame W, with
X + iY -> A e^{i phi} for a component b = A sin(w t + phi). Output: :class:`SignedField`
with signed real components [T], their noise variance [T^2], per-coil validity and the
sector 1..8 (0 before the handshake). Both trackers share ``handshake(r0, t_ns)``,
``update(Z, t_ns)`` and :func:`track_batch` (which runs ``update``, so streaming and batch
agree exactly).

:class:`PaperSignTracker` -- Section "Algorithm Implementation" and Algorithm 2 as intended:
signs initialised from the model at the handshake position r0, flipped on a validated 180 deg
jump of a component's phase (Eq. 17) judged over a moving 200-sample window (periodic mean,
standard deviation, rate of change). Corrections and completions of the printed text:

* Eq. 17 uses tan^-1(Y/X), which is invariant under Z -> -Z and cannot see a flip; we use
  atan2 (the full angle).
* Algorithm 2 flips when ``phi * prev_phi < 0``; that only means "shifted by 180 deg" if
  the carrier phase sits near +-90 deg, and fires on noise when it sits near 0 or 180 deg.
  We measure each component's deviation rho from its tracked reference phase psi (the
  sign-corrected phase while the sign is right); a crossing is |rho| -> 180 deg.
* The printed thresholds are "empirical" and not given: ours are in
  :class:`PaperSignConfig` (mean within 45 deg of 180 deg and circular std < 0.5 rad over
  the trailing ``confirm`` samples, |rate| < 1.5 rad/s over the window, which rejects the
  steady rotation of a reference-frequency error). The reference psi follows slow drift.
* The paper does not say how a component that is near zero at the handshake gets its
  reference phase; we take the coil's strong components' phase (otherwise it is random).

:class:`CarrierSignTracker` -- the sounder alternative. All components of coil i share one
carrier phase: Z_i = a_i e^{i phi_i} + noise with a_i real (signed). sum_j Z_ij^2 =
|a_i|^2 e^{2 i phi_i} carries 2 phi_i without the component signs (it is the
amplitude-weighted principal axis of the 3 complex components). A second-order loop tracks
theta = 2 phi_i continuously (never wrapped; a frequency state absorbs residual reference
frequency error). Its gain is scaled by c = snr^2 / (snr^2 + snr0^2), with the noise taken
from the residual of each sample's best rank-1 fit (independent of the tracked phase, so a
phase error cannot masquerade as noise) and the frequency state adapting with c^2: the
loop coasts through weak or noisy stretches and re-locks after them. phi_c = theta / 2 +
k pi is continuous, and the handshake fixes k (the
coil's overall sign) against the model prediction B_i(r0). The signed vector is
Re(Z_i e^{-i phi_c}) (Gaussian, unbiased, through zero crossings); the quadrature
Im(Z_i e^{-i phi_c}) is pure noise and gives the variance. A cross-coil check (the dipole
off-axis pairs B_i[j]/m_i = B_j[i]/m_j) detects and undoes a cycle slip of one coil, so a
wrong coil sign cannot persist while any off-axis pair is observable; a pair counts only
where both components exceed ``cross_rel_tol`` |B_i| (frame misalignment, finite-coil and
moment errors), and the check assumes the handshake frame is close to D (small dock yaw).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from emfusion.errors import EmfusionError
from emfusion.frontend.bandpass import design_lowpass
from emfusion.frontend.sectors import algorithm1, lookup_state, sector_of
from emfusion.frontend.theory import lockin_noise_std
from emfusion.physics.dipole import dipole_field

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SignedField:
    """One sample: signed components (n_coils, 3) [T], variance [T^2], valid, sector and
    the amplitude SNR |a| / sigma per coil (debiased; 0 before the handshake)."""

    t_ns: int
    vectors: np.ndarray
    variance: np.ndarray
    valid: np.ndarray
    sector: int
    snr: np.ndarray


@dataclass(frozen=True)
class SignedFieldSeries:
    """Batch output: t_ns (N,), vectors/variance (N, n_coils, 3), valid (N, n_coils), sector (N,)."""

    t_ns: np.ndarray
    vectors: np.ndarray
    variance: np.ndarray
    valid: np.ndarray
    sector: np.ndarray


@dataclass(frozen=True)
class SectorConfig:
    min_snr: float = 3.0  # components below this |v|/sigma do not vote for the state
    max_weight: float = 10.0  # SNR weight cap per component
    hold: int = 20  # samples a new state must persist before Algorithm 1 uses it


@dataclass(frozen=True)
class PaperSignConfig:
    window: int = 200  # moving window [samples] (paper: 200)
    confirm: int = 100  # trailing samples that must sit at 180 deg
    mean_tol_rad: float = math.pi / 4  # periodic mean within this of 180 deg
    std_tol_rad: float = 0.5  # circular std of the trailing samples
    rate_tol_rad_s: float = 1.5  # |mean phase rate| over the window
    ref_gain: float = 0.02  # EWMA gain of the reference phase
    min_snr: float = 3.0  # |Z| / sigma below which a component is "weak"
    var_tau_s: float = 5.0  # time constant of the quadrature variance estimate
    sectors: SectorConfig = SectorConfig()


@dataclass(frozen=True)
class CarrierSignConfig:
    loop_bandwidth_hz: float = 0.2  # natural frequency of the 2-phi tracking loop
    damping: float = 0.9
    max_rate_rad_s: float = 5.0  # clamp of d(2 phi)/dt = 4 pi df: df up to 0.4 Hz (the LPF)
    snr0: float = 3.0  # loop gain weight c = snr^2 / (snr^2 + snr0^2)
    min_snr: float = 3.0  # coil valid when |a| / sigma exceeds this
    var_tau_s: float = 5.0  # output variance (quadrature EWMA)
    gate_tau_s: float = 0.5  # fast rank-1-residual noise EWMA that weights the loop
    cross_check: bool = True  # undo one-coil slips with the off-axis pair relation
    cross_tau_s: float = 1.5
    cross_threshold: float = 4.0  # EWMA of the pair z-score product below -this: slip
    cross_rel_tol: float = 0.15  # model/frame error of a pair, relative to |B_i| (5 deg ~ 0.09)
    sectors: SectorConfig = SectorConfig()


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class _SignTracker:
    """Common handshake, sector and batch logic."""

    def __init__(self, moments: np.ndarray, noise_std: float, sectors: SectorConfig) -> None:
        self.moments = np.asarray(getattr(moments, "moments", moments), dtype=float)
        if self.moments.ndim != 2 or self.moments.shape[1] != 3:
            raise EmfusionError(f"moments must be (n_coils, 3), got shape {self.moments.shape}")
        if not noise_std > 0:
            raise EmfusionError(f"noise_std must be > 0 T, got {noise_std}")
        self.n = len(self.moments)
        self.noise_std = float(noise_std)
        self._scfg = sectors
        self._pending: tuple[np.ndarray, int | None] | None = None
        self.handshook = False
        self.sector = 0
        self._cand_state = 0
        self._cand_count = 0
        self._t_prev: int | None = None

    @classmethod
    def from_config(cls, config, tracker_config=None):
        """Build from a :class:`emfusion.config.Config`: moments, lock-in noise, window."""
        fs = config.magnetometer.rate_hz
        sigma = lockin_noise_std(config.magnetometer.noise_std_tesla,
                                 config.magnetometer.resolution_tesla,
                                 design_lowpass(config.frontend, fs), fs)
        if tracker_config is None:
            tracker_config = cls._default_config(config)
        return cls(config.beacon.moments, sigma, tracker_config)

    @staticmethod
    def _default_config(config):  # pragma: no cover - overridden
        raise NotImplementedError

    def handshake(self, r0: np.ndarray, t_ns: int | None = None) -> None:
        """Schedule the handshake at r0 (3,) [m] in D (= W), applied at the first update >= t_ns."""
        r0 = np.asarray(r0, dtype=float).reshape(3)
        if not np.all(np.isfinite(r0)) or not np.linalg.norm(r0) > 0:
            raise EmfusionError(f"handshake position must be finite and non-zero, got {r0}")
        self._pending = (r0, None if t_ns is None else int(t_ns))

    def _model(self, r0: np.ndarray) -> np.ndarray:
        return np.stack([dipole_field(r0[None], m)[0] for m in self.moments])

    def _dt(self, t_ns: int) -> float:
        dt = 0.0 if self._t_prev is None else (t_ns - self._t_prev) * 1e-9
        if dt < 0:
            raise EmfusionError(f"sign tracker: stamp {t_ns} ns goes back in time (previous {self._t_prev})")
        self._t_prev = t_ns
        return min(dt, 1.0)

    def _check(self, Z: np.ndarray) -> np.ndarray:
        Z = np.asarray(Z)
        if Z.shape != (self.n, 3):
            raise EmfusionError(f"sign tracker: Z must be ({self.n}, 3) complex, got {Z.shape}")
        return Z.astype(complex)

    def _due(self, t_ns: int) -> np.ndarray | None:
        if self._pending is None:
            return None
        r0, th = self._pending
        if th is not None and t_ns < th:
            return None
        self._pending = None
        self.handshook = True
        self.sector = sector_of(r0)
        self._cand_state, self._cand_count = 0, 0
        return r0

    def _update_sector(self, v: np.ndarray, var: np.ndarray, valid: np.ndarray) -> int:
        if not self.handshook:
            return 0
        c = self._scfg
        snr = np.abs(v) / np.sqrt(var)
        w = np.where((snr >= c.min_snr) & valid[:, None], np.minimum(snr, c.max_weight), 0.0)
        if self.n < 3:
            return self.sector
        state = lookup_state(np.sign(v[:3]), w[:3])
        if state == 0:
            return self.sector
        if state == self._cand_state:
            self._cand_count += 1
        else:
            self._cand_state, self._cand_count = state, 1
        if self._cand_count >= c.hold:
            self.sector = algorithm1(self.sector, state)
        return self.sector


class PaperSignTracker(_SignTracker):
    """The paper's per-component phase sign logic (see module docstring for corrections)."""

    @staticmethod
    def _default_config(config):
        w = config.frontend.phase_window
        return PaperSignConfig(window=w, confirm=max(1, w // 2))

    def __init__(self, moments, noise_std: float, config: PaperSignConfig = PaperSignConfig()):
        super().__init__(moments, noise_std, config.sectors)
        if not 0 < config.confirm <= config.window:
            raise EmfusionError(f"PaperSignConfig: need 0 < confirm <= window, got {config}")
        self.cfg = config
        self.sign = np.ones((self.n, 3))
        self.ref = np.zeros((self.n, 3))
        self.var = np.full((self.n, 3), self.noise_std**2)
        self._reset_window()

    def _reset_window(self) -> None:
        W = self.cfg.window
        self._ring_e = np.zeros((self.n, 3, W), dtype=complex)  # exp(i rho)
        self._ring_d = np.zeros((self.n, 3, W))  # per-sample phase steps (jumps zeroed)
        self._sum_post = np.zeros((self.n, 3), dtype=complex)  # over the trailing `confirm`
        self._sum_d = np.zeros((self.n, 3))  # over the window
        self._rho_last = np.zeros((self.n, 3))
        self._k = 0
        self._count = 0

    def _init_refs(self, Z: np.ndarray, r0: np.ndarray) -> None:
        b0 = self._model(r0)
        self.sign = np.where(b0 >= 0, 1.0, -1.0)
        zc = Z * self.sign
        strong = np.abs(Z) >= self.cfg.min_snr * self.noise_std
        for i in range(self.n):
            w = np.where(strong[i], np.abs(Z[i]), 0.0)
            if not np.any(w):
                w = np.abs(Z[i])
            coil_phase = np.angle(np.sum(w * zc[i] / np.maximum(np.abs(zc[i]), 1e-300)))
            self.ref[i] = np.where(strong[i], np.angle(zc[i]), coil_phase)
        self._reset_window()

    def _push(self, rho: np.ndarray) -> None:
        W, C, k = self.cfg.window, self.cfg.confirm, self._k
        e = np.exp(1j * rho)
        d = _wrap(rho - self._rho_last) if self._count else np.zeros_like(rho)
        d = np.where(np.abs(d) < np.pi / 2, d, 0.0)
        leaving = self._ring_e[:, :, (k - C) % W] if self._count >= C else 0.0
        self._sum_post = self._sum_post + e - leaving
        self._sum_d = self._sum_d + d - self._ring_d[:, :, k]
        self._ring_e[:, :, k] = e
        self._ring_d[:, :, k] = d
        self._rho_last = rho
        self._k = (k + 1) % W
        self._count += 1

    def update(self, Z: np.ndarray, t_ns: int) -> SignedField:
        Z = self._check(Z)
        t_ns = int(t_ns)
        dt = self._dt(t_ns)
        r0 = self._due(t_ns)
        cfg = self.cfg
        amp = np.abs(Z)
        valid = np.zeros(self.n, dtype=bool)
        if r0 is not None:
            self._init_refs(Z, r0)
        if self.handshook:
            rho = _wrap(np.angle(Z * self.sign) - self.ref)
            self._push(rho)
            if dt > 0:
                beta = min(1.0, dt / cfg.var_tau_s)
                self.var = (1.0 - beta) * self.var + beta * (amp * np.sin(rho)) ** 2
            stable = np.zeros((self.n, 3), dtype=bool)
            if self._count >= cfg.confirm:
                R = self._sum_post / cfg.confirm
                mean_dev = np.abs(_wrap(np.angle(R) - np.pi))
                cstd = np.sqrt(-2.0 * np.log(np.clip(np.abs(R), 1e-12, 1.0)))
                rate = np.abs(self._sum_d) / (min(self._count, cfg.window) * max(dt, 1e-9))
                stable = cstd < cfg.std_tol_rad
                flip = (mean_dev < cfg.mean_tol_rad) & stable & (rate < cfg.rate_tol_rad_s)
                if np.any(flip):
                    self.sign = np.where(flip, -self.sign, self.sign)
                    self._ring_e = np.where(flip[:, :, None], -self._ring_e, self._ring_e)
                    self._sum_post = np.where(flip, -self._sum_post, self._sum_post)
                    rho = np.where(flip, _wrap(rho - np.pi), rho)
                    self._rho_last = rho
            follow = stable & (np.abs(rho) < np.pi / 2) & (amp >= cfg.min_snr * self.noise_std)
            self.ref = np.where(follow, _wrap(self.ref + cfg.ref_gain * rho), self.ref)
            valid = np.max(amp, axis=1) >= cfg.min_snr * np.sqrt(np.max(self.var, axis=1))
        v = self.sign * amp
        # The quadrature estimate is low: the reference phase follows the signal faster than
        # the lock-in noise decorrelates and absorbs part of it (6 nT reported against 18.5 nT
        # true); the theoretical lock-in noise is a floor.
        var = np.maximum(self.var, self.noise_std**2)
        sector = self._update_sector(v, var, valid)
        snr = np.max(amp, axis=1) / np.sqrt(np.max(var, axis=1)) if self.handshook else np.zeros(self.n)
        return SignedField(t_ns, v, var, valid, sector, snr)


class CarrierSignTracker(_SignTracker):
    """Per-coil carrier-phase tracker; projects each component onto the tracked phase."""

    @staticmethod
    def _default_config(config):
        return CarrierSignConfig()

    def __init__(self, moments, noise_std: float, config: CarrierSignConfig = CarrierSignConfig()):
        super().__init__(moments, noise_std, config.sectors)
        self.cfg = config
        self.theta = np.full(self.n, np.nan)  # 2 phi, unwrapped [rad]
        self.rate = np.zeros(self.n)  # d theta / dt [rad/s]
        self.flip = np.zeros(self.n)  # k: 0 or 1, phi_c = theta/2 + k pi
        self.var = np.full((self.n, 3), self.noise_std**2)
        self.noise_fast = np.full(self.n, 3.0 * self.noise_std**2)  # sum_j var_j, fast
        self.cross = np.zeros((self.n, self.n))
        self.slips_corrected = 0
        self._msign = np.sign(np.diag(self.moments)) if self.n == 3 else None

    @property
    def carrier_phase(self) -> np.ndarray:
        """phi_c (n_coils,) [rad], continuous, including the handshake sign."""
        return self.theta / 2.0 + np.pi * self.flip

    def update(self, Z: np.ndarray, t_ns: int, cross_check: bool = True) -> SignedField:
        """One sample Z (n_coils, 3) at t_ns; ``cross_check=False`` skips the cross-coil
        check (Z not a whole vector in the handshake frame, e.g. axes lost to saturation)."""
        Z = self._check(Z)
        if not np.all(np.isfinite(Z)):  # no information: coast (the loop sees zero SNR)
            Z = np.where(np.isfinite(Z), Z, 0.0)
        t_ns = int(t_ns)
        dt = self._dt(t_ns)
        cfg = self.cfg
        w = Z[:, 0] ** 2 + Z[:, 1] ** 2 + Z[:, 2] ** 2
        zz = np.abs(Z) ** 2
        total = zz[:, 0] + zz[:, 1] + zz[:, 2]
        # residual of the best rank-1 fit a e^{i phi} of this sample, (total - |w|) / 2, holds
        # 2 of the 3 quadrature noise dof whatever the tracked phase: a phase-error-free noise
        # estimate (the quadrature about phi_c would deadlock the loop after a slip)
        if dt > 0:
            beta = min(1.0, dt / cfg.gate_tau_s)
            self.noise_fast = (1.0 - beta) * self.noise_fast + beta * 0.75 * (total - np.abs(w))
        # floored: an all-zero window (no samples fitted) must not give 0 / 0
        noise_power = np.maximum(2.0 * self.noise_fast, 1e-6 * self.noise_std**2)
        # debiased |a|^2 / noise power: |w| alone is O(noise power) on pure noise
        snr2 = np.maximum(total - noise_power, 0.0) / noise_power
        self._loop(w, total, snr2, dt)
        r0 = self._due(t_ns)
        phasor = np.exp(-1j * self.carrier_phase)[:, None]
        if r0 is not None:
            b0 = self._model(r0)
            proj = np.sum(np.real(Z * phasor) * b0, axis=1)
            self.flip = np.where(proj < 0, 1.0 - self.flip, self.flip)
            phasor = np.exp(-1j * self.carrier_phase)[:, None]
        zp = Z * phasor
        v = np.real(zp)
        if dt > 0:
            q2 = np.imag(zp) ** 2
            beta = min(1.0, dt / cfg.var_tau_s)
            self.var = (1.0 - beta) * self.var + beta * q2
        valid = np.zeros(self.n, dtype=bool)
        if self.handshook:
            valid = snr2 >= cfg.min_snr**2
            if cross_check and cfg.cross_check and self._msign is not None and dt > 0:
                v = self._cross_check(v, valid, dt)
        var = self.var.copy()
        sector = self._update_sector(v, var, valid)
        return SignedField(t_ns, v, var, valid, sector,
                           np.sqrt(snr2) if self.handshook else np.zeros(self.n))

    def _loop(self, w: np.ndarray, total: np.ndarray, snr2: np.ndarray, dt: float) -> None:
        """One step of the 2-phi loop on w = sum_j Z_j^2 (n,) (total = sum_j |Z_j|^2)."""
        cfg = self.cfg
        fresh = np.isnan(self.theta)
        self.theta = np.where(fresh, np.angle(w), self.theta)
        wn = 2.0 * np.pi * cfg.loop_bandwidth_hz
        pred = self.theta + self.rate * dt
        err = np.angle(w * np.exp(-1j * pred))
        c = snr2 / (snr2 + cfg.snr0**2)
        self.theta = pred + c * (2.0 * cfg.damping * wn * dt) * err
        # the frequency state adapts only at good SNR (c^2), so noise cannot spin it up
        self.rate = np.minimum(np.maximum(self.rate + c * c * (wn * wn * dt) * err, -cfg.max_rate_rad_s),
                               cfg.max_rate_rad_s)  # (np.clip, without its overhead)

    def _cross_check(self, v: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
        """Off-axis pair consistency: sign(v_i[j] v_j[i] m_i m_j) must be +; undo one-coil slips."""
        cfg = self.cfg
        mag2 = np.sum(v * v, axis=1, keepdims=True)
        z = np.minimum(np.maximum(v / np.sqrt(self.var + cfg.cross_rel_tol**2 * mag2), -5.0), 5.0)
        g = min(1.0, dt / cfg.cross_tau_s)
        bad = []
        for i, j in ((0, 1), (0, 2), (1, 2)):
            zeta = z[i, j] * z[j, i] * self._msign[i] * self._msign[j] if valid[i] and valid[j] else 0.0
            e = (1.0 - g) * self.cross[i, j] + g * zeta
            self.cross[i, j] = self.cross[j, i] = e
            if e < -cfg.cross_threshold:
                bad.append((i, j))
        if not bad:
            return v
        i, j = bad[0]
        m = 3 - i - j  # the third coil arbitrates: flip the one less consistent with it
        ei, ej = self.cross[i, m], self.cross[j, m]
        if abs(ei - ej) >= 1.0:
            k = i if ei < ej else j
        else:  # no arbiter: the weaker coil is the likelier to have slipped
            k = i if np.sum(np.abs(z[i])) < np.sum(np.abs(z[j])) else j
        self.flip[k] = 1.0 - self.flip[k]
        self.cross[k, :] *= -1.0
        self.cross[:, k] *= -1.0
        self.slips_corrected += 1
        log.info("carrier sign tracker: coil %d sign corrected by the cross-coil check", k + 1)
        v = v.copy()
        v[k] = -v[k]
        return v


def track_batch(tracker: _SignTracker, Z: np.ndarray, t_ns: np.ndarray) -> SignedFieldSeries:
    """Run ``tracker.update`` over Z (N, n_coils, 3) at stamps t_ns (N,) [ns]."""
    Z = np.asarray(Z)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if Z.ndim != 3 or len(Z) != len(t_ns):
        raise EmfusionError(f"track_batch: Z {Z.shape} and t_ns {t_ns.shape} do not match")
    n = len(t_ns)
    vec = np.empty((n, tracker.n, 3))
    var = np.empty((n, tracker.n, 3))
    valid = np.empty((n, tracker.n), dtype=bool)
    sector = np.empty(n, dtype=int)
    for k in range(n):
        s = tracker.update(Z[k], int(t_ns[k]))
        vec[k], var[k], valid[k], sector[k] = s.vectors, s.variance, s.valid, s.sector
    return SignedFieldSeries(t_ns.copy(), vec, var, valid, sector)
