"""Front-end pipelines: magnetometer + gyro samples and a handshake -> FieldMeasurements.

Two products, one per estimator family:

* :class:`FieldFrontend` / :func:`smoother_measurements` (the main estimator's input).
  Causal and streaming: gyro integration from the handshake attitude gives R_HM; the
  paper's lock-in (with carrier/frequency tracking) runs on the rotated samples only to
  track each coil's carrier phase psi_i(t); the windowed least-squares demodulator
  (0.5 s non-overlapping windows, nearly independent, stamped at the window centre, so
  no low-pass lag) runs twice on the same window grid with references theta_i = w_i t +
  psi_i(t): once on the H-frame samples, for the carrier sign tracker (which fixes each
  coil's sign at the handshake against the model and undoes cycle slips with the
  cross-coil check, both only meaningful in the dock-aligned frame), and once on the raw
  M-frame samples, whose projection onto the tracked carrier phase is the measurement:
  b_M,i = Re(Z_M,i e^{-i phi_c,i}), with var = u^T C u, u = (cos phi_c, sin phi_c).
  Before the handshake, samples are buffered (``pre_s``) and processed when it arrives,
  so the filters have settled by then; nothing after the newest sample is ever used.

* :func:`baseline_measurements` (the paper's chain for the LM baseline): full-rate lock-in
  on H-frame samples (no frequency tracking unless asked: the paper tuned by hand) and the
  paper's per-component phase-sign logic; signed |Z| with the quadrature variance.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from emfusion.config import Config
from emfusion.dive import Dive
from emfusion.errors import EstimationError
from emfusion.frontend.attitude import (
    _prefix_products,
    handshake_rotations,
    so3_exp_batch,
    usable_imu,
)
from emfusion.frontend.demodulator import WindowedDemodulator
from emfusion.frontend.handshake import Handshake
from emfusion.frontend.impulses import ImpulseFilter
from emfusion.frontend.lockin import LockIn, as_chunk, lockin_batch
from emfusion.frontend.measurements import CLIPPED_VAR, FieldMeasurements
from emfusion.frontend.signs import (
    CarrierSignConfig,
    CarrierSignTracker,
    PaperSignTracker,
    track_batch,
)
from emfusion.frontend.window_carrier import WindowCarrierTracker
from emfusion.frontend.windows import FLAG_SATURATED, WindowedDemod
from emfusion.geometry import rpy_to_matrix

log = logging.getLogger(__name__)

# The carrier sign tracker runs at the window rate (2 Hz for 0.5 s windows); the lock-in
# tracker already removes frequency offsets, so a slow loop suffices and stays stable.
WINDOW_TRACKER = CarrierSignConfig(loop_bandwidth_hz=0.05, var_tau_s=10.0)
_HIST = 400  # gyro samples kept for interpolating R_HB at magnetometer stamps (2 s at 200 Hz)


def _increments(t_ns: np.ndarray, gyro: np.ndarray) -> np.ndarray:
    """Rotation vectors (N - 1, 3) [rad, B] between consecutive gyro samples: the
    trapezoidal rate times the stamp spacing (see :mod:`emfusion.frontend.attitude`)."""
    dt = np.diff(t_ns).astype(float) * 1e-9
    return 0.5 * (gyro[:-1] + gyro[1:]) * dt[:, None]


def _complex_var(C: np.ndarray, re: np.ndarray, im: np.ndarray) -> np.ndarray:
    """E|noise|^2 (n, 3) [T^2] of each coil's complex amplitude per axis, from one window's
    (Re, Im) covariance C (3, 2n, 2n)."""
    return (C[:, re, re] + C[:, im, im]).T


def config_R_BM(cfg: Config) -> np.ndarray:
    """The configured magnetometer misalignment R_BM."""
    return rpy_to_matrix(*np.radians(cfg.magnetometer.misalignment_rpy_deg))


def _empty(n: int, frame: str) -> FieldMeasurements:
    return FieldMeasurements(np.zeros(0, np.int64), np.zeros((0, n, 3)), np.zeros((0, n, 3, 3)),
                             np.zeros((0, n), bool), np.zeros(0, np.uint16), frame, "windowed")


class FieldFrontend:
    """Streaming front end for the smoother: push gyro and magnetometer samples, get windows.

    Parameters
    ----------
    cfg : configuration.
    handshake : the handshake (may be given later with :meth:`set_handshake`).
    pre_s : seconds of samples kept before the handshake and processed when it arrives.
    regularise_stamps : magnetometer stamps are arrival times with latency jitter (see
        :class:`WindowedDemodulator`); default: stamps are exact sample times.
    """

    def __init__(self, cfg: Config, handshake: Handshake | None = None, pre_s: float = 6.0,
                 regularise_stamps: bool = False):
        self.cfg = cfg
        self.regularise_stamps = regularise_stamps
        self.n = len(cfg.beacon.coils)
        self.R_BM = config_R_BM(cfg)
        self.pre_ns = int(pre_s * 1e9)
        self.window_ns = round(cfg.frontend.window_s * 1e9)  # windows: multiples of it (start_ns)
        self._psi0 = None  # first tracked carrier phase per coil (continuous_phase)
        self.captured: list | None = None  # a list: collects the lock-in's (t_ns, phase, locked)
        self._imu_t: list[np.ndarray] = []
        self._imu_g: list[np.ndarray] = []
        self._mag_t: list[np.ndarray] = []
        self._mag_b: list[np.ndarray] = []
        self.hs: Handshake | None = None
        self._R_last: np.ndarray | None = None  # R_HB at the last IMU stamp
        self._t_last: int | None = None
        self._g_last: np.ndarray | None = None
        self._hist_t = np.zeros(0, np.int64)  # recent IMU stamps and R_HB for interpolation
        self._hist_R = np.zeros((0, 3, 3))
        self._hist_phi = np.zeros((0, 3))  # rotation vector [rad] from stamp k to k + 1 (B)
        self.lockin: LockIn | None = None
        self.demod: WindowedDemodulator | None = None  # fits in H and M (push_pair)
        self.impulses: ImpulseFilter | None = None  # spikes removed before the lock-in
        self.tracker: WindowCarrierTracker | None = None
        if handshake is not None:
            self.set_handshake(handshake)

    # ------------------------------------------------------------------ input
    def push_imu(self, t_ns: np.ndarray, gyro: np.ndarray) -> None:
        """Gyro samples (n,) int64 [ns], (n, 3) [rad/s] in B, in stamp order (repeated,
        out-of-order and non-finite samples are skipped; mismatched shapes: DiveError)."""
        t, g = as_chunk(t_ns, gyro, self.cfg.topics.imu)
        if self.hs is None:
            if len(t) == 0:
                return
            self._imu_t.append(t)
            self._imu_g.append(g)
            self._trim()
            return
        self._integrate(t, g)

    def push_mag(self, t_ns: np.ndarray, field: np.ndarray) -> FieldMeasurements:
        """Magnetometer samples (n,) [ns], (n, 3) [T] in M; returns the windows they complete."""
        t, b = as_chunk(t_ns, field, self.cfg.topics.mag)
        if self.hs is None:
            if len(t) == 0:
                return _empty(self.n, "M")
            self._mag_t.append(t)
            self._mag_b.append(b)
            self._trim()
            return _empty(self.n, "M")
        return self._process(t, b)

    def set_handshake(self, hs: Handshake) -> FieldMeasurements:
        """Start at the handshake: integrate attitude over the buffer, process it."""
        self.hs = hs
        cfg = self.cfg
        imu_t = np.concatenate(self._imu_t) if self._imu_t else np.zeros(0, np.int64)
        imu_g = np.concatenate(self._imu_g) if self._imu_g else np.zeros((0, 3))
        mag_t = np.concatenate(self._mag_t) if self._mag_t else np.zeros(0, np.int64)
        mag_b = np.concatenate(self._mag_b) if self._mag_b else np.zeros((0, 3))
        self._imu_t, self._imu_g, self._mag_t, self._mag_b = [], [], [], []
        t0 = self.start_ns(cfg, hs, self.pre_ns)
        keep_i, keep_m = imu_t >= t0, mag_t >= t0
        imu_t, imu_g, mag_t, mag_b = imu_t[keep_i], imu_g[keep_i], mag_t[keep_m], mag_b[keep_m]
        self.lockin = LockIn(cfg, t0_ns=t0, track=True)
        self._psi0 = None  # a new lock-in: its own first tracked phase
        self.demod = WindowedDemodulator(cfg, t0_ns=t0, regularise_stamps=self.regularise_stamps)
        fe = cfg.frontend
        self.impulses = ImpulseFilter(cfg, k=fe.impulse_k) if fe.impulse_k > 0 else None
        sig = _window_sigma(cfg)
        self.tracker = WindowCarrierTracker(cfg.beacon.moments, sig, WINDOW_TRACKER)
        self._min_snr = cfg.frontend.fusion_min_snr
        self._hold_ns = round(cfg.frontend.fusion_hold_s * 1e9)
        self._strong_ns = np.full(self.n, int(hs.t_ns), np.int64)  # signed at the handshake
        self.tracker.handshake(hs.r_D, hs.t_ns)
        ok = usable_imu(imu_t, imu_g)
        imu_t, imu_g = imu_t[ok], imu_g[ok]
        if len(imu_t) >= 2:
            from emfusion.frontend.attitude import integrate_gyro

            R = integrate_gyro(imu_t, imu_g, hs.R_DB, int(hs.t_ns))
            self._hist_t, self._hist_R = imu_t, R
            self._hist_phi = _increments(imu_t, imu_g)
            self._R_last, self._t_last, self._g_last = R[-1], int(imu_t[-1]), imu_g[-1]
        else:
            self._R_last, self._t_last = np.asarray(hs.R_DB, float), int(hs.t_ns)
            self._g_last = np.zeros(3)
            self._hist_t = np.array([self._t_last], np.int64)
            self._hist_R = self._R_last[None].copy()
            self._hist_phi = np.zeros((0, 3))
        if len(mag_t) == 0:
            return _empty(self.n, "M")
        return self._process(mag_t, mag_b)

    @staticmethod
    def start_ns(cfg: Config, hs: Handshake, pre_ns: int) -> int:
        """Start of processing: ``pre_ns`` before the handshake, on the absolute window grid
        (multiples of the window length), so every feeding order gives the same windows."""
        win = round(cfg.frontend.window_s * 1e9)
        return (int(hs.t_ns) - pre_ns) // win * win

    # ------------------------------------------------------------------ internals
    def _trim(self) -> None:
        """Keep only the last ``pre_s`` seconds before the handshake."""
        for ts, vs in ((self._imu_t, self._imu_g), (self._mag_t, self._mag_b)):
            while len(ts) > 1 and int(ts[-1][-1]) - int(ts[1][0]) > self.pre_ns:
                ts.pop(0)
                vs.pop(0)

    def _integrate(self, t: np.ndarray, g: np.ndarray) -> None:
        keep = (t > np.maximum.accumulate(np.concatenate([[self._t_last], t]))[:-1]) \
            & np.isfinite(g).all(axis=1)
        t, g = t[keep], g[keep]
        if len(t) == 0:
            return
        phi = _increments(np.concatenate([[self._t_last], t]),
                          np.concatenate([self._g_last[None], g]))
        # R_HB(t_k) = R_HB(t_last) Exp(phi_0) ... Exp(phi_k): the chunk's prefix products
        # (a scan; the same products as one at a time up to rounding, ~1e-16)
        R = self._R_last @ _prefix_products(so3_exp_batch(phi))
        self._R_last, self._t_last, self._g_last = R[-1], int(t[-1]), g[-1]
        self._hist_t = np.concatenate([self._hist_t, t])[-_HIST:]
        self._hist_R = np.concatenate([self._hist_R, R])[-_HIST:]
        self._hist_phi = np.concatenate([self._hist_phi, phi])[-(_HIST - 1):]

    def _R_HM(self, t: np.ndarray) -> np.ndarray:
        """R_HM at magnetometer stamps t (n,) [ns]: R_HB interpolated along each gyro
        increment, R_HB(t_k) Exp(u phi_k) with u the fraction of the interval (the geodesic
        between R_HB(t_k) and R_HB(t_k+1)), extrapolated with the last rate past the last
        gyro sample and held before the first one; times R_BM."""
        ht, hR = self._hist_t, self._hist_R
        k = np.searchsorted(ht, t, side="right") - 1
        ahead = k >= len(ht) - 1
        k = np.maximum(k, 0)
        u = np.zeros(len(t))
        inside = ~ahead & (t >= ht[0])
        if len(ht) >= 2:
            ki = k[inside]
            u[inside] = (t[inside] - ht[ki]).astype(float) / (ht[ki + 1] - ht[ki]).astype(float)
        phi = np.zeros((len(t), 3))
        phi[inside] = self._hist_phi[k[inside]] * u[inside, None]
        # past the last gyro sample: the last rate [rad/s] times the time since it
        phi[ahead] = self._g_last[None] * ((t[ahead] - ht[-1]).astype(float) * 1e-9)[:, None]
        k[ahead] = len(ht) - 1
        return hR[k] @ so3_exp_batch(phi) @ self.R_BM

    def _process(self, t: np.ndarray, b: np.ndarray) -> FieldMeasurements:
        if self.impulses is not None:
            b = self.impulses.push(t, b)
        R_HM = self._R_HM(t)
        lo = self.lockin.push(t, b, R_HM)
        if self.captured is not None:
            self.captured.append((lo.t_ns, lo.carrier_phase, lo.locked))
        psi, self._psi0 = continuous_phase(lo.carrier_phase, self._psi0)
        return self._measure(*self.demod.push_pair(t, b, R_HM, psi))

    def flush(self) -> FieldMeasurements:
        """Emit the last (partial) window."""
        if self.hs is None:
            return _empty(self.n, "M")
        return self._measure(*self.demod.flush_pair())

    def _measure(self, wH: WindowedDemod, wM: WindowedDemod) -> FieldMeasurements:
        W = len(wH)
        if W == 0:
            return _empty(self.n, "M")
        b = np.empty((W, self.n, 3))
        cov = np.zeros((W, self.n, 3, 3))
        valid = np.zeros((W, self.n), bool)
        has_slope = wM.dz is not None
        db = np.zeros((W, self.n, 3)) if has_slope else None
        dcov = np.zeros((W, self.n, 3, 3)) if has_slope else None
        re, im = np.arange(0, 2 * self.n, 2), np.arange(1, 2 * self.n, 2)
        k_min = 2 * self.n + self.cfg.frontend.ls_poly_order + 2
        for w in range(W):
            clipped = not wH.valid[w] and wM.valid[w] and bool(wM.flags[w] & FLAG_SATURATED)
            if wM.n[w] <= k_min or not (clipped or (wH.valid[w] and wH.n[w] > k_min)):
                # nothing was fitted (a gap's edge), or the window is flagged (interference,
                # frozen values, too few samples): the carrier tracker coasts and the
                # output is an invalid zero
                b[w] = 0.0
                continue
            psi_c = wM.psi_c[w]
            if clipped:
                # the H fit lost its clipped samples: the carrier phase from the M axes that
                # kept theirs (sum_j Z_j^2 and |Z|^2 are rotation invariant), without the
                # cross-coil check (it needs the whole vector in a dock-aligned frame)
                zM = np.where(wM.axes[w][None], wM.z[w], 0.0)
                R = self._R_HM(np.array([wM.t_ns[w]]))[0]
                nv = np.where(wM.axes[w][None], _complex_var(wM.cov[w], re, im), 0.0)
                s = self.tracker.update(zM @ R.T, int(wM.t_ns[w]), cross_check=False,
                                        psi_c=psi_c, noise_var=nv)
            else:
                s = self.tracker.update(wH.z[w], int(wH.t_ns[w]), psi_c=psi_c,
                                        noise_var=_complex_var(wH.cov[w], re, im))
            phi = self.tracker.carrier_phase
            b[w] = np.real(wM.z[w] * np.exp(-1j * phi)[:, None])
            # var = u^T C u, u = (cos phi, sin phi), C the (Re, Im) covariance per coil and axis
            C = wM.cov[w]  # (3, 2n, 2n): (Re z_1, Im z_1, Re z_2, ...) per axis
            c, sn = np.cos(phi)[None], np.sin(phi)[None]
            var = c * c * C[:, re, re] + 2.0 * c * sn * C[:, re, im] + sn * sn * C[:, im, im]
            lost = ~wM.axes[w]
            if lost.any():  # an axis lost to saturation carries nothing (measurements.CLIPPED_VAR)
                var[lost] = CLIPPED_VAR
                b[w][:, lost] = 0.0
            cov[w][:, [0, 1, 2], [0, 1, 2]] = var.T  # (n, 3)
            if has_slope:  # the amplitude slope, projected onto the same carrier phase
                db[w] = np.real(wM.dz[w] * np.exp(-1j * phi)[:, None])
                C = wM.cov_dz[w]
                var = c * c * C[:, re, re] + 2.0 * c * sn * C[:, re, im] + sn * sn * C[:, im, im]
                if lost.any():
                    var[lost] = CLIPPED_VAR
                    db[w][:, lost] = 0.0
                dcov[w][:, [0, 1, 2], [0, 1, 2]] = var.T
            ok = bool(wM.valid[w] and (wH.valid[w] or clipped)) & (s.t_ns >= self.hs.t_ns)
            valid[w] = ok & (s.valid | self._weak_usable(s))
        return FieldMeasurements(wM.t_ns.copy(), b, cov, valid, wM.flags | wH.flags, "M", "windowed",
                                 db, dcov)

    def _weak_usable(self, s) -> np.ndarray:
        """Coils below the sign logic's SNR that still feed the fusion: SNR >= fusion_min_snr
        and strong (valid) within the last fusion_hold_s, so the carrier phase that signs
        them is fresh (a coil faded for longer, e.g. out of range, coasts and may slip)."""
        if not self.tracker.handshook:
            return np.zeros(self.n, bool)
        self._strong_ns = np.where(s.valid, s.t_ns, self._strong_ns)
        return (s.snr >= self._min_snr) & (s.t_ns - self._strong_ns <= self._hold_ns)


def _window_sigma(cfg: Config) -> float:
    """Typical std [T] of one windowed-LS amplitude: sigma sqrt(2 / n_window)."""
    mag = cfg.magnetometer
    s = math.hypot(mag.noise_std_tesla, mag.resolution_tesla / math.sqrt(12.0))
    return s * math.sqrt(2.0 / max(cfg.frontend.window_s * mag.rate_hz, 1.0))


def continuous_phase(psi: np.ndarray, psi0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(psi - psi0, psi0): the lock-in's tracked carrier phase psi (N, n) [rad] without its
    initialisation step. psi is exactly 0 until the tracker's first update (when the lock-in
    amplitude passes its gate, ~4 s after the front end starts) and then jumps to the first
    measured carrier phase (any angle). The window tracker takes psi as a known input
    (:mod:`emfusion.frontend.window_carrier`), but a jump inside a window breaks that
    window's fit, and a slower loop once took ~2.5 s to follow it (windows projected
    16-42 % short at the handshake). psi0 (n,): the latched first value per coil (NaN: not
    yet), carried between chunks."""
    psi = np.array(psi, dtype=float)
    p0 = np.full(psi.shape[1], np.nan) if psi0 is None else np.array(psi0, dtype=float)
    if np.isfinite(p0).all():  # (every coil latched: the usual case)
        return np.where(psi != 0.0, psi - p0, 0.0), p0
    for i in range(psi.shape[1]):
        if np.isnan(p0[i]):
            nz = np.flatnonzero(psi[:, i] != 0.0)
            if len(nz):
                p0[i] = psi[nz[0], i]
        if np.isfinite(p0[i]):
            psi[:, i] = np.where(psi[:, i] != 0.0, psi[:, i] - p0[i], 0.0)
    return psi, p0


