"""Records of a dive into the online smoother as array pushes, with the effect of one push each.

:class:`RecordBatcher` takes the ``(kind, record)`` pairs of
:class:`~emfusion.io.dive_reader.DiveIterator` in arrival order and hands IMU and
magnetometer samples to :class:`~emfusion.smoother.online.OnlineSmoother` as
``push_imu_batch`` / ``push_mag_batch`` chunks (one call per chunk instead of one per
sample: ``emfusion run`` pushes 400 samples a second). A chunk ends where a per-sample push
would do more than buffer: at the IMU sample reaching the next keyframe or output stamp
(the smoother's ``t_next``) and at the magnetometer sample filling the front end's buffer.
Other records (pressure, image, camera info) are pushed as they come: they neither read
the sample buffers nor change when samples are passed on, and keyframes and updates happen
only at those two points, so buffering samples across them changes nothing. The smoother
thus sees the same samples buffered at each point where it acts, in the same order of
events, as with :meth:`OnlineSmoother.push` per record, and gives the same estimates; no
estimate uses a sample stamped after it (a chunk never reaches past the sample that makes
an estimate due).
"""

from __future__ import annotations

import numpy as np

# the magnetometer buffer length at which OnlineSmoother.push_mag passes samples on
MAG_FEED_AT = 200


class RecordBatcher:
    """Buffers IMU and magnetometer records for ``sm`` (an OnlineSmoother); call
    :meth:`flush` after the last record (before ``sm.finish()``)."""

    def __init__(self, sm) -> None:
        self.sm = sm
        self._state = sm.state
        self._feed = sm.feed
        self._it: list[int] = []
        self._ig: list[np.ndarray] = []
        self._ia: list[np.ndarray] = []
        self._mt: list[int] = []
        self._mf: list[np.ndarray] = []
        self.n_chunks = 0  # array pushes made

    def push(self, kind: str, rec) -> None:
        """One record of the given kind (as :meth:`OnlineSmoother.push`)."""
        if kind == "imu":
            self._it.append(rec.t_ns)
            self._ig.append(rec.gyro)
            self._ia.append(rec.accel)
            if rec.t_ns >= self._state.t_next:  # may make a keyframe or an estimate
                self._flush(mag_first=True)
        elif kind == "mag":
            self._mt.append(rec.t_ns)
            self._mf.append(rec.field)
            if self._feed is not None and len(self._feed.mag) + len(self._mt) >= MAG_FEED_AT:
                self._flush(mag_first=False)  # push_mag passes the buffer on from here
        else:  # pressure, image, camera info: they do not read the sample buffers
            self.sm.push(kind, rec)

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
        if self._it:
            t = np.array(self._it, np.int64)
            g, a = np.array(self._ig, float), np.array(self._ia, float)
            self._it, self._ig, self._ia = [], [], []
            self.n_chunks += 1
            self.sm.push_imu_batch(t, g, a)

    def _push_mag(self) -> None:
        if self._mt:
            t, f = np.array(self._mt, np.int64), np.array(self._mf, float)
            self._mt, self._mf = [], []
            self.n_chunks += 1
            self.sm.push_mag_batch(t, f)
