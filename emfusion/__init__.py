"""emfusion: terminal-phase AUV docking navigation from an electromagnetic beacon.

Frames and units follow docs/data-contract.md: SI units (tesla, metre, second, radian);
rotations are named ``R_AB`` = frame B expressed in frame A; stamps are int64 nanoseconds.

Library use (a navigation stack embeds an online estimator)::

    import emfusion

    cfg = emfusion.load_config()                  # or load_config("vehicle.toml")
    hs = emfusion.manual_handshake([0.0, 0.0, -1.2], t_ns)  # or find_handshake(dive, cfg)
    est = emfusion.OnlineSmoother(cfg, hs, frontend="auto")  # or emfusion.OnlineFilter(...)
    est.push_imu(t_ns, gyro_rad_s, accel_m_s2)    # frame B, as the samples arrive
    est.push_mag(t_ns, field_tesla)               # frame M
    est.push_pressure(t_ns, pressure_pa)
    e = est.poll()                                # newest Estimate or None
    # e.r_D (m, dock frame), e.q_DB (xyzw), e.cov (6x6 ROS order), e.valid, e.health

Both online estimators implement :class:`OnlineEstimator` (same method names; ``_batch``
variants take arrays). A recorded dive: :func:`read_dive` (MCAP), then :func:`smooth`
(batch smoother) or :func:`filter_dive` (EKF). Runnable walk-throughs: examples/.

The names below are imported on first use, so ``import emfusion`` (and ``emfusion --help``)
stays fast. Bad arguments raise :class:`ArgumentError` (a ValueError); bad files and known
run-time failures raise the other :class:`EmfusionError` subclasses (:class:`ConfigError`,
:class:`DiveError`, :class:`EstimationError`).
"""

import importlib
import logging

from emfusion._version import __version__

logging.getLogger(__name__).addHandler(logging.NullHandler())

# public name -> module that defines it
_EXPORTS = {
    "Config": "emfusion.config",
    "load_config": "emfusion.config",
    "Handshake": "emfusion.frontend.handshake",
    "manual_handshake": "emfusion.frontend.handshake",
    "find_handshake": "emfusion.frontend.handshake",
    "FieldFrontend": "emfusion.frontend.pipeline",
    "FieldMeasurements": "emfusion.frontend.measurements",
    "OnlineEstimator": "emfusion.estimator",
    "OnlineSmoother": "emfusion.smoother.online",
    "SmootherParams": "emfusion.smoother.params",
    "smooth": "emfusion.smoother.batch",
    "BatchResult": "emfusion.smoother.batch",
    "ErrorStateEKF": "emfusion.filter.ekf",
    "FilterParams": "emfusion.filter.ekf",
    "OnlineFilter": "emfusion.filter.online",
    "filter_dive": "emfusion.filter.dive",
    "Estimate": "emfusion.smoother.output",
    "PoseEstimates": "emfusion.io.estimates",
    "Dive": "emfusion.dive",
    "read_dive": "emfusion.io.dive_mcap",
    "iter_dive": "emfusion.io.dive_mcap",
    "simulate": "emfusion.simulation.simulate",
    "SimOptions": "emfusion.simulation.simulate",
    "RecordKind": "emfusion.types",
    "Frame": "emfusion.types",
    "FieldModel": "emfusion.types",
    "DockMount": "emfusion.types",
    "Health": "emfusion.types",
    "ArgumentError": "emfusion.errors",
    "EmfusionError": "emfusion.errors",
    "ConfigError": "emfusion.errors",
    "DiveError": "emfusion.errors",
    "EstimationError": "emfusion.errors",
}

__all__ = [
    "ArgumentError",
    "BatchResult",
    "Config",
    "ConfigError",
    "Dive",
    "DiveError",
    "DockMount",
    "EmfusionError",
    "ErrorStateEKF",
    "Estimate",
    "EstimationError",
    "FieldFrontend",
    "FieldMeasurements",
    "FieldModel",
    "FilterParams",
    "Frame",
    "Handshake",
    "Health",
    "OnlineEstimator",
    "OnlineFilter",
    "OnlineSmoother",
    "PoseEstimates",
    "RecordKind",
    "SimOptions",
    "SmootherParams",
    "__version__",
    "filter_dive",
    "find_handshake",
    "iter_dive",
    "load_config",
    "manual_handshake",
    "read_dive",
    "simulate",
    "smooth",
]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'emfusion' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
