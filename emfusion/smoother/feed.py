"""Inputs of the online smoother from a streaming front end: sample buffering, window screening.

:class:`FrontendFeed` buffers gyro and magnetometer samples and passes them to the front end
in chunks (its windows do not depend on the chunking), hands it the handshake once the
magnetometer stream passes the handshake stamp, and returns the field windows it produced.
:func:`window_valid` decides which coils of a window can give factors.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from emfusion.errors import ArgumentError
from emfusion.frontend.windows import FLAG_FEW, FLAG_RESIDUAL

log = logging.getLogger(__name__)
_INT64_MIN = int(np.iinfo(np.int64).min)
# window flags that no covariance inflation can repair (clipped samples are not: the front
# end drops them per axis, and a lost axis carries measurements.CLIPPED_VAR)
_HARD = FLAG_FEW


def floats(v, n: int | None = None) -> tuple:
    """One sample's values as a tuple of Python floats (fast path for a 1-D float array);
    ``n``: reshaped to n values first (ValueError otherwise, as ``np.reshape``)."""
    if isinstance(v, np.ndarray) and v.dtype == np.float64 and v.ndim == 1 and (n is None or len(v) == n):
        return tuple(v.tolist())
    if n is not None:
        return tuple(np.asarray(v, dtype=float).reshape(n).tolist())
    return tuple(map(float, v))


def window_valid(fm, w: int, residual_windows: bool) -> tuple[np.ndarray, bool]:
    """(valid coils (n,) bool, True if only usable as a residual-flagged window) of window w.

    A window flagged only for a high fit residual (the field changed within the window:
    fast rise near the beacon) still has a centre value good to ~0.5 %, which the relative
    model-error floor covers; with ``residual_windows`` its finite coils are used.
    """
    valid = np.asarray(fm.valid[w])
    flags = int(fm.flags[w])
    if np.any(valid) or not residual_windows or flags & _HARD or not flags & FLAG_RESIDUAL:
        return valid, False
    c = np.asarray(fm.cov[w])
    valid = (np.all(np.isfinite(fm.b[w]), axis=1) & np.all(np.isfinite(c), axis=(1, 2))
             & (np.einsum("nii->ni", np.nan_to_num(c)) > 0).all(axis=1))
    return valid, True


class SampleBuffer:
    """Stamped 3-vectors (int64 ns, values) in arrival order, added one at a time
    (:meth:`append`, Python values) or as arrays (:meth:`extend`, copied), handed on as one
    pair of arrays by :meth:`take`."""

    def __init__(self) -> None:
        self._parts: list[tuple[np.ndarray, np.ndarray]] = []
        self._rows: list[tuple[int, tuple]] = []  # single samples since the last array part
        self._n = 0
        self.last_t: int | None = None  # newest stamp [ns]

    def append(self, t_ns: int, v: tuple) -> None:
        self._rows.append((t_ns, v))
        self._n += 1
        self.last_t = t_ns

    def extend(self, t_ns: np.ndarray, v: np.ndarray) -> None:
        if len(t_ns):
            self._close()
            self._parts.append((np.array(t_ns, np.int64), np.array(v, float).reshape(-1, 3)))
            self._n += len(t_ns)
            self.last_t = int(t_ns[-1])

    def _close(self) -> None:
        if self._rows:
            self._parts.append((np.array([r[0] for r in self._rows], np.int64),
                                np.array([r[1] for r in self._rows], float).reshape(-1, 3)))
            self._rows = []

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """All buffered samples, (n,) [ns] and (n, 3), oldest first; the buffer is emptied."""
        self._close()
        parts, self._parts, self._n = self._parts, [], 0
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def __len__(self) -> int:
        return self._n


class FrontendFeed:
    """Chunked gyro (rad/s, B) and magnetometer (T, M) samples into ``frontend``.

    A front end with a ``window_ns`` attribute (windows on the absolute grid of multiples of
    it, completed by the first later sample, as :class:`~emfusion.frontend.pipeline.FieldFrontend`)
    gets the samples only once they reach into a new window (or ``max_buffer`` samples
    are buffered): the same windows at the same calls, with a fifth of the per-push cost.
    Samples are added to :attr:`imu` and :attr:`mag` (:class:`SampleBuffer`).
    """

    def __init__(self, frontend, handshake, t0_ns: int, max_buffer: int = 400) -> None:
        self.fe = frontend
        self.hs = handshake
        self.t0 = int(t0_ns)
        self.imu = SampleBuffer()
        self.mag = SampleBuffer()
        self.win = getattr(frontend, "window_ns", None)
        self.max_buffer = max_buffer
        self._wid: int | None = None  # window of the last magnetometer sample passed on

    def _due(self) -> bool:
        """True if the buffered samples may complete a window (or the buffer is full)."""
        if not self.win or getattr(self.fe, "hs", True) is None or len(self.mag) >= self.max_buffer:
            return True
        return self._wid is None or self.mag.last_t // self.win != self._wid

    def feed(self, force: bool = False) -> list:
        """Pass the buffered samples on when due (or ``force``); returns the field windows
        produced (possibly [])."""
        fe, out = self.fe, []
        if not (self.mag or self.imu) or not (force or (self.mag and self._due())):
            return out
        if self.imu:
            fe.push_imu(*self.imu.take())
        if self.mag:
            t, b = self.mag.take()
            if getattr(fe, "hs", True) is None and t[-1] >= self.t0:
                pre = t < self.t0
                if pre.any():
                    fe.push_mag(t[pre], b[pre])
                out.append(fe.set_handshake(self.hs))
                t, b = t[~pre], b[~pre]
            if len(t):
                if self.win:
                    self._wid = int(t[-1]) // self.win
                out.append(fe.push_mag(t, b))
        return [fm for fm in out if fm is not None and len(fm)]

    def flush(self) -> list:
        """Everything buffered, then the front end's last window."""
        out = self.feed(force=True)
        if getattr(self.fe, "hs", True) is not None:
            fm = self.fe.flush()
            if fm is not None and len(fm):
                out.append(fm)
        return out


