"""rosbag2 directories (sqlite3 ``.db3`` or MCAP storage) and ROS 1 ``.bag`` files as dive
sources, read with the ``rosbags`` readers in log-time order.

Each source gives the same batches as :class:`emfusion.io.messages.RosMcapReader` (runs of
up to ``batch`` messages, payloads per topic in one buffer), so the fast decoders of
:mod:`emfusion.io.cdr` read them: rosbag2 payloads are CDR, ROS 1 payloads ROS 1's own
serialisation. A channel is decoded fast when its stored message definition has the
contract's layout, or, for a bag that stores no definition, when its type is a standard
one (the generic decoder would assume the same definition); otherwise by the rosbags type
store, one message at a time.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.errors import DiveError
from emfusion.io.cdr import layout_matches, standard_layout
from emfusion.io.messages import Channel, IssueLog, RawBatch, normalise_type

BATCH = 8192  # messages per batch


@functools.cache
def _store(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)


class _BagSource(IssueLog):
    ros1 = False

    def __init__(self, path: Path, topics: set[str] | None,
                 on_issue: Callable[[str], None] | None = None) -> None:
        super().__init__(path, on_issue)
        self.topics = topics

    def _open(self) -> Any:
        raise NotImplementedError

    def _channel(self, conn: Any) -> Channel:
        msgtype = normalise_type(conn.msgtype)
        text = getattr(getattr(conn, "msgdef", None), "data", "") or ""
        fast = layout_matches(msgtype, text, self.ros1) if text else standard_layout(msgtype)
        try:
            store = _store(self.ros1) if fast or not text else _own_store(msgtype, text)
            decode = functools.partial(store.deserialize_ros1 if self.ros1
                                       else store.deserialize_cdr, typename=msgtype)
        except Exception as exc:  # noqa: BLE001 a definition rosbags cannot parse
            decode = exc
        return Channel(conn.topic, msgtype, fast, decode, self.ros1)

    def batches(self) -> Iterator[list[RawBatch]]:
        try:
            reader = self._open()
            reader.open()
        except DiveError:
            raise
        except Exception as exc:  # rosbags' own errors (missing, damaged)
            raise DiveError(f"{self.path}: not a readable {self.kind} ({exc})") from exc
        try:
            conns = []
            chans = {}
            for c in reader.connections:
                self.channels.setdefault(c.topic, normalise_type(c.msgtype))
                if self.topics is None or c.topic in self.topics:
                    conns.append(c)
                    chans[c.id] = self._channel(c)
            if not conns:
                return
            seq = 0
            pending: dict[int, list] = {}
            n = 0
            try:
                for conn, t, data in reader.messages(connections=conns):
                    pending.setdefault(conn.id, []).append((seq, t, data))
                    seq += 1
                    n += 1
                    if n >= BATCH:
                        yield _batches(pending, chans)
                        pending, n = {}, 0
            except Exception as exc:  # noqa: BLE001 damage inside the bag
                self.issue(f"reading stopped ({exc!r}); later messages are lost")
            if pending:
                yield _batches(pending, chans)
        finally:
            reader.close()


@functools.cache
def _own_store(msgtype: str, text: str) -> Any:
    """A type store holding only a bag's own definition of ``msgtype`` (cached per text)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(text, msgtype))
    return store


def _batches(pending: dict[int, list], chans: dict[int, Channel]) -> list[RawBatch]:
    out = []
    for cid, rows in pending.items():
        seq, log, datas = zip(*rows, strict=True)
        size = np.fromiter((len(d) for d in datas), np.int64, len(datas))
        off = np.zeros(len(size), np.int64)
        np.cumsum(size[:-1], out=off[1:])
        buf = np.frombuffer(b"".join(bytes(d) for d in datas), np.uint8)
        out.append(RawBatch(chans[cid], buf, np.array(seq, np.int64), np.array(log, np.int64),
                            off, size))
    return out


class Rosbag2Source(_BagSource):
    """A rosbag2 directory (``metadata.yaml`` and its storage files), or a .db3 in one."""

    kind = "rosbag2 directory"

    def _open(self) -> Any:
        from rosbags.rosbag2 import Reader

        d = self.path if self.path.is_dir() else self.path.parent
        if not (d / "metadata.yaml").exists():
            raise DiveError(f"{self.path}: no metadata.yaml in {d}, not a rosbag2 directory")
        return Reader(d)


class Rosbag1Source(_BagSource):
    """A ROS 1 .bag file."""

    kind = "ROS 1 bag"
    ros1 = True

    def _open(self) -> Any:
        from rosbags.rosbag1 import Reader

        if not self.path.is_file():
            raise DiveError(f"{self.path}: cannot open dive file: no such file")
        return Reader(self.path)


# ----------------------------------------------------------------------------- writing

def _to_ros1(msg: Any, name: str) -> Any:
    """A ROS 2 message (rosbags class) as the ROS 1 message of the same type (Header.seq 0,
    CameraInfo's matrices in capitals)."""
    store = _store(True)
    kw = {}
    for f, (kind, arg) in store.fielddefs[name][1]:
        if name == "std_msgs/msg/Header" and f == "seq":
            kw[f] = 0
            continue
        v = getattr(msg, f if hasattr(msg, f) else f.lower())
        kw[f] = _to_ros1(v, arg) if kind.name == "NAME" else v
    return store.types[name](**kw)


def convert_mcap(src: str | Path, dst: str | Path, ros1: bool = False) -> Path:
    """Copy the messages of the MCAP file ``src`` into a rosbag2 directory (sqlite3
    storage, payloads unchanged) or, with ``ros1``, a ROS 1 bag ``dst`` (re-serialised),
    by the rosbags writers; each message at its log time."""
    from mcap.reader import make_reader

    dst = Path(dst)
    ros2 = _store(False)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(dst)
    else:
        from rosbags.rosbag2 import Writer

        writer = Writer(dst, version=9)
    conns: dict[str, Any] = {}
    with open(src, "rb") as f, writer:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            msgtype = normalise_type(schema.name)
            conn = conns.get(channel.topic)
            if conn is None:
                conn = conns[channel.topic] = writer.add_connection(
                    channel.topic, msgtype, typestore=_store(ros1))
            data = message.data
            if ros1:
                msg = _to_ros1(ros2.deserialize_cdr(data, msgtype), msgtype)
                data = _store(True).serialize_ros1(msg, msgtype)
            writer.write(conn, message.log_time, data)
    return dst
