"""Dive files: a :class:`~emfusion.dive.Dive` as ROS 2 messages in an MCAP file.

Topics and types follow the input contract of docs/data-contract.md: MagneticField
(tesla, frame M, frame_id ``mag``), Imu (rad/s and m/s^2 specific force, frame B,
frame_id ``base_link``; orientation used only when ``orientation_covariance[0] != -1``),
CompressedImage (``jpeg``/``png``) or Image on the image topic, CameraInfo, and
FluidPressure (Pa) when the dive has a depth sensor.

Stamps are header stamps (integer ns). Files written here carry log time = publish
time = header stamp, in stamp order. Foreign files may be ordered by log (receive) time
instead: :func:`read_dive` sorts every stream by header stamp, :func:`iter_dive` reorders
within a window and reports what it had to drop. Every dropped or undecodable message is
reported as one line naming the file, topic, stamp and reason.
"""

from __future__ import annotations

import heapq
import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.config import Topics
from emfusion.dive import CameraInfo, Dive, ImageFrame, ImuSamples, MagSamples, PressureSamples
from emfusion.errors import DiveError
from emfusion.io.messages import (
    RawMessage,
    RosMcapReader,
    RosMcapWriter,
    header,
    header_f64_messages,
    stamp_to_ns,
)
from emfusion.io.records import (
    COMPRESSED_FORMATS,
    EXPECTED_TYPES,
    FRAME_IDS,
    KINDS,
    REQUIRED,
    WRITE_RANK,
    BadMessage,
    ImuMsg,
    MagMsg,
    PressureMsg,
    Record,
    same_record,
    to_record,
)
from emfusion.io.stamps import check_stamps

__all__ = ["DiveIterator", "ImuMsg", "MagMsg", "PressureMsg", "Record", "iter_dive",
           "read_dive", "write_dive"]

logger = logging.getLogger(__name__)

class _Converter:
    """Shared by read_dive and iter_dive: topic -> kind, type checks, conversion, reports."""

    def __init__(self, path: str | Path, topics: Topics, on_skip: Callable[[str], None] | None,
                 progress: bool) -> None:
        self.kinds: dict[str, str] = {}
        for kind in KINDS:
            topic = getattr(topics, kind)
            if topic in self.kinds:
                raise DiveError(f"topics.{kind} and topics.{self.kinds[topic]} are both {topic}")
            self.kinds[topic] = kind
        self.topics = topics
        self.reader = RosMcapReader(path, self.kinds, on_issue=on_skip, progress=progress)
        self.path = self.reader.path
        self._checked: set[str] = set()
        self._last: dict[str, int] = {}
        self.counts = dict.fromkeys(KINDS, 0)

    def __iter__(self) -> Iterator[tuple[str, Record]]:
        for raw in self.reader:
            kind = self.kinds[raw.topic]
            if raw.topic not in self._checked:
                if raw.msgtype not in EXPECTED_TYPES[kind]:
                    raise DiveError(
                        f"{self.path}: topic {raw.topic} carries {raw.msgtype}, expected "
                        f"{' or '.join(EXPECTED_TYPES[kind])} (topics.{kind})")
                self._checked.add(raw.topic)
            try:
                rec = to_record(kind, raw)
            except BadMessage as exc:
                self.reader.issue(f"topic {raw.topic}, stamp {_stamp_or_log(raw)}: "
                                  f"{exc.args[0]}; dropped")
                continue
            except Exception as exc:  # noqa: BLE001 wrong field types from a foreign schema
                self.reader.issue(f"topic {raw.topic}, stamp {_stamp_or_log(raw)}: "
                                  f"unusable message ({exc!r}); dropped")
                continue
            last = self._last.get(kind)
            if last is not None and rec.t_ns < last:
                self.reader.issue(f"topic {raw.topic}, stamp {rec.t_ns} ns: arrived after "
                                  f"stamp {last} ns (out of order); re-sorted, kept")
            self._last[kind] = rec.t_ns if last is None else max(last, rec.t_ns)
            self.counts[kind] += 1
            yield kind, rec

    def missing_error(self, kind: str) -> DiveError:
        topic = getattr(self.topics, kind)
        present = ", ".join(f"{t} ({ty})" for t, ty in sorted(self.reader.channels.items()))
        what = ("all its messages were dropped" if topic in self.reader.channels
                else "topic missing")
        text = (f"{self.path}: no usable {kind} messages on topic {topic} ({what}); "
                f"topics present: {present or 'none'}")
        if self.reader.issues:
            text += f"; {len(self.reader.issues)} problems, first: {self.reader.issues[0]}"
        return DiveError(text)

    def duplicate(self, kind: str, rec: Record, kept: Record) -> None:
        how = "identical message" if same_record(rec, kept) else "different values"
        self.reader.issue(f"topic {getattr(self.topics, kind)}, stamp {rec.t_ns} ns: duplicate "
                          f"stamp ({how}); dropped, first kept")


