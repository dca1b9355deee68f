"""Batch self-calibration of a dive: coil moment scales, magnetometer misalignment, coil
frequencies, estimated jointly with the trajectory in the smoother's own factor graph.

Procedure (:func:`calibrate`):

1. the front end's windowed field measurements (frame M) and the smoother's fixed-lag
   pass with the configured (nominal) hardware give a linearisation point; the builder
   is wrapped so every field window handed to the graph is also recorded;
2. the recorded graph is copied without its nominal field factors, which are replaced by
   :func:`emfusion.calibration.factors.make_calibration_factor` factors on the same
   keyframes with global variables S_i (Vector1 moment scale of coil i, prior N(1,
   ``scale_sigma``^2)) and Q = R_BM (Rot3, prior at the configured misalignment with
   ``misalignment_sigma_deg`` per axis);
3. Gauss-Newton (:func:`emfusion.smoother.batch.gauss_newton`) over everything, marginals
   of S, Q and of every keyframe;
4. each coil's frequency from a straight-line fit of the lock-in carrier tracker's phase
   (step 1's front end runs again at these frequencies when they are significantly off).

Unobservable combinations stay at their priors: the common moment scale k trades with a
range scale k^(1/3) and is pinned only by absolute distances (the handshake position
prior, later ArUco sightings) and only as long as something carries them: zero-velocity
priors at dwells (:class:`RestParams`) and, for a rigidly mounted beacon, ``fixed_dock``
(bound: :func:`emfusion.calibration.crlb.common_scale_bound`); misalignment yaw trades with
dock yaw unless the attitude changes (see :mod:`emfusion.calibration.observability`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from emfusion.calibration.result import CalibrationResult
from emfusion.config import Config
from emfusion.errors import EstimationError
from emfusion.factors.heave import FIXED_DOCK
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.geometry import matrix_to_rpy, rpy_to_matrix
from emfusion.smoother.calibration import Q_KEY, S
from emfusion.smoother.graph import GraphBuilder
from emfusion.smoother.keys import D, H, V, X
from emfusion.smoother.marginals import joint_xd
from emfusion.smoother.output import make_estimate
from emfusion.smoother.params import SmootherParams, resolve

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalibrationPriors:
    """Prior std of the calibration variables (fraction, degrees per axis); False = fixed."""

    scale_sigma: float = 0.10
    misalignment_sigma_deg: float = 5.0
    estimate_scales: bool = True
    estimate_misalignment: bool = True


@dataclass(frozen=True)
class RestParams:
    """Zero-velocity (dwell) detection and prior.

    A keyframe is at rest when the first (nominal) pass's velocity stays below
    ``speed_m_s`` for at least ``min_s`` around it; ``trim_s`` is dropped at both ends of
    each interval (the start/end of a move is slow but not zero). Rest keyframes get
    V_k = 0 with std ``sigma_m_s`` (m/s, world frame): the IMU drift between dwells then
    only acts over the moves, so the handshake's absolute position is carried through the
    first dwell and the IMU displacement of each hop fixes the range scale. With the
    common scale free the fields leave the radial position free (k -> c^3 k, r -> c r),
    so whatever the ZUPT lets the IMU drift during a dwell becomes a scale error: noise-
    free static dive (seed 5, fixed dock), common-scale error -3.8 / -1.7 / -1.0 sigma with
    2 / 0.5 / 0.1 mm/s. 0.5 mm/s: a vehicle held in a calibration rig / station-keeping."""

    speed_m_s: float = 0.01
    min_s: float = 2.0
    trim_s: float = 0.5
    sigma_m_s: float = 0.0005


# A rigidly mounted beacon (tank / bench calibration): the dock does not move in W
def rest_keyframes(t_ns: np.ndarray, v: np.ndarray, rp: RestParams) -> np.ndarray:
    """(K,) bool: keyframes (stamps t_ns [ns], velocities v (K, 3) [m/s]) inside a dwell."""
    t = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    slow = np.linalg.norm(v, axis=1) < rp.speed_m_s
    out = np.zeros(len(t), bool)
    k = 0
    while k < len(t):
        if not slow[k]:
            k += 1
            continue
        j = k
        while j + 1 < len(t) and slow[j + 1]:
            j += 1
        if t[j] - t[k] >= rp.min_s:
            out[k:j + 1] = (t[k:j + 1] >= t[k] + rp.trim_s) & (t[k:j + 1] <= t[j] - rp.trim_s)
        k = j + 1
    return out


class _RecordingBuilder(GraphBuilder):
    """The smoother's builder, also recording every field window it turns into factors."""

    def __init__(self, cfg: Config, params: SmootherParams) -> None:
        super().__init__(cfg, params)
        self.windows: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]] = []

    def field_factors(self, k, b, cov, valid, r_hint, frame="M"):
        out, n = super().field_factors(k, b, cov, valid, r_hint, frame)
        if out:
            self.windows.append((k, np.array(b), np.array(cov), np.array(valid), np.array(r_hint), frame))
        return out, n


