"""Online self-calibration: coil moment scales and the magnetometer misalignment as global
variables of the online (and hence batch) smoother.

With ``SmootherParams.calibrate`` the graph holds, next to the trajectory, one Vector1
S_i per coil (true moment / configured, prior N(1, ``Coil.moment_sigma``^2); a coil with
sigma 0 keeps its configured moment and gets no variable) and Q = R_BM (Rot3, prior at
the configured ``misalignment_rpy_deg`` with ``Magnetometer.misalignment_sigma_deg`` per
tangent axis; all zero = held fixed, no variable). The graph's window factors
(:mod:`emfusion.factors.window`, centre values and ``[frontend] slope_factors``) then take
the scale keys and Q (or the configured R_BM when Q is fixed). The variables are never marginalised (they get the newest
smoother stamp at each update, like the origin depth O), so the fixed-lag smoother keeps
everything it has learnt about them; a reset of the smoother restarts them at their last
estimate under their last marginal std (else their prior). The window gate
(:mod:`emfusion.smoother.reacquire`) predicts with the current estimates.

What pins what (see :mod:`emfusion.calibration.calibrate`): relative scales and the
misalignment roll/pitch come from the fields along the path; yaw needs attitude changes;
the common scale trades with the range (fields homogeneous of degree -3) and is held only
by the absolute references: the handshake position, later ArUco sightings, and the IMU
displacements that carry them.
"""

from __future__ import annotations

import dataclasses
import logging

import gtsam
import numpy as np

from emfusion.calibration.result import CalibrationResult
from emfusion.config import Config
from emfusion.errors import EstimationError
from emfusion.geometry import matrix_to_rpy, rpy_to_matrix

log = logging.getLogger(__name__)

Q_KEY = gtsam.symbol("q", 0)  # R_BM, the magnetometer misalignment
FIXED_RAD = 1e-6  # prior std of a misalignment axis configured as fixed (sigma 0)


def S(i: int) -> int:
    """Key of coil i's moment scale (Vector1, true moment / configured)."""
    return gtsam.symbol("s", i)


class OnlineCalibration:
    """The calibration variables of one smoother graph, their priors and read-back."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.scale_sigma = np.array([c.moment_sigma for c in cfg.beacon.coils], float)
        self.coils = [i for i, s in enumerate(self.scale_sigma) if s > 0]
        mis = np.radians(np.asarray(cfg.magnetometer.misalignment_sigma_deg, float))
        self.q_sigma = np.where(mis > 0, mis, FIXED_RAD)
        self.has_q = bool(np.any(mis > 0))
        self.R_BM0 = gtsam.Rot3(rpy_to_matrix(*np.radians(cfg.magnetometer.misalignment_rpy_deg)))
        if not self.coils and not self.has_q:
            raise EstimationError("calibrate: every beacon.coils[].moment_sigma and "
                                  "magnetometer.misalignment_sigma_deg is 0; nothing to estimate")

    @property
    def keys(self) -> list[int]:
        """Keys of the global calibration variables."""
        return [S(i) for i in self.coils] + ([Q_KEY] if self.has_q else [])

    def add_priors(self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values, scales=None,
                   scale_sigma=None, R_BM: gtsam.Rot3 | None = None, q_cov=None) -> None:
        """Priors and initial values (default: the config's) of the variables into g, v."""
        for i in self.coils:
            s = 1.0 if scales is None else float(scales[i])
            sd = self.scale_sigma[i] if scale_sigma is None else float(scale_sigma[i])
            noise = gtsam.noiseModel.Isotropic.Sigma(1, sd)
            g.add(gtsam.PriorFactorVector(S(i), np.array([s]), noise))
            v.insert(S(i), np.array([s]))
        if self.has_q:
            R = R_BM or self.R_BM0
            noise = (gtsam.noiseModel.Diagonal.Sigmas(self.q_sigma) if q_cov is None
                     else gtsam.noiseModel.Gaussian.Covariance(q_cov))
            g.add(gtsam.PriorFactorRot3(Q_KEY, R, noise))
            v.insert(Q_KEY, R)

    # ----------------------------------------------------------------- read-back
    def current(self, isam) -> tuple[np.ndarray, gtsam.Rot3]:
        """(scales (n,), R_BM) current estimates; configured values where fixed."""
        s = np.ones(len(self.scale_sigma))
        for i in self.coils:
            s[i] = float(isam.calculateEstimateVector(S(i))[0])
        R = isam.calculateEstimateRot3(Q_KEY) if self.has_q else self.R_BM0
        return s, R

    def refresh(self, sm) -> None:
        """Point the online smoother's window gate at the current estimates (scaled beacon,
        estimated R_BM); keeps the previous ones if they are not finite."""
        try:
            s, R = self.current(sm.state.isam)
        except RuntimeError:
            return
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(R.matrix())) and np.all(s > 0)):
            return
        sm.gate.set_scales(self.cfg, s)  # (scaled_beacon, built when the gate next needs it)
        sm.builder.R_BM = R

    def marginals(self, isam) -> tuple[np.ndarray, np.ndarray]:
        """(scale covariance (n, n) (0 where fixed), Q tangent covariance (3, 3) rad^2)."""
        return _marg(isam, self.coils, len(self.scale_sigma), self.has_q)

    def reset_priors(self, isam):
        """(graph, values) restarting the variables at their last estimates under their
        marginal std (the configured priors when iSAM2 cannot give them)."""
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        try:
            s, R = self.current(isam)
            sc, qc = self.marginals(isam)
            ok = (np.all(np.isfinite(s)) and np.all(np.isfinite(sc)) and np.all(np.isfinite(qc))
                  and np.all(np.isfinite(R.matrix())))
        except RuntimeError:
            ok = False
        if ok:
            sd = np.sqrt(np.clip(np.diag(sc), 1e-12, None))
            qcov = 0.5 * (qc + qc.T) if self.has_q else None
            self.add_priors(g, v, s, sd, R, qcov)
        else:
            log.warning("calibration: no estimate to keep at the reset; restarting from the priors")
            self.add_priors(g, v)
        return g, v

    def update_values(self, values: gtsam.Values, isam) -> None:
        """Overwrite the calibration variables in ``values`` with iSAM2's estimates."""
        s, R = self.current(isam)
        for i in self.coils:
            if values.exists(S(i)):
                values.update(S(i), np.array([s[i]]))
        if self.has_q and values.exists(Q_KEY):
            values.update(Q_KEY, R)

    def estimate(self, isam) -> OnlineCalibrationEstimate:
        s, R = self.current(isam)
        sc, qc = self.marginals(isam)
        return OnlineCalibrationEstimate(s, sc, R.matrix(), qc, self.coils, self.has_q)

    def estimate_from(self, values: gtsam.Values, marg) -> OnlineCalibrationEstimate:
        """The same from batch values and a :class:`gtsam.Marginals`."""
        n = len(self.scale_sigma)
        s = np.array([float(values.atVector(S(i))[0]) if i in self.coils else 1.0
                      for i in range(n)])
        R = values.atRot3(Q_KEY) if self.has_q else self.R_BM0
        sc, qc = _marg(marg, self.coils, n, self.has_q)
        return OnlineCalibrationEstimate(s, sc, R.matrix(), qc, self.coils, self.has_q)