def sight_markers(frame, cfg, camera_info):
    """Body pose in the dock from one camera frame (:func:`emfusion.frontend.aruco.body_in_dock`),
    or None (no markers, or a frame that cannot be decoded: logged, never raised)."""
    from emfusion.frontend.aruco import body_in_dock, observe_frame

    try:
        obs = observe_frame(frame, cfg, camera_info)
    except Exception as exc:  # noqa: BLE001 a bad frame must not stop the smoother
        log.warning("camera frame at %d ns skipped: %s", int(frame.t_ns), exc)
        return None
    return None if obs is None else body_in_dock(obs, cfg)


class ImuBuffer:
    """IMU samples (int64 ns, gyro rad/s, accel m/s^2, frame B) in growable NumPy arrays:
    per-sample :meth:`append` or chunk :meth:`extend`; :meth:`arrays` are views."""

    def __init__(self, capacity: int = 1024) -> None:
        self.t = np.zeros(capacity, np.int64)
        self.g = np.zeros((capacity, 3))
        self.a = np.zeros((capacity, 3))
        self.n = 0

    def _reserve(self, m: int) -> None:
        if self.n + m > len(self.t):
            cap = max(2 * len(self.t), self.n + m)
            for name in ("t", "g", "a"):
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], old.dtype)
                new[:self.n] = old[:self.n]
                setattr(self, name, new)

    def append(self, t: int, g, a) -> None:
        self._reserve(1)
        self.t[self.n] = t
        self.g[self.n] = g
        self.a[self.n] = a
        self.n += 1

    def extend_from(self, t_min: int, t: np.ndarray, g: np.ndarray, a: np.ndarray) -> bool:
        """:meth:`extend` with the samples stamped >= t_min (t increasing); True if any."""
        if len(t) and t[0] < t_min:
            keep = t >= t_min
            t, g, a = t[keep], g[keep], a[keep]
        if len(t):
            self.extend(t, g, a)
        return bool(len(t))

    def extend(self, t: np.ndarray, g: np.ndarray, a: np.ndarray) -> None:
        m = len(t)
        self._reserve(m)
        self.t[self.n:self.n + m] = t
        self.g[self.n:self.n + m] = g
        self.a[self.n:self.n + m] = a
        self.n += m

    def last(self) -> int | None:
        return int(self.t[self.n - 1]) if self.n else None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.t[:self.n], self.g[:self.n], self.a[:self.n]

    def drop_before(self, t_ns: int) -> None:
        """Keep the sample in force at t_ns (the last one stamped <= t_ns) and later ones."""
        j = max(int(np.searchsorted(self.t[:self.n], t_ns, side="right")) - 1, 0)
        if j:
            m = self.n - j
            self.t[:m] = self.t[j:self.n]
            self.g[:m] = self.g[j:self.n]
            self.a[:m] = self.a[j:self.n]
            self.n = m

    def __len__(self) -> int:
        return self.n


def saturated(f: np.ndarray, level: float) -> bool:
    """True if some value of the samples f (n, 3) reaches +-level (one max, no mask)."""
    return bool(len(f)) and float(np.abs(f).max()) >= level


def mag_chunk(t_ns, field, level: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Magnetometer samples as (N,) int64 ns and (N, 3) T, and the stamps of those at the
    sensor's range ``level`` (any axis); raises ArgumentError if the lengths differ."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    f = np.asarray(field, dtype=float).reshape(-1, 3)
    if len(t) != len(f):
        raise ArgumentError(f"push_mag_batch: {len(t)} stamps, {len(f)} field rows")
    with np.errstate(invalid="ignore"):
        return t, f, t[(np.abs(f) >= level).any(axis=1)]


def imu_chunk(t_ns, gyro, accel, last: int | None, counts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMU samples (N,) ns, (N, 3), (N, 3) without the non-finite ones and those not after
    the newest accepted stamp ``last`` (counted in ``counts`` as imu_bad / imu_out_of_order)."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    g, a = np.asarray(gyro, dtype=float).reshape(-1, 3), np.asarray(accel, dtype=float).reshape(-1, 3)
    if len(t) != len(g) or len(t) != len(a):
        raise ArgumentError(f"IMU chunk: {len(t)} stamps, {len(g)} gyro, {len(a)} accel rows")
    lo = last if last is not None else _INT64_MIN
    if len(t) and t[0] > lo and math.isfinite(float(g.sum()) + float(a.sum())) and (
            len(t) == 1 or bool((t[1:] > t[:-1]).all())):
        return t, g, a  # the usual chunk: finite, in order
    ok = np.isfinite(g).all(axis=1) & np.isfinite(a).all(axis=1)
    counts["imu_bad"] += int((~ok).sum())
    t, g, a = t[ok], g[ok], a[ok]
    inc = t > (np.maximum.accumulate(np.concatenate(([lo], t[:-1]))) if len(t) else t)
    counts["imu_out_of_order"] += int((~inc).sum())
    return t[inc], g[inc], a[inc]
