"""Reading MCAP files of ROS 2 messages: raw messages and batches (an MCAP chunk's
messages of the wanted topics, payloads undecoded), read sequentially with damage reported
per file (:class:`RosMcapReader`); the message decoders are :mod:`emfusion.io.cdr` and
:mod:`emfusion.io.records`. The writing side is :mod:`emfusion.io.mcap_writer`.

Stamps are integer nanoseconds; a header stamp is ``{'sec': int32, 'nanosec': uint32}``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.errors import DiveError

logger = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000


def stamp_to_ns(t: Any) -> int:
    """Integer nanoseconds of a decoded builtin_interfaces/Time (attribute or dict form)."""
    if isinstance(t, dict):
        return int(t["sec"]) * NS_PER_S + int(t["nanosec"])
    return int(t.sec) * NS_PER_S + int(t.nanosec)


_MAX_LOGGED = 20  # issues logged at warning per file; all are kept in ``issues``
_MAX_CHUNK_BYTES = 2**31
_RECORD = struct.Struct("<BQ")  # opcode, length
_MAGIC = b"\x89MCAP0\r\n"
_SKIPPED = {1, 7, 8, 9, 10, 11, 12, 13, 14, 15}  # header, index, attachment, statistics, ...
_MESSAGE_HEAD = 22  # channel_id u16, sequence u32, log_time u64, publish_time u64


@dataclass
class RawMessage:
    """One decoded ROS 2 message: ``msg`` has attribute access (``msg.header.stamp``)."""

    topic: str
    msgtype: str  # schema name as written in the file, normally 'pkg/msg/Type'
    log_time_ns: int
    msg: Any


def normalise_type(name: str) -> str:
    """'sensor_msgs/Imu' or 'sensor_msgs/msg/Imu' -> 'sensor_msgs/msg/Imu'."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


@dataclass
class Channel:
    """How a topic's payloads are decoded: ``fast`` when its schema has the contract's
    layout (:func:`emfusion.io.cdr.layout_matches`), else ``decode`` (payload bytes ->
    message with attribute access; an Exception when the schema could not be parsed)."""

    topic: str
    msgtype: str  # normalised 'pkg/msg/Type'
    fast: bool
    decode: Any
    ros1: bool = False


@dataclass
class RawBatch:
    """Payloads of one channel, consecutive in a part of the file (one MCAP chunk)."""

    channel: Channel
    buf: np.ndarray  # uint8 buffer holding the payloads
    seq: np.ndarray  # (n,) int64 position of each message in the file's message order
    log_time: np.ndarray  # (n,) int64 ns
    off: np.ndarray  # (n,) int64 payload offsets into buf
    size: np.ndarray  # (n,) int64 payload lengths

    def __len__(self) -> int:
        return len(self.seq)

    def payload(self, i: int) -> bytes:
        return self.buf[self.off[i]:self.off[i] + self.size[i]].tobytes()


def decode_raw(reader: Any, batch: RawBatch, i: int) -> RawMessage | None:
    """Message ``i`` of ``batch`` by the channel's generic decoder; None (reported to
    ``reader.issue``) when it cannot be decoded."""
    ch = batch.channel
    where = f"topic {ch.topic}, log time {batch.log_time[i]} ns"
    if isinstance(ch.decode, Exception) or ch.decode is None:
        reader.issue(f"{where}: cannot parse schema {ch.msgtype!r} ({ch.decode!r}); skipped")
        return None
    try:
        msg = ch.decode(batch.payload(i))
    except Exception as exc:  # noqa: BLE001 struct.error, UnicodeDecodeError.. (bad payload)
        reader.issue(f"{where}: cannot decode {ch.msgtype} ({exc!r}); skipped")
        return None
    return RawMessage(ch.topic, ch.msgtype, int(batch.log_time[i]), msg)


def raw_messages(reader: Any) -> Iterator[RawMessage]:
    """Generic decoding of ``reader.batches()`` in file order."""
    for batches in reader.batches():
        order = sorted((int(s), b, i) for b, batch in enumerate(batches)
                       for i, s in enumerate(batch.seq))
        for _, b, i in order:
            out = decode_raw(reader, batches[b], i)
            if out is not None:
                yield out


def _gather_u(buf: np.ndarray, pos: np.ndarray, dtype: str) -> np.ndarray:
    return buf[pos[:, None] + np.arange(np.dtype(dtype).itemsize)].view(dtype).ravel()


class _ClampedFile:
    """Read-only file wrapper whose reads never ask for more than what is left.

    A corrupt length field could otherwise make the reader allocate gigabytes.
    """

    def __init__(self, f: Any, size: int) -> None:
        self._f = f
        self._size = size

    def read(self, n: int = -1) -> bytes:
        left = self._size - self._f.tell()
        if n is None or n < 0 or n > left:
            n = max(left, 0)
        return self._f.read(n)

    def tell(self) -> int:
        return self._f.tell()


