"""Health of a stream's header stamps in arrival (file) order: gaps, clock steps, jitter.

A dive reader sorts each stream by stamp, which hides what happened to the clock: a
backward step (stamps going back, e.g. a clock resync) becomes interleaved samples, a
forward step looks like a gap. :func:`check_stamps` looks at the stamps as they arrived
and :meth:`StampReport.messages` says it in words naming the topic and the stamps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class StampReport:
    """One topic's stamps. period_s: median spacing; jitter_rms_s: robust std of each
    stamp about a regular grid (from the second differences); gaps: (stamp ns before,
    length s) of spacings over ``gap_periods`` periods; back_steps: (stamp ns, step s < 0)
    of stamps earlier than their predecessor by more than half a period; duplicates:
    spacings of exactly 0 (the reader reports each one itself)."""

    topic: str
    n: int
    period_s: float
    jitter_rms_s: float
    gaps: list[tuple[int, float]] = field(default_factory=list)
    back_steps: list[tuple[int, float]] = field(default_factory=list)
    duplicates: int = 0

    @property
    def jitter_fraction(self) -> float:
        """Jitter rms as a fraction of the period."""
        return self.jitter_rms_s / self.period_s if self.period_s > 0 else 0.0

    def messages(self, source: str, jitter_warn: float = 0.05) -> list[str]:
        """Human-readable findings (empty when the stamps are regular)."""
        out = []
        where = f"{source}: {self.topic}"
        if self.gaps:
            t, g = max(self.gaps, key=lambda x: x[1])
            out.append(f"{where}: {len(self.gaps)} gap(s) in the stamps, longest {g:.3f} s after "
                       f"stamp {t} ns (a dropout, or the clock stepped forward)")
        if self.back_steps:
            t, s = self.back_steps[0]
            out.append(f"{where}: stamps step back {len(self.back_steps)} time(s), first by {-s:.3f} s "
                       f"at stamp {t} ns (a clock step or reordered messages)")
        if self.jitter_fraction > jitter_warn:
            out.append(f"{where}: stamp jitter {1e3 * self.jitter_rms_s:.2f} ms rms "
                       f"({100 * self.jitter_fraction:.0f} % of the {1e3 * self.period_s:.2f} ms period); "
                       "if the driver stamps on arrival, set regularise_stamps in the front end")
        return out

    def as_dict(self) -> dict:
        return {"topic": self.topic, "n": self.n, "period_s": self.period_s,
                "jitter_rms_s": self.jitter_rms_s, "gaps": len(self.gaps),
                "longest_gap_s": max((g for _, g in self.gaps), default=0.0),
                "back_steps": len(self.back_steps),
                "largest_back_step_s": max((-s for _, s in self.back_steps), default=0.0),
                "duplicates": self.duplicates}


def check_stamps(t_ns, topic: str, gap_periods: float = 5.0) -> StampReport:
    """:class:`StampReport` of stamps ``t_ns`` [int ns] in arrival order."""
    t = np.asarray(t_ns, dtype=np.int64)
    if len(t) < 3:
        return StampReport(topic, len(t), 0.0, 0.0)
    d = np.diff(t)
    pos = d[d > 0]
    if len(pos) == 0:
        return StampReport(topic, len(t), 0.0, 0.0, duplicates=int(np.sum(d == 0)))
    period = float(np.median(pos))
    # per-stamp jitter sigma from the second differences (a regular grid cancels; iid
    # jitter gives variance 6 sigma^2), robustly (MAD): gaps and steps are a few outliers
    d2 = np.diff(d).astype(float)
    jitter = float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0)) * 1e-9
    gi = np.flatnonzero(d > gap_periods * period)
    bi = np.flatnonzero(d < -0.5 * period)
    return StampReport(topic, len(t), period * 1e-9, jitter,
                       gaps=[(int(t[i]), float(d[i]) * 1e-9) for i in gi],
                       back_steps=[(int(t[i + 1]), float(d[i]) * 1e-9) for i in bi],
                       duplicates=int(np.sum(d == 0)))
