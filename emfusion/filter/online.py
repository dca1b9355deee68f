"""The error-state EKF as an online estimator: samples pushed in arrival order, estimates polled.

:class:`OnlineFilter` has the push/poll interface of
:class:`emfusion.smoother.online.OnlineSmoother` (:class:`emfusion.estimator.OnlineEstimator`),
so a navigation stack can swap them. Inputs are the smoother's: IMU samples (rad/s, m/s^2,
frame B), magnetometer samples (T, frame M; saturation check, and the streaming front end
if there is one), FluidPressure (Pa), field windows (:class:`FieldMeasurements` in M,
stamped at the window centre). Estimates are made on the smoother's output schedule (every
``keyframe_dt_s`` from the handshake plus the window centres), each from the data that
arrived by its stamp, when the first sample stamped after it is pushed (or at
:meth:`OnlineFilter.finish`).

A window centred at t_c can only arrive once it has ended (t_c + window/2), so the filter
keeps a checkpoint of its state at every output stamp of the last ``field_delay_s`` plus a
window, and the events since: when a window arrives, the filter rewinds to the checkpoint
at t_c (the last one before it for a window off the schedule), applies the field update
and re-applies the buffered IMU, depth, levelling and speed-limit events up to the
present. An IMU sample is held for at most ``FilterParams.imu_gap_s``; over a longer
outage the state coasts. Windows touching a saturated magnetometer sample (unless they
come from the windowed front end, which keeps the unclipped axes), windows before the handshake and windows without a valid coil give no update; non-finite IMU
samples and samples not after an earlier stamp are skipped.
"""

from __future__ import annotations

import bisect
import collections
import heapq
import math

import numpy as np

from emfusion.config import Config
from emfusion.errors import ArgumentError
from emfusion.estimator import dispatch
from emfusion.factors.motion import pressure_to_depth
from emfusion.filter.ekf import ErrorStateEKF, FilterParams
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.io.estimates import PoseEstimates
from emfusion.smoother.feed import FrontendFeed, mag_chunk
from emfusion.smoother.output import Estimate, EstimateLog
from emfusion.smoother.schedule import Schedule
from emfusion.types import Frame, Health, RecordKind

# event order on equal stamps: field arrival, checkpoint, imu, pressure, levelling, output
_ARRIVE, _CKPT, _IMU, _PRESS, _GRAV, _OUT = 0, 1, 2, 3, 4, 5


