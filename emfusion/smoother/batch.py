"""Batch smoothing of a whole dive, and the arrival-order replay shared with ``emfusion run``.

:func:`replay` pushes a dive's samples (and field windows, each released when its window
has ended, i.e. when the front end could have produced it) into an :class:`OnlineSmoother`
in stamp order. :func:`smooth` runs that replay with ``record=True`` on a graph of
``batch_keyframe_dt_s`` keyframes (the fixed-lag pass gives every keyframe a good
linearisation point), then polishes the full graph with a Gauss-Newton loop on
Python-owned Values (docs/method.md: LM's internal Values would be copied into every
CustomFactor callback) with step halving, takes the joint (X, D) marginal of every keyframe
(:mod:`emfusion.smoother.marginals`, block-tridiagonal; if the graph is not a keyframe
chain, ``gtsam.Marginals`` for every ``batch_cov_every``-th keyframe, reused in between), and
fills the online smoother's output schedule by IMU prediction between keyframes
(:mod:`emfusion.smoother.interpolate`). If Gauss-Newton or the marginals fail, the online
smoother's estimates are returned with the reason (``BatchResult.fallback``).
"""
from __future__ import annotations

import dataclasses
import heapq
import logging
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from emfusion.calibration.sea import SeaFit, fit_sea, with_sea
from emfusion.config import Config
from emfusion.errors import EstimationError
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.smoother.interpolate import output_rows
from emfusion.smoother.keys import D, H, V, X
from emfusion.smoother.marginals import XD_INDEX, chain_marginals
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.output import Estimate, make_estimate, to_pose_estimates
from emfusion.smoother.params import SmootherParams, resolve
from emfusion.smoother.predict import Predictor, anchor_cov
from emfusion.smoother.schedule import Schedule

log = logging.getLogger(__name__)


def _events(dive, fm: FieldMeasurements | None, window_s: float, t_start: int):
    """(stamp, order, kind, payload) streams merged in stamp order (imu first on ties)."""
    streams = []
    imu = dive.imu
    streams.append(((int(t), 1, "imu", i) for i, t in enumerate(imu.t_ns)))
    if dive.pressure is not None:
        streams.append(((int(t), 2, "pressure", i) for i, t in enumerate(dive.pressure.t_ns)))
    if fm is not None:
        half = round(window_s * 1e9) // 2
        streams.append(((int(t) + half, 0, "field", i) for i, t in enumerate(fm.t_ns)))
    if dive.images:
        streams.append(((int(f.t_ns), 3, "image", i) for i, f in enumerate(dive.images)
                        if f.t_ns > t_start))
    return heapq.merge(*streams)


_KINDS = ("field", "mag", "imu", "pressure", "image")  # tie order: (order, kind) of _events


def _merged(dive, fm: FieldMeasurements | None, window_s: float, t_start: int, with_mag: bool):
    """The event order of :func:`_events` (plus magnetometer samples) as (stamps, kind codes
    (indices into _KINDS), indices) arrays by one lexsort, or None if some stream's stamps are not sorted (then
    heapq.merge's order, which keeps each stream's own order, is used as is)."""
    half = round(window_s * 1e9) // 2
    streams = [(np.asarray(dive.imu.t_ns, np.int64), 2, 1)]
    if dive.pressure is not None:
        streams.append((np.asarray(dive.pressure.t_ns, np.int64), 3, 2))
    if fm is not None:
        streams.append((np.asarray(fm.t_ns, np.int64) + half, 0, 0))
    if with_mag:
        streams.append((np.asarray(dive.mag.t_ns, np.int64), 1, 0))
    if dive.images:
        ti = np.array([int(f.t_ns) for f in dive.images], np.int64)
        streams.append((ti, 4, 3))
    if any(np.any(np.diff(t) < 0) for t, _, _ in streams):
        return None
    t = np.concatenate([x[0] for x in streams])
    kind = np.concatenate([np.full(len(x[0]), x[1]) for x in streams])
    order = np.concatenate([np.full(len(x[0]), x[2]) for x in streams])
    idx = np.concatenate([np.arange(len(x[0])) for x in streams])
    if dive.images:  # frames at or before the start are not replayed
        keep = (kind != 4) | (t > t_start)
        t, kind, order, idx = t[keep], kind[keep], order[keep], idx[keep]
    o = np.lexsort((idx, kind, order, t))
    return t[o], kind[o], idx[o]