def _stamp_or_log(raw: RawMessage) -> str:
    try:
        return f"{stamp_to_ns(raw.msg.header.stamp)} ns"
    except Exception:  # noqa: BLE001 no usable header
        return f"log time {raw.log_time_ns} ns"


# ------------------------------------------------------------------------- reading

def read_dive(path: str | Path, topics: Topics | None = None, progress: bool = False) -> Dive:
    """Read a dive MCAP into a :class:`Dive` (streams sorted by header stamp).

    Exact duplicate stamps on a topic keep the first message; messages with NaN/inf
    values, undecodable ones and the damage of a truncated file are reported in
    ``Dive.skipped`` (and logged at warning). Raises DiveError when the file is not a
    readable MCAP or lacks usable magnetometer or IMU messages.
    """
    conv = _Converter(path, topics or Topics(), None, progress)
    recs: dict[str, list[Any]] = {k: [] for k in KINDS}
    for kind, rec in conv:
        recs[kind].append(rec)
    stamps = {}
    for kind in ("mag", "imu", "pressure"):  # before sorting: the clock as it arrived
        if recs[kind]:
            topic = getattr(conv.topics, kind)
            stamps[kind] = rep = check_stamps([r.t_ns for r in recs[kind]], topic)
            for msg in rep.messages(str(conv.path)):
                logger.warning("%s", msg)
    for kind in KINDS:
        recs[kind].sort(key=lambda r: r.t_ns)  # stable: first in file order wins a tie
        out: list[Any] = []
        for rec in recs[kind]:
            if out and rec.t_ns == out[-1].t_ns:
                conv.duplicate(kind, rec, out[-1])
            else:
                out.append(rec)
        recs[kind] = out
    for kind in REQUIRED:
        if not recs[kind]:
            raise conv.missing_error(kind)
    mag = MagSamples(np.array([r.t_ns for r in recs["mag"]], dtype=np.int64),
                     np.array([r.field for r in recs["mag"]], dtype=np.float64))
    imu_r = recs["imu"]
    orient = None
    have = [r.orientation is not None for r in imu_r]
    if any(have):
        if not all(have):
            logger.warning("%s: orientation provided by %d of %d IMU messages; rows without "
                           "it are NaN", conv.path, sum(have), len(have))
        nan = np.full(4, np.nan)
        orient = np.array([nan if r.orientation is None else r.orientation for r in imu_r])
    imu = ImuSamples(np.array([r.t_ns for r in imu_r], dtype=np.int64),
                     np.array([r.gyro for r in imu_r], dtype=np.float64),
                     np.array([r.accel for r in imu_r], dtype=np.float64), orient)
    pressure = None
    if recs["pressure"]:
        pressure = PressureSamples(
            np.array([r.t_ns for r in recs["pressure"]], dtype=np.int64),
            np.array([r.pressure_pa for r in recs["pressure"]], dtype=np.float64))
    infos = recs["camera_info"]
    if any(not (np.array_equal(c.K, infos[0].K) and np.array_equal(c.D, infos[0].D))
           for c in infos[1:]):
        logger.warning("%s: camera intrinsics change during the dive; using the first",
                       conv.path)
    return Dive(mag=mag, imu=imu, images=recs["image"], camera_info=infos[0] if infos else None,
                pressure=pressure, source=str(conv.path), skipped=conv.reader.issues,
                stamps=stamps)


