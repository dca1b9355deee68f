"""Delay, settling, noise bandwidth and statistics of the lock-in chain, from the filter
coefficients (numerically, not from textbook tables).

For a unit-DC-gain low-pass with impulse response h_k at sample rate fs:

* group delay at f: -d arg H / d omega, in seconds (paper's 4th-order 0.4 Hz
  Butterworth: 1.04 s at DC = 2.613 / (2 pi 0.4 Hz));
* step settling: the last time the step response is outside 1 +- tol (about 2.7 s to 5 %);
* equivalent noise bandwidth ENBW = (fs / 2) sum h_k^2 [Hz] (one-sided; 0.41 Hz);
* lock-in output noise: white input noise of variance s^2 per axis, times the reference
  2 sin(w t), is white with variance 2 s^2, so each of X and Y has variance
  2 s^2 sum h_k^2 = 4 s^2 ENBW / fs (the band-pass gain at the coil's frequency is divided
  out again, so it cancels to first order);
* independent looks per second: N correlated outputs carry the information of
  N / sum_k rho_k independent ones, and sum_k rho_k = 1 / sum h_k^2 for unit DC gain, so
  the rate is fs sum h_k^2 = 2 ENBW (0.82 per second for the paper's filter: feeding the
  200 Hz output to an estimator at 10 Hz as independent counts the information 12 times).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from emfusion.config import Config
from emfusion.frontend.bandpass import design_bandpass, design_lowpass, sos_response


def impulse_response(sos: np.ndarray, fs_hz: float, duration_s: float = 60.0) -> np.ndarray:
    """Impulse response h_k (k = 0 .. duration * fs)."""
    x = np.zeros(round(duration_s * fs_hz) + 1)
    x[0] = 1.0
    return signal.sosfilt(sos, x)


def group_delay_s(sos: np.ndarray, fs_hz: float, f_hz: float = 0.0) -> float:
    """Group delay [s] at f [Hz], by a central difference of the unwrapped phase."""
    df = 1e-4 * fs_hz
    f = np.array([f_hz - df, f_hz + df]) if f_hz > df else np.array([0.0, df])
    ph = np.unwrap(np.angle(sos_response(sos, f, fs_hz)))
    return float(-(ph[1] - ph[0]) / (2 * np.pi * (f[1] - f[0])))


def step_settling_s(sos: np.ndarray, fs_hz: float, tol: float = 0.05,
                    duration_s: float = 60.0) -> float:
    """Time [s] after which the unit step response stays within 1 +- tol."""
    y = signal.sosfilt(sos, np.ones(round(duration_s * fs_hz)))
    outside = np.nonzero(np.abs(y - 1.0) > tol)[0]
    return 0.0 if len(outside) == 0 else float((outside[-1] + 1) / fs_hz)


def enbw_hz(sos: np.ndarray, fs_hz: float) -> float:
    """One-sided equivalent noise bandwidth [Hz] of a unit-DC-gain filter."""
    h = impulse_response(sos, fs_hz)
    return float(0.5 * fs_hz * np.sum(h**2) / np.sum(h) ** 2)


def autocorrelation(sos: np.ndarray, fs_hz: float, lag_s: np.ndarray) -> np.ndarray:
    """Normalised autocorrelation of the filter's output for white input, at lags [s]."""
    h = impulse_response(sos, fs_hz)
    lags = np.round(np.atleast_1d(lag_s) * fs_hz).astype(int)
    e = np.sum(h**2)
    return np.array([np.sum(h[: len(h) - k] * h[k:]) / e for k in lags])


def decorrelation_time_s(sos: np.ndarray, fs_hz: float, threshold: float = 0.05) -> float:
    """Smallest lag [s] beyond which |rho| stays below threshold (a safe decimation interval)."""
    h = impulse_response(sos, fs_hz, 30.0)
    r = signal.fftconvolve(h, h[::-1])[len(h) - 1:]
    r /= r[0]
    above = np.nonzero(np.abs(r) >= threshold)[0]
    return float((above[-1] + 1) / fs_hz)


def independent_looks_per_s(sos: np.ndarray, fs_hz: float) -> float:
    """Effective number of independent outputs per second, fs sum h^2 = 2 ENBW."""
    return 2.0 * enbw_hz(sos, fs_hz)


def lockin_noise_std(noise_std: float, resolution: float, sos_lp: np.ndarray,
                     fs_hz: float) -> float:
    """Std [T] of each of X, Y (real, imaginary part of Z) for white noise + quantisation."""
    s2 = noise_std**2 + resolution**2 / 12.0
    return float(np.sqrt(4.0 * s2 * enbw_hz(sos_lp, fs_hz) / fs_hz))


@dataclass(frozen=True)
class ChainTheory:
    """Figures of the configured chain (seconds, hertz, tesla)."""

    fs_hz: float
    group_delay_dc_s: float
    settling_5pct_s: float
    settling_1pct_s: float
    enbw_hz: float
    looks_per_s: float
    decorrelation_s: float
    xy_noise_std_t: float  # per real component of Z
    bandpass_gain: np.ndarray  # complex H_BP(f_i) per coil

    def summary(self) -> str:
        g = ", ".join(f"{abs(h):.3f}∠{np.degrees(np.angle(h)):+.1f}°" for h in self.bandpass_gain)
        return (f"fs {self.fs_hz:g} Hz; LPF group delay at DC {self.group_delay_dc_s:.3f} s; "
                f"settling 5 % {self.settling_5pct_s:.2f} s, 1 % {self.settling_1pct_s:.2f} s; "
                f"ENBW {self.enbw_hz:.4f} Hz; {self.looks_per_s:.3f} independent looks/s; "
                f"|rho|<0.05 after {self.decorrelation_s:.2f} s; X/Y noise std "
                f"{self.xy_noise_std_t * 1e4 * 1e3:.4f} mG; band-pass gains {g}")


def chain_theory(cfg: Config, fs_hz: float | None = None) -> ChainTheory:
    """All figures for the lock-in chain of ``cfg`` at fs (default: magnetometer rate)."""
    fs = float(fs_hz or cfg.magnetometer.rate_hz)
    lp = design_lowpass(cfg.frontend, fs)
    bp = design_bandpass(cfg.frontend, fs)
    mag = cfg.magnetometer
    return ChainTheory(
        fs_hz=fs,
        group_delay_dc_s=group_delay_s(lp, fs),
        settling_5pct_s=step_settling_s(lp, fs, 0.05),
        settling_1pct_s=step_settling_s(lp, fs, 0.01),
        enbw_hz=enbw_hz(lp, fs),
        looks_per_s=independent_looks_per_s(lp, fs),
        decorrelation_s=decorrelation_time_s(lp, fs),
        xy_noise_std_t=lockin_noise_std(mag.noise_std_tesla, mag.resolution_tesla, lp, fs),
        bandpass_gain=sos_response(bp, cfg.beacon.frequencies_hz, fs),
    )
