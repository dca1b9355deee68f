"""Cramér-Rao bounds of r per range bin on one simulated dive (the range-resolved tables).

:func:`dive_bounds` runs :mod:`emfusion.calibration.errorstate` along the dive's TRUE path
with the config's sensors and the estimators' dock model (``[dock]``), per-axis saturation
at the magnetometer's range (per sample when the truth records the coils' true frequencies and
phases), the depth sensor only if the dive has one, and the camera
sightings the online smoother takes (ArUco on the dive's frames, >= 0.25 s apart, with
their reported covariance). It returns, per range bin (lo <= |r_true| < hi, m), the RMS
over time of sqrt(trace P_r) [m] of the Kalman filter (causal bound) and of the RTS
smoother (smoothing bound), outside the truth phases ``exclude_phases``; with the beacon
hardware known (the config's coil moments, R_BM = I) or, for an estimator that calibrates
it online from a nominal config, within its priors (coil moment scales and misalignment
unknown constants; ``hardware="priors"``). The within-priors bound is linearised at the
config's hardware (moments as configured, R_BM = I). Cost (2026-12, one core): on a
40.6 s bench dive (812 steps of 0.05 s) one run of the bound takes 0.52 s CPU with 24 states
and 0.62 s with the 6 hardware states; ``"both"`` 1.4 s against 0.8 s for the known-hardware
bound alone (the camera sightings, 0.3 s, are shared).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from emfusion.calibration import bound_report
from emfusion.calibration import errorstate as es
from emfusion.config import Config
from emfusion.evaluation import RANGE_BINS_M, truth_index


def camera_sightings(dive, truth, cfg: Config, min_interval_s: float = 0.25,
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """Times [s after the handshake] and mean ROS-order covariance (6, 6) of the frames with a
    marker fix, taken >= ``min_interval_s`` apart (None without any)."""
    from emfusion.frontend.aruco import body_in_dock, observe_frame

    t_hs = int(truth.meta.get("t_handshake_ns", truth.t_ns[0]))
    times, covs, last = [], [], None
    for fr in dive.images:
        if last is not None and fr.t_ns - last < min_interval_s * 1e9:
            continue
        obs = observe_frame(fr, cfg, dive.camera_info)
        if obs is None:
            continue
        last = fr.t_ns
        times.append((int(fr.t_ns) - t_hs) * 1e-9)
        covs.append(body_in_dock(obs, cfg).cov)
    return np.array(times), (np.mean(covs, axis=0) if covs else None)


def dive_bounds(dive, truth, cfg: Config, bins=RANGE_BINS_M,
                exclude_phases: tuple[str, ...] = ("handshake",), dt: float = 0.05,
                hardware: str = "known"):
    """{(lo, hi): (causal, smoothing)} [m] of the dive (see the module docstring).

    ``hardware``: "known" (coil moments and R_BM = I as in ``cfg``), "priors" (unknown
    constants under the online calibration's priors, :func:`errorstate.hardware_priors`), or
    "both": a tuple (known, priors) of such dicts, sharing the camera sightings."""
    if hardware not in ("known", "priors", "both"):
        raise ValueError(f"hardware must be 'known', 'priors' or 'both', got {hardware!r}")
    from emfusion.simulation.truth import PHASES

    ct, cc = camera_sightings(dive, truth, cfg)
    s = es.Sensors.from_config(cfg, np.eye(6) if cc is None else cc, ct)
    s = dataclasses.replace(s, **es.dock_model(cfg.dock))
    t_hs = int(truth.meta.get("t_handshake_ns", truth.t_ns[0]))
    m = truth.meta
    if "coil_phases_rad" in m and "true_frequencies_hz" in m:  # clipping per sample
        s = dataclasses.replace(s, excitation=tuple(zip(m["true_frequencies_hz"],
                                                        m["coil_phases_rad"])),
                                sample_rate_hz=cfg.magnetometer.rate_hz,
                                phase_t0_s=(t_hs - int(truth.t_ns[0])) * 1e-9)
    use = es.ALL if dive.pressure is not None else es.ALL - {"depth"}
    path = es.path_from_truth(truth, dt)
    ph = np.asarray(truth.phase)[truth_index(truth, t_hs + np.round(path.t * 1e9).astype(np.int64))]
    keep = ~np.isin(ph, [PHASES.index(p) for p in exclude_phases])
    out = []
    for hw in (("known", "priors") if hardware == "both" else (hardware,)):
        sh = s if hw == "known" else dataclasses.replace(s, **es.hardware_priors(cfg))
        out.append(bound_report.range_bin_bounds(path, es.run(path, sh, cfg, use=use), sh, bins, keep))
    return tuple(out) if hardware == "both" else out[0]
