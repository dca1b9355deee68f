"""ROS 2 message definitions and a small MCAP writer for plain-dict ROS 2 messages.

Message definitions are generated from rosbags' ROS 2 Jazzy type store (not pasted), so
the schema text written to a file is exactly what a ROS 2 tool expects. Schema names use
the ``pkg/msg/Type`` form that evo and Foxglove match on.

Stamps are integer nanoseconds; a header stamp is ``{'sec': int32, 'nanosec': uint32}``.
The reading side is :mod:`emfusion.io.messages`.
"""

from __future__ import annotations

import functools
import logging
import struct
from pathlib import Path
from typing import Any, Self

import numpy as np

from emfusion.errors import DiveError
from emfusion.io.messages import NS_PER_S

logger = logging.getLogger(__name__)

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

