"""Records of a dive into the online smoother as array pushes, with the effect of one push each.

:class:`RecordBatcher` takes the records of :class:`~emfusion.io.dive_reader.DiveIterator`
in arrival order, one at a time (:meth:`~RecordBatcher.push`) or as the reader's groups
(:meth:`~RecordBatcher.push_group`), and hands IMU and magnetometer samples to
:class:`~emfusion.smoother.online.OnlineSmoother` as ``push_imu_batch`` / ``push_mag_batch``
chunks (one call per chunk instead of one per sample: ``emfusion run`` pushes 400 samples a
second). A chunk ends where a per-sample push would do more than buffer: at the IMU sample
reaching the next keyframe or output stamp (the smoother's ``t_next``) and at the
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
        self._imu = _Pending(2)
        self._mag = _Pending(1)
        self.n_chunks = 0  # array pushes made

    def push(self, kind: str, rec) -> None:
        """One record of the given kind (as :meth:`OnlineSmoother.push`)."""
        if kind == "imu":
            self._imu.add_row(rec.t_ns, rec.gyro, rec.accel)
            if rec.t_ns >= self._state.t_next:  # may make a keyframe or an estimate
                self._flush(mag_first=True)
        elif kind == "mag":
            self._mag.add_row(rec.t_ns, rec.field)
            if self._mag_room() <= 0:
                self._flush(mag_first=False)  # push_mag passes the buffer on from here
        else:  # pressure, image, camera info: they do not read the sample buffers
            self.sm.push(kind, rec)

    def push_group(self, g, start: int = 0, keep=None) -> int:
        """Records ``start:`` of a :class:`~emfusion.io.dive_reader.Group`, as :meth:`push`
        of each in order; ``keep(kind, record)`` may refuse records of other kinds than IMU
        and magnetometer. Returns the number of records pushed."""
        t, code = g.t, g.code
        n = len(t)
        if start >= n:
            return 0
        imu_pos = np.flatnonzero(code == _IMU)
        mag_pos = np.flatnonzero(code == _MAG)
        other = np.flatnonzero((code != _IMU) & (code != _MAG))
        pushed = 0
        i = start
        while i < n:
            j = int(other[np.searchsorted(other, i)]) if len(other) and other[-1] >= i else n
            # the IMU sample reaching t_next, the magnetometer sample filling the buffer
            a = int(np.searchsorted(imu_pos, max(i, int(np.searchsorted(t, self._state.t_next)))))
            cut_imu = int(imu_pos[a]) if a < len(imu_pos) else n
            m0 = int(np.searchsorted(mag_pos, i))
            k = m0 + max(self._mag_room() - 1, 0)
            cut_mag = int(mag_pos[k]) if k < len(mag_pos) else n
            cut = min(cut_imu, cut_mag, j)
            end = cut + 1 if cut < j else j  # samples [i, end)
            self._take(g, imu_pos, mag_pos, i, end)
            pushed += end - i
            if cut == cut_imu and cut < j:
                self._flush(mag_first=True)
            elif cut == cut_mag and cut < j:
                self._flush(mag_first=False)
            elif j < n:
                rec = g.record(j)
                kind = g.kind(j)
                if keep is None or keep(kind, rec):
                    self.sm.push(kind, rec)
                    pushed += 1
                end = j + 1
            i = end
        return pushed

    def _take(self, g, imu_pos, mag_pos, i: int, end: int) -> None:
        """Buffer the samples at positions [i, end) of group g."""
        for pos, buf, cols in ((imu_pos, self._imu, ("gyro", "accel")), (mag_pos, self._mag, ("field",))):
            p = pos[np.searchsorted(pos, i):np.searchsorted(pos, end)]
            if len(p):
                buf.add(g.t[p], *(g.column(p, c) for c in cols))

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
