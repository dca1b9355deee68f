"""The error-state EKF on a whole dive, in arrival order: ``run_filter(dive, cfg, hs)``.

Inputs are exactly the smoother's: IMU samples, the front end's windowed field
measurements (:func:`emfusion.frontend.pipeline.smoother_measurements`, in M, stamped at
the window centre), FluidPressure depth, the handshake. :func:`filter_dive` pushes them
into an :class:`~emfusion.filter.online.OnlineFilter` in arrival order (a window when it
has ended, t_c + window/2) up to the last IMU sample, and collects its estimates: the
same causality as ``emfusion run``.
"""

from __future__ import annotations

import heapq
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from emfusion.config import Config
from emfusion.dive import Dive
from emfusion.errors import ArgumentError, EstimationError
from emfusion.filter.ekf import FilterParams
from emfusion.filter.online import OnlineFilter
from emfusion.frontend.handshake import Handshake
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.io.estimates import PoseEstimates

log = logging.getLogger(__name__)

# replay order on equal stamps: field arrival, imu, pressure (as the filter orders its events)
_FIELD, _IMU, _PRESS = 0, 2, 3


@dataclass
class FilterResult:
    estimates: PoseEstimates
    counts: dict = field(default_factory=dict)
    cpu_s: float = 0.0
    nis: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per applied/rejected window
    # a-posteriori variance factor of each consistent window's own fit (>= 1; ~1 when the
    # field model and the front end's covariance are right): the model error, made visible
    variance_factors: np.ndarray = field(default_factory=lambda: np.zeros(0))


def measurement_grid(fm: FieldMeasurements) -> tuple[int, int] | None:
    """(origin_ns, period_ns) of the window centres of ``fm`` (first centre, median
    spacing); None with fewer than two windows."""
    if len(fm) < 2:
        return None
    return int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns)))


def replay_filter(flt: OnlineFilter, dive: Dive, fm: FieldMeasurements, t_end_ns: int,
                  progress: bool = False) -> OnlineFilter:
    """Push ``dive``'s IMU and pressure samples and the windows ``fm`` (each when it has
    ended) into ``flt`` in arrival order up to ``t_end_ns``, then finish; returns ``flt``.
    The magnetometer samples are pushed first (only their saturation check applies: the
    windows are given)."""
    imu, pr = dive.imu, dive.pressure
    flt.push_mag_batch(dive.mag.t_ns, dive.mag.field)
    half = round(flt.cfg.frontend.window_s * 1e9) // 2
    streams = [((int(t) + half, _FIELD, w) for w, t in enumerate(fm.t_ns)),
               ((int(t), _IMU, i) for i, t in enumerate(imu.t_ns))]
    if pr is not None and len(pr.t_ns):
        streams.append((int(t), _PRESS, j) for j, t in enumerate(pr.t_ns))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max((t_end_ns - flt.t0) // 10**9, 1), unit="s", desc="filter")
    last_s = 0
    for t, kind, i in heapq.merge(*streams):
        if t > t_end_ns:
            break
        if kind == _IMU:
            flt.push_imu(t, imu.gyro[i], imu.accel[i])
        elif kind == _PRESS:
            flt.push_pressure(t, pr.pressure_pa[i])
        else:
            flt.push_field(fm.select(np.array([i])))
        if bar is not None and (t - flt.t0) // 10**9 > last_s:
            bar.update(int((t - flt.t0) // 10**9 - last_s))
            last_s = int((t - flt.t0) // 10**9)
    if bar is not None:
        bar.close()
    flt.finish()
    return flt


def filter_dive(dive: Dive, cfg: Config, hs: Handshake,
                measurements: FieldMeasurements | None = None,
                params: FilterParams | None = None, label: str = "filter",
                progress: bool = False) -> FilterResult:
    """Run the filter over ``dive`` from the handshake; estimates, counts and CPU time.

    ``measurements`` default: :func:`~emfusion.frontend.pipeline.smoother_measurements`
    (its CPU time is not counted in ``cpu_s``). Raises ArgumentError (a ValueError) for
    measurements not in frame M, EstimationError for a dive with fewer than two IMU samples.
    """
    if measurements is None:
        from emfusion.frontend.pipeline import smoother_measurements

        measurements = smoother_measurements(dive, cfg, hs)
    fm = measurements
    if fm.frame != "M":
        raise ArgumentError(f"the filter needs field measurements in frame M, got {fm.frame!r}")
    if len(dive.imu.t_ns) < 2:
        raise EstimationError(f"{dive.source}: need IMU samples for the filter")
    cpu = time.process_time()
    flt = OnlineFilter(cfg, hs, params, measurement_grid=measurement_grid(fm))
    replay_filter(flt, dive, fm, int(dive.imu.t_ns[-1]), progress)
    cpu = time.process_time() - cpu
    est = flt.estimates(label)
    ekf = flt.ekf
    counts = dict(flt.counts)
    counts.update(ekf.counts)
    vf = np.median(ekf.variance_factors) if ekf.variance_factors else float("nan")
    counts["variance_factor_median"] = float(vf)
    log.info("filter: %d estimates, %d field updates (%d rejected, %d re-acquisitions), "
             "median window variance factor %.2f, %.2f s CPU", len(est.t_ns),
             counts["field_updates"], counts["field_rejected"], counts["reacquired"], vf, cpu)
    return FilterResult(est, counts, cpu, np.array(flt.nis), np.array(ekf.variance_factors))


def run_filter(dive: Dive, cfg: Config, hs: Handshake,
               measurements: FieldMeasurements | None = None,
               params: FilterParams | None = None, label: str = "filter") -> PoseEstimates:
    """The filter's estimates of ``dive`` (see :func:`filter_dive`)."""
    return filter_dive(dive, cfg, hs, measurements, params, label).estimates