class DiveIterator:
    """Records of a dive in global header-stamp order, for online replay.

    Iterating yields ``(kind, record)`` with kind in ``KINDS``. The file is read once,
    sequentially; a reorder buffer of ``reorder_window_ns`` of stamps absorbs messages
    whose file (log-time) order differs from their header-stamp order, as in foreign
    recordings where stamps lag reception. A message older than one already yielded
    (later than the window) and duplicate stamps on a topic are dropped; all problems are
    appended to ``skipped`` and passed to ``on_skip``. For well-formed files the records
    equal those of :func:`read_dive`.
    """

    def __init__(self, path: str | Path, topics: Topics | None = None,
                 on_skip: Callable[[str], None] | None = None,
                 reorder_window_ns: int = 1_000_000_000, progress: bool = False) -> None:
        self._conv = _Converter(path, topics or Topics(), on_skip, progress)
        self.path = self._conv.path
        self.skipped = self._conv.reader.issues
        self.window_ns = int(reorder_window_ns)
        _check_summary(self._conv)

    def __iter__(self) -> Iterator[tuple[str, Record]]:
        conv = self._conv
        heap: list[tuple[int, int, str, Any]] = []
        last_out: dict[str, Any] = {}
        emitted = -(2**63)
        newest = -(2**63)
        seq = 0
        for kind, rec in conv:
            if rec.t_ns < emitted:
                conv.reader.issue(f"topic {getattr(conv.topics, kind)}, stamp {rec.t_ns} ns: "
                                  f"older than already replayed stamp {emitted} ns (beyond "
                                  f"the {self.window_ns} ns reorder window); dropped")
                continue
            heapq.heappush(heap, (rec.t_ns, seq, kind, rec))
            seq += 1
            newest = max(newest, rec.t_ns)
            while heap and heap[0][0] <= newest - self.window_ns:
                emitted, out = self._pop(heap, last_out)
                if out is not None:
                    yield out
        while heap:
            emitted, out = self._pop(heap, last_out)
            if out is not None:
                yield out
        for kind in REQUIRED:
            if conv.counts[kind] == 0:
                raise conv.missing_error(kind)

    def _pop(self, heap: list, last_out: dict) -> tuple[int, tuple[str, Any] | None]:
        t, _, kind, rec = heapq.heappop(heap)
        prev = last_out.get(kind)
        if prev is not None and prev.t_ns == t:
            self._conv.duplicate(kind, rec, prev)
            return t, None
        last_out[kind] = rec
        return t, (kind, rec)