def _replay_chunks(sm: OnlineSmoother, dive, fm, events, use_images: bool, bar, t_end_ns) -> None:
    """Push the lexsorted ``events`` (stamps, kind codes of _KINDS, indices) in chunks that end
    at the IMU sample making the next estimate due (every other event in a chunk only
    buffers, so the order inside a chunk does not matter): per kind, one array push. Each
    stream's events keep their index order, so a chunk holds a contiguous range of each."""
    t_all, kind, idx = events
    n = len(t_all) if t_end_ns is None else int(np.searchsorted(t_all, t_end_ns, side="right"))
    pos = [np.flatnonzero(kind[:n] == c) for c in range(len(_KINDS))]  # merged positions per kind
    first = [int(idx[p[0]]) if len(p) else 0 for p in pos]  # stream index of each kind's first event
    imu_pos, imu_t = pos[2], t_all[pos[2]]
    imu, mag, pr = dive.imu, dive.mag, dive.pressure
    t_min = sm.t0 - 10**9  # IMU samples earlier than this are not replayed
    done = [0] * len(_KINDS)  # events of each kind pushed so far
    at, last_s = 0, 0
    while at < n:
        j = max(int(imu_t.searchsorted(max(sm.state.t_next + sm.wait_ns, t_min), side="left")), done[2])
        end = int(imu_pos[j]) + 1 if j < len(imu_pos) else n
        lo, hi = [], []
        for c in range(len(_KINDS)):
            m = int(pos[c].searchsorted(end)) if c != 2 else min(j + 1, len(imu_pos))
            lo.append(first[c] + done[c])
            hi.append(first[c] + m)
            done[c] = m
        if hi[0] > lo[0]:
            sm.push_field(fm.select(np.arange(lo[0], hi[0])))
        if hi[1] > lo[1]:
            sm.push_mag_batch(mag.t_ns[lo[1]:hi[1]], mag.field[lo[1]:hi[1]])
        for i in range(lo[3], hi[3]):
            sm.push_pressure(int(pr.t_ns[i]), pr.pressure_pa[i])
        if use_images:
            for i in idx[pos[4][done[4] - (hi[4] - lo[4]):done[4]]]:
                sm.push_image(dive.images[i], dive.camera_info)
        a, b = lo[2], hi[2]
        if b > a:
            a = max(a, int(np.searchsorted(imu.t_ns[a:b], t_min)) + a)
            if b > a:
                sm.push_imu_batch(imu.t_ns[a:b], imu.gyro[a:b], imu.accel[a:b])
        at = end
        if bar is not None and (int(t_all[end - 1]) - sm.t0) // 10**9 > last_s:
            bar.update(int((int(t_all[end - 1]) - sm.t0) // 10**9 - last_s))
            last_s = int((int(t_all[end - 1]) - sm.t0) // 10**9)


def replay(sm: OnlineSmoother, dive, fm: FieldMeasurements | None = None,
           use_images: bool = False, progress: bool = False, t_end_ns: int | None = None) -> OnlineSmoother:
    """Push ``dive`` (and windows ``fm``) into ``sm`` in arrival order; returns ``sm``.

    Without ``fm`` the magnetometer samples go to ``sm``'s front end (and its saturation
    check). ``t_end_ns`` stops the replay after that stamp (for no-future-data tests).
    """
    mag = dive.mag
    win = sm.cfg.frontend.window_s
    events = _merged(dive, fm, win, sm.t0, fm is None)
    if events is None and fm is None:
        streams = _events(dive, None, win, sm.t0)
        streams = heapq.merge(streams, ((int(t), 0, "mag", i) for i, t in enumerate(mag.t_ns)))
    elif events is None:
        streams = _events(dive, fm, win, sm.t0)
    if events is None:
        events = ((t, kind, i) for t, _, kind, i in streams)
    if fm is not None:
        sat = np.flatnonzero(np.any(np.abs(mag.field) >= sm.sat_level, axis=1))
        for i in sat:  # saturation check on the raw samples still applies
            sm.state.sat.append(int(mag.t_ns[i]))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(dive.imu.t_ns[-1] - sm.t0) // 10**9, unit="s", desc="replay")
    if isinstance(events, tuple):  # sorted streams: array pushes
        _replay_chunks(sm, dive, fm, events, use_images, bar, t_end_ns)
        events = ()
    last_s = 0
    imu, pr = dive.imu, dive.pressure
    for t, kind, i in events:
        if t_end_ns is not None and t > t_end_ns:
            break
        if kind == "imu":
            if t >= sm.t0 - 10**9:
                sm.push_imu(t, imu.gyro[i], imu.accel[i])
        elif kind == "pressure":
            sm.push_pressure(t, pr.pressure_pa[i])
        elif kind == "field":
            sm.push_field(fm.select(np.array([i])))
        elif kind == "mag":
            sm.push_mag(t, mag.field[i])
        elif kind == "image" and use_images:
            sm.push_image(dive.images[i], dive.camera_info)
        if bar is not None and (t - sm.t0) // 10**9 > last_s:
            bar.update(int((t - sm.t0) // 10**9 - last_s))
            last_s = int((t - sm.t0) // 10**9)
    if bar is not None:
        bar.close()
    sm.finish()
    return sm


@dataclass
class BatchResult:
    rows: list[Estimate]
    iterations: int
    error_initial: float
    error_final: float
    time_s: dict = field(default_factory=dict)
    online: OnlineSmoother | None = None
    fallback: str | None = None  # why Gauss-Newton failed (rows are then the online estimates)
    graph: gtsam.NonlinearFactorGraph | None = None  # the polished graph and its solution
    values: gtsam.Values | None = None
    sea: SeaFit | None = None  # the sea fit used, if fitted
    # the solution's marginals: ChainMarginals (globals by key), else gtsam.Marginals
    marginals: object | None = None

    def estimates(self, label: str = "batch"):
        return to_pose_estimates(self.rows, label)


def gauss_newton(graph: gtsam.NonlinearFactorGraph, vals: gtsam.Values, max_iter: int = 10,
                 rel_tol: float = 1e-4) -> tuple[gtsam.Values, int, float, float]:
    """GN with step halving on Python-owned Values; returns (values, iterations, e0, e1)."""
    e0 = e = graph.error(vals)
    if not math.isfinite(e0):
        raise EstimationError(f"batch smoothing: the initial error is {e0}")
    it = 0
    for it in range(1, max_iter + 1):
        try:
            delta = graph.linearize(vals).optimize()
        except RuntimeError as exc:
            raise EstimationError(f"batch smoothing: linear system failed: {exc}") from exc
        step = 1.0
        while True:
            new = vals.retract(delta if step == 1.0 else _scaled(delta, step))
            en = graph.error(new)
            if en <= e or step < 1e-3:
                break
            step *= 0.5
        if not math.isfinite(en) or en > e:
            break
        done = (e - en) <= rel_tol * max(e, 1e-12)
        vals, e = new, en
        if done:
            break
    return vals, it, e0, e


def _scaled(delta: gtsam.VectorValues, s: float) -> gtsam.VectorValues:
    return delta.scale(s)


def smooth(dive, cfg: Config, handshake, measurements: FieldMeasurements | None = None,
           params: SmootherParams | None = None, frontend=None, max_iter: int = 10,
           use_images: bool = False, progress: bool = False,
           measurement_grid: tuple[int, int] | None = None, fit_sea: bool | None = None) -> BatchResult:
    """Smooth a whole dive from the handshake on; estimates at the online smoother's output
    schedule (every ``keyframe_dt_s`` and every window centre).

    Field windows come from ``measurements``, else from a streaming ``frontend`` fed
    during the replay, else from the whole-dive front end
    (:func:`~emfusion.frontend.pipeline.smoother_measurements`) run here.
    ``fit_sea`` (None: the config's ``[dock] fit_sea``, hanging docks with the oscillator
    model only): the heave oscillators are fitted (:func:`emfusion.calibration.sea.fit_sea`)
    to the dock depths of a first fixed-lag pass, then the dive is smoothed with them
    (``BatchResult.sea``; the configured model if the fit fails or does not beat it; not
    with a streaming ``frontend``, whose windows cannot be replayed).
    """
    p = resolve(params, cfg)
    tt = {}
    t, c = time.perf_counter(), time.process_time()
    if measurements is None and frontend is None:
        from emfusion.frontend.pipeline import smoother_measurements

        measurements = smoother_measurements(dive, cfg, handshake)
        tt["frontend"], tt["frontend_cpu"] = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
    if measurement_grid is None and measurements is not None and len(measurements) > 1:
        win = int(np.median(np.diff(measurements.t_ns)))
        measurement_grid = (int(measurements.t_ns[0]), win)
    sights: dict = {}  # the camera frames decoded once for both passes
    sm = fixed_lag_pass(dive, cfg, handshake, p, measurements, frontend, measurement_grid,
                        use_images, progress, sights)
    graph, vals = sm.recorded()
    tt["online_pass"], tt["online_pass_cpu"] = time.perf_counter() - t, time.process_time() - c
    fit = cfg.dock.fit_sea if fit_sea is None else fit_sea
    sea, p_cfg = None, p  # the fallback below is the online smoother as configured
    if fit and p.heave.model == "oscillator" and cfg.dock.mount != "fixed" and frontend is None:
        t, c = time.perf_counter(), time.process_time()
        sea, p2 = _fit_sea(sm, p)
        tt["sea_fit"], tt["sea_fit_cpu"] = time.perf_counter() - t, time.process_time() - c
        if sea is not None:
            t, c = time.perf_counter(), time.process_time()
            p = p2
            sm = fixed_lag_pass(dive, cfg, handshake, p, measurements, None, measurement_grid,
                                use_images, progress, sights)
            graph, vals = sm.recorded()
            tt["online_pass2"], tt["online_pass2_cpu"] = time.perf_counter() - t, time.process_time() - c
    t, c = time.perf_counter(), time.process_time()
    try:
        rows, it, e0, e1, vals, covs, marg = _polish(graph, vals, sm.times, p, max_iter, tt)
        if p.batch_keyframe_dt_s != p.keyframe_dt_s:  # the output schedule of the online smoother
            t, c = time.perf_counter(), time.process_time()
            out = Schedule.keyframes(sm.t0, round(p.keyframe_dt_s * 1e9), sm.measurement_grid)
            pred = Predictor(sm.builder.pim_params, sm.builder.coast_params, sm.p.heave,
                             round(p.imu_gap_s * 1e9))
            rows = output_rows(sm.times, vals, covs, dive.imu, pred, out, p.valid_max_std_m)
            tt["interpolate"], tt["interpolate_cpu"] = time.perf_counter() - t, time.process_time() - c
    except EstimationError as exc:
        t, c = time.perf_counter(), time.process_time()
        # never lose the dive to an ill-posed batch system (e.g. hardly any field windows):
        # the online smoother's fixed-lag estimates, with their covariances, are the answer
        log.warning("%s; falling back to the online (fixed-lag) smoother's estimates",
                    str(exc).strip().splitlines()[0])
        on = OnlineSmoother(cfg, handshake, p_cfg, measurement_grid=measurement_grid,
                            frontend=None if measurements is not None else "auto")
        replay(on, dive, measurements, use_images=use_images)
        tt["fallback"], tt["fallback_cpu"] = time.perf_counter() - t, time.process_time() - c
        return BatchResult(on.log.rows, 0, math.nan, math.nan, tt, on, fallback=str(exc))
    log.info("batch: %d keyframes, %d estimates, GN %d iterations, error %.4g -> %.4g",
             len(sm.times), len(rows), it, e0, e1)
    return BatchResult(rows, it, e0, e1, tt, sm, graph=graph, values=vals, sea=sea, marginals=marg)


def fixed_lag_pass(dive, cfg: Config, handshake, p: SmootherParams, measurements, frontend=None,
                   measurement_grid=None, use_images: bool = False, progress: bool = False,
                   sightings: dict | None = None) -> OnlineSmoother:
    """The recording fixed-lag pass of :func:`smooth` (``batch_lag_s`` lag, batch keyframes;
    no covariances): ``.recorded()`` gives its graph and values, ``.times`` the keyframes.
    ``sightings``: the marker sightings of the frames, shared between passes."""
    # the fixed-lag pass only initialises Gauss-Newton: a 2 s lag is 20 % cheaper than 5 s
    # (120 s docking: same iterations and result), an infinite one 3x dearer
    pi = dataclasses.replace(p, lag_s=min(p.lag_s, p.batch_lag_s), keyframe_dt_s=p.batch_keyframe_dt_s,
                             online_keyframe_dt_s=p.batch_keyframe_dt_s,
                             slope_factors=p.batch_slope_factors)
    sm = OnlineSmoother(cfg, handshake, pi, frontend=frontend, measurement_grid=measurement_grid,
                        record=True, keep_history=False, sightings=sightings)
    sm.covariances = False  # only the recorded graph and values are used
    replay(sm, dive, measurements, use_images=use_images, progress=progress)
    return sm


def pass_dock_depths(sm: OnlineSmoother) -> tuple[np.ndarray, np.ndarray]:
    """(t s from the handshake, dock z_WD m) at the keyframes of a :func:`fixed_lag_pass`."""
    _, vals = sm.recorded()
    t = (np.asarray(sm.times, np.int64) - int(sm.times[0])) * 1e-9
    return t, np.array([vals.atPose3(D(k)).translation()[2] for k in range(len(sm.times))])


def fit_dive_sea(dive, cfg, handshake, measurements=None, use_images: bool = True) -> SeaFit:
    """The sea of a recorded dive: one fixed-lag smoothing pass with the configured dock
    model (:func:`fixed_lag_pass`), then :func:`emfusion.calibration.sea.fit_sea` on its dock
    depths. Raises EstimationError if the record is too short."""
    if measurements is None:
        from emfusion.frontend.pipeline import smoother_measurements

        measurements = smoother_measurements(dive, cfg, handshake)
    grid = None
    if len(measurements) > 1:
        grid = (int(measurements.t_ns[0]), int(np.median(np.diff(measurements.t_ns))))
    p = resolve(None, cfg)
    sm = fixed_lag_pass(dive, cfg, handshake, p, measurements, measurement_grid=grid,
                        use_images=use_images)
    return fit_sea(*pass_dock_depths(sm), reference=p.heave.oscillators)


def _fit_sea(sm: OnlineSmoother, p: SmootherParams):
    """(SeaFit, params with the fitted heave) from a pass's dock depths, or (None, p) if the
    fit failed or did not beat the configured model (BIC)."""
    try:
        fit = fit_sea(*pass_dock_depths(sm), reference=p.heave.oscillators)
    except EstimationError as exc:
        log.warning("sea fit failed (%s); keeping the configured heave model", exc)
        return None, p
    log.info("sea fit: (period s, damping, std m) %s%s", fit.components,
             "" if fit.accepted else " not better than the configured model: not used")
    if not fit.accepted:
        return None, p
    return fit, dataclasses.replace(p, heave=with_sea(p.heave, fit))


def _polish(graph, vals, times: list[int], p: SmootherParams, max_iter: int, tt: dict):
    """Gauss-Newton on the recorded graph, then marginals; (rows, iterations, e0, e1,
    values, (22, 22) (X, V, B, D, H) marginal per keyframe, the marginals object)."""
    t, c = time.perf_counter(), time.process_time()
    vals, it, e0, e1 = gauss_newton(graph, vals, max_iter)
    tt["gauss_newton"], tt["gauss_newton_cpu"] = time.perf_counter() - t, time.process_time() - c
    t, c = time.perf_counter(), time.process_time()
    marg = chain_marginals(graph, vals, len(times), p.heave.state_dim)  # every keyframe, O(n)
    sig = None if marg is None else marg.keyframes
    if marg is None:
        try:
            marg = gtsam.Marginals(graph, vals)
        except RuntimeError as exc:
            raise EstimationError(f"batch smoothing: marginals failed: {exc}") from exc
    rows, covs = [], []
    cov = None
    for k, tk in enumerate(times):
        x, d = vals.atPose3(X(k)), vals.atPose3(D(k))
        if sig is not None:
            cov = sig[k]
        elif k % p.batch_cov_every == 0 or cov is None:
            cov = anchor_cov(marg, k)
        covs.append(cov)
        rows.append(make_estimate(tk, x, d, vals.atVector(V(k)), float(vals.atVector(H(k))[0]),
                                  cov[XD_INDEX][:, XD_INDEX], p.valid_max_std_m))
    tt["marginals"], tt["marginals_cpu"] = time.perf_counter() - t, time.process_time() - c
    return rows, it, e0, e1, vals, covs, marg
