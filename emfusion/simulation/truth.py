"""Ground truth of a simulated dive, kept apart from the sensor topics.

Arrays are over the truth grid ``t_ns`` (int64 ns: the magnetometer's nominal stamps, or a
coarser grid when the simulation asked for a truth rate; use :meth:`Truth.interp_r`):
vehicle pose in W (``p_WB`` m, ``q_WB`` xyzw, ``v_WB`` m/s), dock pose in W (``p_WD``,
``q_WD``; heave is ``p_WD[:, 2]``), the magnetometer position in the dock frame
``r_D = R_WD^T (p_WB - p_WD)`` (m) and the vehicle attitude in the dock frame ``q_DB``.
``segment`` is the dwell/point index (static and range scenarios; -1 while moving) and
``phase`` a code into :data:`PHASES`. ``meta`` holds the scenario, seed, coil phases,
true frequencies, moment scales, misalignment and field model.

Files: ``truth.npz`` (all arrays + ``meta`` as JSON), ``truth.tum`` (``r_D``, ``q_DB``:
the relative pose an estimator outputs) and ``truth_dock.tum`` (``p_WD``, ``q_WD``), TUM
format ``timestamp tx ty tz qx qy qz qw`` with the timestamp in seconds.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.errors import DiveError
from emfusion.io.tum import write_tum

PHASES = ("handshake", "descent", "approach", "rise", "transit")
_ARRAYS = ("t_ns", "p_WB", "q_WB", "v_WB", "p_WD", "q_WD", "r_D", "q_DB", "segment", "phase")


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like np.savez_compressed but at deflate level 1 (as small for this data, 3x faster) and
    with fixed entry dates, so the same truth gives the same bytes."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name, a in arrays.items():
            buf = io.BytesIO()
            np.save(buf, np.asarray(a), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            z.writestr(info, buf.getvalue(), compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)


@dataclass
class Truth:
    """Ground truth over the truth grid; see the module docstring for frames and units."""

    t_ns: np.ndarray
    p_WB: np.ndarray
    q_WB: np.ndarray
    v_WB: np.ndarray
    p_WD: np.ndarray
    q_WD: np.ndarray
    r_D: np.ndarray
    q_DB: np.ndarray
    segment: np.ndarray
    phase: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def t_s(self) -> np.ndarray:
        """Dive-relative time (s) from the first truth stamp (computed in integers first)."""
        return (self.t_ns - self.t_ns[0]).astype(float) * 1e-9

    def interp_r(self, t_ns: np.ndarray) -> np.ndarray:
        """r_D (N, 3) linearly interpolated at stamps ``t_ns`` (clamped at the ends)."""
        t = (np.asarray(t_ns, dtype=np.int64) - self.t_ns[0]).astype(float)
        grid = (self.t_ns - self.t_ns[0]).astype(float)
        return np.column_stack([np.interp(t, grid, self.r_D[:, k]) for k in range(3)])

    def phase_name(self, code: int) -> str:
        return PHASES[code]

    def segments(self) -> list[tuple[int, int, int]]:
        """Dwell windows as (segment index, first row, last row + 1), in time order."""
        seg = self.segment
        edges = np.flatnonzero(np.diff(seg)) + 1
        starts = np.concatenate([[0], edges])
        ends = np.concatenate([edges, [len(seg)]])
        return [(int(seg[a]), int(a), int(b)) for a, b in zip(starts, ends) if seg[a] >= 0]

    def save(self, directory: str | Path) -> Path:
        """Write truth.npz, truth.tum and truth_dock.tum into ``directory``; returns the npz."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        _write_npz(d / "truth.npz", {"meta": np.array(json.dumps(self.meta)), **arrays})
        write_tum(d / "truth.tum", self.t_ns, self.r_D, self.q_DB)
        write_tum(d / "truth_dock.tum", self.t_ns, self.p_WD, self.q_WD)
        return d / "truth.npz"

    @classmethod
    def load(cls, path: str | Path) -> Truth:
        """Read a truth.npz (or the directory holding it)."""
        p = Path(path)
        if p.is_dir():
            p = p / "truth.npz"
        try:
            with np.load(p, allow_pickle=False) as z:
                missing = [k for k in (*_ARRAYS, "meta") if k not in z.files]
                if missing:
                    raise DiveError(f"{p}: truth file lacks array '{missing[0]}'")
                arrays = {k: z[k] for k in _ARRAYS}
                meta = json.loads(str(z["meta"]))
        except FileNotFoundError:
            raise DiveError(f"{p}: truth file not found") from None
        except (OSError, ValueError) as e:
            raise DiveError(f"{p}: cannot read truth file: {e}") from None
        return cls(meta=meta, **arrays)
