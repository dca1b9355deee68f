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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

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
        self.count = 0

    def write(self, topic: str, msgtype: str, msg: dict[str, Any], t_ns: int) -> None:
        """Write ``msg`` (a dict of the ROS 2 type ``msgtype``) on ``topic`` at ``t_ns``."""
        known = self._topic_types.setdefault(topic, msgtype)
        if known != msgtype:
            raise DiveError(
                f"{self.path}: topic {topic} already carries {known}, cannot write {msgtype}"
            )
        schema = self._schemas.get(msgtype)
        if schema is None:
            schema = self._writer.register_msgdef(msgtype, msgdef(msgtype))
            self._schemas[msgtype] = schema
        t_ns = int(t_ns)
        try:
            self._writer.write_message(topic, schema, msg, log_time=t_ns, publish_time=t_ns)
        except Exception as exc:  # encoder errors: struct.error, TypeError, McapError
            raise DiveError(
                f"{self.path}: cannot encode {msgtype} on {topic} at stamp {t_ns}: {exc}"
            ) from exc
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

    def _decode(self, rec: Any, schemas: dict, chans: dict, decoders: dict) -> RawMessage | None:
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
        if isinstance(decoder, Exception) or decoder is None:
            self.issue(f"{where}: cannot parse schema {schema.name!r} ({decoder!r}); skipped")
            return None
        try:
            msg = decoder(rec.data)
        except Exception as exc:  # noqa: BLE001 struct.error, UnicodeDecodeError.. (bad CDR)
            self.issue(f"{where}: cannot decode {schema.name} ({exc!r}); skipped")
            return None
        return RawMessage(chan.topic, normalise_type(schema.name), int(rec.log_time), msg)
