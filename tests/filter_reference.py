"""The error-state EKF's whole-dive event loop as it was before the online interface
(emfusion 0.1.0, commit e0dd177): the reference that :func:`emfusion.filter.dive.filter_dive`
(a replay through :class:`emfusion.filter.online.OnlineFilter`) must reproduce."""

from __future__ import annotations

import heapq
import time

import numpy as np

from emfusion.config import Config
from emfusion.dive import Dive
from emfusion.errors import EstimationError
from emfusion.factors.motion import pressure_to_depth
from emfusion.filter.dive import FilterResult
from emfusion.filter.ekf import ErrorStateEKF, FilterParams
from emfusion.frontend.handshake import Handshake
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.io.estimates import PoseEstimates

# event order on equal stamps: field arrival, checkpoint, imu, pressure, output
_ARRIVE, _CKPT, _IMU, _PRESS, _GRAV, _OUT = 0, 1, 2, 3, 4, 5


def output_stamps(cfg: Config, hs: Handshake, fm: FieldMeasurements, t_end_ns: int,
                  keyframe_dt_s: float) -> np.ndarray:
    """The smoother's keyframe stamps: regular grid from the handshake + window centres."""
    from emfusion.smoother.schedule import Schedule

    dt_ns = round(keyframe_dt_s * 1e9)
    t0 = int(hs.t_ns)
    if len(fm) > 1:
        win = int(np.median(np.diff(fm.t_ns)))
        origin = int(fm.t_ns[0])  # as OnlineSmoother with measurement_grid=(origin, win)
        grids = [(origin, dt_ns)] if win % dt_ns == 0 else [(t0, dt_ns), (origin, win)]
    else:
        grids = [(t0, dt_ns)]
    return Schedule(t0, grids).times(t_end_ns)


def _saturated_windows(dive: Dive, cfg: Config, fm: FieldMeasurements) -> np.ndarray:
    level = cfg.magnetometer.range_tesla - cfg.magnetometer.resolution_tesla
    sat_t = dive.mag.t_ns[np.any(np.abs(dive.mag.field) >= level, axis=1)]
    if len(sat_t) == 0 or len(fm) == 0:
        return np.zeros(len(fm), bool)
    half = round(cfg.frontend.window_s * 1e9) // 2
    lo = np.searchsorted(sat_t, fm.t_ns - half, side="left")
    hi = np.searchsorted(sat_t, fm.t_ns + half, side="right")
    return hi > lo