def smoother_measurements(dive: Dive, cfg: Config, hs: Handshake, pre_s: float = 6.0,
                          regularise_stamps: bool = False) -> FieldMeasurements:
    """Whole-dive windowed measurements in M for the smoother (the streaming front end, fed
    all gyro samples first, then all magnetometer samples: interpolated attitude)."""
    fe = FieldFrontend(cfg, pre_s=pre_s, regularise_stamps=regularise_stamps)
    t_start = FieldFrontend.start_ns(cfg, hs, int(pre_s * 1e9))
    mi = dive.mag.t_ns >= t_start
    ii = dive.imu.t_ns >= t_start
    fe.push_imu(dive.imu.t_ns[ii], dive.imu.gyro[ii])
    fe.set_handshake(hs)
    a = fe.push_mag(dive.mag.t_ns[mi], dive.mag.field[mi])
    c = fe.flush()
    return _concat([a, c])


def _concat(parts: list[FieldMeasurements]) -> FieldMeasurements:
    parts = [p for p in parts if len(p)] or parts[:1]
    p0 = parts[0]
    sl = (tuple(np.concatenate([getattr(p, f) for p in parts]) for f in ("slope", "slope_cov"))
          if all(p.slope is not None for p in parts) else ())
    return FieldMeasurements(*(np.concatenate([getattr(p, f) for p in parts])
                               for f in ("t_ns", "b", "cov", "valid", "flags")), p0.frame, p0.source,
                             *sl)


