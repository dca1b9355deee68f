"""Dive message records: decoded ROS 2 dive messages as small typed dataclasses.

Stamps are header stamps in integer ns; values SI in the sensor frame (docs/data-contract.md).
:func:`to_record` converts one decoded message and raises :class:`BadMessage` with the
reason when the message is unusable (NaN/inf values, invalid stamp, bad image layout).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from emfusion.dive import CameraInfo, ImageFrame
from emfusion.io.messages import RawMessage, stamp_to_ns

KINDS = ("mag", "imu", "image", "camera_info", "pressure")
REQUIRED = ("mag", "imu")
EXPECTED_TYPES = {
    "mag": ("sensor_msgs/msg/MagneticField",),
    "imu": ("sensor_msgs/msg/Imu",),
    "image": ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "pressure": ("sensor_msgs/msg/FluidPressure",),
}
FRAME_IDS = {"mag": "mag", "imu": "base_link", "image": "camera", "camera_info": "camera",
             "pressure": "base_link"}
COMPRESSED_FORMATS = ("jpeg", "png")
_BYTES_PER_PIXEL = {"mono8": 1, "8UC1": 1, "mono16": 2, "16UC1": 2, "bgr8": 3, "rgb8": 3,
                    "8UC3": 3, "bgra8": 4, "rgba8": 4, "8UC4": 4, "32FC1": 4}
# write order of kinds sharing one stamp: intrinsics before the frame they describe
WRITE_RANK = {"camera_info": 0, "image": 1, "imu": 2, "mag": 3, "pressure": 4}


@dataclass
class MagMsg:
    t_ns: int
    field: np.ndarray  # (3,) T, frame M


@dataclass
class ImuMsg:
    t_ns: int
    gyro: np.ndarray  # (3,) rad/s, frame B
    accel: np.ndarray  # (3,) m/s^2 specific force, frame B
    orientation: np.ndarray | None = None  # (4,) xyzw R_WB, None when not provided


@dataclass
class PressureMsg:
    t_ns: int
    pressure_pa: float  # absolute pressure at B's origin


Record = MagMsg | ImuMsg | PressureMsg | ImageFrame | CameraInfo


class BadMessage(Exception):
    """A message that is decoded but unusable (reason in args[0])."""


# ------------------------------------------------------------------ message -> record

def _vec(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _finite(name: str, *arrays: Any) -> None:
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise BadMessage(f"non-finite {name}")


def _image_record(t: int, msg: Any, msgtype: str) -> ImageFrame:
    if msgtype.endswith("/CompressedImage"):
        fmt = str(msg.format).lower()
        fmt = "png" if "png" in fmt else "jpeg" if ("jpeg" in fmt or "jpg" in fmt) else fmt
        if fmt not in COMPRESSED_FORMATS:
            raise BadMessage(f"unsupported CompressedImage format {msg.format!r}")
        if len(msg.data) == 0:
            raise BadMessage("empty image data")
        return ImageFrame(t, fmt, bytes(msg.data))
    w, h, step, data = int(msg.width), int(msg.height), int(msg.step), bytes(msg.data)
    if w == 0 or h == 0 or len(data) < step * h or step == 0:
        raise BadMessage(f"raw image {w}x{h} step {step} has {len(data)} bytes")
    bpp = _BYTES_PER_PIXEL.get(msg.encoding)
    data = data[: step * h]
    if bpp is not None and step != w * bpp:  # strip row padding
        if step < w * bpp:
            raise BadMessage(f"raw image step {step} < width {w} x {bpp} bytes")
        data = np.frombuffer(data, np.uint8).reshape(h, step)[:, : w * bpp].tobytes()
    return ImageFrame(t, str(msg.encoding), data, w, h)


def to_record(kind: str, raw: RawMessage) -> Record:
    """Convert a decoded message to its record; raises _Bad with the reason."""
    msg = raw.msg
    stamp = msg.header.stamp
    if not 0 <= int(stamp.nanosec) < 1_000_000_000:
        raise BadMessage(f"invalid header stamp nanosec {stamp.nanosec}")
    t = stamp_to_ns(stamp)
    if kind == "mag":
        field = _vec(msg.magnetic_field)
        _finite("magnetic field", field)
        return MagMsg(t, field)
    if kind == "imu":
        gyro, accel = _vec(msg.angular_velocity), _vec(msg.linear_acceleration)
        _finite("angular velocity or linear acceleration", gyro, accel)
        q = None
        if msg.orientation_covariance[0] != -1:
            o = msg.orientation
            q = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
            _finite("orientation", q)
            if not np.any(q):
                q = None  # all-zero quaternion: orientation not provided
        return ImuMsg(t, gyro, accel, q)
    if kind == "pressure":
        p = float(msg.fluid_pressure)
        _finite("fluid pressure", p)
        return PressureMsg(t, p)
    if kind == "image":
        return _image_record(t, msg, raw.msgtype)
    k, d = (msg.k, msg.d) if hasattr(msg, "k") else (msg.K, msg.D)  # ROS 1 names: K, D
    K = np.array(k, dtype=np.float64).reshape(3, 3)
    D = np.array(d, dtype=np.float64)
    _finite("camera matrix or distortion", K, D)
    if not np.any(K):
        raise BadMessage("uncalibrated camera (K is all zero)")
    return CameraInfo(t, int(msg.width), int(msg.height), K, D, str(msg.distortion_model))


def same_record(a: Record, b: Record) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True
