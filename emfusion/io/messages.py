"""ROS 2 message definitions and a small MCAP writer for plain-dict ROS 2 messages.

Message definitions are generated from rosbags' ROS 2 Jazzy type store (not pasted), so
the schema text written to a file is exactly what a ROS 2 tool expects. Schema names use
the ``pkg/msg/Type`` form that evo and Foxglove match on.

Stamps are integer nanoseconds; a header stamp is ``{'sec': int32, 'nanosec': uint32}``.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import os
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Self

import numpy as np

from emfusion.errors import DiveError

logger = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
_INT32_MAX = 2**31 - 1


@functools.cache
def msgdef(msgtype: str) -> str:
    """Full ``.msg`` definition text (with dependencies) of ``msgtype`` ('pkg/msg/Type')."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise DiveError(f"message type {msgtype!r} is not of the form 'pkg/msg/Type'")
    try:
        return _typestore().generate_msgdef(msgtype, ros_version=2)[0]
    except Exception as exc:  # rosbags raises its own errors for unknown types
        raise DiveError(f"unknown ROS 2 message type {msgtype!r}: {exc}") from exc


@functools.cache
def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def stamp(t_ns: int) -> dict[str, int]:
    """builtin_interfaces/Time dict from integer nanoseconds (0 <= t_ns < 2**31 s)."""
    t_ns = int(t_ns)
    sec, nanosec = divmod(t_ns, NS_PER_S)
    if t_ns < 0 or sec > _INT32_MAX:
        raise DiveError(f"stamp {t_ns} ns is outside the ROS 2 Time range [0, 2**31) s")
    return {"sec": sec, "nanosec": nanosec}


def stamp_to_ns(t: Any) -> int:
    """Integer nanoseconds of a decoded builtin_interfaces/Time (attribute or dict form)."""
    if isinstance(t, dict):
        return int(t["sec"]) * NS_PER_S + int(t["nanosec"])
    return int(t.sec) * NS_PER_S + int(t.nanosec)


def header(t_ns: int, frame_id: str) -> dict[str, Any]:
    """std_msgs/Header dict."""
    return {"stamp": stamp(t_ns), "frame_id": str(frame_id)}


_CDR_LE = b"\x00\x01\x00\x00"


def header_f64_messages(t_ns: np.ndarray, frame_id: str, values: np.ndarray) -> list[bytes]:
    """CDR (little-endian) bytes of messages made of a std_msgs/Header and float64 fields.

    MagneticField, Imu, FluidPressure, PointStamped, Vector3Stamped and
    PoseWithCovarianceStamped are all of this form; ``values`` (N, k) holds each
    message's float64 fields flattened in definition order. Byte-identical to
    mcap_ros2's generic encoder (tested), about 30 times faster.
    """
    frame = frame_id.encode("utf-8")
    pad = b"\x00" * ((-(13 + len(frame))) % 8)  # align float64 after the header
    tail = struct.pack("<I", len(frame) + 1) + frame + b"\x00" + pad
    body = np.ascontiguousarray(values, dtype="<f8")
    out = []
    for t, row in zip(np.asarray(t_ns, dtype=np.int64).tolist(), body, strict=True):
        st = stamp(t)
        out.append(_CDR_LE + struct.pack("<iI", st["sec"], st["nanosec"]) + tail
                   + row.tobytes())
    return out


class RosMcapWriter:
    """Write ROS 2 (CDR) messages given as dicts to an MCAP file.

    Schemas are registered on first use of a message type; ``log_time`` and
    ``publish_time`` are both set to the given stamp (use the header stamp), so a reader
    in log-time order sees header-stamp order.

    Use as a context manager; the file is finalised (summary, footer) on exit.
    """

    def __init__(self, path: str | Path, chunk_size: int = 1024 * 1024,
                 compression: str = "zstd", enable_crcs: bool = True) -> None:
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise DiveError(f"unknown MCAP compression {compression!r} (zstd, lz4, none)")

        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise DiveError(f"{self.path}: cannot open for writing: {exc}") from exc
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp,
                              enable_crcs=enable_crcs)
        self._schemas: dict[str, Any] = {}
        self._topic_types: dict[str, str] = {}
        self._channels: dict[str, int] = {}
        self.count = 0

    def _schema(self, topic: str, msgtype: str) -> Any:
        """Schema id of ``msgtype`` (registered on first use); one type per topic."""
        known = self._topic_types.setdefault(topic, msgtype)
        if known != msgtype:
            raise DiveError(
                f"{self.path}: topic {topic} already carries {known}, cannot write {msgtype}"
            )
        schema = self._schemas.get(msgtype)
        if schema is None:
            schema = self._writer.register_msgdef(msgtype, msgdef(msgtype))
            self._schemas[msgtype] = schema
        return schema

    def write(self, topic: str, msgtype: str, msg: dict[str, Any], t_ns: int) -> None:
        """Write ``msg`` (a dict of the ROS 2 type ``msgtype``) on ``topic`` at ``t_ns``."""
        schema = self._schema(topic, msgtype)
        t_ns = int(t_ns)
        try:
            self._writer.write_message(topic, schema, msg, log_time=t_ns, publish_time=t_ns)
        except Exception as exc:  # encoder errors: struct.error, TypeError, McapError
            raise DiveError(
                f"{self.path}: cannot encode {msgtype} on {topic} at stamp {t_ns}: {exc}"
            ) from exc
        self.count += 1

    def write_cdr(self, topic: str, msgtype: str, data: bytes, t_ns: int) -> None:
        """Write an already CDR-encoded message (see :func:`header_f64_messages`)."""
        schema = self._schema(topic, msgtype)
        mcap = self._writer._writer  # mcap_ros2 keeps the plain mcap writer here
        chan = self._channels.get(topic)
        if chan is None:
            chan = mcap.register_channel(topic=topic, message_encoding="cdr", schema_id=schema.id)
            self._channels[topic] = chan
        t_ns = int(t_ns)
        mcap.add_message(channel_id=chan, log_time=t_ns, publish_time=t_ns, sequence=0,
                         data=data)
        self.count += 1

    def close(self) -> None:
        if not self._file.closed:
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- reading

