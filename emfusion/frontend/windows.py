"""Windowed demodulator output: the per-window results and their quality flags.

One :class:`WindowedDemod` holds W windows of :mod:`emfusion.frontend.demodulator`'s fit
(complex amplitudes per coil and axis [T], their covariance per axis [T^2], flags); the
flags say why a window is unusable (``INVALID``) or only what happened in it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLAG_FEW = 1  # fewer than min_fill of the expected samples (gap, NaNs)
FLAG_SATURATED = 2  # clipped samples in the window (dropped from their axis' fit; see axes)
FLAG_RESIDUAL = 4  # residual std > residual_factor x the expected noise (model mismatch)
FLAG_DROPPED = 8  # NaN or out-of-order samples were dropped (informational)
FLAG_OUTLIERS = 16  # isolated spikes (> outlier_sigma x the expected noise) removed, refitted
FLAG_STUCK = 32  # residual far below the sensor's noise: frozen / repeated values
INVALID = FLAG_FEW | FLAG_RESIDUAL | FLAG_STUCK  # a window with any of these is not used


@dataclass
class WindowedDemod:
    """Per-window results (W windows).

    t_ns (W,) window centre stamps; z (W, nc, 3) complex amplitude per coil and axis [T];
    cov (W, 3, 2 nc, 2 nc) covariance of (Re z_1, Im z_1, Re z_2, ...) per axis [T^2];
    sigma (W, 3) residual std per axis [T]; n (W,) samples fitted (the most of any usable
    axis); flags (W,) uint16; axes (W, 3) bool: the axis was fitted (False: lost to
    saturation; its z and cov are zero).
    With ``ls_amplitude_slope``: dz (W, nc, 3) complex amplitude slope Z' per coil and axis
    [T per half window: Z(t_end) - Z(t_c) of the linear model], cov_dz (W, 3, 2 nc, 2 nc)
    its covariance and cov_zdz (W, 3, 2 nc, 2 nc) the centre-slope cross-covariance
    (rows: centre (Re, Im) per coil, columns: slope) [T^2]; else None. psi_c (W, nc): the
    reference phase psi (the pushed ``carrier_phase``) at the window centre [rad],
    interpolated between the window's samples.
    """

    t_ns: np.ndarray
    z: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray
    n: np.ndarray
    flags: np.ndarray
    axes: np.ndarray
    dz: np.ndarray | None = None
    cov_dz: np.ndarray | None = None
    cov_zdz: np.ndarray | None = None
    psi_c: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def valid(self) -> np.ndarray:
        return ((self.flags & INVALID) == 0) & self.axes.any(axis=1)

    @property
    def cov_coil(self) -> np.ndarray:
        """(W, nc, 3, 2, 2) covariance of (Re, Im) per coil and axis [T^2]."""
        W, _, m, _ = self.cov.shape
        nc = m // 2
        out = np.empty((W, nc, 3, 2, 2))
        for i in range(nc):
            out[:, i] = self.cov[:, :, 2 * i:2 * i + 2, 2 * i:2 * i + 2]
        return out

    @staticmethod
    def concatenate(parts: list[WindowedDemod]) -> WindowedDemod:
        fields = ("t_ns", "z", "cov", "sigma", "n", "flags", "axes")
        if all(p.dz is not None for p in parts):
            fields += ("dz", "cov_dz", "cov_zdz")
        if all(p.psi_c is not None for p in parts):
            fields += ("psi_c",)
        return WindowedDemod(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in fields})


def one_window(tc: int, z: np.ndarray, cov: np.ndarray, sigma: np.ndarray, n: int,
            flags: int, *slope: np.ndarray, fitted: bool = True) -> WindowedDemod:
    """A one-window :class:`WindowedDemod`; ``slope``: (dz, cov_dz, cov_zdz) or nothing."""
    return WindowedDemod(np.array([tc]), z[None], cov[None], sigma[None], np.array([n]),
                         np.array([flags], np.uint16), np.full((1, 3), fitted),
                         *(a[None] for a in slope))


def join_windows(parts: list[WindowedDemod]) -> WindowedDemod:
    return parts[0] if len(parts) == 1 else WindowedDemod.concatenate(parts)
