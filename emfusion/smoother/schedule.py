"""Keyframe and output stamps of the smoothers (and the EKF's output schedule)."""

from __future__ import annotations

import numpy as np

from emfusion.errors import EstimationError


class Schedule:
    """Keyframe stamps: t_start, then the union of a regular grid and measurement grids.

    Grids are (origin_ns, period_ns); ``after(t)`` returns the first scheduled stamp > t.
    Deterministic, so the online engine knows in advance where windows will be centred.
    """

    def __init__(self, t_start_ns: int, grids: list[tuple[int, int]]) -> None:
        self.t_start = int(t_start_ns)
        self.grids = [(int(o), int(p)) for o, p in grids if p > 0]
        if not self.grids:
            raise EstimationError("keyframe schedule needs at least one grid with period > 0")

    @classmethod
    def keyframes(cls, t0_ns: int, dt_ns: int,
                  measurement_grid: tuple[int, int] | None) -> Schedule:
        """Keyframes every dt_ns from t0 plus the window centres (origin_ns, period_ns)
        (one grid when the centres lie on the regular one)."""
        if measurement_grid is None:
            return cls(t0_ns, [(t0_ns, dt_ns)])
        if int(measurement_grid[1]) % dt_ns == 0:  # window centres lie on the regular grid
            return cls(t0_ns, [(int(measurement_grid[0]), dt_ns)])
        return cls(t0_ns, [(t0_ns, dt_ns), (int(measurement_grid[0]), int(measurement_grid[1]))])

    def after(self, t_ns: int) -> int:
        best = None
        for o, p in self.grids:
            n = (int(t_ns) - o) // p + 1
            c = o + n * p
            best = c if best is None or c < best else best
        return int(best)

    def times(self, t_end_ns: int) -> np.ndarray:
        out = [self.t_start]
        while True:
            t = self.after(out[-1])
            if t > t_end_ns:
                break
            out.append(t)
        return np.array(out, dtype=np.int64)
