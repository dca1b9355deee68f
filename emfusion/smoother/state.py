"""The online smoother's state shared with its helper modules.

:class:`SmootherState` is what :mod:`~emfusion.smoother.attach`,
:mod:`~emfusion.smoother.emit`, :mod:`~emfusion.smoother.recovery`,
:mod:`~emfusion.smoother.record`, :mod:`~emfusion.smoother.reacquire` and the batch replay
read and change, besides the smoother's public attributes (``p``, ``times``, ``builder``,
``pred``, ``log``, ``counts``, ``cur``). Stamps are int64 ns on the dive's clock; keyframe
estimates are dicts with x = T_WB (Pose3), v = v_WB (m/s, frame W), b (IMU bias),
d = T_WD (Pose3), h (heave, m) and hv (the heave state vector).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import gtsam

from emfusion.smoother.feed import ImuBuffer


@dataclass
class SmootherState:
    """Mutable state of one :class:`~emfusion.smoother.online.OnlineSmoother`."""

    # the fixed-lag smoother's iSAM2 (a reference) and its linearisation point (kept alive)
    isam: gtsam.ISAM2 | None = None
    lp: gtsam.Values | None = None
    # factors waiting for the next iSAM2 update; True when field or ArUco factors are in it
    pending: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    fields_pending: bool = False
    fields_new: bool = False  # field factors since the last joint (X, D) marginal
    last_field_t: int | None = None  # newest attached field window's centre [ns]
    reacquire_next: bool = False  # fields back after a gap: the next update iterates
    joint_k: int = -1  # keyframe of the last joint marginal
    good: dict | None = None  # last finite keyframe estimates (the reset fallback)
    imu: ImuBuffer = field(default_factory=ImuBuffer)  # samples since the newest keyframe
    sat: collections.deque = field(  # saturated magnetometer stamps [ns], ascending
        default_factory=lambda: collections.deque(maxlen=4096))
    future_fields: list = field(default_factory=list)  # windows (attach.field items) ahead of the keyframes
    future_slopes: list = field(default_factory=list)  # window slopes waiting for their end keyframe
    future_aruco: list = field(default_factory=list)  # marker sightings ahead of the keyframes
    await_depth: list[int] = field(default_factory=list)  # keyframes waiting for a depth
    has_origin: bool = False  # the origin depth O (m below the surface) is in the graph
    origin_values: gtsam.Values | None = None  # O's initial value
    t_next: int = 0  # next keyframe or output stamp [ns]
    t_done: int = 0  # the last keyframe or output stamp made [ns]
    # inputs stamped after t_done, held until a stamp >= theirs is made, in arrival order:
    # (window end ns, True, attach.field item) and (stamp ns, False, depth m)
    held: list = field(default_factory=list)
