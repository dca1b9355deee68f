"""Online fusion: samples pushed in arrival order, iSAM2 fixed-lag smoother, poll estimates.

:class:`OnlineSmoother` keeps a sparse keyframe graph (every ``online_keyframe_dt_s``
plus the field-window centres) and emits estimates at the output schedule (every
``keyframe_dt_s`` plus the window centres): when the IMU passes a keyframe
stamp, one iSAM2 update with everything that arrived since; when field windows arrived
since the last update, one update before the next estimate; every estimate is the newest
keyframe predicted with the IMU samples up to its stamp (:mod:`emfusion.smoother.emit`),
a filtered estimate using only samples stamped <= its time. Samples come one at a time
(``push_imu``, ``push_mag``) or in arrival-ordered chunks (``push_imu_batch``,
``push_mag_batch``). Field windows (from a streaming
front end, or pushed directly as :class:`FieldMeasurements`) attach to the keyframe at
their centre stamp, which already exists when the window completes. Memory is bounded by
``gtsam.IncrementalFixedLagSmoother`` (variables older than ``lag_s`` are marginalised;
the global ones, origin depth and calibration (:mod:`emfusion.smoother.calibration`), are
kept alive). Magnetometer samples at the sensor's range mark saturation (the estimate's
health flag); the windowed front end fits each axis on its unclipped samples, so its
windows keep the unclipped axes; windows of other sources touching a clipped sample give
no factor.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import time

import gtsam
import numpy as np

from emfusion.config import Config
from emfusion.errors import EstimationError
from emfusion.estimator import dispatch
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.smoother import attach, emit, reacquire, recovery
from emfusion.smoother.depth import (
    DepthAt,
    DepthBuffer,
    DepthStatus,
    depth_factors,
    depth_m,
    take_depth,
)
from emfusion.smoother.feed import (
    FrontendFeed,
    floats,
    imu_chunk,
    mag_chunk,
    sight_markers,
    window_valid,
)
from emfusion.smoother.graph import GraphBuilder
from emfusion.smoother.keys import M_KEY, O_KEY, D, X, keyframe_keys
from emfusion.smoother.output import Estimate, EstimateLog
from emfusion.smoother.params import SmootherParams, isam2_params, resolve
from emfusion.smoother.predict import Predictor
from emfusion.smoother.record import Recorder
from emfusion.smoother.schedule import Schedule
from emfusion.smoother.state import SmootherState
from emfusion.types import RecordKind

log = logging.getLogger(__name__)


class OnlineSmoother:
    """Incremental fixed-lag smoother of one dive, started at the handshake.

    Parameters
    ----------
    cfg, handshake : hardware config and :class:`~emfusion.frontend.handshake.Handshake`.
    params : :class:`SmootherParams`.
    frontend : "auto" (:class:`emfusion.frontend.pipeline.FieldFrontend`), None, or an
        object with ``push_imu(t, gyro)``, ``push_mag(t, field) -> FieldMeasurements`` and
        ``flush()`` (and optionally ``hs``/``set_handshake``, ``start_ns``); without one,
        field windows come via :meth:`push_field`.
    measurement_grid : (origin_ns, period_ns) of the window centres, merged into the
        keyframe schedule; default from the front end's ``start_ns``, else none (then
        windows off the keyframe grid go to the nearest keyframe, with a warning).
    record : keep every factor and keyframe values (the batch smoother polishes them).
    keep_history : keep every emitted estimate (for files); poll() works either way.
    aruco_min_interval_s : camera frames closer than this to the last decoded one are
        skipped (0.25 s: docking hold error 17-20 -> 3-5 mm against 1 s; 0.1 s no better).
    sightings : a dict shared by smoothers replaying the same frames (the batch smoother's
        passes): each frame object is decoded once, its sighting reused.
    """

    def __init__(self, cfg: Config, handshake, params: SmootherParams | None = None, *,
                 frontend=None, measurement_grid: tuple[int, int] | None = None,
                 record: bool = False, keep_history: bool = True, camera_info=None,
                 aruco_min_interval_s: float = 0.25, sightings: dict | None = None) -> None:
        self.cfg = cfg
        self.p = resolve(params, cfg)
        self.hs = handshake
        self.builder = GraphBuilder(cfg, self.p)
        self.t0 = int(handshake.t_ns)
        self.vmax = cfg.limits.max_speed_m_s
        dt_ns = round(self.p.keyframe_dt_s * 1e9)
        self.kf_dt_s = self.p.online_keyframe_dt_s  # keyframe spacing of the graph
        if frontend == "auto":
            from emfusion.frontend.pipeline import FieldFrontend

            frontend = FieldFrontend(cfg)
        self.frontend = frontend
        if measurement_grid is None and frontend is not None and hasattr(frontend, "start_ns"):
            win = round(cfg.frontend.window_s * 1e9)
            start = frontend.start_ns(cfg, handshake, getattr(frontend, "pre_ns", 0))
            measurement_grid = (int(start) + win // 2, win)
        self.measurement_grid = measurement_grid  # (origin_ns, period_ns) of window centres or None
        self.schedule = Schedule.keyframes(self.t0, round(self.kf_dt_s * 1e9), measurement_grid)
        # estimates: every dt_ns and at the window centres (keyframes elsewhere emit nothing)
        self.out_schedule = Schedule.keyframes(self.t0, dt_ns, measurement_grid)
        self._emit_keyframe = True  # the keyframe being made is also an output stamp
        self.times: list[int] = [self.t0]
        self.state = SmootherState()  # shared with the helper modules (smoother.state)
        self.new_smoother()
        self.record = record
        self.recorder = Recorder() if record else None
        self.log = EstimateLog(keep_history)
        self.latency_s: list[float] = []  # wall time per update + emit [s]
        self.cpu_s: list[float] = []  # process CPU time per update + emit [s]
        self.output_cpu_s: list[float] = []  # ... per predicted estimate [s]
        self.output_latency_s: list[float] = []
        self.counts = collections.Counter()
        self._imu_last: int | None = None  # newest IMU stamp accepted
        self.pred = Predictor(self.builder.pim_params, self.builder.coast_params, self.p.heave,
                              round(self.p.imu_gap_s * 1e9))
        self._slopes = cfg.frontend.slope_factors and self.p.slope_factors
        self.depth = DepthBuffer(3.0 / cfg.depth.rate_hz)  # pressure depths to keyframe stamps
        self.feed = FrontendFeed(frontend, handshake, self.t0) if frontend is not None else None
        self.state.t_next = min(self.schedule.after(self.t0), self.out_schedule.after(self.t0))
        self.state.t_done = self.t0
        self.wait_ns = round(self.p.stamp_wait_s * 1e9)  # stamps are made this IMU time late
        self.gate = reacquire.WindowGate(self.p, cfg.beacon)
        self._latest = None  # (k, estimates of keyframe k) fetched after its update
        self.covariances = True  # False: emitted covariances stay the first one (batch pass)
        self._camera_info = camera_info
        self._sightings = sightings  # id(frame) -> (frame, camera info, sighting)
        self._aruco_dt_ns = round(aruco_min_interval_s * 1e9)
        self._last_aruco_t = self.t0
        # magnetometer samples at or above this (T, any axis) are saturated
        self.sat_level = cfg.magnetometer.range_tesla - cfg.magnetometer.resolution_tesla
        self.win_ns = round(cfg.frontend.window_s * 1e9)
        g, v = self.builder.first(handshake)
        self.cur = {"x": v.atPose3(X(0)), "v": np.zeros(3), "b": gtsam.imuBias.ConstantBias(),
                    "d": gtsam.Pose3(), "h": 0.0}
        self.state.good = self.cur  # last finite keyframe estimates (reset fallback)
        self._update(g, v, {k: 0.0 for k in keyframe_keys(0)})
        self._emit(0)

    def new_smoother(self) -> None:
        ip = isam2_params(self.p)
        lag = self.p.lag_s if math.isfinite(self.p.lag_s) else 1e9
        self.smoother = gtsam.IncrementalFixedLagSmoother(lag, ip)
        self.state.isam = self.smoother.getISAM2()  # a reference (checked in the tests)
        self.state.lp = None

    def _reset(self, k: int, v, why: str) -> None:
        recovery.reset(self, k, v, why)

    def fetch(self, k: int) -> dict:
        return recovery.fetch_state(self.state.isam, k)

    # ------------------------------------------------------------------ input
    def push(self, kind: RecordKind | str, record) -> None:
        """Dispatch an :func:`~emfusion.io.dive_mcap.iter_dive` record by kind
        (:class:`~emfusion.types.RecordKind`; ValueError for an unknown kind)."""
        if not dispatch(self, kind, record):
            self._camera_info = record

    def push_imu(self, t_ns: int, gyro, accel) -> None:
        """One IMU sample (rad/s, m/s^2 specific force, frame B); may create keyframes."""
        t = int(t_ns)
        g, a = floats(gyro), floats(accel)
        if len(g) != 3 or len(a) != 3 or not all(map(math.isfinite, g + a)):
            self.counts["imu_bad"] += 1
            return
        last = self._imu_last
        if last is not None and t <= last:
            self.counts["imu_out_of_order"] += 1
            return
        self._imu_last = t
        if self.feed is not None:
            self.feed.imu.append(t, g)
        if t < self.t0 - 10**9:  # long before the handshake: only the front end needs it
            return
        self.state.imu.append(t, g, a)
        if t >= self.state.t_next + self.wait_ns:
            self._feed_frontend()
            self._advance(t)

    def push_imu_batch(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        """IMU samples (N,) int64 ns, (N, 3) rad/s and m/s^2 in B, in arrival order: the same
        as N :meth:`push_imu` calls when no other sample arrives in between (estimates and
        keyframes due at the last sample are made after all of them are buffered; each uses
        only the samples up to its own stamp). Raises ValueError if the lengths differ."""
        t, g, a = imu_chunk(t_ns, gyro, accel, self._imu_last, self.counts)
        if not len(t):
            return
        self._imu_last = int(t[-1])
        if self.feed is not None:
            self.feed.imu.extend(t, g)
        if (self.state.imu.extend_from(self.t0 - 10**9, t, g, a)
                and int(t[-1]) >= self.state.t_next + self.wait_ns):
            self._feed_frontend()
            self._advance(int(t[-1]))

    def _advance(self, t: int, wait: int | None = None) -> None:
        """Keyframes and estimates at every output stamp <= t - wait (default
        ``wait_ns``), in order, each after the held inputs stamped at or before it."""
        wait = self.wait_ns if wait is None else wait
        while t >= (s := self.state.t_next) + wait:
            if self.state.held:
                attach.release(self, s)
            out = s == self.out_schedule.after(s - 1)
            if s == self.schedule.after(self.times[-1]):
                self._emit_keyframe = out
                self._keyframe(s)
            elif out:
                if self.state.fields_pending:  # new windows on existing keyframes: update first
                    self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
                    emit.refresh(self, len(self.times) - 1, fresh=True)
                emit.output(self, s)
            self.state.t_done = s
            self.state.t_next = min(self.schedule.after(s), self.out_schedule.after(s))

    def push_mag(self, t_ns: int, field) -> None:
        """One magnetometer sample (T, frame M): saturation check, then the front end."""
        f = floats(field, 3)
        lv = self.sat_level
        if abs(f[0]) >= lv or abs(f[1]) >= lv or abs(f[2]) >= lv:
            self.state.sat.append(int(t_ns))
            self.counts["mag_saturated"] += 1
        if self.feed is not None:
            self.feed.mag.append(int(t_ns), f)
            if len(self.feed.mag) >= 200:
                self._feed_frontend()

    def push_mag_batch(self, t_ns: np.ndarray, field: np.ndarray) -> None:
        """Magnetometer samples (N,) int64 ns, (N, 3) T in M (as N :meth:`push_mag` calls).
        Raises ValueError if the lengths differ."""
        t, f, sat = mag_chunk(t_ns, field, self.sat_level)
        if len(sat):
            self.state.sat.extend(sat.tolist())
            self.counts["mag_saturated"] += len(sat)
        if self.feed is not None:
            self.feed.mag.extend(t, f)
            if len(self.feed.mag) >= 200:
                self._feed_frontend()

    def push_pressure(self, t_ns: int, pressure_pa: float) -> None:
        d = depth_m(float(pressure_pa), self.cfg.depth)
        if not math.isfinite(d):
            self.counts["pressure_nonfinite"] += 1
            return
        if int(t_ns) > self.state.t_done:  # for the first stamp at or after it
            self.state.held.append((int(t_ns), False, d))
        else:
            take_depth(self, int(t_ns), d)

    def push_field(self, fm: FieldMeasurements) -> None:
        """Field windows (signed coil fields with covariance) at their centre stamps."""
        for w in range(len(fm)):
            t = int(fm.t_ns[w])
            valid, residual = window_valid(fm, w, self.p.residual_windows)
            if residual:
                self.counts["window_residual_used"] += 1
            if not np.any(valid):
                self.counts["window_invalid"] += 1
                continue
            if fm.source != "windowed" and self._saturated(t):
                # (the windowed front end drops clipped samples per axis itself)
                self.counts["window_saturated"] += 1
                continue
            sl = ((np.asarray(fm.slope[w]), np.asarray(fm.slope_cov[w]))
                  if self._slopes and fm.slope is not None and fm.frame == "M" else None)
            item = (t, np.asarray(fm.b[w]), np.asarray(fm.cov[w]), valid, fm.frame, sl)
            end = t + self.win_ns // 2  # the window holds samples up to its end
            if end > self.state.t_done:  # for the first stamp at or after its end
                self.state.held.append((end, True, item))
            else:
                attach.take_field(self, item)

    def push_image(self, frame, camera_info=None) -> None:
        """Camera frame: after the handshake, a marker sighting becomes an ArUco prior
        (at most one per ``aruco_min_interval_s``: a decode costs ~20 ms CPU)."""
        t = int(frame.t_ns)
        if camera_info is not None:
            self._camera_info = camera_info
        if t - self._last_aruco_t < self._aruco_dt_ns:
            return
        bid = self._sight(frame)
        self._last_aruco_t = t
        if bid is None:
            return
        self.counts["aruco"] += 1
        if t > self.times[-1]:
            self.state.future_aruco.append(bid)
        else:
            attach.aruco(self, bid)

    def _sight(self, frame):
        """:func:`sight_markers` of ``frame``, from ``sightings`` if this frame object was
        decoded with this camera info before."""
        if self._sightings is None:
            return sight_markers(frame, self.cfg, self._camera_info)
        hit = self._sightings.get(id(frame))
        if hit is not None and hit[0] is frame and hit[1] is self._camera_info:
            return hit[2]
        bid = sight_markers(frame, self.cfg, self._camera_info)
        self._sightings[id(frame)] = (frame, self._camera_info, bid)
        return bid

    # ----------------------------------------------------------------- output
    def poll(self) -> Estimate | None:
        """Latest emitted estimate (the newest output stamp)."""
        return self.log.last

    def estimates(self, label: str = "online"):
        """All emitted estimates as :class:`~emfusion.io.estimates.PoseEstimates`."""
        return self.log.to_pose_estimates(label)

    def num_variables(self) -> int:
        return int(self.smoother.calculateEstimate().size())

    def _feed_frontend(self, flush: bool = False) -> None:
        if self.feed is not None:
            for fm in (self.feed.flush() if flush else self.feed.feed()):
                self.push_field(fm)

    def finish(self) -> None:
        """The stamps up to the last IMU sample (no input can come for them now), then the
        front end's last window and everything held; pending factors are applied."""
        if self._imu_last is not None:
            self._feed_frontend()
            self._advance(self._imu_last, wait=0)
        self._feed_frontend(flush=True)
        if self.state.held:
            attach.release(self, max(h[0] for h in self.state.held))
        if self.state.pending.size():
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})

    # -------------------------------------------------------------- internals
    def _saturated(self, t_c: int) -> bool:
        if not self.state.sat:
            return False
        lo, hi = t_c - self.win_ns // 2, t_c + self.win_ns // 2
        i = bisect.bisect_left(self.state.sat, lo)
        return i < len(self.state.sat) and self.state.sat[i] <= hi

    def _nearest(self, t: int) -> tuple[int, int]:
        return attach.nearest(self.times, t)

    def alive(self, k: int) -> bool:
        return self.state.isam.valueExists(X(k)) and (
            (self.times[-1] - self.times[k]) * 1e-9 < self.p.lag_s - self.kf_dt_s)

    def _keyframe(self, t1: int) -> None:
        k = len(self.times)
        t0 = self.times[-1]
        # the predictor's preintegration from keyframe k-1 (its anchor), coast parameters
        # over an IMU outage (constant velocity)
        pim = self.pred.preintegrated(t1, *self.state.imu.arrays())
        coasting = self.pred.coasting
        self.counts["coast_keyframes"] += coasting
        self.state.fields_new |= coasting  # the covariance grows fast: a fresh joint marginal
        g, v = self.builder.next(k, (t1 - t0) * 1e-9, pim, self.cur, (t1 - self.t0) * 1e-9)
        self.times.append(t1)
        self._update_new(k, g, v)
        self.state.imu.drop_before(t1)  # keep the sample in force at t1 and later ones

    def _update_new(self, k: int, g, v) -> None:
        tk = self.times[k]
        attach.due(self, k, v)
        r = self.depth.at(tk)
        stamps = dict.fromkeys(keyframe_keys(k), self.stamp(tk))
        self._update(g, v, stamps, new_k=k, depth=r)
        self._emit(k)

    def stamp(self, t_ns: int) -> float:
        """Smoother timestamp [s]: quantised to ``marginalise_every_s`` blocks, so the
        fixed-lag smoother marginalises a block of keyframes at once (cheaper than one
        re-ordering per keyframe); the lag then varies within [lag, lag + block). The block
        is at most the lag: a longer one would marginalise keyframes younger than the lag
        (a keyframe just before a block boundary would leave at once, with its fields)."""
        b = min(self.p.marginalise_every_s, self.p.lag_s)
        q = max(round(b * 1e9), 1) if math.isfinite(b) else 10**18
        return float((int(t_ns) - self.t0) // q * q) * 1e-9

    def _update(self, g, v, stamps: dict, new_k: int | None = None,
                depth: DepthAt | None = None) -> None:
        start, cpu = time.perf_counter(), time.process_time()
        g.push_back(self.state.pending)
        self.state.pending = gtsam.NonlinearFactorGraph()
        had_fields = self.state.fields_pending
        self.state.fields_pending = False
        if new_k is not None and depth is not None and depth.status is not DepthStatus.NONE:
            if depth.status is DepthStatus.LATER:
                self.state.await_depth.append(new_k)
            else:
                z = float(v.atPose3(X(new_k)).translation()[2])
                depth_factors(self, g, new_k, depth.depth_m, z)
        latest = max(stamps.values(), default=self.stamp(self.times[-1]))
        if self.state.has_origin:
            if not self.state.isam.valueExists(O_KEY) and not v.exists(O_KEY):
                v.insert(O_KEY, self.state.origin_values.atVector(O_KEY))
            stamps[O_KEY] = latest
        if self.builder.has_mean:
            stamps[M_KEY] = latest  # global: never marginalised
        cal = self.builder.calib  # calibration variables: global too
        stamps.update({key: latest for key in (cal.keys if cal is not None else ())})
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, s in stamps.items():
            ts.insert((key, s))
        if self.record:
            self.recorder.add(g, v)
        try:
            self.smoother.update(g, v, ts)
            if had_fields and new_k and self._near(v, new_k):
                # one more Gauss-Newton step where the field bends fast (see SmootherParams)
                self.counts["near_iterations"] += 1
                self.smoother.update()
        except RuntimeError as exc:  # IndeterminantLinearSystemException and friends
            self.counts["indeterminant"] += 1
            if new_k == 0:
                raise EstimationError(f"smoother update failed at keyframe "
                                      f"{len(self.times) - 1}: {exc}") from exc
            k = len(self.times) - 1 if new_k is None else new_k
            self._reset(k, v if new_k is not None else None, f"update failed: {exc}")
        if self.state.lp is None:
            # keep alive: no Values copy per callback
            self.state.lp = self.smoother.getLinearizationPoint()
        if self.state.reacquire_next:
            # fields back after an IMU-only stretch: one GN step of iSAM2 from a state that
            # drifted centimetres next to the beacon (1000x the noise) can overshoot, so
            # iterate (re-linearising) before emitting
            self.state.reacquire_next = False
            self.counts["reacquire"] += 1
            for _ in range(self.p.reacquire_iterations):
                self.smoother.update()
        if cal is not None:
            cal.refresh(self)  # the window gate predicts with the current calibration
        if new_k is not None and new_k > 0:
            st = self.fetch(new_k)
            if recovery.diverged(st, self.p.diverge_speed_factor * self.vmax):
                self._reset(new_k, v, "diverged (non-finite or speed far above the limit)")
                st = self.fetch(new_k)
            self._latest = (new_k, st)
        self.latency_s.append(time.perf_counter() - start)
        self.cpu_s.append(time.process_time() - cpu)

    def _near(self, v, k: int) -> bool:
        """True if keyframe k's initial values in ``v`` put the vehicle within
        ``near_iteration_m`` of the beacon."""
        lim = self.p.near_iteration_m
        if not lim or not (v.exists(X(k)) and v.exists(D(k))):
            return False
        r = v.atPose3(D(k)).transformTo(v.atPose3(X(k)).translation())
        return float(np.linalg.norm(r)) < lim

    def _emit(self, k: int) -> None:
        """After keyframe k's update: anchor the predictor there, emit its estimate (if k's
        stamp is on the output schedule)."""
        start, cpu = time.perf_counter(), time.process_time()
        st = self._latest[1] if self._latest is not None and self._latest[0] == k else None
        self._latest = None
        emit.refresh(self, k, st)
        if self._emit_keyframe:
            emit.output(self, self.times[k])
        if self.latency_s:
            self.latency_s[-1] += time.perf_counter() - start
            self.cpu_s[-1] += time.process_time() - cpu
        if self.record:
            self.recorder.snapshot_old(self)

    def recorded(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """(all factors, best values) for batch polishing; needs ``record=True``."""
        if not self.record:
            raise EstimationError("OnlineSmoother was created without record=True")
        g, v = self.recorder.finish(self)
        if self.builder.calib is not None:
            self.builder.calib.update_values(v, self.state.isam)
        return g, v
