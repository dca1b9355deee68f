"""Fast decoding of the input contract's fixed-layout messages (ROS 2 CDR and ROS 1).

MagneticField, Imu and FluidPressure are a std_msgs/Header followed by float64 fields
only: :func:`decode_header_f64` decodes a whole batch of such payloads with NumPy (the
stamp, frame_id length and the float64 block gathered from one buffer). CompressedImage
and CameraInfo (a few per dive) are read by a small sequential decoder,
:func:`decode_sequential`. :func:`layout_matches` says whether a channel's schema text
has the contract's layout (field by field, dependencies included), so a file with
another definition under the same name goes to the generic decoder instead.

CDR: a 4-byte encapsulation header (``00 01`` little-, ``00 00`` big-endian), then the
fields, each aligned to its size counted from the end of that header. ROS 1: little-endian,
unaligned, the Header with a leading uint32 ``seq`` and strings without the NUL.
"""

from __future__ import annotations

import functools
import hashlib
import struct
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

# types read by decode_header_f64: number of float64 fields after the Header
HEADER_F64 = {"sensor_msgs/msg/MagneticField": 12, "sensor_msgs/msg/Imu": 37,
              "sensor_msgs/msg/FluidPressure": 2}
SEQUENTIAL = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo")
_ROS1_HEADER = [("seq", ("uint32",)), ("stamp", "builtin_interfaces/msg/Time"),
                ("frame_id", ("string",))]


class Truncated(Exception):
    """A payload shorter than its layout needs (args[0]: the field being read)."""


@functools.cache
def _ros2_store() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _shape(node: Any) -> Any:
    """Comparable form of a rosbags field node (kind and element type, array length)."""
    kind, arg = node
    name = getattr(kind, "name", str(kind))
    if name == "BASE":
        return (arg[0],)
    if name == "NAME":
        return arg
    if name in ("ARRAY", "SEQUENCE"):
        return (name, _shape(arg[0]), arg[1] if name == "ARRAY" else 0)
    return (name, arg)


def _fields(defs: dict, name: str) -> list:
    return [(f, _shape(node)) for f, node in defs[name][1]]


# SHA-256 of the schema texts emfusion's own writer stores (emfusion.io.mcap_writer.msgdef,
# ROS 2 Jazzy). They have the contract's layout, so a file carrying them is recognised
# without parsing them against rosbags' type store (~0.25 s CPU to load);
# tests/test_cdr.py recomputes them and checks them by the full comparison.
KNOWN_SCHEMAS = {
    "sensor_msgs/msg/CameraInfo": "6eab3d5588ff85a83835e17f80dfde40f1f55bcb959126c3418b1859c8c55bab",
    "sensor_msgs/msg/CompressedImage": "807b0566d5903f6e0a6fcad95e66e397bef4f992480d6db3d0d84b28044d65ad",
    "sensor_msgs/msg/FluidPressure": "c599e34f1571ed664faf3e6c598dc30f3ccba92ace7a95f205ba3ae71cf03b68",
    "sensor_msgs/msg/Imu": "f2f4c5b5c6c19cba83d23e3101a750aa1641112ba9839b0d7b2fcaea46f0961c",
    "sensor_msgs/msg/MagneticField": "521f0c485e0b83ffeb44e40d2dd5ad27dcb8130dc8c93abf2cfa46e643566ddf",
}


@functools.cache
def layout_matches(msgtype: str, text: str, ros1: bool = False) -> bool:
    """Whether the schema ``text`` of ``msgtype`` defines the contract's layout.

    The fields of the type and of every type it uses are compared with ROS 2 Jazzy's
    (for ``ros1``: with ROS 1's Header, which adds ``seq``). Unparsable text: False.
    The texts of :data:`KNOWN_SCHEMAS` (emfusion's own) are known to match.
    """
    if msgtype not in HEADER_F64 and msgtype not in SEQUENTIAL:
        return False
    if not ros1 and KNOWN_SCHEMAS.get(msgtype) == hashlib.sha256(text.encode()).hexdigest():
        return True
    return compare_layout(msgtype, text, ros1)


