"""The front end's product for the estimators: signed coil-field vectors with covariance.

``FieldMeasurements`` is what the smoother, the filter and the baseline consume: per
measurement stamp, the signed peak field of every coil (the component of B_i along the
coil's carrier sin(w_i t + phi_i)) in a stated frame, its covariance and a validity flag.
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
    """

    t_ns: np.ndarray
    b: np.ndarray
    cov: np.ndarray
    valid: np.ndarray
    flags: np.ndarray
    frame: str
    source: str

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def sigma(self) -> np.ndarray:
        """(W, n, 3) standard deviation per component [T]."""
        return np.sqrt(np.einsum("wnii->wni", self.cov))

    def select(self, idx: np.ndarray) -> FieldMeasurements:
        return FieldMeasurements(self.t_ns[idx], self.b[idx], self.cov[idx], self.valid[idx],
                                 self.flags[idx], self.frame, self.source)
