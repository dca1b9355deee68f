"""Beacon field from finite coils computed by magpylib: the independent bench's truth.

Shares no field code with the estimators (:mod:`emfusion.physics`): each coil is a
solenoid of ``length_m`` along its axis, modelled as ``loops`` coaxial circular current
loops (magpylib ``current.Circle``) of the core's diameter, evenly spaced over the length,
each carrying ``turns * current_a * moment_scale * core_gain / loops`` ampere-turns.
``length_m = 0`` (or ``loops = 1``) is one flat loop. Far from the beacon the field is a
dipole of moment ``turns * current_a * pi a^2 * moment_scale * core_gain`` [A m^2]; inside
~3 coil sizes the finite length and radius change it by several per cent.

Units SI (magpylib >= 5): tesla, metres, amperes. Points in the dock frame D (the coils
are centred at D's origin). magpylib is an optional dependency (``pip install
emfusion[bench]``), imported on first use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emfusion.config import Beacon
from emfusion.errors import ConfigError


def _magpylib():
    try:
        import magpylib
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise ConfigError("the independent bench needs magpylib>=5: pip install 'emfusion[bench]'"
                          ) from None
    return magpylib


@dataclass(frozen=True)
class CoilGeometry:
    """Finite-coil shape of the truth: solenoid length [m], loops per coil, core gain (the
    moment multiplier of a permeable core; 1 = air core)."""

    length_m: float = 0.0
    loops: int = 1
    core_gain: float = 1.0

    def __post_init__(self) -> None:
        if not (self.length_m >= 0 and self.loops >= 1 and self.core_gain > 0):
            raise ConfigError(f"coil geometry needs length_m >= 0, loops >= 1, core_gain > 0, "
                              f"got {self}")


def _orientation(axis: np.ndarray):
    """Rotation taking magpylib's loop normal (z) onto ``axis``."""
    from scipy.spatial.transform import Rotation

    z = np.array([0.0, 0.0, 1.0])
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    if np.allclose(a, z):
        return Rotation.identity()
    if np.allclose(a, -z):
        return Rotation.from_rotvec([np.pi, 0.0, 0.0])
    return Rotation.align_vectors([a], [z])[0]


def coil_sources(beacon: Beacon, geometry: CoilGeometry = CoilGeometry(),
                 moment_scale: np.ndarray | None = None) -> list:
    """One magpylib Collection of loops per coil (in coil order)."""
    mp = _magpylib()
    scale = np.ones(len(beacon.coils)) if moment_scale is None else np.asarray(moment_scale)
    n = geometry.loops
    offsets = (np.arange(n) + 0.5) / n * geometry.length_m - 0.5 * geometry.length_m
    out = []
    for c, s in zip(beacon.coils, scale):
        rot = _orientation(np.asarray(c.axis))
        axis = rot.apply([0.0, 0.0, 1.0])
        amp_turns = c.turns * c.current_a * float(s) * geometry.core_gain / n
        loops = [mp.current.Circle(current=amp_turns, diameter=c.core_diameter_m,
                                   position=tuple(o * axis), orientation=rot) for o in offsets]
        out.append(mp.Collection(*loops))
    return out


def finite_coil_fields(r: np.ndarray, sources: list) -> np.ndarray:
    """Peak field of each coil (N, n_coils, 3) [T] at points r (N, 3) [m] in D."""
    r = np.atleast_2d(np.asarray(r, float))
    return np.stack([np.asarray(src.getB(r)).reshape(len(r), 3) for src in sources], axis=1)