def _is_field_factor(f, keys: list[int]) -> bool:
    """The nominal field factors (a window's, :mod:`emfusion.factors.window`) are the only
    CustomFactors keyed exactly (X_k, D_k)."""
    if len(keys) != 2:
        return False
    a, b = gtsam.Symbol(keys[0]), gtsam.Symbol(keys[1])
    return (chr(a.chr()) == "x" and chr(b.chr()) == "d" and a.index() == b.index()
            and isinstance(f, gtsam.CustomFactor))


def carrier_frequencies(lo_t_ns: np.ndarray, nominal_hz: np.ndarray, phase: np.ndarray,
                        locked: np.ndarray, decorrelation_s: float = 10.0,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """True coil frequencies [Hz] from the tracked carrier phase psi(t) (N, n) [rad]:
    f = f_ref + slope / 2 pi of a straight-line fit over locked samples; the std assumes
    residuals independent every ``decorrelation_s`` (the tracker's memory)."""
    t = (lo_t_ns - lo_t_ns[0]).astype(float) * 1e-9
    n = phase.shape[1]
    f, s = np.array(nominal_hz, float).copy(), np.full(n, np.nan)
    for i in range(n):
        m = locked[:, i]
        if m.sum() < 10 or np.ptp(t[m]) < 2 * decorrelation_s:
            continue
        tt, pp = t[m], np.unwrap(phase[m, i])
        A = np.column_stack([tt - tt.mean(), np.ones_like(tt)])
        coef, *_ = np.linalg.lstsq(A, pp, rcond=None)
        res = pp - A @ coef
        n_eff = max(np.ptp(tt) / decorrelation_s, 2.0)
        se = np.std(res) / math.sqrt(np.sum((tt - tt.mean()) ** 2) * n_eff / len(tt))
        f[i] += coef[0] / (2 * math.pi)
        s[i] = se / (2 * math.pi)
    return f, s


def tracked_measurements(dive, cfg: Config, hs, pre_s: float = 6.0):
    """:func:`emfusion.frontend.pipeline.smoother_measurements`, also returning the lock-in
    carrier tracker's (t_ns, carrier_phase, locked) over the dive (the raw phase)."""
    from emfusion.frontend.pipeline import FieldFrontend, _concat

    fe = FieldFrontend(cfg, pre_s=pre_s)
    fe.captured = []
    t_start = FieldFrontend.start_ns(cfg, hs, int(pre_s * 1e9))
    mi, ii = dive.mag.t_ns >= t_start, dive.imu.t_ns >= t_start
    fe.push_imu(dive.imu.t_ns[ii], dive.imu.gyro[ii])
    parts = [fe.set_handshake(hs), fe.push_mag(dive.mag.t_ns[mi], dive.mag.field[mi]), fe.flush()]
    parts = [p for p in parts if len(p)] or parts[:1]
    cap = fe.captured
    lo = tuple(np.concatenate([c[j] for c in cap]) for j in range(3)) if cap else None
    return _concat(parts), lo


FREQUENCY_TOL_HZ = 1e-3  # below this a frequency error turns the carrier < 0.2 deg per 0.5 s window


def tracked_frequencies(lo, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies, std) [Hz] from the tracker's (t_ns, phase, locked) ``lo`` (or None)."""
    n = len(cfg.beacon.coils)
    if lo is None:
        return np.asarray(cfg.beacon.frequencies_hz, float), np.full(n, np.nan)
    return carrier_frequencies(lo[0], cfg.beacon.frequencies_hz, lo[1], lo[2],
                               cfg.frontend.tracker_time_s / 3.0)


def with_frequencies(cfg: Config, freq: np.ndarray) -> Config:
    """``cfg`` with the coils' frequencies [Hz] replaced by ``freq`` (finite entries)."""
    coils = tuple(dataclasses.replace(c, frequency_hz=float(f)) if np.isfinite(f) else c
                  for c, f in zip(cfg.beacon.coils, freq, strict=True))
    return cfg.replace(beacon=dataclasses.replace(cfg.beacon, coils=coils))


def first_pass_params(params: SmootherParams | None, cfg: Config,
                      fixed_dock: bool = False) -> SmootherParams:
    """The nominal first pass's smoother parameters: no calibration variables, and the
    rigid-dock model :data:`FIXED_DOCK` when ``fixed_dock`` or the config's ``[dock] mount``
    is "fixed" (a ``params.heave`` given explicitly is kept otherwise); no window-slope
    factors (they use the nominal R_BM and moments, and the calibration graph keeps only
    its own field factors)."""
    p = dataclasses.replace(resolve(params, cfg), calibrate=False, slope_factors=False,
                            batch_slope_factors=False)
    if fixed_dock or cfg.dock.mount == "fixed":
        p = dataclasses.replace(p, heave=FIXED_DOCK)
    return p


def calibrate(dive, cfg: Config, handshake, measurements: FieldMeasurements | None = None,
              params: SmootherParams | None = None, priors: CalibrationPriors | None = None,
              max_iter: int = 15, use_images: bool = False, progress: bool = False,
              rows: bool = True, rest: RestParams | None = RestParams(),
              fixed_dock: bool = False, rel_tol: float = 1e-4,
              refine_frequencies: bool = True) -> CalibrationResult:
    """Jointly estimate trajectory and hardware parameters over a whole dive (see module).

    ``fixed_dock``: the beacon is rigidly mounted (tank calibration; implied by the config's
    ``[dock] mount = "fixed"``), so the dock model is replaced by :data:`FIXED_DOCK`; then the IMU's displacements are displacements in D
    and the handshake's absolute position holds through the dive (the dock's modelled
    sway, 1 cm x/y and 5 cm heave, otherwise absorbs the range scale after the handshake).
    ``rest``: zero-velocity priors at detected dwells (:class:`RestParams`; None = off).
    ``refine_frequencies``: when the tracked frequencies differ significantly (4 sigma and
    :data:`FREQUENCY_TOL_HZ`) from the configured ones, run the front end again at them
    (only when ``measurements`` is None; they are reported either way).
    """
    from emfusion.smoother.batch import gauss_newton, replay
    from emfusion.smoother.online import OnlineSmoother

    p = first_pass_params(params, cfg, fixed_dock)
    pr = priors or CalibrationPriors()
    n = len(cfg.beacon.coils)
    freq, fstd = np.asarray(cfg.beacon.frequencies_hz, float), np.full(n, np.nan)
    if measurements is None:
        measurements, lo = tracked_measurements(dive, cfg, handshake)
        freq, fstd = tracked_frequencies(lo, cfg)
        off = np.abs(freq - cfg.beacon.frequencies_hz)
        if refine_frequencies and np.any(off > np.maximum(4 * np.nan_to_num(fstd, nan=np.inf),
                                                          FREQUENCY_TOL_HZ)):
            # the carrier tracker follows the offset, but until it has converged the sign
            # logic can flip a coil (0.6 % at the dive start: every sign flipped by 6 s):
            # demodulate again at the tracked frequencies
            log.info("calibration: frequencies %s Hz off the configured ones; second front-end pass",
                     np.round(freq - cfg.beacon.frequencies_hz, 5))
            cfg_f = with_frequencies(cfg, freq)
            measurements, lo = tracked_measurements(dive, cfg_f, handshake)
            freq, fstd = tracked_frequencies(lo, cfg_f)
    grid = None
    if len(measurements) > 1:
        grid = (int(measurements.t_ns[0]), int(np.median(np.diff(measurements.t_ns))))
    sm = OnlineSmoother(cfg, handshake, p, measurement_grid=grid, record=True, keep_history=False)
    sm.builder = rec = _RecordingBuilder(cfg, p)
    replay(sm, dive, measurements, use_images=use_images, progress=progress)
    graph0, vals = sm.recorded()
    if not rec.windows:
        raise EstimationError(f"{dive.source}: no field measurement reached the graph; nothing to calibrate")
    graph = gtsam.NonlinearFactorGraph()
    dropped = 0
    for i in range(graph0.size()):
        f = graph0.at(i)
        if f is None:
            continue
        if _is_field_factor(f, list(f.keys())):
            dropped += 1
            continue
        graph.add(f)
    R_BM0 = rpy_to_matrix(*np.radians(cfg.magnetometer.misalignment_rpy_deg))
    vals.insert(Q_KEY, gtsam.Rot3(R_BM0))
    qs = math.radians(pr.misalignment_sigma_deg) if pr.estimate_misalignment else 1e-9
    graph.add(gtsam.PriorFactorRot3(Q_KEY, gtsam.Rot3(R_BM0), gtsam.noiseModel.Isotropic.Sigma(3, qs)))
    ss = pr.scale_sigma if pr.estimate_scales else 1e-9
    for i in range(n):
        vals.insert(S(i), np.ones(1))
        graph.add(gtsam.PriorFactorVector(S(i), np.ones(1), gtsam.noiseModel.Isotropic.Sigma(1, ss)))
    from emfusion.calibration.factors import make_calibration_factor
    from emfusion.factors.dipole import choose_model

    beacon = cfg.beacon
    added = 0
    for k, b, cov, valid, r_hint, frame in rec.windows:
        if frame != "M":
            raise EstimationError("calibration needs field measurements in the magnetometer frame M")
        for i in range(n):
            if not valid[i] or not np.all(np.isfinite(b[i])):
                continue
            model = ("dipole" if beacon.model == "dipole"
                     else choose_model(r_hint, beacon, cov[i], p.loop_ratio))
            graph.add(make_calibration_factor(X(k), D(k), S(i), Q_KEY, i, b[i], cov[i], beacon,
                                              model=model, robust=p.robust, k=p.robust_k))
            added += 1
    t_kf = np.asarray(sm.times, np.int64)
    is_rest = np.zeros(len(t_kf), bool)
    if rest is not None:
        v0 = np.array([vals.atVector(V(k)) for k in range(len(t_kf))])
        is_rest = rest_keyframes(t_kf, v0, rest)
        zn = gtsam.noiseModel.Isotropic.Sigma(3, rest.sigma_m_s)
        for k in np.flatnonzero(is_rest):
            graph.add(gtsam.PriorFactorVector(V(int(k)), np.zeros(3), zn))
        log.info("calibration: zero-velocity prior on %d of %d keyframes", is_rest.sum(), len(t_kf))
    if dropped != len(rec.windows):
        log.warning("calibration: replaced %d nominal window factors (of %d windows) by %d "
                    "calibration factors", dropped, len(rec.windows), added)
    vals, it, e0, e1 = gauss_newton(graph, vals, max_iter, rel_tol)
    try:
        marg = gtsam.Marginals(graph, vals)
        keys = gtsam.KeyVector([S(i) for i in range(n)])
        jm = marg.jointMarginalCovariance(keys)
        scale_cov = np.array([[jm.at(S(i), S(j))[0, 0] for j in range(n)] for i in range(n)])
        q_cov = marg.marginalCovariance(Q_KEY)
    except RuntimeError as exc:
        raise EstimationError(f"calibration: marginals failed: {exc}") from exc
    out_rows = []
    if rows:
        for k, tk in enumerate(sm.times):
            x, d = vals.atPose3(X(k)), vals.atPose3(D(k))
            out_rows.append(make_estimate(tk, x, d, vals.atVector(V(k)), float(vals.atVector(H(k))[0]),
                                          joint_xd(marg, X(k), D(k)), p.valid_max_std_m))
    R = vals.atRot3(Q_KEY).matrix()
    log.info("calibration: GN %d iterations, error %.4g -> %.4g", it, e0, e1)
    return CalibrationResult(np.array([vals.atVector(S(i))[0] for i in range(n)]), scale_cov, R,
                             np.degrees(matrix_to_rpy(R)), q_cov, freq, fstd, out_rows, it, e0, e1,
                             added, rest=is_rest, t_ns=t_kf)