def compare_layout(msgtype: str, text: str, ros1: bool = False) -> bool:
    """:func:`layout_matches` by parsing ``text`` and comparing its fields (no shortcut)."""
    if msgtype not in HEADER_F64 and msgtype not in SEQUENTIAL:
        return False
    from rosbags.typesys import get_types_from_msg

    try:
        got = get_types_from_msg(text, msgtype)
    except Exception:  # noqa: BLE001 any parse error: not the contract's layout
        return False
    want = _ros2_store().fielddefs
    todo, seen = [msgtype], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if ros1 and (name == "builtin_interfaces/msg/Time"
                     or name == "std_msgs/msg/Header" and name not in got):
            continue  # ROS 1 builtins: time, and a Header tools may leave undefined
        if name not in got or name not in want:
            return False
        expect = _fields(want, name)
        if ros1 and name == "std_msgs/msg/Header":
            expect = _ROS1_HEADER
        have = _fields(got, name)
        if ros1:  # ROS 1 names CameraInfo's matrices in capitals
            have = [(f.lower(), s) for f, s in have]
        if have != expect:
            return False
        todo += [s for _, s in expect if isinstance(s, str)]
    return True


def standard_layout(msgtype: str) -> bool:
    """Whether ``msgtype`` is one of the types the fast decoders know."""
    return msgtype in HEADER_F64 or msgtype in SEQUENTIAL


# ----------------------------------------------------------------- batched Header + f64

def _gather(buf: np.ndarray, pos: np.ndarray, dtype: str) -> np.ndarray:
    """Values of ``dtype`` starting at byte offsets ``pos`` of ``buf`` (uint8)."""
    size = np.dtype(dtype).itemsize
    return buf[pos[:, None] + np.arange(size)].view(dtype).ravel()


@dataclass
class F64Batch:
    """Decoded Header + float64 messages: rows ``ok`` of the input were decoded."""

    t_ns: np.ndarray  # (n,) int64 header stamps of the decoded rows
    nanosec: np.ndarray  # (n,) uint32 (checked by the caller: < 1e9)
    values: np.ndarray  # (n, count) float64
    ok: np.ndarray  # (N,) bool over the input
    bad: list[tuple[int, str]]  # (input row, reason) of the rest


def decode_header_f64(buf: np.ndarray, off: np.ndarray, size: np.ndarray, count: int,
                      ros1: bool = False) -> F64Batch:
    """Decode messages of a Header and ``count`` float64 fields.

    ``buf``: uint8 buffer; message i is ``buf[off[i]:off[i] + size[i]]``. Rows whose
    encapsulation is not plain CDR are returned in ``bad`` with the reason
    ``"encapsulation"`` (for the generic decoder); truncated rows with a reason naming
    the field that does not fit.
    """
    off = np.asarray(off, np.int64)
    size = np.asarray(size, np.int64)
    n = len(off)
    ok = np.zeros(n, bool)
    bad: list[tuple[int, str]] = []
    t_all = np.zeros(n, np.int64)
    ns_all = np.zeros(n, np.uint32)
    vals = np.zeros((n, count), np.float64)
    head = 16
    short = size < head + (0 if ros1 else 1)
    for i in np.flatnonzero(short):
        bad.append((int(i), (f"truncated payload ({size[i]} bytes): header.stamp / "
                            "header.frame_id do not fit")))
    live = np.flatnonzero(~short)
    if ros1:
        groups = [(live, "<")]
    else:
        enc = buf[off[live]].astype(np.int64) * 256 + buf[off[live] + 1]
        for i in live[(enc != 0) & (enc != 1)]:
            bad.append((int(i), "encapsulation"))
        groups = [(live[enc == 1], "<"), (live[enc == 0], ">")]
    for rows, e in groups:
        if not len(rows):
            continue
        o, sz = off[rows], size[rows]
        sec_t = f"{e}u4" if ros1 else f"{e}i4"
        sec = _gather(buf, o + 4, sec_t).astype(np.int64)
        nsec = _gather(buf, o + 8, f"{e}u4")
        slen = _gather(buf, o + 12, f"{e}u4").astype(np.int64)
        end = o + 16 + slen  # one past the string (its NUL for CDR)
        start = end if ros1 else end + (-(end - o - 4)) % 8
        need = start - o + 8 * count
        fits = (need <= sz) & (ros1 or slen >= 1)
        if not ros1:
            fits &= buf[np.where(fits, end - 1, o)] == 0  # the NUL ending frame_id
        for j in np.flatnonzero(~fits):
            what = ("header.frame_id" if end[j] - o[j] > sz[j] or (not ros1 and slen[j] < 1)
                    else f"float64 field {max(int(sz[j] - start[j] + o[j]) // 8, 0)} of {count}")
            bad.append((int(rows[j]), (f"truncated or malformed payload ({sz[j]} bytes, "
                                      f"{need[j]} needed): {what}")))
        g = np.flatnonzero(fits)
        r = rows[g]
        idx = start[g][:, None] + np.arange(8 * count)
        vals[r] = buf[idx].view(f"{e}f8").reshape(len(g), count)
        t_all[r] = sec[g] * 1_000_000_000 + nsec[g].astype(np.int64)
        ns_all[r] = nsec[g]
        ok[r] = True
    bad.sort()
    return F64Batch(t_all[ok], ns_all[ok], vals[ok], ok, bad)


