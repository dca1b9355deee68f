"""Hardware impairments applied to the simulated TRUTH only (the estimator keeps nominal values).

- moment errors: coil i's true moment is (1 + e_i) times the configured one (paper: 10 %);
- magnetometer misalignment: the true R_BM = rpy(a_x, a_y, a_z) (paper: 5 deg per axis);
- reference-frequency errors: coil i truly runs at f_i (1 + e_i) (lab: 0.56-0.7 %);
- sample-time jitter: the magnetometer samples at its nominal stamp + N(0, jitter_s^2).

Each of the first three is given either as one magnitude, realised per coil/axis with a
random sign drawn from ``seed`` (so "10 %" means exactly +-10 %), or as explicit per-coil
(per-axis) signed values. Every impairment draws from its own seeded stream, so switching
one on never changes the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emfusion.errors import ConfigError
from emfusion.geometry import rpy_to_matrix

_STREAM = {"moment": 1, "misalignment": 2, "frequency": 3, "jitter": 4}


@dataclass(frozen=True)
class Impairments:
    """Impairment settings; ``None`` or 0 disables one. Units: fraction, deg, fraction, s."""

    moment_error: float | tuple[float, ...] | None = None
    misalignment_deg: float | tuple[float, float, float] | None = None
    frequency_error: float | tuple[float, ...] | None = None
    jitter_s: float = 0.0
    seed: int = 0

    def _rng(self, kind: str) -> np.random.Generator:
        return np.random.default_rng([self.seed, _STREAM[kind]])

    def _values(self, value: float | tuple[float, ...] | None, n: int, kind: str) -> np.ndarray:
        if value is None:
            return np.zeros(n)
        if np.ndim(value) == 0:
            signs = self._rng(kind).choice([-1.0, 1.0], size=n)
            return float(value) * signs
        v = np.asarray(value, dtype=float)
        if v.shape != (n,):
            raise ConfigError(f"impairment '{kind}': expected 1 or {n} values, got {len(v)}")
        return v

    def moment_scale(self, n_coils: int) -> np.ndarray:
        """(n,) factors multiplying each coil's true moment."""
        return 1.0 + self._values(self.moment_error, n_coils, "moment")

    def misalignment_rpy_deg(self) -> np.ndarray:
        return self._values(self.misalignment_deg, 3, "misalignment")

    def R_BM(self, nominal_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
        """True magnetometer misalignment: the configured R_BM times the impairment."""
        extra = np.deg2rad(self.misalignment_rpy_deg())
        return rpy_to_matrix(*np.deg2rad(nominal_rpy_deg)) @ rpy_to_matrix(*extra)

    def true_frequencies(self, nominal_hz: np.ndarray) -> np.ndarray:
        nominal_hz = np.asarray(nominal_hz, dtype=float)
        return nominal_hz * (1.0 + self._values(self.frequency_error, len(nominal_hz), "frequency"))

    def sample_offsets_s(self, n: int) -> np.ndarray:
        """(n,) true sampling instant minus nominal stamp, seconds."""
        if self.jitter_s <= 0:
            return np.zeros(n)
        return self._rng("jitter").normal(0.0, self.jitter_s, n)

    def describe(self, n_coils: int) -> dict:
        return {
            "moment_scale": self.moment_scale(n_coils).tolist(),
            "misalignment_rpy_deg": self.misalignment_rpy_deg().tolist(),
            "frequency_error": self._values(self.frequency_error, n_coils, "frequency").tolist(),
            "jitter_s": self.jitter_s,
            "impairment_seed": self.seed,
        }