def _check_summary(conv: _Converter) -> None:
    """Fail early when an intact file's summary shows a required topic is missing."""
    from mcap.reader import make_reader

    try:
        with open(conv.path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 no usable summary: the streaming pass reports damage
        return
    if summary is None:
        return
    present = {c.topic for c in summary.channels.values()}
    for kind in REQUIRED:
        if getattr(conv.topics, kind) not in present:
            conv.reader.channels.update({c.topic: summary.schemas[c.schema_id].name
                                         if c.schema_id in summary.schemas else ""
                                         for c in summary.channels.values()})
            raise conv.missing_error(kind)


def iter_dive(path: str | Path, topics: Topics | None = None,
              on_skip: Callable[[str], None] | None = None,
              reorder_window_ns: int = 1_000_000_000) -> DiveIterator:
    """Iterator of ``(kind, record)`` in header-stamp order; see :class:`DiveIterator`."""
    return DiveIterator(path, topics, on_skip, reorder_window_ns)


# ------------------------------------------------------------------------- writing

def _cov(std: float | None) -> list[float]:
    v = 0.0 if std is None else float(std) ** 2  # all zero = "covariance unknown" in ROS
    return [v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v]


def _camera_info_msg(t: int, c: CameraInfo) -> dict[str, Any]:
    K = np.asarray(c.K, dtype=np.float64).reshape(3, 3)
    P = np.hstack([K, np.zeros((3, 1))])
    return {"header": header(t, FRAME_IDS["camera_info"]), "height": int(c.height),
            "width": int(c.width), "distortion_model": c.distortion_model,
            "d": np.asarray(c.D, dtype=np.float64).ravel().tolist(), "k": K.ravel().tolist(),
            "r": np.eye(3).ravel().tolist(), "p": P.ravel().tolist(), "binning_x": 0,
            "binning_y": 0, "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                                    "do_rectify": False}}


def _image_msg(f: ImageFrame) -> tuple[str, dict[str, Any]]:
    hdr = header(f.t_ns, FRAME_IDS["image"])
    if f.format in COMPRESSED_FORMATS:
        return "sensor_msgs/msg/CompressedImage", {"header": hdr, "format": f.format,
                                                   "data": bytes(f.data)}
    if f.height <= 0 or f.width <= 0 or len(f.data) % f.height:
        raise DiveError(f"raw image at stamp {f.t_ns} ns: {len(f.data)} bytes do not make "
                        f"{f.height} rows of width {f.width}")
    return "sensor_msgs/msg/Image", {
        "header": hdr, "height": int(f.height), "width": int(f.width), "encoding": f.format,
        "is_bigendian": 0, "step": len(f.data) // f.height, "data": bytes(f.data)}


def _float_streams(dive: Dive, orient: np.ndarray | None, mag_std: float | None,
                   gyro_std: float | None, accel_std: float | None,
                   p_std: float | None) -> dict[str, tuple[str, list[bytes]]]:
    """CDR bytes of the mag, IMU and pressure messages (Header + float64 fields)."""
    mag, imu = dive.mag, dive.imu
    n = len(imu.t_ns)
    ones = np.ones((len(mag.t_ns), 1))
    mag_vals = np.hstack([mag.field, ones * _cov(mag_std)])
    q = np.zeros((n, 4)) if orient is None else orient.copy()
    q_cov = np.zeros((n, 9))
    missing = ~np.all(np.isfinite(q), axis=1) if orient is not None else np.ones(n, bool)
    q[missing] = 0.0
    q_cov[missing, 0] = -1.0  # ROS: orientation not provided
    ones = np.ones((n, 1))
    imu_vals = np.hstack([q, q_cov, imu.gyro, ones * _cov(gyro_std), imu.accel,
                          ones * _cov(accel_std)])
    out = {"mag": ("sensor_msgs/msg/MagneticField",
                   header_f64_messages(mag.t_ns, FRAME_IDS["mag"], mag_vals)),
           "imu": ("sensor_msgs/msg/Imu",
                   header_f64_messages(imu.t_ns, FRAME_IDS["imu"], imu_vals))}
    if dive.pressure is not None:
        p = np.asarray(dive.pressure.pressure_pa, dtype=np.float64).reshape(-1, 1)
        var = 0.0 if p_std is None else float(p_std) ** 2
        out["pressure"] = ("sensor_msgs/msg/FluidPressure", header_f64_messages(
            dive.pressure.t_ns, FRAME_IDS["pressure"], np.hstack([p, np.full_like(p, var)])))
    return out


def write_dive(path: str | Path, dive: Dive, topics: Topics | None = None, *,
               mag_noise_std: float | None = None, gyro_noise_std: float | None = None,
               accel_noise_std: float | None = None, pressure_noise_std: float | None = None,
               chunk_size: int = 1024 * 1024, compression: str = "zstd",
               enable_crcs: bool = True, progress: bool = False, arrival_order: bool = False) -> None:
    """Write ``dive`` to an MCAP file of ROS 2 messages, all streams in stamp order.

    ``arrival_order``: instead, each stream's messages in their array order, logged at the
    running maximum of their stamps (as a recorder receives a stream whose clock steps
    back: header stamps go back, log times do not).

    Noise standard deviations (T, rad/s, m/s^2, Pa) fill the diagonal covariances; left
    None the covariance is all zero ("unknown"). IMU rows whose orientation is missing
    (``dive.imu.orientation`` None or a non-finite row) get ``orientation_covariance[0] =
    -1``. CameraInfo is written with every image (same stamp) and once at its own stamp
    when that is not an image stamp, so reading back gives the earliest of them. Compressed
    frames ('jpeg'/'png') become CompressedImage, other formats raw Image with that
    encoding. ``chunk_size``, ``compression`` ('zstd', 'lz4', 'none') and ``enable_crcs``
    go to the MCAP writer; smaller chunks lose less to a truncation. The file appears
    atomically (written to ``<path>.part`` first).
    """
    topics = topics or Topics()
    path = Path(path)
    mag, imu = dive.mag, dive.imu
    n_mag, n_imu = len(mag.t_ns), len(imu.t_ns)
    if np.shape(mag.field) != (n_mag, 3) or np.shape(imu.gyro) != (n_imu, 3) \
            or np.shape(imu.accel) != (n_imu, 3):
        raise DiveError(f"{path}: dive arrays have inconsistent shapes")
    orient = None if imu.orientation is None else np.asarray(imu.orientation, np.float64)
    if orient is not None and orient.shape != (n_imu, 4):
        raise DiveError(f"{path}: imu.orientation has shape {orient.shape}, expected ({n_imu}, 4)")
    kinds = {"camera_info": topics.camera_info, "image": topics.image}
    if len({topics.mag, topics.imu, topics.image, topics.camera_info, topics.pressure}) < 5:
        raise DiveError(f"{path}: two streams share one topic in {topics}")

    images = list(dive.images)
    info_stamps: list[int] = []
    if dive.camera_info is not None:
        info_stamps = sorted({int(f.t_ns) for f in images} | {int(dive.camera_info.t_ns)})
    streams = [("camera_info", np.array(info_stamps, np.int64)),
               ("image", np.array([f.t_ns for f in images], np.int64)),
               ("imu", np.asarray(imu.t_ns, np.int64)), ("mag", np.asarray(mag.t_ns, np.int64))]
    if dive.pressure is not None:
        streams.append(("pressure", np.asarray(dive.pressure.t_ns, np.int64)))
    t_all = np.concatenate([s for _, s in streams])
    kind_all = np.concatenate([np.full(len(s), WRITE_RANK[k]) for k, s in streams])
    idx_all = np.concatenate([np.arange(len(s)) for _, s in streams])
    log_all = t_all
    if arrival_order:
        log_all = np.concatenate([np.maximum.accumulate(st) if len(st) else st for _, st in streams])
    order = np.lexsort((idx_all, kind_all, log_all))
    by_rank = {WRITE_RANK[k]: k for k, _ in streams}

    cdr = _float_streams(dive, orient, mag_noise_std, gyro_noise_std, accel_noise_std,
                         pressure_noise_std)
    tmp = path.with_name(path.name + ".part")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(order), desc=f"write {path.name}", unit="msg", leave=False)
    try:
        with RosMcapWriter(tmp, chunk_size, compression, enable_crcs) as w:
            for j in order:
                kind, i, t = by_rank[int(kind_all[j])], int(idx_all[j]), int(t_all[j])
                lt = int(log_all[j])
                if kind in cdr:
                    msgtype, data = cdr[kind]
                    w.write_cdr(getattr(topics, kind), msgtype, data[i], lt)
                elif kind == "image":
                    msgtype, msg = _image_msg(images[i])
                    w.write(kinds["image"], msgtype, msg, lt)
                else:
                    w.write(kinds["camera_info"], "sensor_msgs/msg/CameraInfo",
                            _camera_info_msg(t, dive.camera_info), lt)
                if bar is not None:
                    bar.update()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    logger.info("%s: wrote %d messages", path, len(order))
