"""Pressure depth in the online smoother: the buffer interpolating it to keyframe stamps, and
the depth factors it gives the keyframes (:func:`take_depth`, :func:`depth_factors`)."""

from __future__ import annotations

import bisect
import collections
import math
from dataclasses import dataclass
from enum import Enum

import gtsam
import numpy as np

from emfusion.smoother.keys import O_KEY, X


def depth_m(pressure_pa: float, depth) -> float:
    """Depth below the surface [m] of one pressure [Pa]
    (:func:`emfusion.factors.motion.pressure_to_depth`
    on a Python float, without NumPy's scalar overhead): (p - p_atm) / (rho g)."""
    return (pressure_pa - depth.atmospheric_pressure_pa) / (depth.water_density * depth.gravity)


class DepthStatus(Enum):
    """Outcome of a depth look-up (:meth:`DepthBuffer.at`)."""

    FOUND = "found"  # interpolated between two samples (or a sample at the stamp)
    LATER = "later"  # the stamp is not bracketed yet: ask again after the next sample
    NONE = "none"  # before the first sample or across a gap: no depth there


@dataclass(frozen=True, slots=True)
class DepthAt:
    """A depth look-up: its status and, when FOUND, the depth below the surface [m]."""

    status: DepthStatus
    depth_m: float = math.nan


_LATER, _NONE = DepthAt(DepthStatus.LATER), DepthAt(DepthStatus.NONE)


class DepthBuffer:
    """The last ``maxlen`` (stamp ns, depth m) samples, in stamp order.

    :meth:`at` linearly interpolates the depth at a keyframe stamp (:class:`DepthAt`):
    LATER if the stamp is not bracketed yet, NONE across a gap longer than ``max_gap_s``
    or before the first sample.
    """

    def __init__(self, max_gap_s: float, maxlen: int = 64) -> None:
        self.max_gap_ns = max_gap_s * 1e9
        self.samples: collections.deque = collections.deque(maxlen=maxlen)

    def push(self, t_ns: int, depth_m: float) -> bool:
        """Append a sample; False (dropped) if not after the previous one."""
        if self.samples and t_ns <= self.samples[-1][0]:
            return False
        self.samples.append((int(t_ns), float(depth_m)))
        return True

    def at(self, tk: int) -> DepthAt:
        """The depth at stamp ``tk`` [ns] (see the class docstring)."""
        ps = self.samples
        if not ps or ps[-1][0] < tk:
            return _LATER
        ts = [p[0] for p in ps]
        i = bisect.bisect_left(ts, tk)
        if ts[i] == tk:
            return DepthAt(DepthStatus.FOUND, ps[i][1])
        if i == 0:
            return _NONE
        (ta, da), (tb, db) = ps[i - 1], ps[i]
        if tb - ta > self.max_gap_ns:
            return _NONE  # gap: no depth here
        w = (tk - ta) / (tb - ta)
        return DepthAt(DepthStatus.FOUND, (1.0 - w) * da + w * db)


def take_depth(sm, t_ns: int, d: float) -> None:
    """Depth sample d [m] at t_ns into the online smoother ``sm``'s buffer; keyframes that
    waited for it get their depth factors (in the pending graph)."""
    buf, state = sm.depth, sm.state
    if not buf.push(t_ns, d):
        sm.counts["pressure_out_of_order"] += 1
        return
    keep = []
    for k in state.await_depth:
        r = buf.at(sm.times[k])
        if r.status is DepthStatus.LATER:
            keep.append(k)
        elif r.status is DepthStatus.FOUND and sm.alive(k):
            x = state.isam.calculateEstimatePose3(X(k)) if k else sm.cur["x"]
            depth_factors(sm, state.pending, k, r.depth_m, float(x.translation()[2]))
    state.await_depth = keep


def depth_factors(sm, g, k: int, depth: float, z: float) -> None:
    """Depth factor of keyframe k (and, first, the origin prior; z = z_WB estimate) into g."""
    state = sm.state
    if not state.has_origin:
        g.add(sm.builder.origin_prior(depth, z))
        state.origin_values = gtsam.Values()
        state.origin_values.insert(O_KEY, np.array([depth + z]))
        state.has_origin = True
    g.add(sm.builder.depth_factor(k, depth))
    sm.counts["depth_factors"] += 1