def reference_filter_dive(dive: Dive, cfg: Config, hs: Handshake,
                          measurements: FieldMeasurements | None = None,
                params: FilterParams | None = None, label: str = "filter",
                progress: bool = False) -> FilterResult:
    """Run the filter over ``dive`` from the handshake; estimates, counts and CPU time.

    ``measurements`` default: :func:`~emfusion.frontend.pipeline.smoother_measurements`
    (its CPU time is not counted in ``cpu_s``).
    """
    p = params or FilterParams()
    if measurements is None:
        from emfusion.frontend.pipeline import smoother_measurements

        measurements = smoother_measurements(dive, cfg, hs)
    fm = measurements
    if fm.frame != "M":
        raise EstimationError(f"the filter needs field measurements in frame M, got {fm.frame!r}")
    imu = dive.imu
    if len(imu.t_ns) < 2:
        raise EstimationError(f"{dive.source}: need IMU samples for the filter")
    from emfusion.frontend.pipeline import config_R_BM

    cpu = time.process_time()
    t0 = int(hs.t_ns)
    t_end = int(imu.t_ns[-1])
    ekf = ErrorStateEKF(cfg, hs, p, config_R_BM(cfg))
    counts = {"windows_saturated": 0, "windows_invalid": 0, "windows_before_handshake": 0}
    sat = _saturated_windows(dive, cfg, fm)
    half = round(cfg.frontend.window_s * 1e9) // 2
    use = np.zeros(len(fm), bool)
    for w in range(len(fm)):
        if fm.t_ns[w] < t0:
            counts["windows_before_handshake"] += 1
        elif not fm.valid[w].any():
            counts["windows_invalid"] += 1
        elif sat[w]:
            counts["windows_saturated"] += 1
        else:
            use[w] = True
    wins = np.flatnonzero(use)
    outs = output_stamps(cfg, hs, fm, t_end, p.keyframe_dt_s)
    depth = None
    if dive.pressure is not None and len(dive.pressure.t_ns):
        depth = pressure_to_depth(dive.pressure.pressure_pa, cfg.depth)
    # non-finite IMU samples are skipped (the previous sample stays in force), as are
    # samples stamped at or before an earlier one
    imu_ok = np.isfinite(imu.gyro).all(axis=1) & np.isfinite(imu.accel).all(axis=1)
    imu_ok[1:] &= imu.t_ns[1:] > np.maximum.accumulate(imu.t_ns)[:-1]
    counts["imu_skipped"] = int((~imu_ok).sum())
    i0 = max(int(np.searchsorted(imu.t_ns, t0, side="right")) - 1, 0)
    while i0 > 0 and not imu_ok[i0]:
        i0 -= 1
    streams = [
        ((int(fm.t_ns[w]) + half, _ARRIVE, w) for w in wins),
        ((int(fm.t_ns[w]), _CKPT, w) for w in wins),
        ((int(imu.t_ns[i]), _IMU, i) for i in range(i0 + 1, len(imu.t_ns)) if imu_ok[i]),
        ((int(t), _OUT, k) for k, t in enumerate(outs)),
    ]
    if depth is not None:
        j0 = int(np.searchsorted(dive.pressure.t_ns, t0, side="left"))
        streams.append((int(dive.pressure.t_ns[j]), _PRESS, j)
                        for j in range(j0, len(dive.pressure.t_ns)) if np.isfinite(depth[j]))
    if p.level_s > 0:  # levelling at the end of the handshake hover (uses samples <= then)
        t_lv = t0 + round(p.level_s * 1e9)
        sel = (imu.t_ns >= t0) & (imu.t_ns <= t_lv) & imu_ok
        if sel.sum() >= 2:
            f_level = imu.accel[sel].mean(axis=0)
            streams.append(iter([(t_lv, _GRAV, 0)]))
    state = {"t": t0, "i": i0}  # current time and index of the IMU sample in force
    ckpts: dict[int, tuple] = {}
    hist: list[tuple[int, int, int]] = []  # events since the oldest pending checkpoint
    rows = {"t": [], "r": [], "q": [], "cov": [], "v": [], "z": [], "ok": []}
    nis: list[float] = []

    gap_ns = round(p.imu_gap_s * 1e9)

    def advance(t: int) -> None:
        """Propagate to t: the IMU sample in force is held for at most ``imu_gap_s``;
        beyond that (an IMU outage) the state coasts on grown covariance."""
        if t > state["t"]:
            i = state["i"]
            hold_end = int(imu.t_ns[i]) + gap_ns
            if state["t"] < hold_end:
                ekf.propagate((min(t, hold_end) - state["t"]) * 1e-9, imu.gyro[i], imu.accel[i])
            if t > hold_end:
                ekf.coast((t - max(state["t"], hold_end)) * 1e-9)
            state["t"] = t

    def apply(t: int, kind: int, idx: int, replaying: bool) -> None:
        advance(t)
        if kind == _IMU:
            state["i"] = idx
        elif kind == _PRESS:
            ekf.update_depth(float(depth[idx]))
        elif kind == _GRAV:
            ekf.update_gravity(f_level, p.level_sigma)
        elif kind == _CKPT:
            ckpts[idx] = (t, state["i"], ekf.snapshot())
        elif kind == _OUT:
            ekf.update_speed_limit()
            if not replaying:
                emit(t)

    def emit(t: int) -> None:
        r, q, c = ekf.relative()
        std = float(np.sqrt(max(np.max(np.diag(c)[:3]), 0.0)))
        rows["t"].append(t)
        rows["r"].append(r)
        rows["q"].append(q)
        rows["cov"].append(c)
        rows["v"].append(ekf.x.v.copy())
        rows["z"].append(float(ekf.x.pD[2]))
        rows["ok"].append(bool(np.all(np.isfinite(r)) and std <= p.valid_max_std_m))

    def arrive(t_now: int, w: int) -> None:
        if w not in ckpts:
            return
        t_c, i_c, snap = ckpts.pop(w)
        ekf.restore(snap)
        state["t"], state["i"] = t_c, i_c
        ekf.update_field(fm.b[w], fm.cov[w], fm.valid[w])
        nis.append(ekf.last_nis)
        for ev in hist:  # replay what came after the checkpoint
            if (ev[0], ev[1]) > (t_c, _CKPT) and ev[0] <= t_now:
                apply(*ev, replaying=True)
        advance(t_now)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max((t_end - t0) // 10**9, 1), unit="s", desc="filter")
    last_s = 0
    for t, kind, idx in heapq.merge(*streams):
        if t < t0:
            continue
        if kind == _ARRIVE:
            arrive(t, idx)
        else:
            apply(t, kind, idx, replaying=False)
            hist.append((t, kind, idx))
        if ckpts:
            oldest = min(c[0] for c in ckpts.values())
            if hist and hist[0][0] < oldest:
                hist = [e for e in hist if e[0] >= oldest]
        else:
            hist.clear()
        if bar is not None and (t - t0) // 10**9 > last_s:
            bar.update(int((t - t0) // 10**9 - last_s))
            last_s = int((t - t0) // 10**9)
    if bar is not None:
        bar.close()
    cpu = time.process_time() - cpu
    n = len(rows["t"])
    est = PoseEstimates(np.array(rows["t"], np.int64), np.array(rows["r"]).reshape(n, 3),
                        np.array(rows["q"]).reshape(n, 4), np.array(rows["cov"]).reshape(n, 6, 6),
                        velocity=np.array(rows["v"]).reshape(n, 3), dock_z=np.array(rows["z"]),
                        valid=np.array(rows["ok"], bool), label=label)
    counts.update(ekf.counts)
    vf = np.median(ekf.variance_factors) if ekf.variance_factors else float("nan")
    counts["variance_factor_median"] = float(vf)
    return FilterResult(est, counts, cpu, np.array(nis), np.array(ekf.variance_factors))
