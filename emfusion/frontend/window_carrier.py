"""The window-rate carrier tracker: a Kalman filter on each coil's carrier phase.

The windowed demodulator fits each window against references theta_i(t) = w_i t +
psi_i(t), psi_i the lock-in tracker's carrier phase (:mod:`emfusion.frontend.frequency`).
What remains in a window's Z_i is the residual carrier phase phi_i - psi_i, and the
measurement projects Z_i onto it (:mod:`emfusion.frontend.pipeline`): a phase error e
scales the measured field by cos e. The residual is not small at first: the lock-in's
filters settle for seconds before its tracker updates (psi flat meanwhile, so a 0.5 %
frequency error turns the residual at 2 pi 0.12 Hz at 25 Hz), then psi takes the
low-pass filter's lag (a constant phase delta_w tau). A fixed-bandwidth loop slow enough
for weak windows trailed by 30-80 deg for the first 10 s of a dive that starts at its
handshake, and the calibrating smoothers read that as moment scales 10-25 % low.

Here theta = 2 phi (sign-free, as in :class:`~emfusion.frontend.signs.CarrierSignTracker`,
whose sign, sector and cross-coil logic this keeps) is the state of a two-state Kalman
filter per coil, with psi a known input: (theta_res, rate) with theta_res = 2 (phi - psi)
and rate = d(2 phi)/dt the carrier's own frequency offset from the reference [rad/s]:

    predict   theta_res += rate dt - 2 (psi(t_k) - psi(t_k-1)),  white rate noise q
    measure   angle(sum_j Z_j^2) = theta_res + n,  var n = 2 s^2 / A^2

(s^2 = E|noise|^2 of one complex component, A^2 = sum_j a_j^2: the linearised phase of
sum_j Z_j^2; A^2 from the window's total power less its noise). The carrier of a crystal-
driven coil has a constant frequency, so q is small: it is set so that the filter's
steady-state bandwidth at the SNR ``snr0`` is ``loop_bandwidth_hz`` (the fixed loop's
value), wn^4 = q / (R dt) with R = 2 / (3 snr0^2); at higher SNR it is wider (wn grows as
sqrt(SNR)), and the first windows after start, with the rate unknown (prior sd
``max_rate_rad_s`` / 3), follow the carrier within a few windows.
"""

from __future__ import annotations

import numpy as np

from emfusion.frontend.signs import CarrierSignTracker


class WindowCarrierTracker(CarrierSignTracker):
    """:class:`CarrierSignTracker` for windows: Kalman phase/frequency per coil.

    ``update(Z, t_ns, psi_c=..., noise_var=...)``: psi_c (n,) [rad] the demodulator's
    reference phase at the window centre; noise_var (n, 3) [T^2] E|noise|^2 of each complex
    component of Z_i (the window fit's Re + Im variance), 0 for an axis not in Z (lost to
    saturation).
    """

    def __init__(self, moments, noise_std: float, config) -> None:
        super().__init__(moments, noise_std, config)
        self.P = np.zeros((self.n, 2, 2))  # covariance of (theta_res, rate)
        self._psi = None  # psi at the previous update [rad]
        self._t_kf: int | None = None
        # this update's inputs, for _loop (called from the base class's update)
        self._psi_c = None
        self._noise_var = None
        self._dt_kf = 0.0  # the true spacing [s] (the base class clamps its dt at 1 s)
        wn = 2.0 * np.pi * config.loop_bandwidth_hz
        self._q_per_dt = wn**4 * 2.0 / (3.0 * config.snr0**2)  # q = this x dt [rad^2/s^3]

    def update(self, Z, t_ns: int, cross_check: bool = True, *, psi_c=None, noise_var=None):
        self._psi_c = None if psi_c is None else np.asarray(psi_c, dtype=float)
        self._noise_var = None if noise_var is None else np.asarray(noise_var, dtype=float)
        t_ns = int(t_ns)
        self._dt_kf = 0.0 if self._t_kf is None else max(t_ns - self._t_kf, 0) * 1e-9
        self._t_kf = t_ns
        return super().update(Z, t_ns, cross_check)

    def _loop(self, w, total, snr2, dt) -> None:
        cfg = self.cfg
        dt = self._dt_kf
        dpsi = np.zeros(self.n)
        if self._psi_c is not None:
            if self._psi is not None:
                dpsi = 2.0 * (self._psi_c - self._psi)
            self._psi = self._psi_c
        if self._noise_var is not None:
            nv = self._noise_var
            n_ax = np.maximum(np.count_nonzero(nv > 0.0, axis=1), 1)
            s2 = np.maximum(nv.sum(axis=1) / n_ax, 1e-300)
            A2 = total - n_ax * s2
        else:  # the base class's rank-1 noise estimate
            s2 = np.maximum(2.0 * self.noise_fast / 3.0, 1e-300)
            A2 = snr2 * 3.0 * s2
        info = A2 > 0.0
        R = np.where(info, 2.0 * s2 / np.where(info, A2, 1.0), np.inf)
        fresh = np.isnan(self.theta)
        if fresh.any():
            start = fresh  # the first window starts the track (an uninformative one loosely)
            self.theta = np.where(start, np.angle(w), self.theta)
            self.rate = np.where(start, 0.0, self.rate)
            P0 = np.zeros((self.n, 2, 2))
            P0[:, 0, 0] = np.where(info, np.minimum(R, np.pi**2), np.pi**2)
            P0[:, 1, 1] = (cfg.max_rate_rad_s / 3.0) ** 2
            self.P = np.where(start[:, None, None], P0, self.P)
            run = ~fresh
        else:
            run = np.ones(self.n, bool)
        if dt > 0.0 and run.any():
            P = self.P
            q = self._q_per_dt * dt
            p00 = P[:, 0, 0] + 2.0 * dt * P[:, 0, 1] + dt * dt * P[:, 1, 1] + q * dt**3 / 3.0
            p01 = P[:, 0, 1] + dt * P[:, 1, 1] + q * dt**2 / 2.0
            p11 = P[:, 1, 1] + q * dt
            pred = self.theta + self.rate * dt - dpsi
            err = np.angle(w * np.exp(-1j * pred))
            S = p00 + R
            k0 = np.where(info, p00 / np.where(info, S, 1.0), 0.0)
            k1 = np.where(info, p01 / np.where(info, S, 1.0), 0.0)
            theta = pred + k0 * err
            rate = np.clip(self.rate + k1 * err, -cfg.max_rate_rad_s, cfg.max_rate_rad_s)
            Pn = np.empty_like(P)
            Pn[:, 0, 0] = (1.0 - k0) * p00
            Pn[:, 0, 1] = Pn[:, 1, 0] = (1.0 - k0) * p01
            Pn[:, 1, 1] = p11 - k1 * p01
            self.theta = np.where(run, theta, self.theta)
            self.rate = np.where(run, rate, self.rate)
            self.P = np.where(run[:, None, None], Pn, self.P)
        elif run.any() and dpsi.any():  # same instant: only the known input moves
            self.theta = np.where(run, self.theta - dpsi, self.theta)