_MAX_LOGGED = 20  # issues logged at warning per file; all are kept in ``issues``
_MAX_CHUNK_BYTES = 2**31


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


def _v3(v: tuple[float, ...]) -> SimpleNamespace:
    return SimpleNamespace(x=v[0], y=v[1], z=v[2])


# Header + float64-only types: number of float64s and how to name them
_FLAT_TYPES: dict[str, tuple[int, Callable[[tuple[float, ...]], dict[str, Any]]]] = {
    "sensor_msgs/msg/MagneticField": (12, lambda v: {
        "magnetic_field": _v3(v[0:3]), "magnetic_field_covariance": list(v[3:12])}),
    "sensor_msgs/msg/Imu": (37, lambda v: {
        "orientation": SimpleNamespace(x=v[0], y=v[1], z=v[2], w=v[3]),
        "orientation_covariance": list(v[4:13]), "angular_velocity": _v3(v[13:16]),
        "angular_velocity_covariance": list(v[16:25]), "linear_acceleration": _v3(v[25:28]),
        "linear_acceleration_covariance": list(v[28:37])}),
    "sensor_msgs/msg/FluidPressure": (2, lambda v: {"fluid_pressure": v[0], "variance": v[1]}),
}


def _flat_layout(schema: Any) -> tuple[int, Callable] | None:
    """Fast-path layout when the schema text is exactly our generated definition."""
    name = normalise_type(schema.name)
    if name not in _FLAT_TYPES:
        return None
    try:
        return _FLAT_TYPES[name] if schema.data.decode() == msgdef(name) else None
    except (UnicodeDecodeError, DiveError):
        return None


def decode_flat(data: bytes, count: int, fields: Callable) -> SimpleNamespace | None:
    """Decode little-endian CDR of a Header + ``count`` float64 message; None if not so.

    The inverse of :func:`header_f64_messages`; anything unexpected (other encapsulation,
    wrong length) returns None so the caller falls back to the generic decoder.
    """
    if len(data) < 17 or data[:2] != _CDR_LE[:2]:
        return None
    sec, nanosec, n = struct.unpack_from("<iII", data, 4)
    off = 16 + n
    if n < 1 or off > len(data) or data[off - 1] != 0:
        return None
    off += (-(off - 4)) % 8
    if len(data) != off + 8 * count:
        return None
    try:
        frame = data[16 : 16 + n - 1].decode("utf-8")
    except UnicodeDecodeError:
        return None
    vals = struct.unpack_from(f"<{count}d", data, off)
    hdr = SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=frame)
    return SimpleNamespace(header=hdr, **fields(vals))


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


