"""Records of a dive into the online smoother as array pushes, with the effect of one push each.

:class:`RecordBatcher` takes the records of :class:`~emfusion.io.dive_stream.DiveIterator`
in arrival order, one at a time (:meth:`~RecordBatcher.push`) or as the reader's groups
(:meth:`~RecordBatcher.push_group`), and hands IMU and magnetometer samples to
:class:`~emfusion.smoother.online.OnlineSmoother` as ``push_imu_batch`` / ``push_mag_batch``
chunks (one call per chunk instead of one per sample: ``emfusion run`` pushes 400 samples a
second). A chunk ends where a per-sample push would do more than buffer: at the IMU sample
making the next keyframe or output stamp (the smoother's ``t_next`` plus its ``wait_ns``) and at the
magnetometer sample filling the front end's buffer. Other records (pressure, image, camera
info) are pushed as they come: they neither read the sample buffers nor change when samples
are passed on, and keyframes and updates happen only at those two points, so buffering
samples across them changes nothing. The smoother thus sees the same samples buffered at
each point where it acts, in the same order of events, as with :meth:`OnlineSmoother.push`
per record, and gives the same estimates; no estimate uses a sample stamped after it (a
chunk never reaches past the sample that makes an estimate due).
"""

from __future__ import annotations

import numpy as np

from emfusion.io.records import KINDS

# the magnetometer buffer length at which OnlineSmoother.push_mag passes samples on
MAG_FEED_AT = 200
_IMU, _MAG = KINDS.index("imu"), KINDS.index("mag")


class _Pending:
    """Buffered samples of one kind: single records and array parts, in arrival order."""

    def __init__(self, cols: int) -> None:
        self.parts: list[tuple] = []  # (t (n,), col (n, 3), ...) arrays
        self.rows: list[list] = [[] for _ in range(cols + 1)]  # stamps, then each column
        self.n = 0

    def add_row(self, *v) -> None:
        for lst, x in zip(self.rows, v, strict=True):
            lst.append(x)
        self.n += 1

    def add(self, *arrays) -> None:
        if len(arrays[0]):
            self._close()
            self.parts.append(arrays)
            self.n += len(arrays[0])

    def _close(self) -> None:
        if self.rows[0]:
            self.parts.append((np.array(self.rows[0], np.int64),
                               *(np.array(c, float) for c in self.rows[1:])))
            self.rows = [[] for _ in self.rows]

    def take(self) -> tuple | None:
        if not self.n:
            return None
        self._close()
        parts, self.parts, self.n = self.parts, [], 0
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate(c) for c in zip(*parts, strict=True))


class RecordBatcher:
    """Buffers IMU and magnetometer records for ``sm`` (an OnlineSmoother); call
    :meth:`flush` after the last record (before ``sm.finish()``)."""

    def __init__(self, sm) -> None:
        self.sm = sm
        self._state = sm.state
        self._feed = sm.feed
        self._wait = sm.wait_ns  # the IMU sample at t_next + wait makes the stamp t_next
        self._imu = _Pending(2)
        self._mag = _Pending(1)
        self.n_chunks = 0  # array pushes made

    def push(self, kind: str, rec) -> None:
        """One record of the given kind (as :meth:`OnlineSmoother.push`)."""
        if kind == "imu":
            self._imu.add_row(rec.t_ns, rec.gyro, rec.accel)
            if rec.t_ns >= self._state.t_next + self._wait:  # may make a keyframe or an estimate
                self._flush(mag_first=True)
        elif kind == "mag":
            self._mag.add_row(rec.t_ns, rec.field)
            if self._mag_room() <= 0:
                self._flush(mag_first=False)  # push_mag passes the buffer on from here
        else:  # pressure, image, camera info: they do not read the sample buffers
            self.sm.push(kind, rec)

    def push_group(self, g, start: int = 0, keep=None) -> int:
        """Records ``start:`` of a :class:`~emfusion.io.dive_stream.Group`, as :meth:`push`
        of each in order; ``keep(kind, record)`` may refuse records of other kinds than IMU
        and magnetometer. Returns the number of records pushed."""
        code = g.code[start:]
        n = len(code)
        if not n:
            return 0
        ip = np.flatnonzero(code == _IMU)  # positions (from start) of each kind
        mp = np.flatnonzero(code == _MAG)
        op = np.flatnonzero((code != _IMU) & (code != _MAG))
        # the group's samples as arrays once; chunks are slices of them
        it = g.t[start:][ip]
        imu = (it, g.column(ip + start, "gyro"), g.column(ip + start, "accel")) if len(ip) else ()
        mag = (g.t[start:][mp], g.column(mp + start, "field")) if len(mp) else ()
        ni, nm, no = len(ip), len(mp), len(op)
        pushed = ai = mi = oi = 0
        i = 0
        while i < n:
            j = int(op[oi]) if oi < no else n  # the next record of another kind
            # the IMU sample reaching t_next, the magnetometer sample filling the buffer
            a = max(ai, int(np.searchsorted(it, self._state.t_next + self._wait))) if ai < ni else ni
            cut_imu = int(ip[a]) if a < ni else n
            k = mi + max(self._mag_room() - 1, 0)
            cut_mag = int(mp[k]) if k < nm else n
            cut = min(cut_imu, cut_mag, j)
            end = cut + 1 if cut < j else j  # samples [i, end)
            a_end = int(np.searchsorted(ip, end)) if ai < ni else ai
            m_end = int(np.searchsorted(mp, end)) if mi < nm else mi
            if a_end > ai:
                self._imu.add(*(c[ai:a_end] for c in imu))
            if m_end > mi:
                self._mag.add(*(c[mi:m_end] for c in mag))
            pushed += end - i
            ai, mi = a_end, m_end
            if cut < j:
                self._flush(mag_first=cut == cut_imu)
            elif j < n:
                rec, kind = g.record(start + j), g.kind(start + j)
                if keep is None or keep(kind, rec):
                    self.sm.push(kind, rec)
                    pushed += 1
                end, oi = j + 1, oi + 1
            i = end
        return pushed

    def _mag_room(self) -> int:
        """Magnetometer samples that can still be buffered before push_mag passes them on."""
        if self._feed is None:
            return 1 << 62
        return MAG_FEED_AT - len(self._feed.mag) - self._mag.n

    def flush(self) -> None:
        """Push the buffered samples."""
        self._flush(mag_first=True)

    def _flush(self, mag_first: bool) -> None:
        # the samples of the other kind arrived before the one that ends the chunk: at an
        # IMU trigger the magnetometer samples go first, at a magnetometer trigger the IMU's
        if mag_first:
            self._push_mag()
            self._push_imu()
        else:
            self._push_imu()
            self._push_mag()

    def _push_imu(self) -> None:
        c = self._imu.take()
        if c is not None:
            self.n_chunks += 1
            self.sm.push_imu_batch(*c)

    def _push_mag(self) -> None:
        c = self._mag.take()
        if c is not None:
            self.n_chunks += 1
            self.sm.push_mag_batch(*c)
