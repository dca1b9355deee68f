"""Magnetometer impulse rejection before the lock-in, against a robust running noise scale.

A single-sample spike is removed by the windowed demodulator's own refit, but the lock-in
that tracks each coil's carrier phase (the demodulator's references) has already filtered
it: a 200 uT spike rings through its band-pass and kicks the tracked phase of the weak
coils at 1.4 m (measured: windows 15-2700 sigma off for the rest of the dive). So each
sample is checked first, causally, against a prediction: per block of ``block`` samples
(on the absolute sample count, so any chunking gives the same result), the coils' tones
(sin/cos at the nominal frequencies) plus a constant are fitted per axis to the preceding
``history`` accepted samples and extrapolated over the block. A sample is an impulse when
some axis' residual exceeds ``k`` times a robust running scale: 1.4826 x the median
absolute residual of the last ``scale_samples`` accepted samples (the noise floor, or the
model error where the field is strong and changing: no fixed level), floored at the
sensor's noise. Impulses become NaN (the lock-in holds its last good value, the
demodulator drops the sample) and the prediction stands in for them in the history.
"""

from __future__ import annotations

import numpy as np

from emfusion.config import Config
from emfusion.frontend.lsq import median0


class ImpulseFilter:
    """Streaming impulse rejection of magnetometer samples (n, 3) [T] in M.

    Parameters
    ----------
    cfg : configuration (coil frequencies, magnetometer noise).
    k : detection threshold in robust scales.
    block, history : samples predicted per fit, and samples the fit uses.
    scale_samples : residuals kept for the running median absolute deviation.
    max_per_block : more detections in one block are not isolated impulses (a fast change
        of the field, a disturbance): the block is kept as it is.
    """

    def __init__(self, cfg: Config, k: float = 10.0, block: int = 20, history: int = 60,
                 scale_samples: int = 400, max_per_block: int = 2) -> None:
        mag = cfg.magnetometer
        self.max_per_block = max_per_block
        self.stale_ns = round(2 * block / mag.rate_hz * 1e9)
        self.f = np.asarray(cfg.beacon.frequencies_hz, dtype=float)
        self.k = k
        self.block = block
        self.history = history
        self.floor = float(np.hypot(mag.noise_std_tesla, mag.resolution_tesla / 12**0.5))
        self.sat_level = mag.range_tesla - 0.5 * mag.resolution_tesla
        self._t = np.zeros(0, np.int64)  # accepted history (cleaned), stamps and values
        self._x = np.zeros((0, 3))
        self._res = np.zeros((0, 3))  # recent residuals |e| of accepted samples
        self.scale_samples = scale_samples
        self._count = 0  # samples seen (block phase)
        self._t0: int | None = None
        self._coef: np.ndarray | None = None  # the current block's fit
        self.removed = 0

    def push(self, t_ns: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Samples t_ns (n,) [ns], x (n, 3) [T] -> a copy with impulses set to NaN."""
        out = np.array(x, dtype=float)
        t = np.asarray(t_ns, dtype=np.int64)
        if self._t0 is None and len(t):
            self._t0 = int(t[0])
        i = 0
        while i < len(t):
            if self._count % self.block == 0 or self._coef is None:
                self._fit()
            j = min(len(t), i + self.block - self._count % self.block)
            self._check(t[i:j], out[i:j])
            self._count += j - i
            i = j
        return out

    def _design(self, t: np.ndarray) -> np.ndarray:
        th = 2.0 * np.pi * ((t - self._t0).astype(float) * 1e-9)[:, None] * self.f[None, :]
        return np.concatenate([np.sin(th), np.cos(th), np.ones((len(t), 1))], axis=1)

    def _fit(self) -> None:
        """The tone model of the last ``history`` accepted samples (None: too few)."""
        if len(self._t) < self.history:
            self._coef = None
            return
        A = self._design(self._t)
        self._coef = np.linalg.lstsq(A, self._x, rcond=None)[0]

    def _check(self, t: np.ndarray, x: np.ndarray) -> None:
        """Judge one block's samples (in place: impulses -> NaN); extend the history."""
        ok = np.isfinite(x).all(axis=1) & (np.abs(np.where(np.isfinite(x), x, 0.0))
                                           < self.sat_level).all(axis=1)
        clean = x.copy()
        if self._coef is not None and len(self._t) and t[0] - self._t[-1] > self.stale_ns:
            self._coef, self._res = None, self._res[:0]  # a gap: the history is stale
        if self._coef is not None:
            pred = self._design(t) @ self._coef
            e = np.abs(x - pred)
            spike = np.zeros(len(t), bool)
            if len(self._res) >= self.history:
                scale = np.maximum(1.4826 * median0(self._res), self.floor)
                spike = ok & (e > self.k * scale).any(axis=1)
                if spike.sum() > self.max_per_block:  # not isolated: a change, not impulses
                    spike[:] = False
            if spike.any():
                self.removed += int(spike.sum())
                x[spike] = np.nan
                clean[spike] = pred[spike]
            self._res = np.concatenate([self._res, e[ok & ~spike]])[-self.scale_samples:]
        self._t = np.concatenate([self._t, t[ok]])[-self.history:]
        self._x = np.concatenate([self._x, clean[ok]])[-self.history:]