def _marg(marg, coils, n, has_q):
    sc = np.zeros((n, n))
    if coils:
        jm = marg.jointMarginalCovariance(gtsam.KeyVector([S(i) for i in coils]))
        for i in coils:
            for j in coils:
                sc[i, j] = jm.at(S(i), S(j))[0, 0]
    qc = np.asarray(marg.marginalCovariance(Q_KEY)) if has_q else np.zeros((3, 3))
    return sc, qc


def scaled_beacon(cfg: Config, scales: np.ndarray):
    """``cfg.beacon`` with coil i's moment times scales[i]."""
    coils = tuple(dataclasses.replace(c, moment_am2=float(c.moment * scales[i]))
                  for i, c in enumerate(cfg.beacon.coils))
    return dataclasses.replace(cfg.beacon, coils=coils)


@dataclasses.dataclass
class OnlineCalibrationEstimate:
    """Estimated calibration with 1-sigma marginals (scales: true / configured moment)."""

    scales: np.ndarray  # (n,)
    scale_cov: np.ndarray  # (n, n), zero rows for coils held fixed
    R_BM: np.ndarray  # (3, 3)
    misalignment_cov_rad: np.ndarray  # (3, 3) in Q's tangent
    coils: list
    has_q: bool

    def result(self, cfg: Config):
        """As a :class:`~emfusion.calibration.result.CalibrationResult` (configured
        frequencies): its summary, common/relative scales and calibrated TOML."""
        n = len(self.scales)
        return CalibrationResult(self.scales.copy(), self.scale_cov.copy(), self.R_BM.copy(),
                                 np.degrees(matrix_to_rpy(self.R_BM)),
                                 self.misalignment_cov_rad.copy(),
                                 np.asarray(cfg.beacon.frequencies_hz, float), np.full(n, np.nan))

    def summary(self, cfg: Config) -> dict:
        out = self.result(cfg).summary()
        for k in ("frequencies_hz", "frequency_std_hz", "iterations", "error_initial",
                  "error_final", "field_factors"):
            out.pop(k, None)
        out["estimated"] = {"scales": [int(i) for i in self.coils], "misalignment": self.has_q}
        return out


def online_estimate(sm) -> OnlineCalibrationEstimate | None:
    """The calibration estimate of an :class:`~emfusion.smoother.online.OnlineSmoother`
    (None when it does not calibrate)."""
    cal = sm.builder.calib
    if cal is None:
        return None
    try:
        return cal.estimate(sm.state.isam)
    except RuntimeError as exc:
        raise EstimationError(f"calibration: marginals failed: {exc}") from exc


def batch_estimate(res) -> OnlineCalibrationEstimate | None:
    """Calibration estimate of a batch result (:func:`emfusion.smoother.batch.smooth`): its
    solution and the marginals of the calibration variables in its graph (the result's own,
    else computed here)."""
    sm = res.online
    cal = sm.builder.calib if sm is not None else None
    if cal is None or res.fallback is not None or res.values is None:
        return None
    try:
        marg = res.marginals if res.marginals is not None else gtsam.Marginals(res.graph, res.values)
        return cal.estimate_from(res.values, marg)
    except RuntimeError as exc:
        raise EstimationError(f"calibration: batch marginals failed: {exc}") from exc

