"""Online fusion: samples pushed in arrival order, iSAM2 fixed-lag smoother, poll estimates.

:class:`OnlineSmoother` creates a keyframe each time the IMU passes the next scheduled
stamp (regular grid at ``keyframe_dt_s`` plus the field-window centres), runs one iSAM2
update with everything that arrived since, and emits the estimate of that keyframe: a
filtered estimate using only samples stamped <= its time. Field windows (from a streaming
front end, or pushed directly as :class:`FieldMeasurements`) attach to the keyframe at
their centre stamp, which already exists when the window completes. Memory is bounded by
``gtsam.IncrementalFixedLagSmoother`` (variables older than ``lag_s`` are marginalised;
the origin-depth variable is kept alive). Magnetometer samples at the sensor's range mark
saturation: windows touching them give no factor and the IMU carries the estimate.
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
from emfusion.factors.heave import make_heave_rate_prior
from emfusion.factors.imu import bias_prior, integrate_imu, make_preintegrated
from emfusion.factors.motion import pressure_to_depth
from emfusion.frontend.demodulator import FLAG_FEW, FLAG_RESIDUAL, FLAG_SATURATED
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.smoother.graph import (
    O_KEY,
    B,
    D,
    GraphBuilder,
    H,
    Schedule,
    SmootherParams,
    V,
    X,
    joint_xd,
    keyframe_keys,
)
from emfusion.smoother.output import Estimate, EstimateLog, make_estimate

log = logging.getLogger(__name__)

_HARD = FLAG_FEW | FLAG_SATURATED  # window flags that no covariance inflation can repair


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
    """

    def __init__(self, cfg: Config, handshake, params: SmootherParams | None = None, *,
                 frontend=None, measurement_grid: tuple[int, int] | None = None,
                 record: bool = False, keep_history: bool = True, camera_info=None,
                 aruco_min_interval_s: float = 1.0) -> None:
        self.cfg = cfg
        self.p = params or SmootherParams()
        self.hs = handshake
        self.builder = GraphBuilder(cfg, self.p)
        self.t0 = int(handshake.t_ns)
        self.vmax = cfg.limits.max_speed_m_s
        dt_ns = round(self.p.keyframe_dt_s * 1e9)
        if frontend == "auto":
            from emfusion.frontend.pipeline import FieldFrontend

            frontend = FieldFrontend(cfg)
        self.frontend = frontend
        if measurement_grid is None and frontend is not None and hasattr(frontend, "start_ns"):
            win = round(cfg.frontend.window_s * 1e9)
            start = frontend.start_ns(cfg, handshake, getattr(frontend, "pre_ns", 0))
            measurement_grid = (int(start) + win // 2, win)
        if measurement_grid is None:
            grids = [(self.t0, dt_ns)]
        elif int(measurement_grid[1]) % dt_ns == 0:  # window centres lie on the regular grid
            grids = [(int(measurement_grid[0]), dt_ns)]
        else:
            grids = [(self.t0, dt_ns), (int(measurement_grid[0]), int(measurement_grid[1]))]
        self.schedule = Schedule(self.t0, grids)
        self.times: list[int] = [self.t0]
        self._new_smoother()
        self.record = record
        self.graph_all = gtsam.NonlinearFactorGraph() if record else None
        self.values_all = gtsam.Values() if record else None
        self.log = EstimateLog(keep_history)
        self.latency_s: list[float] = []
        self.counts = collections.Counter()
        self._imu_t: list[int] = []
        self._imu_g: list[np.ndarray] = []
        self._imu_a: list[np.ndarray] = []
        self._pending = gtsam.NonlinearFactorGraph()
        self._future_fields: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, str]] = []
        self._future_aruco: list = []
        self._await_depth: list[int] = []
        self._pressure: collections.deque = collections.deque(maxlen=64)
        self._sat: collections.deque = collections.deque(maxlen=4096)
        self._has_origin = False
        self._stored = 0
        self._fe_imu: list = []
        self._fe_mag: list = []
        self._t_next = self.schedule.after(self.t0)
        self._last_field_t: int | None = None
        self._reacquire = False
        self._camera_info = camera_info
        self._aruco_dt_ns = round(aruco_min_interval_s * 1e9)
        self._last_aruco_t = self.t0
        self._sat_level = cfg.magnetometer.range_tesla - cfg.magnetometer.resolution_tesla
        self._win_ns = round(cfg.frontend.window_s * 1e9)
        g, v = self.builder.first(handshake)
        self.cur = {"x": v.atPose3(X(0)), "v": np.zeros(3), "b": gtsam.imuBias.ConstantBias(),
                    "d": gtsam.Pose3(), "h": 0.0}
        self._update(g, v, {k: 0.0 for k in keyframe_keys(0)})
        self._emit(0)

    def _new_smoother(self) -> None:
        ip = gtsam.ISAM2Params()
        ip.setRelinearizeThreshold(self.p.relinearize_threshold)
        ip.relinearizeSkip = self.p.relinearize_skip
        gn = gtsam.ISAM2GaussNewtonParams()
        # biases (1e-3 m/s^2) are below the default wildfire threshold (1e-3): without
        # this, their updates stop propagating and consecutive biases jump (50 sigma)
        gn.setWildfireThreshold(self.p.wildfire_threshold)
        ip.setOptimizationParams(gn)
        lag = self.p.lag_s if math.isfinite(self.p.lag_s) else 1e9
        self.smoother = gtsam.IncrementalFixedLagSmoother(lag, ip)
        self._isam = self.smoother.getISAM2()  # a reference (checked in the tests)
        self._lp = None

    def _reset(self, k: int, v, why: str) -> None:
        """Restart the fixed-lag smoother at keyframe k from the values ``v`` (the
        prediction from the last good state) with broad priors: a failed or diverged
        update must not end the dive."""
        self.counts["reset"] += 1
        log.warning("online smoother reset at keyframe %d (%s)", k, why)
        o = None
        if self._has_origin:
            try:
                o = np.asarray(self._isam.calculateEstimateVector(O_KEY))
            except RuntimeError:
                o = self._origin_values.atVector(O_KEY)
            if not np.all(np.isfinite(o)):
                o = self._origin_values.atVector(O_KEY)
        self._new_smoother()
        self._pending = gtsam.NonlinearFactorGraph()
        self._await_depth = []
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        for key in keyframe_keys(k):
            vals.insert(key, v.atPose3(key) if key in (X(k), D(k)) else
                        (v.atConstantBias(key) if key == B(k) else v.atVector(key)))
        Dg = gtsam.noiseModel.Diagonal.Sigmas
        r2, r1 = math.radians(2.0), math.radians(1.0)
        g.add(gtsam.PriorFactorPose3(X(k), vals.atPose3(X(k)), Dg(np.r_[r2, r2, r2, 0.05, 0.05, 0.05])))
        g.add(gtsam.PriorFactorPose3(D(k), vals.atPose3(D(k)), Dg(np.r_[r1, r1, r2, 0.05, 0.05, 0.1])))
        g.add(gtsam.PriorFactorVector(V(k), vals.atVector(V(k)), gtsam.noiseModel.Isotropic.Sigma(3, 0.05)))
        g.add(bias_prior(B(k), self.cfg.imu, vals.atConstantBias(B(k))))
        g.add(make_heave_rate_prior(H(k), self.p.heave, float(vals.atVector(H(k))[0])))
        stamps = {key: self._stamp(self.times[k]) for key in keyframe_keys(k)}
        if o is not None:
            vals.insert(O_KEY, o)
            g.add(gtsam.PriorFactorVector(O_KEY, o, gtsam.noiseModel.Isotropic.Sigma(1, 0.05)))
            stamps[O_KEY] = stamps[X(k)]
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, st in stamps.items():
            ts.insert((key, st))
        self.smoother.update(g, vals, ts)
        self._lp = self.smoother.getLinearizationPoint()

    def _diverged(self, k: int) -> bool:
        x = self._isam.calculateEstimatePose3(X(k))
        vel = np.asarray(self._isam.calculateEstimateVector(V(k)))
        return not (np.all(np.isfinite(x.matrix())) and np.all(np.isfinite(vel))
                    and float(np.linalg.norm(vel)) < self.p.diverge_speed_factor * self.vmax)

    # ------------------------------------------------------------------ input
    def push(self, kind: str, record) -> None:
        """Dispatch an :func:`~emfusion.io.dive_mcap.iter_dive` record by kind."""
        if kind == "imu":
            self.push_imu(record.t_ns, record.gyro, record.accel)
        elif kind == "mag":
            self.push_mag(record.t_ns, record.field)
        elif kind == "pressure":
            self.push_pressure(record.t_ns, record.pressure_pa)
        elif kind == "image":
            self.push_image(record)
        elif kind == "camera_info":
            self._camera_info = record
        else:
            raise EstimationError(f"unknown record kind {kind!r}")

    def push_imu(self, t_ns: int, gyro, accel) -> None:
        """One IMU sample (rad/s, m/s^2 specific force, frame B); may create keyframes."""
        t = int(t_ns)
        g = tuple(map(float, gyro))
        a = tuple(map(float, accel))
        if len(g) != 3 or len(a) != 3 or not all(map(math.isfinite, g + a)):
            self.counts["imu_bad"] += 1
            return
        if self._imu_t and t <= self._imu_t[-1]:
            self.counts["imu_out_of_order"] += 1
            return
        if self.frontend is not None:
            self._fe_imu.append((t, g))
        if t < self.t0 - 10**9:  # long before the handshake: only the front end needs it
            return
        self._imu_t.append(t)
        self._imu_g.append(g)
        self._imu_a.append(a)
        if t < self._t_next:
            return
        self._feed_frontend()
        while t >= (t1 := self.schedule.after(self.times[-1])):
            self._keyframe(t1)
        self._t_next = self.schedule.after(self.times[-1])

    def push_mag(self, t_ns: int, field) -> None:
        """One magnetometer sample (T, frame M): saturation check, then the front end."""
        f = np.asarray(field, dtype=float).reshape(3)
        if np.any(np.abs(f) >= self._sat_level):
            self._sat.append(int(t_ns))
            self.counts["mag_saturated"] += 1
        if self.frontend is not None:
            self._fe_mag.append((int(t_ns), f))
            if len(self._fe_mag) >= 200:
                self._feed_frontend()

    def push_pressure(self, t_ns: int, pressure_pa: float) -> None:
        d = float(pressure_to_depth(float(pressure_pa), self.cfg.depth))
        if not math.isfinite(d):
            self.counts["pressure_nonfinite"] += 1
            return
        t = int(t_ns)
        if self._pressure and t <= self._pressure[-1][0]:
            self.counts["pressure_out_of_order"] += 1
            return
        self._pressure.append((t, d))
        keep = []
        for k in self._await_depth:
            r = self._depth_at(self.times[k])
            if r == "later":
                keep.append(k)
            elif r is not None:
                self._add_depth(k, r)
        self._await_depth = keep

    def push_field(self, fm: FieldMeasurements) -> None:
        """Field windows (signed coil fields with covariance) at their centre stamps."""
        for w in range(len(fm)):
            t = int(fm.t_ns[w])
            valid = np.asarray(fm.valid[w])
            if not np.any(valid) and self.p.residual_windows and int(fm.flags[w]) & _HARD == 0 \
                    and int(fm.flags[w]) & FLAG_RESIDUAL:
                # flagged only for a high fit residual: the field changed within the window
                # (fast rise near the beacon); its centre value is still good to ~0.5 %,
                # which the relative model-error floor covers
                c = np.asarray(fm.cov[w])
                valid = (np.all(np.isfinite(fm.b[w]), axis=1) & np.all(np.isfinite(c), axis=(1, 2))
                         & (np.einsum("nii->ni", np.nan_to_num(c)) > 0).all(axis=1))
                self.counts["window_residual_used"] += 1
            if not np.any(valid):
                self.counts["window_invalid"] += 1
                continue
            if self._saturated(t):
                self.counts["window_saturated"] += 1
                continue
            item = (t, np.asarray(fm.b[w]), np.asarray(fm.cov[w]), valid, fm.frame)
            if t > self.times[-1]:
                self._future_fields.append(item)
            else:
                self._attach_field(item)

    def push_image(self, frame, camera_info=None) -> None:
        """Camera frame: after the handshake, a marker sighting becomes an ArUco prior
        (at most one per ``aruco_min_interval_s``; decoding costs tens of ms)."""
        t = int(frame.t_ns)
        if camera_info is not None:
            self._camera_info = camera_info
        if t <= self._last_aruco_t + self._aruco_dt_ns:
            return
        from emfusion.frontend.aruco import body_in_dock, observe_frame

        try:
            obs = observe_frame(frame, self.cfg, self._camera_info)
        except Exception as exc:  # noqa: BLE001 a bad frame must not stop the smoother
            log.warning("camera frame at %d ns skipped: %s", t, exc)
            return
        self._last_aruco_t = t
        if obs is None:
            return
        bid = body_in_dock(obs, self.cfg)
        self.counts["aruco"] += 1
        if t > self.times[-1]:
            self._future_aruco.append(bid)
        else:
            self._attach_aruco(bid)

    # ----------------------------------------------------------------- output
    def poll(self) -> Estimate | None:
        """Latest emitted estimate (the newest keyframe)."""
        return self.log.last

    def estimates(self, label: str = "online"):
        """All emitted estimates as :class:`~emfusion.io.estimates.PoseEstimates`."""
        return self.log.to_pose_estimates(label)

    def num_variables(self) -> int:
        return int(self.smoother.calculateEstimate().size())

    def _feed_frontend(self) -> None:
        """Pass buffered gyro then magnetometer samples to the front end (in chunks: the
        front end's windows do not depend on how samples are chunked)."""
        fe = self.frontend
        if fe is None or not (self._fe_mag or self._fe_imu):
            return
        if self._fe_imu:
            fe.push_imu(np.array([x[0] for x in self._fe_imu], np.int64),
                        np.array([x[1] for x in self._fe_imu]))
            self._fe_imu = []
        if getattr(fe, "hs", True) is None and self._fe_mag and self._fe_mag[-1][0] >= self.t0:
            pre = [m for m in self._fe_mag if m[0] < self.t0]
            self._fe_mag = [m for m in self._fe_mag if m[0] >= self.t0]
            if pre:
                fe.push_mag(np.array([m[0] for m in pre], np.int64), np.array([m[1] for m in pre]))
            self._push_fm(fe.set_handshake(self.hs))
        if self._fe_mag:
            t = np.array([m[0] for m in self._fe_mag], np.int64)
            b = np.array([m[1] for m in self._fe_mag])
            self._fe_mag = []
            self._push_fm(fe.push_mag(t, b))

    def _push_fm(self, fm) -> None:
        if fm is not None and len(fm):
            self.push_field(fm)

    def finish(self) -> None:
        """Flush the front end (its last window) and apply pending factors."""
        self._feed_frontend()
        if self.frontend is not None and getattr(self.frontend, "hs", True) is not None:
            fm = self.frontend.flush()
            if fm is not None and len(fm):
                self.push_field(fm)
        if self._pending.size():
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})

    # -------------------------------------------------------------- internals
    def _saturated(self, t_c: int) -> bool:
        if not self._sat:
            return False
        lo, hi = t_c - self._win_ns // 2, t_c + self._win_ns // 2
        i = bisect.bisect_left(self._sat, lo)
        return i < len(self._sat) and self._sat[i] <= hi

    def _nearest(self, t: int) -> tuple[int, int]:
        i = bisect.bisect_left(self.times, t)
        cands = [j for j in (i - 1, i) if 0 <= j < len(self.times)]
        j = min(cands, key=lambda j: abs(self.times[j] - t))
        return j, t - self.times[j]

    def _alive(self, k: int) -> bool:
        return self._isam.valueExists(X(k)) and (
            (self.times[-1] - self.times[k]) * 1e-9 < self.p.lag_s - self.p.keyframe_dt_s)

    def _attach_field(self, item) -> None:
        t, b, cov, valid, frame = item
        k, off = self._nearest(t)
        if not self._alive(k):
            self.counts["window_too_old"] += 1
            return
        if abs(off) > self.p.attach_tol_s * 1e9:
            self.counts["window_off_grid"] += 1
            if self.counts["window_off_grid"] == 1:
                log.warning("field window at %d ns is %.1f ms from the nearest keyframe; pass "
                            "measurement_grid so windows get their own keyframes", t, off * 1e-6)
        x = self._isam.calculateEstimatePose3(X(k))
        d = self._isam.calculateEstimatePose3(D(k))
        r = d.transformTo(x.translation())
        last = self._last_field_t
        if frame == "M" and last is not None and (t - last) * 1e-9 > self.p.reacquire_gap_s:
            self._reacquire_prior(k, x, d, b, cov, valid, np.asarray(r))
        fs = self.builder.field_factors(k, b, cov, valid, np.asarray(r), frame)
        for f in fs:
            self._pending.add(f)
        if fs:
            self._note_field(t, len(fs))

    def _note_field(self, t: int, n: int) -> None:
        self.counts["field_factors"] += n
        last = self._last_field_t
        if last is None or (t - last) * 1e-9 > self.p.reacquire_gap_s:
            self._reacquire = True  # IMU-only drift: the new window may be far off
        self._last_field_t = t if last is None else max(last, t)

    def _attach_aruco(self, bid) -> None:
        k, off = self._nearest(int(bid.t_ns))
        if not self._alive(k):
            return
        self._pending.add(self.builder.aruco_factor(k, bid.r_D, bid.R_DB, bid.cov, off * 1e-9))

    def _depth_at(self, tk: int):
        """Pressure depth linearly interpolated at tk; "later" if not bracketed yet."""
        ps = self._pressure
        if not ps or ps[-1][0] < tk:
            return "later"
        ts = [p[0] for p in ps]
        i = bisect.bisect_left(ts, tk)
        if ts[i] == tk:
            return ps[i][1]
        if i == 0:
            return None
        (ta, da), (tb, db) = ps[i - 1], ps[i]
        if (tb - ta) * 1e-9 > 3.0 / self.cfg.depth.rate_hz:
            return None  # gap: no depth here
        w = (tk - ta) / (tb - ta)
        return (1.0 - w) * da + w * db

    def _add_depth(self, k: int, depth: float) -> None:
        if not self._alive(k):
            return
        if not self._has_origin:
            z = self._isam.calculateEstimatePose3(X(k)).translation()[2] if k else self.cur["x"].translation()[2]
            self._pending.add(self.builder.origin_prior(depth, float(z)))
            self._origin_values = gtsam.Values()
            self._origin_values.insert(O_KEY, np.array([depth + float(z)]))
            self._has_origin = True
        self._pending.add(self.builder.depth_factor(k, depth))
        self.counts["depth_factors"] += 1

    def _keyframe(self, t1: int) -> None:
        k = len(self.times)
        t0 = self.times[-1]
        pim = make_preintegrated(self.builder.pim_params, self.cur["b"])
        ts = np.array(self._imu_t, dtype=np.int64)
        integrate_imu(pim, ts, np.array(self._imu_g), np.array(self._imu_a), t0, t1)
        g, v = self.builder.next(k, (t1 - t0) * 1e-9, pim, self.cur, (t1 - self.t0) * 1e-9)
        self.times.append(t1)
        # keep the sample in force at t1 and later ones
        j = max(int(np.searchsorted(ts, t1, side="right")) - 1, 0)
        del self._imu_t[:j], self._imu_g[:j], self._imu_a[:j]
        self._update_new(k, g, v)

    def _update_new(self, k: int, g, v) -> None:
        tk = self.times[k]
        still = []
        fut, self._future_fields = self._future_fields, []
        # the new keyframe's values are not in iSAM2 yet: attach using the prediction
        for item in fut:
            if item[0] <= tk:
                self._attach_field_pred(item, k, v)
            else:
                still.append(item)
        self._future_fields = still
        fa, self._future_aruco = self._future_aruco, []
        for bid in fa:
            if bid.t_ns <= tk:
                kk, off = self._nearest(int(bid.t_ns))
                self._pending.add(self.builder.aruco_factor(kk, bid.r_D, bid.R_DB, bid.cov, off * 1e-9))
            else:
                self._future_aruco.append(bid)
        r = self._depth_at(tk)
        stamps = {key: self._stamp(tk) for key in keyframe_keys(k)}
        self._update(g, v, stamps, new_k=k, depth=r)
        self._emit(k)

    def _stamp(self, t_ns: int) -> float:
        """Smoother timestamp [s]: quantised to ``marginalise_every_s`` blocks, so the
        fixed-lag smoother marginalises a block of keyframes at once (cheaper than one
        re-ordering per keyframe); the lag then varies within [lag, lag + block)."""
        q = round(self.p.marginalise_every_s * 1e9)
        return float((int(t_ns) - self.t0) // q * q) * 1e-9

    def _attach_field_pred(self, item, k: int, v) -> None:
        t, b, cov, valid, frame = item
        kk, _off = self._nearest(t)
        if kk != k:
            self._attach_field(item)
            return
        r = v.atPose3(D(k)).transformTo(v.atPose3(X(k)).translation())
        last = self._last_field_t
        if frame == "M" and last is not None and (t - last) * 1e-9 > self.p.reacquire_gap_s:
            r = self._reinit(k, v, b, cov, valid, np.asarray(r))
        fs = self.builder.field_factors(k, b, cov, valid, np.asarray(r), frame)
        for f in fs:
            self._pending.add(f)
        if fs:
            self._note_field(t, len(fs))

    def _reinit(self, k: int, v, b, cov, valid, r_pred: np.ndarray) -> np.ndarray:
        """Move the new keyframe's initial X_k to the window-only position solution."""
        from emfusion.smoother.reacquire import window_position

        x, d = v.atPose3(X(k)), v.atPose3(D(k))
        R_AD = x.rotation().matrix().T @ d.rotation().matrix()
        if self.builder.R_BM is not None:
            R_AD = self.builder.R_BM.matrix().T @ R_AD
        r, rms, rms0 = window_position(b, cov, valid, R_AD, r_pred, self.cfg.beacon)
        # only when the drifted prediction is far outside the window's noise (near the
        # beacon); far away the window alone is too coarse for a 1 cm prior
        if not (np.all(np.isfinite(r)) and rms < self.p.reacquire_max_rms
                and rms0 > self.p.reacquire_min_rms):
            return r_pred
        self.counts["reinit"] += 1
        log.info("re-acquired at keyframe %d: moved %.1f mm (window RMS %.1f sigma)", k,
                 1e3 * float(np.linalg.norm(r - r_pred)), rms)
        v.update(X(k), gtsam.Pose3(x.rotation(), d.transformFrom(r)))
        return r

    def _reacquire_prior(self, k: int, x, d, b, cov, valid, r_pred: np.ndarray) -> None:
        """Keyframe k already in iSAM2: a soft prior D_k -> X_k at the window-only position
        (``reacquire_sigma_m``; attitude left free) steers the next steps into the right
        basin; it re-counts one window at a far coarser std than the window's own."""
        from emfusion.smoother.reacquire import window_position

        R_AD = x.rotation().matrix().T @ d.rotation().matrix()
        if self.builder.R_BM is not None:
            R_AD = self.builder.R_BM.matrix().T @ R_AD
        r, rms, rms0 = window_position(b, cov, valid, R_AD, r_pred, self.cfg.beacon)
        # only when the drifted prediction is far outside the window's noise (near the
        # beacon); far away the window alone is too coarse for a 1 cm prior
        if not (np.all(np.isfinite(r)) and rms < self.p.reacquire_max_rms
                and rms0 > self.p.reacquire_min_rms):
            return
        self.counts["reacquire_prior"] += 1
        T = gtsam.Pose3(d.between(x).rotation(), r)
        sig = np.r_[np.full(3, 1.0), np.full(3, self.p.reacquire_sigma_m)]
        self._pending.add(gtsam.BetweenFactorPose3(D(k), X(k), T, gtsam.noiseModel.Diagonal.Sigmas(sig)))

    def _update(self, g, v, stamps: dict, new_k: int | None = None, depth=None) -> None:
        start = time.perf_counter()
        g.push_back(self._pending)
        self._pending = gtsam.NonlinearFactorGraph()
        if new_k is not None and depth is not None:
            if depth == "later":
                self._await_depth.append(new_k)
            else:
                self._add_depth_into(g, new_k, depth, v)
        if self._has_origin:
            if not self._isam.valueExists(O_KEY) and not v.exists(O_KEY):
                v.insert(O_KEY, self._origin_values.atVector(O_KEY))
            stamps[O_KEY] = max(stamps.values(), default=(self.times[-1] - self.t0) * 1e-9)
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, s in stamps.items():
            ts.insert((key, s))
        if self.record:
            self.graph_all.push_back(g)
            self.values_all.insert(v)
        try:
            self.smoother.update(g, v, ts)
        except RuntimeError as exc:  # IndeterminantLinearSystemException and friends
            self.counts["indeterminant"] += 1
            if new_k is None or new_k == 0:
                raise EstimationError(f"smoother update failed at keyframe {len(self.times) - 1}: {exc}") from exc
            self._reset(new_k, v, f"update failed: {exc}")
        if self._lp is None:
            self._lp = self.smoother.getLinearizationPoint()  # keep alive: no Values copy per callback
        if self._reacquire:
            # fields back after an IMU-only stretch: one GN step of iSAM2 from a state that
            # drifted centimetres next to the beacon (1000x the noise) can overshoot, so
            # iterate (re-linearising) before emitting
            self._reacquire = False
            self.counts["reacquire"] += 1
            for _ in range(self.p.reacquire_iterations):
                self.smoother.update()
        if new_k is not None and new_k > 0 and self._diverged(new_k):
            self._reset(new_k, v, "diverged (non-finite or speed far above the limit)")
        self.latency_s.append(time.perf_counter() - start)

    def _add_depth_into(self, g, k: int, depth: float, v) -> None:
        if not self._has_origin:
            z = float(v.atPose3(X(k)).translation()[2])
            g.add(self.builder.origin_prior(depth, z))
            self._origin_values = gtsam.Values()
            self._origin_values.insert(O_KEY, np.array([depth + z]))
            self._has_origin = True
        g.add(self.builder.depth_factor(k, depth))
        self.counts["depth_factors"] += 1

    def _emit(self, k: int) -> None:
        start = time.perf_counter()
        isam = self._isam
        x = isam.calculateEstimatePose3(X(k))
        d = isam.calculateEstimatePose3(D(k))
        vel = np.asarray(isam.calculateEstimateVector(V(k)))
        h = float(isam.calculateEstimateVector(H(k))[0])
        b = isam.calculateEstimateConstantBias(B(k))
        self.cur = {"x": x, "v": vel, "b": b, "d": d, "h": h}
        joint = joint_xd(isam, X(k), D(k))
        stale = (self._last_field_t is None
                 or (self.times[k] - self._last_field_t) * 1e-9 > self.p.field_timeout_s)
        i = bisect.bisect_right(self._sat, self.times[k])  # samples up to t_k only
        sat = i > 0 and (self.times[k] - self._sat[i - 1]) < 10**9
        est = make_estimate(self.times[k], x, d, vel, h, joint, self.p.valid_max_std_m,
                            field_stale=stale, saturated=sat)
        self.log.append(est)
        if self.latency_s:
            self.latency_s[-1] += time.perf_counter() - start
        if self.record:
            self._snapshot_old()

    def _snapshot_old(self) -> None:
        """Store the latest estimates of keyframes about to leave the lag window (batch init)."""
        if not math.isfinite(self.p.lag_s):
            return  # nothing is marginalised; recorded() reads every keyframe at the end
        horizon = self.times[-1] - round((self.p.lag_s - 2 * self.p.keyframe_dt_s) * 1e9)
        k_hi = bisect.bisect_left(self.times, horizon)
        for k in range(self._stored, min(k_hi, len(self.times))):
            if self._isam.valueExists(X(k)):
                self._store(k)
        self._stored = max(self._stored, k_hi)

    def _store(self, k: int) -> None:
        isam = self._isam
        for key, get in ((X(k), isam.calculateEstimatePose3), (D(k), isam.calculateEstimatePose3),
                         (V(k), isam.calculateEstimateVector), (H(k), isam.calculateEstimateVector),
                         (B(k), isam.calculateEstimateConstantBias)):
            self.values_all.update(key, get(key))

    def recorded(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """(all factors, best values) for batch polishing; needs ``record=True``."""
        if not self.record:
            raise EstimationError("OnlineSmoother was created without record=True")
        for k in range(len(self.times)):
            if self._isam.valueExists(X(k)):
                self._store(k)
        if self._has_origin and self._isam.valueExists(O_KEY):
            self.values_all.update(O_KEY, self._isam.calculateEstimateVector(O_KEY))
        return self.graph_all, self.values_all
