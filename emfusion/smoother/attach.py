"""Attaching field windows and marker sightings to the online smoother's keyframes.

A window (or sighting) goes to the keyframe nearest its stamp (the schedule contains the
window centres, so normally exactly there) if that keyframe is still inside the lag; a
magnetometer-frame window is screened by the gate (:func:`emfusion.smoother.reacquire.screen`)
first. Its factors wait in the smoother's pending graph for the next iSAM2 update. With
``[frontend] slope_factors``, a window whose centre factors were added also gets
a window-slope factor (:mod:`emfusion.factors.window`) from its start (or centre)
keyframe to its end keyframe, for the same coils, once the end keyframe exists.
Inputs stamped after the newest stamp made wait in the state's held list until a stamp
reaches theirs (:func:`release`); windows and sightings ahead of the keyframes wait for
the keyframe that reaches them (:func:`due`).
"""

from __future__ import annotations

import bisect
import logging

import numpy as np

from emfusion.frontend.measurements import split_coils
from emfusion.smoother import reacquire
from emfusion.smoother.depth import take_depth
from emfusion.smoother.keys import D, X

log = logging.getLogger(__name__)


def nearest(times: list[int], t: int) -> tuple[int, int]:
    """(index of the stamp in ``times`` nearest t, t minus that stamp) [ns]."""
    i = bisect.bisect_left(times, t)
    cands = [j for j in (i - 1, i) if 0 <= j < len(times)]
    j = min(cands, key=lambda j: abs(times[j] - t))
    return j, t - times[j]


def field(sm, item, k_new: int | None = None, v=None) -> None:
    """Field factors of one window ``item`` = (t_ns, b, cov, valid, frame, slope) on its
    keyframe of the online smoother ``sm`` (slope: None or (slope (n, 3), cov (n, 3, 3)));
    ``k_new``/``v``: the keyframe being created and its predicted values (not in iSAM2 yet)."""
    t, b, cov, valid, frame, sl = item
    k, off = nearest(sm.times, t)
    pred = k_new is not None and k == k_new
    if not pred and not sm.alive(k):
        sm.counts["window_too_old"] += 1
        return
    if abs(off) > sm.p.attach_tol_s * 1e9:
        sm.counts["window_off_grid"] += 1
        if sm.counts["window_off_grid"] == 1:
            log.warning("field window at %d ns is %.1f ms from the nearest keyframe; pass "
                        "measurement_grid so windows get their own keyframes", t, off * 1e-6)
    if pred:
        x, d = v.atPose3(X(k)), v.atPose3(D(k))
    else:
        isam = sm.state.isam
        x, d = isam.calculateEstimatePose3(X(k)), isam.calculateEstimatePose3(D(k))
    r = np.asarray(d.transformTo(x.translation()))
    if frame == "M":
        strong, weak = split_coils(b, cov, valid)
        if not strong.any():  # weak coils never stand alone (a faded or failing signal)
            sm.counts["window_weak_only"] += int(weak.any())
            return
        r = reacquire.screen(sm, k, x, d, b, cov, strong, r, v if pred else None)
        if r is None:
            return
        if weak.any():
            weak = reacquire.weak_consistent(sm, k, x, d, b, cov, weak, r)
        valid = strong | weak
    fs, n = sm.builder.field_factors(k, b, cov, valid, r, frame)
    for f in fs:
        sm.state.pending.add(f)
    if fs:
        _note(sm, t, n)
        if sl is not None:
            item = (t, sl[0], sl[1], valid, r)
            if t + sm.win_ns // 2 > sm.times[-1]:
                sm.state.future_slopes.append(item)
            else:
                slope(sm, item, k_new)


def slope(sm, item, k_new: int | None = None) -> None:
    """Window-slope factors of ``item`` = (t_c, slope, cov, valid, r_hint) between the
    window's start (``slope_from_start``) or centre keyframe and its end keyframe, which
    exist (``k_new``: the keyframe being created); none if either is off the grid or
    marginalised."""
    t, dz, cov, valid, r = item
    half = sm.win_ns // 2
    tol = sm.p.attach_tol_s * 1e9
    ends = []
    for ta in ((t - half) if sm.p.slope_from_start else t, t + half):
        k, off = nearest(sm.times, ta)
        if abs(off) > tol or (k != k_new and not sm.alive(k)):
            sm.counts["slope_no_keyframe"] += 1
            return
        ends.append(k)
    fs, n = sm.builder.slope_factors(ends[0], ends[1], 2.0 if sm.p.slope_from_start else 1.0,
                                  dz, cov, valid, r)
    for f in fs:
        sm.state.pending.add(f)
    sm.counts["slope_factors"] += n  # coils (in one window factor)
    sm.state.fields_pending |= bool(fs)


def _note(sm, t: int, n: int) -> None:
    sm.counts["field_factors"] += n
    sm.state.fields_new = True
    sm.state.fields_pending = True
    last = sm.state.last_field_t
    if last is None or (t - last) * 1e-9 > sm.p.reacquire_gap_s:
        sm.state.reacquire_next = True  # IMU-only drift: the new window may be far off
    sm.state.last_field_t = t if last is None else max(last, t)


def aruco(sm, bid, k_new: int | None = None) -> None:
    """ArUco prior of a sighting ``bid`` (:func:`~emfusion.frontend.aruco.body_in_dock`)."""
    k, off = nearest(sm.times, int(bid.t_ns))
    if k != k_new and not sm.alive(k):
        return
    sm.state.pending.add(sm.builder.aruco_factor(k, bid.r_D, bid.R_DB, bid.cov, off * 1e-9))
    sm.state.fields_pending = True


def take_field(sm, item) -> None:
    """Window ``item`` on its keyframe, or waiting for it if its centre is after the newest."""
    if item[0] > sm.times[-1]:
        sm.state.future_fields.append(item)
    else:
        field(sm, item)


def release(sm, s: int) -> None:
    """Apply the held inputs (``state.held``) stamped <= s, in arrival order."""
    held = sm.state.held
    sm.state.held = [h for h in held if h[0] > s]
    for stamp, is_field, x in held:
        if stamp > s:
            continue
        if is_field:
            take_field(sm, x)
        else:
            take_depth(sm, stamp, x)


def due(sm, k: int, v) -> None:
    """The windows, slopes and sightings waiting for keyframe k, which is being created:
    its values ``v`` are not in iSAM2 yet, so they attach using the prediction."""
    state, tk = sm.state, sm.times[k]
    fut, state.future_fields = state.future_fields, []
    for item in fut:
        if item[0] <= tk:
            field(sm, item, k, v)
        else:
            state.future_fields.append(item)
    if state.future_slopes:
        half = sm.win_ns // 2
        ready = [it for it in state.future_slopes if it[0] + half <= tk]
        state.future_slopes = [it for it in state.future_slopes if it[0] + half > tk]
        for it in ready:
            slope(sm, it, k)
    fa, state.future_aruco = state.future_aruco, []
    for bid in fa:
        if bid.t_ns <= tk:
            aruco(sm, bid, k)
        else:
            state.future_aruco.append(bid)
