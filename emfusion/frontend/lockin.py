"""The paper's lock-in chain, streaming and batch (identical results).

Per magnetometer sample k (stamp t_k, field b_k in M):

1. band-pass (Butterworth, ``bandpass.py``) in M, on the samples in stamp order;
2. rotation into the handshake frame H: y_k = R_HM(t_k) BP(b)_k (``attitude.py``);
3. per coil i, references 2 sin(w_i t_k), 2 cos(w_i t_k) at the dive-relative stamp
   time t_k = (t_ns - t0_ns) 1e-9 (integer arithmetic first), followed through a type-2
   stamp smoother: rate errors, drift and gaps in the stamps are honoured exactly, while
   per-sample jitter (1 ms is 9 deg at 25 Hz) is not put into the references, because the
   uniform-grid band-pass has already smeared it (the LS demodulator, which has no
   uniform-grid filter, uses every stamp as is); products low-passed (Butterworth, order 4, 0.4 Hz): X = LPF(2 y sin),
   Y = LPF(2 y cos). For b = A sin(w t + phi): X -> A cos phi, Y -> A sin phi;
4. Z_i = (X + i Y) / H_BP(f_i): the band-pass's complex gain at the coil's (tracked)
   frequency is divided out (at 25 Hz it is 0.707 at -90 deg, a 29 % moment error if left);
5. optional carrier tracking (``frequency.py``) at the decimated rate: tracked frequency
   f_i, carrier phase psi_i(t), Z exp(-i psi) ~ real (``signed``); the band-pass gain is
   then evaluated at the tracked frequency and the LPF's passband droop at the offset is
   divided out. The references stay at f_ref: de-rotating the output by the tracked phase
   is equivalent to references at the tracked frequency and phase while |f - f_ref| is well
   inside the LPF passband (|df| < ~0.3 Hz for 0.4 Hz, 1.2 % at 25 Hz).

Amplitude |Z| and phase arg Z per component are the paper's Eq. 16 and 17 (``phase``
uses atan2; ``phase_paper`` is the printed tan^-1(Y/X), blind to sign flips).

IIR filters assume uniform sampling at fs (nominal, or the stamps' median spacing in
:func:`lockin_batch`); the references follow the (smoothed) stamps.
Bad input is flagged per sample (``FLAGS``): NaN and saturated samples are replaced by
the last good value (no NaN spreads); out-of-order / duplicate stamps are dropped and
their outputs repeat the last one; a gap > ``gap_factor`` sample periods re-initialises
the band-pass at the next sample (LPF bridged), a gap > ``max_bridge_s`` also restarts the
LPF. Outputs are flagged SETTLING until the filters have settled again.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import numpy as np
from scipy import signal

from emfusion.config import Config
from emfusion.errors import DiveError
from emfusion.frontend.bandpass import SosFilter, design_bandpass, design_lowpass, sos_response
from emfusion.frontend.frequency import CarrierTracker
from emfusion.frontend.theory import lockin_noise_std, step_settling_s

log = logging.getLogger(__name__)

FLAG_NAN = 1  # sample had a NaN/inf: replaced by the last good value
FLAG_SATURATED = 2  # a component at the sensor's range: replaced by the last good value
FLAG_GAP = 4  # stamp gap > gap_factor periods before this sample: band-pass restarted
FLAG_OUT_OF_ORDER = 8  # stamp <= an earlier one: dropped, output repeats the last
FLAG_JITTER = 16  # spacing off nominal by > jitter_tol (informational: stamps are used)
FLAG_SETTLING = 32  # filters still settling after a reset, gap or replaced sample
FLAG_RESET = 64  # gap > max_bridge_s (or stream start): lock-in low-pass restarted
FLAGS = {"nan": FLAG_NAN, "saturated": FLAG_SATURATED, "gap": FLAG_GAP,
         "out_of_order": FLAG_OUT_OF_ORDER, "jitter": FLAG_JITTER, "settling": FLAG_SETTLING,
         "reset": FLAG_RESET}
INVALID = FLAG_NAN | FLAG_SATURATED | FLAG_GAP | FLAG_OUT_OF_ORDER | FLAG_SETTLING | FLAG_RESET


def flag_names(flags: int) -> list[str]:
    """Names of the bits set in one flag word."""
    return [k for k, v in FLAGS.items() if int(flags) & v]


def as_chunk(t_ns, values, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (n,) int64 and values (n, 3) float of one pushed chunk; DiveError naming the
    topic on non-finite stamps or mismatched shapes (never a NumPy error later on)."""
    t = np.asarray(t_ns).reshape(-1)
    if t.dtype.kind not in "iu":
        if t.dtype.kind not in "f" or not np.all(np.abs(t) < 9.2e18):  # finite, in int64
            raise DiveError(f"{topic}: stamps must be finite integers (ns), got {t.dtype} "
                            f"values {t[:3]}")
        t = np.round(t)
    v = np.asarray(values, dtype=float)
    if v.size != 3 * len(t) or (v.ndim > 1 and v.shape[-1] != 3):
        raise DiveError(f"{topic}: {len(t)} stamps but values of shape {v.shape} "
                        f"(expected ({len(t)}, 3))")
    return t.astype(np.int64), v.reshape(len(t), 3)