# ----------------------------------------------------------------- sequential (few messages)

class _Cursor:
    """Reads CDR (aligned, either endianness) or ROS 1 (packed, little-endian) fields."""

    def __init__(self, data: bytes, ros1: bool) -> None:
        self.data = data
        self.ros1 = ros1
        if ros1:
            self.e, self.pos, self.base = "<", 0, 0
        else:
            if len(data) < 4:
                raise Truncated("encapsulation")
            rep = data[0] * 256 + data[1]
            if rep not in (0, 1):
                raise ValueError(f"unsupported CDR encapsulation {data[:2].hex()}")
            self.e, self.pos, self.base = ("<" if rep == 1 else ">"), 4, 4

    def _take(self, fmt: str, field: str, n: int = 1) -> tuple:
        size = struct.calcsize(fmt)
        if not self.ros1:
            self.pos += (-(self.pos - self.base)) % size
        end = self.pos + size * n
        if end > len(self.data):
            raise Truncated(field)
        out = struct.unpack_from(f"{self.e}{n}{fmt}", self.data, self.pos)
        self.pos = end
        return out

    def u32(self, field: str) -> int:
        return self._take("I", field)[0]

    def f64s(self, n: int, field: str) -> tuple:
        return self._take("d", field, n) if n else ()

    def string(self, field: str) -> str:
        n = self.u32(field)
        end = self.pos + n
        if end > len(self.data) or (not self.ros1 and n < 1):
            raise Truncated(field)
        raw = self.data[self.pos:end if self.ros1 else end - 1]
        self.pos = end
        return raw.decode("utf-8")

    def octets(self, field: str) -> bytes:
        n = self.u32(field)
        end = self.pos + n
        if end > len(self.data):
            raise Truncated(field)
        out = self.data[self.pos:end]
        self.pos = end
        return out

    def octet(self, field: str) -> int:
        if self.pos >= len(self.data):
            raise Truncated(field)
        self.pos += 1
        return self.data[self.pos - 1]

    def header(self) -> SimpleNamespace:
        if self.ros1:
            self.u32("header.seq")
            sec = self.u32("header.stamp")
        else:
            sec = self._take("i", "header.stamp")[0]
        nsec = self.u32("header.stamp")
        return SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nsec),
                               frame_id=self.string("header.frame_id"))


def decode_sequential(msgtype: str, data: bytes, ros1: bool = False) -> SimpleNamespace:
    """CompressedImage or CameraInfo as attribute namespaces (the fields a dive uses).

    Raises :class:`Truncated` naming the field that does not fit, ValueError for an
    encapsulation other than plain CDR.
    """
    c = _Cursor(data, ros1)
    hdr = c.header()
    if msgtype == "sensor_msgs/msg/CompressedImage":
        fmt = c.string("format")
        return SimpleNamespace(header=hdr, format=fmt, data=c.octets("data"))
    height, width = c.u32("height"), c.u32("width")
    model = c.string("distortion_model")
    d = c.f64s(c.u32("d"), "d")
    k, r, p = c.f64s(9, "k"), c.f64s(9, "r"), c.f64s(12, "p")
    for field in ("binning_x", "binning_y", "roi.x_offset", "roi.y_offset", "roi.height",
                  "roi.width"):
        c.u32(field)
    c.octet("roi.do_rectify")
    return SimpleNamespace(header=hdr, height=height, width=width, distortion_model=model,
                           d=list(d), k=list(k), r=list(r), p=list(p))
