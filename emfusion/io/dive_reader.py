"""The one dive reader: MCAP files, rosbag2 directories (sqlite3 or MCAP storage) and ROS 1
bags, decoded in one sequential pass into the records of the input contract (docs/data-contract.md).

Payloads are read in batches (an MCAP chunk, or a run of bag messages): the contract's
fixed-layout types by the NumPy decoders of :mod:`emfusion.io.cdr` when the channel's
schema has the contract's layout, anything else by the generic decoder, one message at a
time. :func:`read_dive` gives the whole dive as arrays sorted by header stamp;
:class:`~emfusion.io.dive_stream.DiveIterator` streams records in header-stamp order for
online replay, holding only a reorder window and one batch. Every dropped or undecodable message is reported as
one line naming the file, topic, stamp (or log time) and reason.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.config import Topics
from emfusion.dive import Dive, ImuSamples, MagSamples, PressureSamples
from emfusion.errors import DiveError
from emfusion.io.cdr import HEADER_F64, SEQUENTIAL, Truncated, decode_header_f64, decode_sequential
from emfusion.io.messages import RawBatch, RawMessage, RosMcapReader, decode_raw, stamp_to_ns
from emfusion.io.records import (
    EXPECTED_TYPES,
    KINDS,
    REQUIRED,
    BadMessage,
    ImuMsg,
    MagMsg,
    PressureMsg,
    Record,
    same_record,
    to_record,
)
from emfusion.io.stamps import StampReport, check_stamps

__all__ = ["open_recording", "read_dive"]

logger = logging.getLogger(__name__)

_CODE = {k: i for i, k in enumerate(KINDS)}
_ARRAY_KINDS = ("mag", "imu", "pressure")


def open_recording(path: str | Path, topics: set[str], on_issue=None, progress: bool = False):
    """The reader of ``path``: an MCAP file, a rosbag2 directory (or its .db3 / .mcap
    storage file inside one) or a ROS 1 .bag; each has ``batches()`` and ``issues``."""
    p = Path(path)
    if p.suffix == ".bag":
        from emfusion.io.bags import Rosbag1Source

        return Rosbag1Source(p, topics, on_issue)
    if p.is_dir() or p.suffix == ".db3":
        from emfusion.io.bags import Rosbag2Source

        return Rosbag2Source(p, topics, on_issue)
    return RosMcapReader(p, topics, on_issue=on_issue, progress=progress)


@dataclass
class Block:
    """Decoded records of one kind from one batch, in file order. Array kinds keep columns
    (mag: field (n, 3) T; imu: gyro, accel (n, 3), orientation (n, 4) xyzw, NaN rows when
    not provided; pressure: pressure_pa (n,)); image and camera_info keep the records."""

    kind: str
    seq: np.ndarray  # (n,) int64 file order
    t_ns: np.ndarray  # (n,) int64 header stamps
    cols: dict[str, np.ndarray] = field(default_factory=dict)
    items: list = field(default_factory=list)

    def take(self, idx: np.ndarray) -> Block:
        return Block(self.kind, self.seq[idx], self.t_ns[idx],
                     {k: v[idx] for k, v in self.cols.items()},
                     [self.items[i] for i in idx] if self.items else [])

    def record(self, i: int) -> Record:
        """Row ``i`` as a record."""
        t = int(self.t_ns[i])
        if self.kind == "mag":
            return MagMsg(t, self.cols["field"][i])
        if self.kind == "imu":
            q = self.cols["orientation"][i]
            return ImuMsg(t, self.cols["gyro"][i], self.cols["accel"][i],
                          None if np.isnan(q[0]) else q)
        if self.kind == "pressure":
            return PressureMsg(t, float(self.cols["pressure_pa"][i]))
        return self.items[i]


def _concat(kind: str, blocks: list[Block]) -> Block:
    if len(blocks) == 1:
        return blocks[0]
    cols = {k: np.concatenate([b.cols[k] for b in blocks]) for k in blocks[0].cols}
    return Block(kind, np.concatenate([b.seq for b in blocks]),
                 np.concatenate([b.t_ns for b in blocks]), cols,
                 [r for b in blocks for r in b.items])


def _from_records(kind: str, seq: list[int], recs: list[Any]) -> Block:
    t = np.array([r.t_ns for r in recs], np.int64)
    s = np.array(seq, np.int64)
    if kind == "mag":
        return Block(kind, s, t, {"field": np.array([r.field for r in recs]).reshape(-1, 3)})
    if kind == "imu":
        nan = np.full(4, np.nan)
        q = np.array([nan if r.orientation is None else r.orientation for r in recs])
        return Block(kind, s, t, {"gyro": np.array([r.gyro for r in recs]).reshape(-1, 3),
                                  "accel": np.array([r.accel for r in recs]).reshape(-1, 3),
                                  "orientation": q.reshape(-1, 4)})
    if kind == "pressure":
        return Block(kind, s, t, {"pressure_pa": np.array([r.pressure_pa for r in recs],
                                                          np.float64)})
    return Block(kind, s, t, items=list(recs))


def _f64_columns(kind: str, v: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray,
                                                    list[str]]:
    """Columns of Header + float64 messages (values ``v`` (n, count)); the rows' validity
    and reasons, as :func:`emfusion.io.records.to_record` gives them."""
    if kind == "mag":
        f = v[:, 0:3]
        ok = np.isfinite(f).all(axis=1)
        return {"field": f}, ok, ["non-finite magnetic field"]
    if kind == "pressure":
        p = v[:, 0]
        return {"pressure_pa": p}, np.isfinite(p), ["non-finite fluid pressure"]
    q, gyro, accel = v[:, 0:4].copy(), v[:, 13:16], v[:, 25:28]
    ok = np.isfinite(gyro).all(axis=1) & np.isfinite(accel).all(axis=1)
    given = v[:, 4] != -1
    q_ok = np.isfinite(q).all(axis=1)
    q[~given | ~q.any(axis=1)] = np.nan  # not provided, or an all-zero quaternion
    ok2 = ok & (~given | q_ok)
    reasons = np.where(ok, "non-finite orientation",
                       "non-finite angular velocity or linear acceleration")
    return {"gyro": gyro, "accel": accel, "orientation": q}, ok2, list(reasons)


class _Converter:
    """Shared by read_dive and DiveIterator: topic -> kind, type checks, decoding, reports."""

    def __init__(self, path: str | Path, topics: Topics, on_skip: Callable[[str], None] | None,
                 progress: bool) -> None:
        self.kinds: dict[str, str] = {}
        for kind in KINDS:
            topic = getattr(topics, kind)
            if topic in self.kinds:
                raise DiveError(f"topics.{kind} and topics.{self.kinds[topic]} are both {topic}")
            self.kinds[topic] = kind
        self.topics = topics
        self.reader = open_recording(path, set(self.kinds), on_skip, progress)
        self.path = self.reader.path
        self._checked: set[str] = set()
        self._last: dict[str, int] = {}
        self._arrival: dict[str, list[np.ndarray]] = {k: [] for k in _ARRAY_KINDS}
        self.counts = dict.fromkeys(KINDS, 0)

    def drop(self, topic: str, where: str, reason: str) -> None:
        self.reader.issue(f"topic {topic}, stamp {where}: {reason}; dropped")

    def _generic(self, kind: str, batch: RawBatch, rows) -> tuple[list[int], list[Any]]:
        seq, recs = [], []
        for i in rows:
            raw = decode_raw(self.reader, batch, int(i))
            if raw is None:
                continue
            try:
                rec = to_record(kind, raw)
            except BadMessage as exc:
                self.drop(raw.topic, _stamp_or_log(raw), exc.args[0])
                continue
            except Exception as exc:  # noqa: BLE001 wrong field types from a foreign schema
                self.drop(raw.topic, _stamp_or_log(raw), f"unusable message ({exc!r})")
                continue
            seq.append(int(batch.seq[i]))
            recs.append(rec)
        return seq, recs

    def _sequential(self, kind: str, batch: RawBatch) -> tuple[list[int], list[Any], list[int]]:
        ch = batch.channel
        seq, recs, generic = [], [], []
        for i in range(len(batch)):
            log = f"log time {batch.log_time[i]} ns"
            try:
                msg = decode_sequential(ch.msgtype, batch.payload(i), ch.ros1)
            except Truncated as exc:
                self.drop(ch.topic, log, f"truncated payload ({batch.size[i]} bytes): "
                                         f"{exc.args[0]} does not fit")
                continue
            except (ValueError, UnicodeDecodeError):
                generic.append(i)
                continue
            raw = RawMessage(ch.topic, ch.msgtype, int(batch.log_time[i]), msg)
            try:
                recs.append(to_record(kind, raw))
            except BadMessage as exc:
                self.drop(ch.topic, _stamp_or_log(raw), exc.args[0])
                continue
            seq.append(int(batch.seq[i]))
        return seq, recs, generic

    def _fast_f64(self, kind: str, batch: RawBatch) -> tuple[Block | None, list[int]]:
        ch = batch.channel
        res = decode_header_f64(batch.buf, batch.off, batch.size, HEADER_F64[ch.msgtype],
                                ch.ros1)
        generic = []
        for i, why in res.bad:
            if why == "encapsulation":
                generic.append(i)
            else:
                self.drop(ch.topic, f"log time {batch.log_time[i]} ns", why)
        rows = np.flatnonzero(res.ok)
        cols, ok, reasons = _f64_columns(kind, res.values)
        stamp_ok = res.nanosec < 1_000_000_000
        for j in np.flatnonzero(~stamp_ok | ~ok):
            why = (f"invalid header stamp nanosec {res.nanosec[j]}" if not stamp_ok[j]
                   else reasons[j] if len(reasons) > 1 else reasons[0])
            where = f"{res.t_ns[j]} ns" if stamp_ok[j] else f"log time {batch.log_time[rows[j]]} ns"
            self.drop(ch.topic, where, why)
        keep = np.flatnonzero(stamp_ok & ok)
        block = Block(kind, batch.seq[rows[keep]], res.t_ns[keep],
                      {k: np.ascontiguousarray(v[keep]) for k, v in cols.items()})
        return block, generic

    def _decode(self, kind: str, batch: RawBatch) -> Block | None:
        ch = batch.channel
        parts: list[Block] = []
        generic: Any = range(len(batch))
        if ch.fast and ch.msgtype in HEADER_F64:
            block, generic = self._fast_f64(kind, batch)
            parts.append(block)
        elif ch.fast and ch.msgtype in SEQUENTIAL:
            seq, recs, generic = self._sequential(kind, batch)
            if recs:
                parts.append(_from_records(kind, seq, recs))
        if len(generic):
            seq, recs = self._generic(kind, batch, generic)
            if recs:
                parts.append(_from_records(kind, seq, recs))
        parts = [p for p in parts if len(p.seq)]
        if not parts:
            return None
        block = _concat(kind, parts)
        if len(parts) > 1:
            block = block.take(np.argsort(block.seq, kind="stable"))
        return block

    def blocks(self) -> Iterator[list[Block]]:
        """Per batch of the file: one Block per kind, records in file order."""
        for batches in self.reader.batches():
            out = []
            for batch in batches:
                ch = batch.channel
                kind = self.kinds[ch.topic]
                if ch.topic not in self._checked:
                    if ch.msgtype not in EXPECTED_TYPES[kind]:
                        raise DiveError(
                            f"{self.path}: topic {ch.topic} carries {ch.msgtype}, expected "
                            f"{' or '.join(EXPECTED_TYPES[kind])} (topics.{kind})")
                    self._checked.add(ch.topic)
                block = self._decode(kind, batch)
                if block is not None:
                    out.append(block)
            by_kind: dict[str, list[Block]] = {}
            for b in out:
                by_kind.setdefault(b.kind, []).append(b)
            merged = []
            for kind, bs in by_kind.items():
                b = _concat(kind, bs)
                if len(bs) > 1:
                    b = b.take(np.argsort(b.seq, kind="stable"))
                self._order_check(b)
                merged.append(b)
            if merged:
                yield merged

    def _order_check(self, b: Block) -> None:
        """Report records stamped before an earlier record of their kind (file order)."""
        last = self._last.get(b.kind)
        t = b.t_ns
        prev = np.maximum.accumulate(np.concatenate([[t[0] if last is None else last], t]))[:-1]
        topic = getattr(self.topics, b.kind)
        for i in np.flatnonzero(t < prev):
            self.reader.issue(f"topic {topic}, stamp {t[i]} ns: arrived after stamp {prev[i]} "
                              "ns (out of order); re-sorted, kept")
        self._last[b.kind] = int(max(prev[-1], t[-1]))
        self.counts[b.kind] += len(t)
        if b.kind in self._arrival:
            self._arrival[b.kind].append(t)

    def stamp_reports(self) -> dict[str, StampReport]:
        """Stamp health of mag, imu, pressure in arrival order (logged at warning)."""
        out = {}
        for kind, parts in self._arrival.items():
            if parts:
                rep = check_stamps(np.concatenate(parts), getattr(self.topics, kind))
                for msg in rep.messages(str(self.path)):
                    logger.warning("%s", msg)
                out[kind] = rep
        return out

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
    """Read a dive (MCAP, rosbag2 directory or ROS 1 bag) into a :class:`Dive`, streams
    sorted by header stamp.

    Exact duplicate stamps on a topic keep the first message; messages with NaN/inf
    values, undecodable ones and the damage of a truncated file are reported in
    ``Dive.skipped`` (and logged at warning). Raises DiveError when the file is not a
    readable recording or lacks usable magnetometer or IMU messages.
    """
    conv = _Converter(path, topics or Topics(), None, progress)
    parts: dict[str, list[Block]] = {k: [] for k in KINDS}
    for blocks in conv.blocks():
        for b in blocks:
            parts[b.kind].append(b)
    stamps = conv.stamp_reports()  # before sorting: the clock as it arrived
    data: dict[str, Block | None] = {}
    for kind in KINDS:
        if not parts[kind]:
            data[kind] = None
            continue
        b = _concat(kind, parts[kind])
        b = b.take(np.argsort(b.t_ns, kind="stable"))  # stable: first in file order wins a tie
        dup = np.flatnonzero(np.diff(b.t_ns) == 0) + 1
        if len(dup):
            first = dup.copy()
            for j in range(len(dup)):  # the kept record of a run of equal stamps
                first[j] = first[j - 1] if j and dup[j - 1] == dup[j] - 1 else dup[j] - 1
            for i, k in zip(dup.tolist(), first.tolist(), strict=True):
                conv.duplicate(kind, b.record(i), b.record(k))
            b = b.take(np.setdiff1d(np.arange(len(b.t_ns)), dup))
        data[kind] = b
    for kind in REQUIRED:
        if data[kind] is None:
            raise conv.missing_error(kind)
    m, im, pr = data["mag"], data["imu"], data["pressure"]
    mag = MagSamples(m.t_ns, m.cols["field"])
    q = im.cols["orientation"]
    have = ~np.isnan(q[:, 0])
    orient = None
    if have.any():
        if not have.all():
            logger.warning("%s: orientation provided by %d of %d IMU messages; rows without "
                           "it are NaN", conv.path, int(have.sum()), len(have))
        orient = q
    imu = ImuSamples(im.t_ns, im.cols["gyro"], im.cols["accel"], orient)
    pressure = None if pr is None else PressureSamples(pr.t_ns, pr.cols["pressure_pa"])
    infos = [] if data["camera_info"] is None else data["camera_info"].items
    if any(not (np.array_equal(c.K, infos[0].K) and np.array_equal(c.D, infos[0].D))
           for c in infos[1:]):
        logger.warning("%s: camera intrinsics change during the dive; using the first",
                       conv.path)
    images = [] if data["image"] is None else data["image"].items
    return Dive(mag=mag, imu=imu, images=images, camera_info=infos[0] if infos else None,
                pressure=pressure, source=str(conv.path), skipped=conv.reader.issues,
                stamps=stamps)
