"""Windowed least-squares demodulator: nearly independent measurements with covariance.

The paper's lock-in output at 200 Hz behind a 0.4 Hz low-pass is strongly correlated
(0.82 independent looks per second) and lags by ~1 s. This demodulator instead fits, on
non-overlapping windows of ``window_s`` (default 0.5 s) on a fixed grid from t0, per axis

    b(t) = sum_i [(X_i + X'_i u) sin(theta_i(t)) + (Y_i + Y'_i u) cos(theta_i(t))]
           + sum_j c_j P_j(u) + e

with theta_i(t) = 2 pi f_i t + psi_i(t) at the actual dive-relative stamps (psi: optional
tracked carrier phase), P_j Legendre polynomials of u = (t - t_c) / (window / 2) (Earth
field rotated by vehicle motion, bias; order ``ls_poly_order``) and, with
``ls_amplitude_slope``, a linear change of each tone's amplitude across the window (the
field of a vehicle moving at 0.1 m/s 0.5 m from the beacon changes by ~30 % in 0.5 s,
which a constant amplitude cannot follow: the fit residual flags the window and the
centre value is biased), and, with ``ls_amplitude_curvature``, a u^2 term added to a
window whose residual flags it (rising at 0.05 m/s through 0.15-0.25 m the field changes
by 50-100 % in a window, far from linear: those windows were all RESIDUAL-flagged and the
IMU coasted through the last 0.1 m), by linear least squares
on the raw (optionally rotated into H) samples; no band-pass, so no gain correction. The
output Z_i = X_i + i Y_i matches the lock-in's convention (b = A sin(theta + phi) gives
Z = A e^{i phi}), stamped at the window centre (the time it represents). Covariance is
sigma^2 (A^T A)^-1 with sigma^2 the residual variance per axis (or a given noise std);
windows share no samples, so with white noise consecutive windows are independent.

Saturation is per axis: a sample whose raw (M-frame) component reaches the sensor's range
is clipped on that axis only. In the M frame each axis is fitted on its own unclipped
samples (one design matrix per axis where the masks differ); an axis keeping fewer than
``min_axis_fill`` of its window's samples carries nothing (``axes`` False) while the others
keep their fit and their own covariance. In the H frame every axis mixes all raw axes,
so a sample clipped on any axis is dropped there (the window is then FEW-flagged when too
few remain). Near the beacon (inside ~0.15-0.2 m at +-2.5 G) the strongest axis clips and
the other two still carry the estimate. The output type and its flags:
:mod:`emfusion.frontend.windows`.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from emfusion.config import Config
from emfusion.errors import DiveError
from emfusion.frontend.lsq import legendre_columns, lstsq_qr, median0
from emfusion.frontend.windows import (
    FLAG_DROPPED,
    FLAG_FEW,
    FLAG_OUTLIERS,
    FLAG_RESIDUAL,
    FLAG_SATURATED,
    FLAG_STUCK,
    WindowedDemod,
    join_windows,
    one_window,
)
from emfusion.tones import tone_inflation

MAX_CURVED_INFLATION = 50.0  # tone variance inflation up to which the u^2 refit is used
# an axis fitted on its unclipped samples alone is kept while its tones' variance is at most
# this many times a whole window's (sigma^2 2 / n): the kept samples cluster between the
# clipped peaks, and too few of them leave the fit ill-conditioned (metres of field)
MAX_AXIS_INFLATION = 1000.0


class WindowedDemodulator:
    """Streaming windowed LS demodulator; a window is emitted once a later sample arrives.

    Parameters
    ----------
    cfg : configuration (coils, ``frontend.window_s``, ``frontend.ls_poly_order``, noise).
    t0_ns : origin of the window grid and of the references (default first stamp).
    frequencies_hz : reference frequencies (default the coils' nominal ones).
    noise_std : if given, covariance uses this per-axis std [T] instead of the residual.
    min_fill : fraction of the expected samples a window needs to be valid.
    residual_factor : residual std above this times the expected noise flags the window.
    outlier_sigma, max_outliers : samples whose residual exceeds ``outlier_sigma`` times
        max(expected noise, the residuals' robust MAD scale) are dropped and the window
        refitted (a few passes, largest first), if they are at most ``max_outliers`` of it
        (isolated spikes); more leave the window as is (RESIDUAL-flagged if it misfits).
    min_axis_fill : fraction of a window's samples an axis must keep unclipped to be fitted
        (M frame; see the module docstring); None: ``[frontend] min_axis_fill``.
    stuck_factor : residual std below this times the expected noise on every axis flags
        the window STUCK (a frozen driver repeats one value; its zero residual would
        claim infinite precision).
    regularise_stamps : per window, replace the stamps by a line through stamp vs. sample
        index (the count when no sample is missing, else round(offset / nominal period),
        so lost samples keep their slot) when their scatter about it is below half
        (a quarter, with lost samples) a period: a driver that stamps at
        arrival adds latency jitter (0.5 ms rms is 4.5 deg at 25 Hz) that the sensor's
        own clock does not have. Off by default: stamps are then taken as the exact sample
        times (right when the sensor, not the driver, jitters). Uniform stamps are left
        unchanged either way; larger scatter is used as is.
    """

    def __init__(self, cfg: Config, t0_ns: int | None = None,
                 frequencies_hz: np.ndarray | None = None, noise_std: float | None = None,
                 min_fill: float = 0.8, residual_factor: float = 2.0,
                 outlier_sigma: float = 8.0, max_outliers: float = 0.05,
                 stuck_factor: float = 0.05, regularise_stamps: bool = False,
                 min_axis_fill: float | None = None) -> None:
        fe, mag = cfg.frontend, cfg.magnetometer
        self.regularise = regularise_stamps
        self.T_ns = 1e9 / mag.rate_hz
        self.f = np.asarray(cfg.beacon.frequencies_hz if frequencies_hz is None
                            else frequencies_hz, dtype=float)
        self.nc = len(self.f)
        self.t0_ns = None if t0_ns is None else int(t0_ns)
        self.win_ns = round(fe.window_s * 1e9)
        self.order = fe.ls_poly_order
        self.slope = fe.ls_amplitude_slope
        # the u^2 refit only where the window still separates the tones with it (0.5 s at
        # 16/20/25 Hz: tone variance x12, taken only for windows lost otherwise)
        self.curvature = fe.ls_amplitude_slope and fe.ls_amplitude_curvature and tone_inflation(
            self.f, mag.rate_hz, fe.window_s, fe.ls_poly_order, True, True) <= MAX_CURVED_INFLATION
        self.noise_std = noise_std
        self.expected = fe.window_s * mag.rate_hz
        self.min_fill = min_fill
        self.min_axis_fill = fe.min_axis_fill if min_axis_fill is None else min_axis_fill
        self.sigma_expected = float(np.hypot(mag.noise_std_tesla, mag.resolution_tesla / 12**0.5))
        self.residual_factor = residual_factor
        self.outlier_sigma = outlier_sigma
        self.max_outliers = max_outliers
        self.stuck_factor = stuck_factor
        self.sat_level = mag.range_tesla - 0.5 * mag.resolution_tesla
        self._buf: list[tuple[np.ndarray, ...]] = []
        self._t_max: int | None = None
        self._cur: int | None = None  # window id of the buffered samples
        self._nf: int | None = None  # frames per sample: 1 (push) or 2 (push_pair)
        self._raw: tuple[bool, ...] = (True,)  # per frame: fitted on the raw M samples

    def push(self, t_ns: np.ndarray, field: np.ndarray, R_HM: np.ndarray | None = None,
             carrier_phase: np.ndarray | None = None) -> WindowedDemod:
        """Add samples (t_ns (n,), field (n, 3) [T] in M, R_HM (n, 3, 3), psi (n, nc) [rad]);
        returns the windows completed by them (fitted in H = R_HM field with R_HM, else in M)."""
        return self._push(t_ns, field, R_HM, carrier_phase, pair=False)[0]

    def push_pair(self, t_ns: np.ndarray, field: np.ndarray, R_HM: np.ndarray,
                  carrier_phase: np.ndarray | None = None) -> tuple[WindowedDemod, WindowedDemod]:
        """The windows completed by these samples, fitted in H (R_HM field) and in M (field).

        The same as two demodulators fed ``push(t, field, R_HM, psi)`` and ``push(t, field,
        None, psi)``: the two fits share their design matrix (same stamps and references), so
        each window is factorised once for the six right-hand sides; only a window whose two
        frames keep different samples (saturation is judged per frame) or that has spikes
        (removed per frame) is refitted per frame. Do not mix with :meth:`push`.
        """
        return self._push(t_ns, field, R_HM, carrier_phase, pair=True)

    def flush(self) -> WindowedDemod:
        """Emit the buffered (last, possibly partial) window."""
        return self._flush(pair=False)[0]

    def flush_pair(self) -> tuple[WindowedDemod, WindowedDemod]:
        """:meth:`flush` for :meth:`push_pair`: the last window in H and in M."""
        return self._flush(pair=True)

    # -------------------------------------------------------------- internals
    def _frames(self, pair: bool) -> int:
        nf = 2 if pair else 1
        if self._nf is None:
            self._nf = nf
        elif self._nf != nf:
            raise DiveError("demodulator: push and push_pair mixed on one demodulator")
        return nf

    def _push(self, t_ns, field, R_HM, carrier_phase, pair: bool) -> tuple[WindowedDemod, ...]:
        nf = self._frames(pair)
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        x = np.asarray(field, dtype=float).reshape(-1, 3)
        if len(x) != len(t):
            raise DiveError(f"demodulator: {len(t)} stamps but field {x.shape}")
        if len(t) == 0:
            return (self._empty(),) * nf
        if self.t0_ns is None:
            self.t0_ns = int(t[0])
        clip = clipped_samples(x, self.sat_level)  # (n, 3) raw axes
        raw = (False, True) if pair else (R_HM is None,)  # per frame: the raw M samples
        if R_HM is not None:
            xH = np.einsum("nij,nj->ni", R_HM, x)
            x = np.concatenate([xH, x], axis=1) if pair else xH  # (n, 3 nf): H [, M]
        elif pair:
            raise DiveError("demodulator: push_pair needs R_HM")
        psi = np.zeros((len(t), self.nc)) if carrier_phase is None else np.asarray(carrier_phase)
        prevmax = np.iinfo(np.int64).min if self._t_max is None else self._t_max
        acc = t > np.maximum.accumulate(np.concatenate([[prevmax], t]))[:-1]
        self._t_max = int(max(prevmax, t.max()))
        wid = np.floor_divide(t - self.t0_ns, self.win_ns)
        # windows follow the running-max stamp: an out-of-order sample is dropped from
        # (and marks) the current window
        lo = np.iinfo(np.int64).min if self._cur is None else self._cur
        wid = np.maximum.accumulate(np.concatenate([[lo], wid]))[1:]
        starts = np.nonzero(np.diff(wid) > 0)[0] + 1
        bounds = [0, *starts.tolist(), len(t)]
        outs = []
        self._raw = raw  # (fixed per demodulator: push and push_pair do not mix)
        for a, b in itertools.pairwise(bounds):
            w = int(wid[a])
            if self._cur is not None and w != self._cur and self._buf:  # (empty after flush)
                outs.append(self._solve())
            self._cur = w
            self._buf.append((t[a:b], x[a:b], psi[a:b], acc[a:b], clip[a:b]))
        return tuple(join_windows([o[f] for o in outs]) if outs else self._empty() for f in range(nf))

    def _flush(self, pair: bool) -> tuple[WindowedDemod, ...]:
        nf = self._frames(pair)
        return self._solve() if self._buf else (self._empty(),) * nf

    def _empty(self) -> WindowedDemod:
        m = 2 * self.nc
        sl = (np.zeros((0, self.nc, 3), complex), np.zeros((0, 3, m, m)),
              np.zeros((0, 3, m, m))) if self.slope else ()
        return WindowedDemod(np.zeros(0, np.int64), np.zeros((0, self.nc, 3), complex),
                             np.zeros((0, 3, m, m)), np.zeros((0, 3)), np.zeros(0, int),
                             np.zeros(0, np.uint16), np.zeros((0, 3), bool), *sl,
                             psi_c=np.zeros((0, self.nc)))

    def _solve(self) -> tuple[WindowedDemod, ...]:
        """Fit the buffered window; one result per frame (the buffer's columns in threes),
        each with the references' phase psi at the window centre."""
        t, x, psi, acc, clip = (np.concatenate(c) for c in zip(*self._buf, strict=True))
        self._buf = []
        tc = self.t0_ns + self._cur * self.win_ns + self.win_ns // 2
        u, tu = (t - t[0]).astype(float), float(tc - t[0])
        psi_c = np.array([[np.interp(tu, u, psi[:, i]) for i in range(self.nc)]])
        return tuple(dataclasses.replace(o, psi_c=psi_c)
                     for o in self._solve_frames(t, x, psi, acc, clip, tc))

    def _solve_frames(self, t, x, psi, acc, clip, tc: int) -> tuple[WindowedDemod, ...]:
        nf = x.shape[1] // 3
        finite = np.isfinite(x).reshape(-1, nf, 3).all(axis=2)  # (n, nf)
        sat = finite & clip.any(axis=1)[:, None]  # (n, nf): some raw axis clipped
        base = acc[:, None] & finite
        flags = [(FLAG_DROPPED if (~acc | ~finite[:, f]).any() else 0)
                 | (FLAG_SATURATED if sat[:, f].any() else 0) for f in range(nf)]
        if not sat.any():
            if nf == 1 or np.array_equal(base[:, 0], base[:, 1]):
                return self._fit(t, x, psi, base[:, 0], tc, flags)
            return tuple(self._fit(t, x[:, 3 * f:3 * f + 3], psi, base[:, f], tc, flags[f:f + 1])[0]
                         for f in range(nf))
        out = []
        for f in range(nf):
            c = slice(3 * f, 3 * f + 3)
            if self._raw[f]:
                out.append(self._fit_axes(t, x[:, c], psi, base[:, f], clip, tc, flags[f]))
            else:
                out.append(self._fit(t, x[:, c], psi, base[:, f] & ~sat[:, f], tc, flags[f:f + 1])[0])
        return tuple(out)

    def _fit_axes(self, t: np.ndarray, x: np.ndarray, psi: np.ndarray, base: np.ndarray,
                  clip: np.ndarray, tc: int, flags: int) -> WindowedDemod:
        """One raw (M-frame) window with clipped samples: each axis fitted on its own
        unclipped samples among ``base`` (n,); clip (n, 3). An axis keeping fewer than
        ``min_axis_fill`` of ``base``, or whose fit on them inflates the tones' variance
        beyond ``MAX_AXIS_INFLATION``, is lost (axes False, z and cov zero)."""
        m = 2 * self.nc
        nb = int(base.sum())
        if nb < self.min_fill * self.expected:
            flags |= FLAG_FEW
        z = np.zeros((self.nc, 3), complex)
        cov = np.zeros((3, m, m))
        sigma = np.zeros(3)
        axes = np.zeros(3, bool)
        sl = (np.zeros((self.nc, 3), complex), np.zeros((3, m, m)),
              np.zeros((3, m, m))) if self.slope else ()
        n_max, stuck, fl = 0, True, flags
        groups: dict[bytes, list[int]] = {}
        for a in range(3):
            use = base & ~clip[:, a]
            if use.sum() >= self.min_axis_fill * max(nb, 1):
                groups.setdefault(use.tobytes(), []).append(a)
        for key, ax in groups.items():
            use = np.frombuffer(key, dtype=bool)
            cols = [ax[j % len(ax)] for j in range(3)]  # the group's axes, padded to three
            wd = self._fit(t, x[:, cols], psi, use, tc, [flags], fill_ref=0.0)[0]
            if wd.n[0] <= m + (m if self.slope else 0) + self.order + 2:
                continue
            ref = self.sigma_expected**2 * 2.0 / self.expected  # a whole window's tone variance
            for j, a in enumerate(ax):
                if not np.all(np.isfinite(wd.z[0][:, j])) or (
                        np.diag(wd.cov[0][j]).max() > MAX_AXIS_INFLATION * ref):
                    continue  # ill-conditioned on the kept samples: the axis is lost
                z[:, a], cov[a], sigma[a], axes[a] = wd.z[0][:, j], wd.cov[0][j], wd.sigma[0][j], True
                if sl:
                    sl[0][:, a], sl[1][a], sl[2][a] = wd.dz[0][:, j], wd.cov_dz[0][j], wd.cov_zdz[0][j]
            n_max = max(n_max, int(wd.n[0]))
            fl |= int(wd.flags[0]) & ~FLAG_STUCK
            stuck &= bool(wd.flags[0] & FLAG_STUCK)
        if stuck and axes.any():
            fl |= FLAG_STUCK
        return WindowedDemod(np.array([tc]), z[None], cov[None], sigma[None], np.array([n_max]),
                             np.array([fl], np.uint16), axes[None], *(a[None] for a in sl))

    def _fit(self, t: np.ndarray, x: np.ndarray, psi: np.ndarray, use: np.ndarray, tc: int,
             flags: list[int], fill_ref: float | None = None,
             curved: bool = False) -> tuple[WindowedDemod, ...]:
        """LS fit of one window's samples ``use`` for the frames in x's columns (n, 3 nf) [T]
        sharing them: one design matrix A and one QR; per frame, its spike removal (which
        refits that frame alone) and its residual statistics. ``fill_ref``: the sample count
        the FEW flag is judged against (default ``min_fill`` x the expected count).
        ``curved``: the tones' amplitudes also get a u^2 term (see ``ls_amplitude_curvature``;
        a frame RESIDUAL-flagged without it is refitted so)."""
        few = self.min_fill * self.expected if fill_ref is None else fill_ref
        m = 2 * self.nc
        ms = (2 * m if curved else m) if self.slope else 0  # amplitude slope (and u^2) columns
        k = m + ms + self.order + 1
        n = int(use.sum())
        if n < few or n <= k + 1:
            flags = [f | FLAG_FEW for f in flags]
            if n <= k + 1:
                sl = (np.zeros((self.nc, 3), complex), np.zeros((3, m, m)),
                      np.zeros((3, m, m))) if ms else ()
                return tuple(one_window(tc, np.zeros((self.nc, 3), complex), np.zeros((3, m, m)),
                                     np.zeros(3), n, f, *sl, fitted=False) for f in flags)
        tt, xx, pp = t[use], x[use], psi[use]
        trel = (tt - self.t0_ns).astype(float) * 1e-9
        if self.regularise:
            trel = self._regular(tt, trel)
        theta = 2.0 * np.pi * trel[:, None] * self.f[None, :] + pp
        u = (tt - tc).astype(float) / (0.5 * self.win_ns)
        A = np.empty((n, k))
        A[:, 0:m:2] = np.sin(theta)
        A[:, 1:m:2] = np.cos(theta)
        if ms:  # linearly varying amplitudes; the centre value (u = 0) stays coefficient 0..m
            A[:, m:2 * m] = A[:, :m] * u[:, None]
            if curved:
                A[:, 2 * m:3 * m] = A[:, :m] * (u * u)[:, None]
        legendre_columns(u, A[:, m + ms:])
        coef, rinv = lstsq_qr(A, xx)  # (k, 3 nf), R^-1 (k, k)
        res = xx - A @ coef
        s2 = np.sum(res**2, axis=0) / (n - k)  # (3 nf,)
        spiky = self._outliers(res, np.ones(n, bool))  # (n, nf)
        mt = 2 * m if ms else m  # the tone (and amplitude-slope) columns
        ata_inv = (rinv @ rinv.T)[:mt, :mt]  # (A^T A)^-1 of the tone (and slope) columns
        out = []
        for f, fl in enumerate(flags):
            c = slice(3 * f, 3 * f + 3)
            keep = self._spikes(A, xx[:, c], res[:, c], k, spiky[:, f]) if spiky[:, f].any() \
                else None
            if keep is None:
                out.append(self._stats(tc, coef[:, c], s2[c], ata_inv, n, fl))
                continue
            # isolated spikes: one LS fit spreads a spike over the window; drop and refit
            fl |= FLAG_OUTLIERS
            nk = int(keep.sum())
            if nk < few:
                fl |= FLAG_FEW
            coef2, rinv2 = lstsq_qr(A[keep], xx[keep, c])
            s2_2 = np.sum((xx[keep, c] - A[keep] @ coef2) ** 2, axis=0) / (nk - k)
            out.append(self._stats(tc, coef2, s2_2, (rinv2 @ rinv2.T)[:mt, :mt], nk, fl))
        if self.curvature and not curved and any(o.flags[0] & FLAG_RESIDUAL for o in out):
            # the field changed faster than linearly (rising into the near field): refit
            # with a u^2 amplitude term; the flagged frames take that fit (its own residual
            # decides its flag)
            redo = self._fit(t, x, psi, use, tc, flags, fill_ref, curved=True)
            out = [r if o.flags[0] & FLAG_RESIDUAL and r.axes.all() else o
                   for o, r in zip(out, redo, strict=True)]
        return tuple(out)

    def _stats(self, tc: int, coef: np.ndarray, s2: np.ndarray, ata_inv: np.ndarray, n: int,
               flags: int) -> WindowedDemod:
        """One frame's window from its coefficients (k, 3), residual variance per axis s2
        (3,) [T^2] and (A^T A)^-1 restricted to the tone (and amplitude-slope) columns."""
        m = 2 * self.nc
        sigma = np.sqrt(s2)
        var = s2 if self.noise_std is None else np.full(3, self.noise_std**2)
        cov = var[:, None, None] * ata_inv[None, :m, :m]
        z = (coef[0:m:2] + 1j * coef[1:m:2])  # (nc, 3)
        smax = float(sigma.max())
        if smax > self.residual_factor * self.sigma_expected:
            flags |= FLAG_RESIDUAL
        if smax < self.stuck_factor * self.sigma_expected:  # (every axis)
            flags |= FLAG_STUCK
        sl = ()
        if self.slope:  # the slope columns follow the tones in the same (Re, Im) order
            sl = (coef[m:2 * m:2] + 1j * coef[m + 1:2 * m:2],
                  var[:, None, None] * ata_inv[None, m:, m:], var[:, None, None] * ata_inv[None, :m, m:])
        return one_window(tc, z, cov, sigma, n, flags, *sl)

    def _regular(self, tt: np.ndarray, trel: np.ndarray) -> np.ndarray:
        """Dive-relative times [s] of one window's samples: the line through stamp vs.
        sample index when the stamps scatter little about it (``regularise_stamps``)."""
        d = (tt - tt[0]).astype(float)
        n = len(d)
        if n < 3:
            return trel
        if round(d[-1] / self.T_ns) == n - 1:  # no sample lost: the index is the count
            k, tol = np.arange(n, dtype=float), 0.5
        else:
            k, tol = np.round(d / self.T_ns), 0.25
            if np.any(np.diff(k) < 1):
                return trel
        A = np.stack([np.ones_like(k), k], axis=1)
        coef, *_ = np.linalg.lstsq(A, d, rcond=None)
        res = d - A @ coef
        if np.sqrt(np.mean(res**2)) >= tol * self.T_ns or abs(coef[1] / self.T_ns - 1) > 0.01:
            return trel
        return trel - res * 1e-9

    def _outliers(self, res: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """(n, nf) outliers per frame among the kept samples: a residual res (n, 3 nf) [T]
        above ``outlier_sigma`` x max(expected noise, robust (MAD) scale of the kept
        samples' residuals, per axis) on some axis of that frame."""
        a = np.abs(res)
        scale = np.maximum(1.4826 * median0(a[keep]), self.sigma_expected)
        return keep[:, None] & (a > self.outlier_sigma * scale).reshape(len(a), -1, 3).any(axis=2)

    def _spikes(self, A: np.ndarray, xx: np.ndarray, res: np.ndarray, k: int, out: np.ndarray,
                max_iter: int = 4) -> np.ndarray | None:
        """Mask of one frame's samples (xx (n, 3)) to keep after removing isolated spikes,
        or None (too many: the window is then judged as is). ``out``: the outliers of the
        first fit (:meth:`_outliers`, not all False). A spike spreads over the whole first
        fit, so the samples are dropped a few at a time, largest first, refitting between."""
        n = len(xx)
        keep = np.ones(n, bool)
        for it in range(max_iter):
            if it:
                out = self._outliers(res, keep)[:, 0]
            if not out.any():
                break
            if (~keep | out).sum() > self.max_outliers * n or (keep & ~out).sum() <= k + 1:
                return None
            keep &= ~out
            res = xx - A @ lstsq_qr(A[keep], xx[keep])[0]
        return None if keep.all() else keep


def clipped_samples(x: np.ndarray, level: float) -> np.ndarray:
    """(n, 3) bool: the samples x (n, 3) [T] at the sensor's range (|x| >= level), and a
    single sample between two clipped ones of the same sign on its axis: the coil tones
    (<= 25 Hz at 200 Hz) cannot leave the rail for one sample, an impulse on a clipped
    reading can (it would otherwise enter the fit as an in-range value)."""
    xf = np.where(np.isfinite(x), x, 0.0)
    clip = np.abs(xf) >= level
    if len(x) >= 3:
        rail = np.sign(xf) * clip
        clip[1:-1] |= (rail[:-2] != 0) & (rail[:-2] == rail[2:])
    return clip


def demodulate_windows(cfg: Config, t_ns: np.ndarray, field: np.ndarray,
                       R_HM: np.ndarray | None = None, *, carrier_phase: np.ndarray | None = None,
                       t0_ns: int | None = None, frequencies_hz: np.ndarray | None = None,
                       noise_std: float | None = None) -> WindowedDemod:
    """Whole-dive windowed LS demodulation; identical to streaming pushes plus ``flush``."""
    d = WindowedDemodulator(cfg, t0_ns=t0_ns, frequencies_hz=frequencies_hz,
                            noise_std=noise_std)
    a = d.push(t_ns, field, R_HM, carrier_phase)
    return WindowedDemod.concatenate([a, d.flush()])