@dataclass
class LockInOutput:
    """Lock-in outputs for N samples (full rate unless decimated).

    t_ns (N,) int64 sample stamps; index (N,) sample number from the stream start;
    z (N, ncoils, 3) complex peak field per coil and handshake-frame axis [T], relative
    to the reference 2 pi f_ref t; flags (N,) uint16 (``FLAGS``); freq_hz (N, ncoils)
    tracked frequency (f_ref without tracking); carrier_phase (N, ncoils) tracked carrier
    phase psi [rad] (0 without tracking); locked (N, ncoils) tracker locked.
    """

    t_ns: np.ndarray
    index: np.ndarray
    z: np.ndarray
    flags: np.ndarray
    freq_hz: np.ndarray
    carrier_phase: np.ndarray
    locked: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def amplitude(self) -> np.ndarray:
        """|Z| (N, ncoils, 3) [T], Eq. 16."""
        return np.abs(self.z)

    @property
    def phase(self) -> np.ndarray:
        """arg Z = atan2(Y, X) (N, ncoils, 3) [rad], Eq. 17 with the quadrant kept."""
        return np.angle(self.z)

    @property
    def phase_paper(self) -> np.ndarray:
        """The printed Eq. 17, tan^-1(Y / X) in (-pi/2, pi/2) [rad] (baseline only)."""
        return np.arctan(self.z.imag / np.where(self.z.real == 0.0, 1e-300, self.z.real))

    @property
    def z_tracked(self) -> np.ndarray:
        """Z exp(-i psi): real up to noise when the carrier is tracked."""
        return self.z * np.exp(-1j * self.carrier_phase)[:, :, None]

    @property
    def signed(self) -> np.ndarray:
        """Projection onto the tracked carrier, Re(Z exp(-i psi)) (N, ncoils, 3) [T]."""
        return self.z_tracked.real

    @property
    def valid(self) -> np.ndarray:
        """(N,) True where no invalidating flag is set."""
        return (self.flags & INVALID) == 0

    def select(self, mask_or_idx: np.ndarray) -> LockInOutput:
        return LockInOutput(*(getattr(self, f)[mask_or_idx] for f in _FIELDS))

    def decimate(self, step: int) -> LockInOutput:
        """Every ``step``-th sample counted from the stream start (chunking-independent)."""
        return self.select(self.index % step == 0)

    @staticmethod
    def concatenate(parts: list[LockInOutput]) -> LockInOutput:
        return LockInOutput(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


_FIELDS = ("t_ns", "index", "z", "flags", "freq_hz", "carrier_phase", "locked")


class LockIn:
    """Streaming lock-in chain for all coils; feed it sample by sample or in chunks.

    Parameters
    ----------
    cfg : configuration (filters from ``cfg.frontend``, coils from ``cfg.beacon``).
    fs_hz : sample rate the IIR filters are designed for (default magnetometer rate).
    t0_ns : origin of dive-relative time for the references (default first stamp).
    frequencies_hz : reference frequencies f_ref per coil (default the coils' nominal).
    track : carrier/frequency tracking (default ``cfg.frontend.track_frequency``).
    gap_factor, max_bridge_s, jitter_tol : see module docstring.
    """

    def __init__(self, cfg: Config, fs_hz: float | None = None, t0_ns: int | None = None,
                 frequencies_hz: np.ndarray | None = None, track: bool | None = None,
                 gap_factor: float = 1.5, max_bridge_s: float = 2.0,
                 jitter_tol: float = 0.25, short_settle_s: float = 0.5,
                 stamp_memory: float = 200.0) -> None:
        fe, mag = cfg.frontend, cfg.magnetometer
        self.fs = float(fs_hz or mag.rate_hz)
        self.f_ref = np.asarray(cfg.beacon.frequencies_hz if frequencies_hz is None
                                else frequencies_hz, dtype=float)
        self.nc = len(self.f_ref)
        self.t0_ns = None if t0_ns is None else int(t0_ns)
        self.track = fe.track_frequency if track is None else bool(track)
        self.bp_sos, self.lp_sos = design_bandpass(fe, self.fs), design_lowpass(fe, self.fs)
        self.h_ref = sos_response(self.bp_sos, self.f_ref, self.fs)
        self._bp, self._lp = SosFilter(self.bp_sos, 3), SosFilter(self.lp_sos, 6 * self.nc)
        self.T_ns = round(1e9 / self.fs)
        self.gap_ns = int(gap_factor * self.T_ns)
        self.bridge_ns = int(max_bridge_s * 1e9)
        self.jitter_ns = int(jitter_tol * self.T_ns)
        self.sat_level = mag.range_tesla - 0.5 * mag.resolution_tesla
        self.settle_long = int(np.ceil(step_settling_s(self.lp_sos, self.fs, 0.01) * self.fs))
        self.settle_short = int(np.ceil(short_settle_s * self.fs))
        self.decim = max(1, round(self.fs / fe.output_rate_hz))
        self.noise_std = lockin_noise_std(mag.noise_std_tesla, mag.resolution_tesla,
                                          self.lp_sos, self.fs)
        gate = cfg.limits.activation_snr * self.noise_std * np.sqrt(2.0)
        self.tracker = CarrierTracker(self.nc, fe.tracker_time_s, self.decim / self.fs, gate)
        th = 1.0 - 1.0 / stamp_memory
        g, h = 1.0 - th**2, (1.0 - th) ** 2
        self._tb, self._ta = np.array([g, h - g]), np.array([1.0, g + h - 2.0, 1.0 - g])
        self._grid0, self._kgrid, self._tzi = 0, 0, np.zeros(2)
        self._n = 0  # samples pushed
        self._t_max: int | None = None
        self._t_prev: int | None = None
        self._last_good: np.ndarray | None = None
        self._last_long = -(10**18)
        self._last_short = -(10**18)
        self._last_out = (np.zeros((self.nc, 3), complex), self.f_ref.copy(),
                          np.zeros(self.nc), np.zeros(self.nc, bool))

    # ------------------------------------------------------------------ public API
    def push(self, t_ns: np.ndarray, field: np.ndarray,
             R_HM: np.ndarray | None = None) -> LockInOutput:
        """Process samples t_ns (n,) int64 [ns], field (n, 3) [T] in M, R_HM (n, 3, 3) or None.

        Returns the outputs of exactly these n samples (full rate).
        """
        t, x = as_chunk(t_ns, field, "lock-in")
        n = len(t)
        if R_HM is not None and np.shape(R_HM) != (n, 3, 3):
            raise DiveError(f"lock-in: {n} stamps but field {x.shape}"
                            f"{'' if R_HM is None else f' and R_HM {np.shape(R_HM)}'}")
        idx = self._n + np.arange(n)
        self._n += n
        flags = np.zeros(n, np.uint16)
        if n == 0:
            return self._assemble(t, idx, flags, np.zeros(0, int), None)
        if self.t0_ns is None:
            self.t0_ns = int(t[0])
        prevmax = np.iinfo(np.int64).min if self._t_max is None else self._t_max
        acc = t > np.maximum.accumulate(np.concatenate([[prevmax], t]))[:-1]
        self._t_max = int(max(prevmax, t.max()))
        flags[~acc] |= FLAG_OUT_OF_ORDER
        finite = np.isfinite(x).all(axis=1)
        sat = finite & (np.abs(np.where(np.isfinite(x), x, 0.0)) >= self.sat_level).any(axis=1)
        flags[~finite] |= FLAG_NAN
        flags[sat] |= FLAG_SATURATED
        good = finite & ~sat
        if self._last_good is None:  # not started: wait for the first good sample
            started = np.cumsum(good & acc) > 0
            flags[acc & ~started] |= FLAG_SETTLING
            acc &= started
        ai = np.nonzero(acc)[0]
        if len(ai) == 0:
            return self._assemble(t, idx, flags, ai, None)
        return self._assemble(t, idx, flags, ai, self._process(t, x, R_HM, idx, flags, ai, good))

    # ------------------------------------------------------------------ internals
    def _process(self, t, x, R_HM, idx, flags, ai, good):
        ta = t[ai]
        first = self._t_prev is None
        tprev = np.concatenate([[ta[0] if first else self._t_prev], ta[:-1]])
        dt = ta - tprev
        gap = dt > self.gap_ns
        reset = dt > self.bridge_ns
        if first:
            gap[0] = reset[0] = True
        jit = np.abs(dt - self.T_ns) > self.jitter_ns
        jit[0] &= not first
        flags[ai[gap & ~(first & (np.arange(len(ai)) == 0))]] |= FLAG_GAP
        flags[ai[reset]] |= FLAG_RESET
        flags[ai[jit]] |= FLAG_JITTER
        self._t_prev = int(ta[-1])
        # replace bad values by the last good one (forward fill)
        ga = good[ai]
        pos = np.maximum.accumulate(np.where(ga, np.arange(len(ai)), -1))
        xa = x[ai][np.maximum(pos, 0)]
        if (pos < 0).any():
            xa[pos < 0] = self._last_good
        self._last_good = xa[-1].copy()
        # events -> settling
        ia = idx[ai]
        long_ev = np.maximum.accumulate(np.where(gap | reset, ia, self._last_long))
        short_ev = np.maximum.accumulate(np.where(~ga, ia, self._last_short))
        self._last_long, self._last_short = int(long_ev[-1]), int(short_ev[-1])
        settling = ((ia - long_ev) < self.settle_long) | ((ia - short_ev) < self.settle_short)
        flags[ai[settling]] |= FLAG_SETTLING
        # filters, segment by segment (restart points: gaps)
        na, nc = len(ai), self.nc
        out = np.empty((na, 2 * nc * 3))
        trel = np.empty(na)
        bounds = list(np.nonzero(gap)[0]) + [na]
        if bounds[0] != 0:
            bounds = [0] + bounds
        for a, b in itertools.pairwise(bounds):
            if gap[a]:
                self._bp.reset(xa[a])
                self._grid0, self._kgrid = int(ta[a]), 0
                self._tzi = np.zeros(2)
            if reset[a]:
                self._lp.reset(None)
            trel[a:b] = self._grid_time(ta[a:b])
            theta = 2.0 * np.pi * trel[a:b, None] * self.f_ref[None, :]
            s2, c2 = 2.0 * np.sin(theta), 2.0 * np.cos(theta)
            y = self._bp.process(xa[a:b])
            if R_HM is not None:
                y = np.einsum("nij,nj->ni", R_HM[ai[a:b]], y)
            prod = np.empty((b - a, 2, nc, 3))
            prod[:, 0] = y[:, None, :] * s2[:, :, None]
            prod[:, 1] = y[:, None, :] * c2[:, :, None]
            out[a:b] = self._lp.process(prod.reshape(b - a, -1))
        out = out.reshape(na, 2, nc, 3)
        z = (out[:, 0] + 1j * out[:, 1]) / self.h_ref[None, :, None]
        ok = (flags[ai] & INVALID) == 0
        if not self.track:
            return z, np.broadcast_to(self.f_ref, (na, nc)).copy(), np.zeros((na, nc)), \
                np.zeros((na, nc), bool)
        psi, dw, lk, seg = self._track(trel, ia, z, ok)
        # the gains change only at tracker updates: evaluate them per tracker state
        f_hat = self.f_ref[None, :] + dw / (2.0 * np.pi)  # (states, nc)
        ratio = self.h_ref[None, :] / sos_response(self.bp_sos, f_hat, self.fs)
        droop = np.abs(sos_response(self.lp_sos, f_hat - self.f_ref[None, :], self.fs))
        z = z * (ratio / droop)[seg][:, :, None]
        return z, f_hat[seg], psi + np.angle(ratio)[seg], lk[seg]

    def _grid_time(self, ts: np.ndarray) -> np.ndarray:
        """Dive-relative reference time [s] of samples ts (one gap-free run).

        The IIR band-pass output of sample k describes the signal on a uniform grid, so the
        references follow the stamps through a type-2 smoother (g-h filter as an IIR,
        memory ``stamp_memory`` samples): rate errors, drift and gaps are followed,
        per-sample jitter that the band-pass cannot honour is not.
        """
        k = self._kgrid + np.arange(len(ts), dtype=np.int64)
        self._kgrid += len(ts)
        u = (ts - self._grid0 - k * self.T_ns).astype(float) * 1e-9
        if u.any() or self._tzi.any():
            us, self._tzi = signal.lfilter(self._tb, self._ta, u, zi=self._tzi)
        else:  # stamps on the grid and a filter at rest: it stays at rest (the usual case)
            us = u
        return ((self._grid0 - self.t0_ns) + k * self.T_ns).astype(float) * 1e-9 + us

    def _track(self, trel, ia, z, ok):
        """Tracker updates at the decimated samples; (psi (na, nc), and per tracker state
        dw (S, nc), locked (S, nc), and seg (na,) the state in force at each sample: the
        one before the push, then the one after each update at or before the sample)."""
        tr = self.tracker
        upd = np.nonzero(ia % self.decim == 0)[0]
        states = [tr.state()]
        for tu, zu, oku in zip(trel[upd].tolist(), z[upd].tolist(), ok[upd].tolist(),
                               strict=True):
            tr.update(tu, zu, oku)
            states.append(tr.state())
        t_last, w, base, lk = (np.array(c, dtype=d) for c, d in
                               zip(zip(*states, strict=True), (float, float, float, bool),
                                   strict=True))
        base = np.where(np.isnan(t_last), 0.0, base)
        seg = np.searchsorted(upd, np.arange(len(trel)), side="right")
        psi = base[seg] + w[seg] * (trel[:, None] - np.where(np.isnan(t_last), 0.0, t_last)[seg])
        return psi, w, lk, seg

    def _assemble(self, t, idx, flags, ai, res) -> LockInOutput:
        n = len(t)
        if res is not None and len(ai) == n:  # every sample processed: the results as they are
            z, f, psi, lk = res
            self._last_out = (z[-1].copy(), f[-1].copy(), psi[-1].copy(), lk[-1].copy())
            return LockInOutput(t, idx, z, flags, f, psi, lk)
        z = np.empty((n, self.nc, 3), complex)
        f = np.empty((n, self.nc))
        psi = np.empty((n, self.nc))
        lk = np.empty((n, self.nc), bool)
        src = np.full(n, -1)
        src[ai] = np.arange(len(ai))
        src = np.maximum.accumulate(src)
        prev = src < 0
        for arr, last, k in ((z, self._last_out[0], 0), (f, self._last_out[1], 1),
                             (psi, self._last_out[2], 2), (lk, self._last_out[3], 3)):
            arr[prev] = last
            if res is not None:
                arr[~prev] = res[k][src[~prev]]
        if res is not None:
            self._last_out = (z[-1].copy(), f[-1].copy(), psi[-1].copy(), lk[-1].copy())
        return LockInOutput(t, idx, z, flags, f, psi, lk)


def median_rate_hz(t_ns: np.ndarray) -> float:
    """Sample rate [Hz] from the median positive spacing of the stamps."""
    d = np.diff(np.asarray(t_ns, dtype=np.int64))
    d = d[d > 0]
    if len(d) == 0:
        raise DiveError("lock-in: need at least two increasing magnetometer stamps")
    return 1e9 / float(np.median(d))


def lockin_batch(cfg: Config, t_ns: np.ndarray, field: np.ndarray,
                 R_HM: np.ndarray | None = None, *, t0_ns: int | None = None,
                 fs_hz: float | None = None, frequencies_hz: np.ndarray | None = None,
                 track: bool | None = None, **options: float) -> LockInOutput:
    """Whole-dive lock-in: identical to pushing the same samples into :class:`LockIn`.

    fs defaults to the stamps' median spacing; ``options`` go to :class:`LockIn`.
    """
    fs = fs_hz or median_rate_hz(t_ns)
    li = LockIn(cfg, fs_hz=fs, t0_ns=t0_ns, frequencies_hz=frequencies_hz, track=track,
                **options)
    return li.push(t_ns, field, R_HM)
