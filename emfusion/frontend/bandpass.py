"""Butterworth filters of the front end and a streaming multi-channel SOS filter.

The paper's band-pass is "fourth order, centre 20 Hz, bandwidth 10 Hz": that is
``scipy.signal.butter(N=2, [15, 25], btype="band")`` (a band-pass of scipy order N has
2N poles, so N=2 is fourth order overall; ``frontend.bandpass_order`` is scipy's N). Its
-3 dB edges sit at 15 and 25 Hz, so the 25 Hz coil passes with |H| = 0.707 and a large
phase shift; :func:`sos_response` gives the complex gain that the lock-in divides out.

IIR filters assume uniform sampling at ``fs``; the lock-in feeds them the samples in
stamp order and uses the (smoothed) stamps only for the references (see ``lockin.py``).
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from emfusion.config import Frontend


def _kernel():
    """The compiled kernel of scipy.signal.sosfilt (private: see :class:`SosFilter`), or None
    if this scipy lacks it or it does not filter (rows of x in place, state (rows, n_sections,
    2)) exactly as the public function."""
    try:
        from scipy.signal._sosfilt import _sosfilt as k

        sos = signal.butter(2, 0.1, output="sos")
        x = np.linspace(-1.0, 1.0, 14).reshape(2, 7)  # 2 channels (rows) of 7 samples
        zi = np.arange(2.0 * len(sos) * 2).reshape(len(sos), 2, 2) / 8.0  # (sections, rows, 2)
        y_ref, z_ref = signal.sosfilt(sos, x, axis=-1, zi=zi)
        y, z = np.array(x, order="C"), np.ascontiguousarray(zi.transpose(1, 0, 2))
        k(sos, y, z)
        ok = np.array_equal(y, y_ref) and np.array_equal(z.transpose(1, 0, 2), z_ref)
        return k if ok else None
    except Exception:  # noqa: BLE001 any failure: the public function
        return None


_sosfilt = _kernel()


def design_bandpass(fe: Frontend, fs_hz: float) -> np.ndarray:
    """Band-pass SOS (scipy order ``fe.bandpass_order`` -> 2N poles) for sample rate fs [Hz]."""
    return signal.butter(fe.bandpass_order, [fe.bandpass_low_hz, fe.bandpass_high_hz],
                         btype="band", fs=fs_hz, output="sos")


def design_lowpass(fe: Frontend, fs_hz: float) -> np.ndarray:
    """Lock-in low-pass SOS (order ``fe.lowpass_order``, cut-off ``fe.lowpass_hz``), unit DC gain."""
    return signal.butter(fe.lowpass_order, fe.lowpass_hz, btype="low", fs=fs_hz, output="sos")


def sos_response(sos: np.ndarray, f_hz: np.ndarray | float, fs_hz: float) -> np.ndarray:
    """Complex gain H(e^{i 2 pi f / fs}) of an SOS filter at frequencies f [Hz] (any shape)."""
    f = np.asarray(f_hz, dtype=float)
    zinv = np.exp(-2j * np.pi * f / fs_hz)
    h = np.ones_like(zinv)
    for b0, b1, b2, _, a1, a2 in sos:
        h = h * (b0 + zinv * (b1 + zinv * b2)) / (1.0 + zinv * (a1 + zinv * a2))
    return h


class SosFilter:
    """Streaming SOS filter over ``nch`` channels (axis 0 is time); chunked == batch exactly.

    State is scipy's ``zi`` (n_sections, 2, nch). :meth:`reset` sets the state to the
    steady state of a constant input ``x0`` (zeros: at rest). :meth:`process` calls the
    compiled kernel behind ``scipy.signal.sosfilt`` directly when it is available (the
    same arithmetic, bit for bit; the public wrapper's argument handling costs ~4x the
    filtering of a 0.5 s chunk), keeping the state in the kernel's layout (nch, n_sections, 2).
    """

    def __init__(self, sos: np.ndarray, nch: int) -> None:
        self.sos = np.ascontiguousarray(sos, dtype=float)
        self.nch = nch
        self._zi_unit = signal.sosfilt_zi(self.sos)  # (ns, 2) steady state for a unit step
        self._z = np.zeros((nch, len(self.sos), 2))

    @property
    def zi(self) -> np.ndarray:
        """Filter state in scipy's layout (n_sections, 2, nch)."""
        return self._z.transpose(1, 2, 0).copy()

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Steady state for constant input x0 (nch,), or rest (zero state) if None."""
        if x0 is None:
            self._z = np.zeros((self.nch, len(self.sos), 2))
        else:
            zi = self._zi_unit[:, :, None] * np.asarray(x0, dtype=float)[None, None, :]
            self._z = np.ascontiguousarray(zi.transpose(2, 0, 1))

    def process(self, x: np.ndarray) -> np.ndarray:
        """Filter x (n, nch) and carry the state; returns y (n, nch)."""
        if len(x) == 0:
            return np.empty((0, self.nch))
        if _sosfilt is None:  # (no compiled kernel: the public function)
            y, zi = signal.sosfilt(self.sos, x, axis=0, zi=self.zi)
            self._z = np.ascontiguousarray(zi.transpose(2, 0, 1))
            return y
        y = np.array(np.asarray(x, dtype=float).T, order="C")  # (nch, n), filtered in place
        _sosfilt(self.sos, y, self._z)
        return y.T