class RosMcapReader:
    """Robust single-pass reader of ROS 2 messages from an MCAP file.

    Reads records sequentially (no summary or index needed), so the messages before a
    truncation or a corrupt region are still delivered. Chunks are CRC-checked; a corrupt
    chunk is reported and skipped, and reading goes on with the next record. Messages
    are yielded in file order (for files written here that is log-time order).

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
        self.path = Path(path)
        self.topics = None if topics is None else set(topics)
        self.on_issue = on_issue
        self.progress = progress
        self.issues: list[str] = []
        self.channels: dict[str, str] = {}
        self.truncated = False
        self.complete = False

    def issue(self, text: str) -> None:
        line = f"{self.path}: {text}"
        self.issues.append(line)
        if len(self.issues) <= _MAX_LOGGED:
            logger.warning("%s", line)
        elif len(self.issues) == _MAX_LOGGED + 1:
            logger.warning("%s: further problems are not logged (see Dive.skipped)", self.path)
        if self.on_issue is not None:
            self.on_issue(line)

    def __iter__(self) -> Iterator[RawMessage]:
        from mcap.exceptions import EndOfFile, InvalidMagic
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.stream_reader import StreamReader, breakup_chunk

        try:
            size = os.path.getsize(self.path)
            f = open(self.path, "rb")  # noqa: SIM115 (used in `with f` below)
        except OSError as exc:
            raise DiveError(f"{self.path}: cannot open dive file: {exc.strerror}") from exc
        if size == 0:
            f.close()
            raise DiveError(f"{self.path}: file is empty, not an MCAP file")
        schemas: dict[int, Any] = {}
        chans: dict[int, Any] = {}
        decoders: dict[int, Any] = {}
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=size, unit="B", unit_scale=True, desc=self.path.name, leave=False)
        with f:
            stream = StreamReader(
                _ClampedFile(f, size), emit_chunks=True, record_size_limit=size
            )
            records = stream.records
            first = True
            last_pos = 0
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    self.complete = True
                    break
                except InvalidMagic as exc:
                    if first:
                        raise DiveError(f"{self.path}: not an MCAP file ({exc})") from exc
                    self.issue(f"bad end magic after the footer ({exc}); file may be damaged")
                    break
                except EndOfFile as exc:
                    if first:
                        raise DiveError(f"{self.path}: not an MCAP file (too short)") from exc
                    self.truncated = True
                    self.issue(f"file truncated at byte {f.tell()} of {size}; "
                               "messages after that point are lost")
                    break
                except Exception as exc:  # any corruption inside mcap's record parser
                    if first:
                        raise DiveError(f"{self.path}: not a readable MCAP file ({exc!r})") from exc
                    self.truncated = True
                    self.issue(f"file ends early or is corrupt near byte {f.tell()} of {size} "
                               f"({exc!r}); reading stopped, later messages are lost")
                    break
                first = False
                if bar is not None:
                    pos = f.tell()
                    bar.update(pos - last_pos)
                    last_pos = pos
                if isinstance(record, Chunk):
                    inner = self._open_chunk(record, breakup_chunk, f.tell())
                else:
                    inner = [record]
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        chans[rec.id] = rec
                        sch = schemas.get(rec.schema_id)
                        self.channels.setdefault(rec.topic, sch.name if sch else "")
                    elif isinstance(rec, Message):
                        out = self._decode(rec, schemas, chans, decoders)
                        if out is not None:
                            yield out
        if bar is not None:
            bar.close()

    def _open_chunk(self, chunk: Any, breakup: Any, pos: int) -> list[Any]:
        where = (f"chunk ending at byte {pos} (log times {chunk.message_start_time}.."
                 f"{chunk.message_end_time} ns)")
        if chunk.uncompressed_size > _MAX_CHUNK_BYTES:
            self.issue(f"{where} claims {chunk.uncompressed_size} bytes: corrupt, skipped")
            return []
        try:
            return breakup(chunk, validate_crc=True)
        except Exception as exc:  # noqa: BLE001 CRC, decompression, inner record
            self.issue(f"{where} is corrupt ({exc!r}); its messages are lost")
            return []

    def _decode(self, rec: Any, schemas: dict, chans: dict, decoders: dict[Any, Any]) -> RawMessage | None:
        from mcap_ros2.decoder import DecoderFactory

        chan = chans.get(rec.channel_id)
        if chan is None:
            self.issue(f"message at log time {rec.log_time} ns has unknown channel "
                       f"{rec.channel_id}; skipped")
            return None
        if self.topics is not None and chan.topic not in self.topics:
            return None
        schema = schemas.get(chan.schema_id)
        where = f"topic {chan.topic}, log time {rec.log_time} ns"
        if schema is None or chan.message_encoding != "cdr":
            self.issue(f"{where}: no ROS 2 schema or not CDR-encoded; skipped")
            return None
        decoder = decoders.get(schema.id)
        if decoder is None:
            noise = io.StringIO()  # the vendored msg parser prints its complaints
            try:
                with contextlib.redirect_stdout(noise), contextlib.redirect_stderr(noise):
                    decoder = DecoderFactory().decoder_for("cdr", schema)
            except Exception as exc:  # noqa: BLE001 malformed schema text
                decoder = exc
            if noise.getvalue():
                logger.debug("%s: schema %s: %s", self.path, schema.name, noise.getvalue())
            decoders[schema.id] = decoder
            decoders[("flat", schema.id)] = _flat_layout(schema)
        flat = decoders[("flat", schema.id)]
        if flat is not None:
            msg = decode_flat(rec.data, *flat)
            if msg is not None:
                return RawMessage(chan.topic, normalise_type(schema.name), int(rec.log_time), msg)
        if isinstance(decoder, Exception) or decoder is None:
            self.issue(f"{where}: cannot parse schema {schema.name!r} ({decoder!r}); skipped")
            return None
        try:
            msg = decoder(rec.data)
        except Exception as exc:  # noqa: BLE001 struct.error, UnicodeDecodeError.. (bad CDR)
            self.issue(f"{where}: cannot decode {schema.name} ({exc!r}); skipped")
            return None
        return RawMessage(chan.topic, normalise_type(schema.name), int(rec.log_time), msg)