def baseline_measurements(dive: Dive, cfg: Config, hs: Handshake, track: bool = False,
                          carrier_signs: bool = False) -> FieldMeasurements:
    """The paper's chain: full-rate lock-in in H and the paper's phase-sign logic.

    Returns signed |Z| per component in frame "H" from the handshake on (the lock-in runs
    over the whole dive so its filters have settled at the handshake), stamped at the
    sample time (the ~1 s low-pass lag is *not* removed here; see the baseline's
    ``delay_s``). ``track`` follows each coil's frequency (as the smoothers' front end
    does); ``carrier_signs`` signs the outputs with the smoothers' carrier-phase tracker
    (:class:`CarrierSignTracker`, projection onto the tracked phase with the cross-coil
    check) instead of the paper's per-component phase logic: the same lock-in and LM with
    this project's sign logic, so a comparison separates what the sign logic costs.
    """
    mag, imu = dive.mag, dive.imu
    if len(imu.t_ns) < 2:
        raise EstimationError(f"{dive.source}: need IMU samples to rotate into the handshake frame")
    if not usable_imu(mag.t_ns).all():
        # a batch tool may reorder: stamps are sensor time; out-of-order deliveries are sorted
        # in, repeated stamps skipped (the streaming lock-in drops both)
        order = np.argsort(mag.t_ns, kind="stable")
        ts = mag.t_ns[order]
        keep = np.concatenate([[True], np.diff(ts) > 0])
        n_ooo = int(np.sum(np.diff(mag.t_ns) < 0))
        first = int(mag.t_ns[1:][np.diff(mag.t_ns) <= 0][0])
        log.warning("%s: magnetometer stamps on %s not increasing (first at stamp %d ns): %d "
                    "out-of-order samples sorted in, %d repeated stamps skipped", dive.source,
                    cfg.topics.mag, first, n_ooo, int((~keep).sum()))
        mag = type(mag)(ts[keep], mag.field[order][keep])
    if usable_imu(imu.t_ns, imu.gyro).sum() < 2:
        raise EstimationError(f"{dive.source}: fewer than 2 usable IMU samples on {cfg.topics.imu}")
    R_HM = handshake_rotations(mag.t_ns, imu.t_ns, imu.gyro, hs.R_DB, int(hs.t_ns), config_R_BM(cfg))
    lo = lockin_batch(cfg, mag.t_ns, mag.field, R_HM, t0_ns=int(mag.t_ns[0]), track=track)
    start = int(np.searchsorted(lo.t_ns, hs.t_ns))
    lo = lo.select(np.arange(start, len(lo)))
    # The signs are initialised from r0 on the first settled lock-in output at or after the
    # handshake (a handshake at the very start of a recording meets unsettled filters; the
    # paper's vehicle hovers at the handshake, so r0 still holds then).
    settled = np.flatnonzero(lo.valid)
    if len(settled) == 0:
        raise EstimationError(f"{dive.source}: the lock-in never settles after the handshake")
    tracker = (CarrierSignTracker if carrier_signs else PaperSignTracker).from_config(cfg)
    tracker.handshake(hs.r_D, int(lo.t_ns[settled[0]]))
    z = lo.z_tracked if track else lo.z
    s = track_batch(tracker, z, lo.t_ns)
    n = s.vectors.shape[1]
    cov = np.zeros((len(s.t_ns), n, 3, 3))
    idx = np.arange(3)
    cov[:, :, idx, idx] = s.variance
    valid = s.valid & lo.valid[:, None]
    return FieldMeasurements(s.t_ns, s.vectors, cov, valid, lo.flags.astype(np.uint16), "H", "lockin")