class OnlineFilter:
    """Error-state EKF of one dive from the handshake, fed sample by sample.

    Parameters
    ----------
    cfg, handshake : hardware config and :class:`~emfusion.frontend.handshake.Handshake`.
    params : :class:`~emfusion.filter.ekf.FilterParams`.
    frontend : "auto" (:class:`emfusion.frontend.pipeline.FieldFrontend`), None, or an
        object as for :class:`~emfusion.smoother.online.OnlineSmoother`; without one, field
        windows come via :meth:`push_field`.
    measurement_grid : (origin_ns, period_ns) of the window centres, merged into the
        output schedule; default from the front end's ``start_ns``, else none (then a
        window is applied at the last output stamp before its centre).
    keep_history : keep every emitted estimate (for :meth:`estimates`); :meth:`poll`
        works either way.
    R_BM : magnetometer misalignment (3, 3); default the configured one.
    field_delay_s : how late (s) after its end a window may arrive and still be applied.

    Raises ValueError for a negative ``field_delay_s``.
    """

    def __init__(self, cfg: Config, handshake, params: FilterParams | None = None, *,
                 frontend=None, measurement_grid: tuple[int, int] | None = None,
                 keep_history: bool = True, R_BM: np.ndarray | None = None,
                 field_delay_s: float = 1.0) -> None:
        from emfusion.frontend.pipeline import config_R_BM

        if not field_delay_s >= 0:
            raise ArgumentError(f"OnlineFilter: field_delay_s must be >= 0, got {field_delay_s}")
        self.cfg = cfg
        self.hs = handshake
        self.ekf = ErrorStateEKF(cfg, handshake, params, config_R_BM(cfg) if R_BM is None else R_BM)
        self.p = p = self.ekf.p
        self.t0 = int(handshake.t_ns)
        if frontend == "auto":
            from emfusion.frontend.pipeline import FieldFrontend

            frontend = FieldFrontend(cfg)
        self.frontend = frontend
        win = round(cfg.frontend.window_s * 1e9)
        if measurement_grid is None and frontend is not None and hasattr(frontend, "start_ns"):
            start = frontend.start_ns(cfg, handshake, getattr(frontend, "pre_ns", 0))
            measurement_grid = (int(start) + win // 2, win)
        self.measurement_grid = measurement_grid
        dt_ns = round(p.keyframe_dt_s * 1e9)
        self.schedule = Schedule.keyframes(self.t0, dt_ns, measurement_grid)
        self.feed = FrontendFeed(frontend, handshake, self.t0) if frontend is not None else None
        self.log = EstimateLog(keep_history)
        self.counts = collections.Counter(windows_saturated=0, windows_invalid=0,
                                          windows_before_handshake=0, imu_skipped=0)
        self.nis: list[float] = []  # NIS of every window applied or rejected by the gate
        self._half = win // 2
        self._gap_ns = round(p.imu_gap_s * 1e9)
        self._keep_ns = self._half + round(field_delay_s * 1e9) + dt_ns  # checkpoint retention
        self._sat_level = cfg.magnetometer.range_tesla - cfg.magnetometer.resolution_tesla
        self._sat: list[int] = []  # stamps of saturated magnetometer samples, ascending
        self._t = self.t0  # the filter's time [ns]
        self._now = self.t0  # newest stamp pushed [ns]
        self._held = None  # (t_ns, gyro, accel) IMU sample in force
        self._imu_max: int | None = None  # newest IMU stamp pushed (skipped ones included)
        self._next_out = self.t0  # next output stamp; its checkpoint is taken first
        self._ckpt_taken = False
        self._ckpts: dict[int, tuple] = {}  # stamp -> (held sample, ekf snapshot)
        self._ckpt_t: collections.deque = collections.deque()  # their stamps, ascending
        self._hist: collections.deque = collections.deque()  # (t, kind, payload) applied
        self._arrivals: list = []  # heap of (t_arrive, seq, t_c, b, cov, valid, per_axis)
        self._seq = 0
        self._level_t = self.t0 + round(p.level_s * 1e9) if p.level_s > 0 else None
        self._level: list[np.ndarray] = []  # accelerometer samples of the handshake hover
        self._last_field_t: int | None = None

    # ------------------------------------------------------------------ input
    def push(self, kind: RecordKind | str, record) -> None:
        """Dispatch an :func:`~emfusion.io.dive_mcap.iter_dive` record by kind
        (:class:`~emfusion.types.RecordKind`; ValueError for an unknown kind)."""
        if not dispatch(self, kind, record):
            self.counts["camera_info_unused"] += 1

    def push_imu(self, t_ns: int, gyro, accel) -> None:
        """One IMU sample (rad/s, m/s^2 specific force, frame B); may emit estimates."""
        t = int(t_ns)
        g = np.asarray(gyro, dtype=float).reshape(3)
        a = np.asarray(accel, dtype=float).reshape(3)
        gl, al = g.tolist(), a.tolist()
        # finite iff the sum is (a NaN or an infinity propagates)
        ok = math.isfinite(gl[0] + gl[1] + gl[2] + al[0] + al[1] + al[2]) and (
            self._imu_max is None or t > self._imu_max)
        self._imu_max = t if self._imu_max is None else max(self._imu_max, t)
        if not ok:
            self.counts["imu_skipped"] += 1
            return
        if self.feed is not None:
            self.feed.imu.append(t, tuple(gl))
        if self._level_t is not None and self.t0 <= t <= self._level_t:
            self._level.append(a)
        if t <= self.t0:  # the sample in force at the handshake
            self._held = (t, g, a)
            return
        self._pushed(t, _IMU, (t, g, a))

    def push_imu_batch(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        """IMU samples (N,) int64 ns, (N, 3) rad/s and m/s^2 in B, in arrival order (as N
        :meth:`push_imu` calls). Raises ValueError if the lengths differ."""
        t = np.asarray(t_ns, dtype=np.int64)
        g = np.asarray(gyro, dtype=float).reshape(-1, 3)
        a = np.asarray(accel, dtype=float).reshape(-1, 3)
        if not len(t) == len(g) == len(a):
            raise ArgumentError(f"push_imu_batch: {len(t)} stamps, {len(g)} gyro, "
                                f"{len(a)} accel rows")
        for i in range(len(t)):
            self.push_imu(int(t[i]), g[i], a[i])

    def push_mag(self, t_ns: int, field) -> None:
        """One magnetometer sample (T, frame M): saturation check, then the front end."""
        self.push_mag_batch(np.array([int(t_ns)], np.int64), np.asarray(field, float).reshape(1, 3))

    def push_mag_batch(self, t_ns: np.ndarray, field: np.ndarray) -> None:
        """Magnetometer samples (N,) int64 ns, (N, 3) T in M (as N :meth:`push_mag` calls).
        Raises ValueError if the lengths differ."""
        t, f, sat = mag_chunk(t_ns, field, self._sat_level)
        for s in sat.tolist():
            if self._sat and s < self._sat[-1]:
                bisect.insort(self._sat, s)
            else:
                self._sat.append(s)
        self.counts["mag_saturated"] += len(sat)
        if self.feed is not None:
            self.feed.mag.extend(t, f)
            if len(self.feed.mag) >= 200:
                self._feed_frontend()

    def push_pressure(self, t_ns: int, pressure_pa: float) -> None:
        """One absolute pressure [Pa] (depth below the surface, :mod:`emfusion.factors.motion`)."""
        t = int(t_ns)
        if t < self.t0:
            return
        d = float(pressure_to_depth(pressure_pa, self.cfg.depth))
        if not math.isfinite(d):
            self.counts["pressure_nonfinite"] += 1
            return
        self._pushed(t, _PRESS, d)

    def push_field(self, fm: FieldMeasurements) -> None:
        """Field windows (signed coil fields in frame M with covariance) at their centre
        stamps; each is applied once the data reaches its end. Raises ValueError for
        windows in another frame."""
        if Frame(fm.frame) is not Frame.M:
            raise ArgumentError(f"the filter needs field measurements in frame M, got {fm.frame!r}")
        for w in range(len(fm)):
            t_c = int(fm.t_ns[w])
            if t_c < self.t0:
                self.counts["windows_before_handshake"] += 1
            elif not np.any(fm.valid[w]):
                self.counts["windows_invalid"] += 1
            else:
                heapq.heappush(self._arrivals, (max(t_c + self._half, self._now), self._seq, t_c,
                                                fm.b[w], fm.cov[w], fm.valid[w],
                                                fm.source == "windowed"))
                self._seq += 1

    def push_image(self, frame, camera_info=None) -> None:
        """Camera frame: not used by the filter (counted as ``images_unused``)."""
        self.counts["images_unused"] += 1

    # ----------------------------------------------------------------- output
    def poll(self) -> Estimate | None:
        """Latest emitted estimate (the newest output stamp), None before the first."""
        return self.log.last

    def estimates(self, label: str = "filter") -> PoseEstimates:
        """All emitted estimates (``keep_history``) as :class:`PoseEstimates`."""
        return self.log.to_pose_estimates(label)

    def finish(self) -> None:
        """Flush the front end (its last window) and emit what is due at the newest stamp."""
        self._feed_frontend(flush=True)
        self._run_until(self._now, _OUT + 1)

    # -------------------------------------------------------------- internals
    def _feed_frontend(self, flush: bool = False) -> None:
        if self.feed is not None:
            for fm in (self.feed.flush() if flush else self.feed.feed()):
                self.push_field(fm)

    def _pushed(self, t: int, kind: int, payload) -> None:
        if self.feed is not None and kind == _IMU and self.feed.mag:
            self._feed_frontend()
        self._now = max(self._now, t)
        self._run_until(t, kind)
        self._apply(t, kind, payload, False)
        self._hist.append((t, kind, payload))
        self._prune()

    def _run_until(self, t: int, kind: int) -> None:
        """Fire the internal events (arrivals, checkpoints, levelling, outputs) before (t, kind)."""
        while True:
            s = self._next_out
            ev = (s, _OUT if self._ckpt_taken else _CKPT)
            if self._arrivals and (self._arrivals[0][0], _ARRIVE) < ev:
                ev = (self._arrivals[0][0], _ARRIVE)
            if self._level_t is not None and (self._level_t, _GRAV) < ev:
                ev = (self._level_t, _GRAV)
            if ev >= (t, kind):
                return
            te, ke = ev
            if ke == _ARRIVE:
                self._arrive(heapq.heappop(self._arrivals))
            elif ke == _GRAV:
                self._level_t = None
                if len(self._level) >= 2:
                    f = np.array(self._level).mean(axis=0)
                    self._apply(te, _GRAV, f, False)
                    self._hist.append((te, _GRAV, f))
                self._level = []
            elif ke == _CKPT:
                self._apply(te, _CKPT, None, False)
                self._ckpt_t.append(te)
                self._hist.append((te, _CKPT, None))
                self._ckpt_taken = True
            else:
                self._apply(te, _OUT, None, False)
                self._hist.append((te, _OUT, None))
                self._next_out = self.schedule.after(te)
                self._ckpt_taken = False

    def _advance(self, t: int) -> None:
        """Propagate to t: the IMU sample in force is held for at most ``imu_gap_s``;
        beyond that (an IMU outage, or no sample yet) the state coasts."""
        if t <= self._t:
            return
        if self._held is None:
            self.ekf.coast((t - self._t) * 1e-9)
        else:
            ti, g, a = self._held
            hold_end = ti + self._gap_ns
            if self._t < hold_end:
                self.ekf.propagate((min(t, hold_end) - self._t) * 1e-9, g, a)
            if t > hold_end:
                self.ekf.coast((t - max(self._t, hold_end)) * 1e-9)
        self._t = t

    def _apply(self, t: int, kind: int, payload, replaying: bool) -> None:
        self._advance(t)
        if kind == _IMU:
            self._held = payload
        elif kind == _PRESS:
            self.ekf.update_depth(payload)
        elif kind == _GRAV:
            self.ekf.update_gravity(payload, self.p.level_sigma)
        elif kind == _CKPT:
            self._ckpts[t] = (self._held, self.ekf.snapshot())
        elif kind == _OUT:
            self.ekf.update_speed_limit()
            if not replaying:
                self._emit(t)

    def _arrive(self, item) -> None:
        """Apply a field window: rewind to its checkpoint, update, re-apply what followed."""
        t_a, _, t_c, b, cov, valid, per_axis = item
        if self._saturated(t_c) and not per_axis:  # (the windowed front end clips per axis)
            self.counts["windows_saturated"] += 1
            return
        ts = self._ckpt_t
        if t_c in self._ckpts:
            s = t_c
        else:
            i = bisect.bisect_right(ts, t_c) - 1
            if i < 0:
                self.counts["windows_late"] += 1
                return
            s = ts[i]
            self.counts["windows_off_schedule"] += 1
        held, snap = self._ckpts[s]
        self.ekf.restore(snap)
        self._t, self._held = s, held
        if s < t_c:
            for ev in self._hist:
                if (s, _CKPT) < (ev[0], ev[1]) <= (t_c, _CKPT):
                    self._apply(*ev, replaying=True)
            self._advance(t_c)
        if self.ekf.update_field(b, cov, valid):
            self._last_field_t = t_c
        self.nis.append(self.ekf.last_nis)
        for ev in self._hist:  # re-apply what came after the window centre
            if (ev[0], ev[1]) > (t_c, _CKPT) and ev[0] <= t_a:
                self._apply(*ev, replaying=True)
        self._advance(t_a)

    def _saturated(self, t_c: int) -> bool:
        lo = bisect.bisect_left(self._sat, t_c - self._half)
        return lo < len(self._sat) and self._sat[lo] <= t_c + self._half

    def _prune(self) -> None:
        """Forget checkpoints older than the retention and the events before the oldest."""
        ts, old = self._ckpt_t, self._now - self._keep_ns
        while len(ts) > 1 and ts[0] < old:
            self._ckpts.pop(ts.popleft(), None)
        oldest = ts[0] if ts else self._now
        h = self._hist
        while h and h[0][0] < oldest:
            h.popleft()
        if len(self._sat) > 4096:
            del self._sat[:bisect.bisect_left(self._sat, old - 10**9)]

    def _emit(self, t: int) -> None:
        ekf = self.ekf
        r, q, c = ekf.relative()
        std = float(np.sqrt(max(np.max(np.diag(c)[:3]), 0.0)))
        ok = bool(np.all(np.isfinite(r)) and std <= self.p.valid_max_std_m)
        health = Health(0)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(c))):
            health |= Health.NONFINITE
        elif not std <= self.p.valid_max_std_m:
            health |= Health.LARGE_COV
        if self._last_field_t is None or (t - self._last_field_t) * 1e-9 > self.p.field_timeout_s:
            health |= Health.IMU_ONLY
        i = bisect.bisect_right(self._sat, t)
        if i and self._sat[i - 1] > t - 10**9:
            health |= Health.SATURATED
        self.log.append(Estimate(t, r, q, c, ekf.x.v.copy(), float(ekf.x.pD[2]),
                                 float(ekf.x.heave_rate), ok, health))