class IssueLog:
    """A reader's problem lines: each names the file; the first few are logged at warning,
    all are kept in ``issues`` and passed to ``on_issue``. ``channels``: topic -> type."""

    def __init__(self, path: str | Path, on_issue: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.on_issue = on_issue
        self.issues: list[str] = []
        self.channels: dict[str, str] = {}

    def issue(self, text: str) -> None:
        line = f"{self.path}: {text}"
        self.issues.append(line)
        if len(self.issues) <= _MAX_LOGGED:
            logger.warning("%s", line)
        elif len(self.issues) == _MAX_LOGGED + 1:
            logger.warning("%s: further problems are not logged (see Dive.skipped)", self.path)
        if self.on_issue is not None:
            self.on_issue(line)


class RosMcapReader(IssueLog):
    """Robust single-pass reader of ROS 2 messages from an MCAP file.

    Reads records sequentially (no summary or index needed), so the messages before a
    truncation or a corrupt region are still delivered. Chunks are CRC-checked; a corrupt
    chunk is reported and skipped, and reading goes on with the next record.
    :meth:`batches` gives each chunk's payloads per channel as arrays (for the fast
    decoders); iterating gives generically decoded :class:`RawMessage` in file order.

    Every problem is appended to ``issues`` as one line naming the file and, where it is
    known, the topic and stamp; ``on_issue`` (if given) is called with the same line.
    A file that is not MCAP at all (missing, empty, wrong magic) raises DiveError.

    After iteration ``channels`` maps every topic seen to its schema name, and
    ``truncated`` tells whether the file ended before its footer.
    """

    def __init__(
        self,
        path: str | Path,
        topics: Iterator[str] | list[str] | set[str] | None = None,
        on_issue: Callable[[str], None] | None = None,
        progress: bool = False,
    ) -> None:
        super().__init__(path, on_issue)
        self.topics = None if topics is None else set(topics)
        self.progress = progress
        self.truncated = False
        self.complete = False

    def __iter__(self) -> Iterator[RawMessage]:
        return raw_messages(self)

    def batches(self) -> Iterator[list[RawBatch]]:
        """Per chunk (or top-level message) of the file: its messages, one batch per channel.

        The top-level records are walked here (index records skipped unread); chunk,
        schema, channel and message records are parsed by the mcap library's record types.
        """
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel as McapChannel
        from mcap.records import Chunk, Message, Schema

        try:
            size = os.path.getsize(self.path)
            f = open(self.path, "rb")  # noqa: SIM115 (used in `with f` below)
        except OSError as exc:
            raise DiveError(f"{self.path}: cannot open dive file: {exc.strerror}") from exc
        if size == 0:
            f.close()
            raise DiveError(f"{self.path}: file is empty, not an MCAP file")
        self._schemas: dict[int, Any] = {}
        self._chans: dict[int, Channel | None] = {}
        self._seq = 0
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=size, unit="B", unit_scale=True, desc=self.path.name, leave=False)
        with f:
            magic = f.read(8)
            if len(magic) < 8:
                raise DiveError(f"{self.path}: not an MCAP file (too short)")
            if magic != _MAGIC:
                raise DiveError(f"{self.path}: not an MCAP file (magic {magic!r})")
            first = True
            while True:
                start = f.tell()
                head = f.read(9)
                if len(head) == 9:
                    op, ln = _RECORD.unpack(head)
                if len(head) < 9 or ln > size - start - 9:
                    if first:
                        raise DiveError(f"{self.path}: not an MCAP file (too short)")
                    self.truncated = True
                    self.issue(f"file truncated at byte {start} of {size}; "
                               "messages after that point are lost")
                    break
                if op in _SKIPPED:
                    f.seek(ln, 1)
                    first = False
                    continue
                body = f.read(ln)
                if bar is not None:
                    bar.update(f.tell() - start)
                out = []
                try:
                    rs = ReadDataStream(io.BytesIO(body))
                    if op == 6:
                        out = self._chunk(Chunk.read(rs), f.tell())
                    elif op == 3:
                        sch = Schema.read(rs)
                        self._schemas[sch.id] = sch
                    elif op == 4:
                        self._channel(McapChannel.read(rs))
                    elif op == 5:
                        m = Message.read(rs, ln)
                        buf = np.frombuffer(m.data, np.uint8)
                        out = self._split(buf, np.array([m.channel_id]),
                                          np.array([m.log_time], np.int64),
                                          np.zeros(1, np.int64), np.array([len(buf)], np.int64))
                except Exception as exc:  # any corruption inside a record
                    if first:
                        raise DiveError(f"{self.path}: not a readable MCAP file ({exc!r})") from exc
                    self.truncated = True
                    self.issue(f"file ends early or is corrupt near byte {f.tell()} of {size} "
                               f"({exc!r}); reading stopped, later messages are lost")
                    break
                first = False
                if op == 2:  # footer
                    end = f.read(8)
                    if end != _MAGIC:
                        self.issue(f"bad end magic after the footer ({end!r}); file may be "
                                   "damaged")
                    else:
                        self.complete = True
                    break
                if out:
                    yield out
        if bar is not None:
            bar.close()

    def _channel(self, rec: Any) -> None:
        from mcap_ros2.decoder import DecoderFactory

        from emfusion.io.cdr import layout_matches

        sch = self._schemas.get(rec.schema_id)
        self.channels.setdefault(rec.topic, sch.name if sch else "")
        if self.topics is not None and rec.topic not in self.topics:
            self._chans[rec.id] = None
            return
        if sch is None or rec.message_encoding != "cdr":
            self._chans[rec.id] = Channel(rec.topic, normalise_type(sch.name) if sch else "",
                                          False, ValueError("no ROS 2 schema or not CDR-encoded"))
            return
        name = normalise_type(sch.name)
        noise = io.StringIO()  # the vendored msg parser prints its complaints
        try:
            with contextlib.redirect_stdout(noise), contextlib.redirect_stderr(noise):
                decoder = DecoderFactory().decoder_for("cdr", sch)
        except Exception as exc:  # noqa: BLE001 malformed schema text
            decoder = exc
        if noise.getvalue():
            logger.debug("%s: schema %s: %s", self.path, sch.name, noise.getvalue())
        try:
            text = sch.data.decode()
        except UnicodeDecodeError:
            text = ""
        self._chans[rec.id] = Channel(rec.topic, name, layout_matches(name, text), decoder)

    def _chunk(self, chunk: Any, pos: int) -> list[RawBatch]:
        from mcap.records import Channel as McapChannel
        from mcap.records import Schema
        from mcap.stream_reader import get_chunk_data_stream

        where = (f"chunk ending at byte {pos} (log times {chunk.message_start_time}.."
                 f"{chunk.message_end_time} ns)")
        if chunk.uncompressed_size > _MAX_CHUNK_BYTES:
            self.issue(f"{where} claims {chunk.uncompressed_size} bytes: corrupt, skipped")
            return []
        try:
            stream, n = get_chunk_data_stream(chunk, validate_crc=True)
            data = stream.read(n)
        except Exception as exc:  # noqa: BLE001 CRC, decompression
            self.issue(f"{where} is corrupt ({exc!r}); its messages are lost")
            return []
        starts = []
        pos_ = 0
        unpack = _RECORD.unpack_from
        try:
            while pos_ < n:
                op, ln = unpack(data, pos_)
                body = pos_ + 9
                if body + ln > n or (op == 5 and ln < _MESSAGE_HEAD):
                    raise ValueError(f"record of {ln} bytes at offset {pos_} overruns the chunk")
                if op == 5:
                    starts.append(body)
                elif op in (3, 4):
                    from mcap.data_stream import ReadDataStream

                    rs = ReadDataStream(io.BytesIO(data[body:body + ln]))
                    if op == 3:
                        s = Schema.read(rs)
                        self._schemas[s.id] = s
                    else:
                        self._channel(McapChannel.read(rs))
                pos_ = body + ln
        except Exception as exc:  # noqa: BLE001 struct.error or a bad inner record
            self.issue(f"{where} is corrupt ({exc!r}); its messages are lost")
            return []
        if not starts:
            return []
        buf = np.frombuffer(data, np.uint8)
        st = np.array(starts, np.int64)
        ln = _gather_u(buf, st - 8, "<u8").astype(np.int64)
        cid = _gather_u(buf, st, "<u2")
        log = _gather_u(buf, st + 6, "<u8").astype(np.int64)
        return self._split(buf, cid, log, st + _MESSAGE_HEAD, ln - _MESSAGE_HEAD)

    def _split(self, buf: np.ndarray, cid: np.ndarray, log: np.ndarray, off: np.ndarray,
               size: np.ndarray) -> list[RawBatch]:
        seq = self._seq + np.arange(len(cid), dtype=np.int64)
        self._seq += len(cid)
        out = []
        for c in np.unique(cid).tolist():
            m = cid == c
            ch = self._chans.get(c, False)
            if ch is False:
                for t in log[m].tolist():
                    self.issue(f"message at log time {t} ns has unknown channel {c}; skipped")
                continue
            if ch is None:
                continue
            out.append(RawBatch(ch, buf, seq[m], log[m], off[m], size[m]))
        return out
