"""The front end's product for the estimators: signed coil-field vectors with covariance.

``FieldMeasurements`` is what the smoother, the filter and the baseline consume: per
measurement stamp, the signed peak field of every coil (the component of B_i along the
coil's carrier sin(w_i t + phi_i)) in a stated frame, its covariance and a validity flag.

An axis lost to saturation (the magnetometer clipped it over the window) carries nothing:
its value is 0 and its variance ``CLIPPED_VAR`` (1 T^2, ~10^7 times the squared sensor
range, uncorrelated with the other axes), so every consumer that whitens by the covariance
(factors, window fixes, gates) gives it no weight, and :func:`axis_mask` tells which axes
carry information (SNR and degrees of freedom count only those).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FieldMeasurements:
    """W measurements of n coils.

    t_ns (W,) int64: the time each measurement represents (window centre; no lag for the
    windowed demodulator, ~1 s lag for the paper's lock-in unless compensated);
    b (W, n, 3) signed peak field [T] in ``frame`` ("M": magnetometer, "H": handshake);
    cov (W, n, 3, 3) its covariance [T^2]; valid (W, n) bool; flags (W,) source flags;
    source: "windowed" | "lockin".
    Windowed with the amplitude slope: slope (W, n, 3) the signed field's change from the
    window centre to its end under the window's linear amplitude model [T], slope_cov
    (W, n, 3, 3) its covariance [T^2]; else None.
    """

    t_ns: np.ndarray
    b: np.ndarray
    cov: np.ndarray
    valid: np.ndarray
    flags: np.ndarray
    frame: str
    source: str
    slope: np.ndarray | None = None
    slope_cov: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def sigma(self) -> np.ndarray:
        """(W, n, 3) standard deviation per component [T]."""
        return np.sqrt(np.einsum("wnii->wni", self.cov))

    def select(self, idx: np.ndarray) -> FieldMeasurements:
        sl = () if self.slope is None else (self.slope[idx], self.slope_cov[idx])
        return FieldMeasurements(self.t_ns[idx], self.b[idx], self.cov[idx], self.valid[idx],
                                 self.flags[idx], self.frame, self.source, *sl)


CLIPPED_VAR = 1.0  # [T^2]: the variance of an axis lost to saturation (see the module docstring)


def axis_mask(cov: np.ndarray) -> np.ndarray:
    """(..., 3) bool: the axes of covariances cov (..., 3, 3) [T^2] that carry information
    (variance below ``CLIPPED_VAR`` / 2)."""
    return np.einsum("...ii->...i", np.asarray(cov, dtype=float)) < 0.5 * CLIPPED_VAR


STRONG_SNR = 3.0  # on the window's own SNR (the sign tracker's SNR 3 is a window SNR of ~6)


def split_coils(b: np.ndarray, cov: np.ndarray, valid: np.ndarray,
                min_snr: float = STRONG_SNR) -> tuple[np.ndarray, np.ndarray]:
    """(strong, weak) coil masks (n,) of one window: b (n, 3) [T], cov (n, 3, 3) [T^2].

    Strong: valid with a debiased window SNR sqrt((|b|^2 - tr cov) / (tr cov / k)) of at
    least ``min_snr``, over the k axes that carry information (:func:`axis_mask`); weak: the other valid coils (a faded signal: the front end passes
    coils below its sign logic's SNR, ``[frontend] fusion_min_snr``). The estimators decide
    on the strong coils (gate, window-only fixes, re-acquisition) and add a weak coil only
    where it agrees with the prediction: a faded signal (out of range, a failing coil) must
    not drag the state."""
    b = np.asarray(b, dtype=float)
    var = np.einsum("nii->ni", np.asarray(cov, dtype=float))
    ax = var < 0.5 * CLIPPED_VAR
    k = ax.sum(axis=1)
    tr = np.where(ax, var, 0.0).sum(axis=1)
    ok = np.asarray(valid, bool) & np.all(np.isfinite(b), axis=1) & (tr > 0) & (k > 0)
    bo = np.where(ok[:, None] & ax, b, 0.0)
    snr2 = np.where(ok, (np.einsum("ni,ni->n", bo, bo) - tr) / np.where(ok, tr / np.maximum(k, 1), 1.0), 0.0)
    strong = ok & (snr2 >= min_snr**2)
    return strong, ok & ~strong
