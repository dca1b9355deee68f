"""In-memory dive data: the sensor streams of one recorded or simulated dive.

Stamps are integer nanoseconds of sensor time (ROS header stamps). Fields are SI in the
sensor's own frame: magnetometer in M (tesla), IMU in B (rad/s, m/s^2 specific force).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MagSamples:
    t_ns: np.ndarray  # (N,) int64
    field: np.ndarray  # (N, 3) T, frame M


@dataclass
class ImuSamples:
    t_ns: np.ndarray  # (N,) int64
    gyro: np.ndarray  # (N, 3) rad/s, frame B
    accel: np.ndarray  # (N, 3) m/s^2 specific force, frame B
    orientation: np.ndarray | None = None  # (N, 4) xyzw R_WB when the driver provides it


@dataclass
class PressureSamples:
    t_ns: np.ndarray  # (N,) int64
    pressure_pa: np.ndarray  # (N,) absolute pressure at B's origin


@dataclass
class ImageFrame:
    t_ns: int
    format: str  # "jpeg", "png" (CompressedImage) or a raw encoding such as "mono8"
    data: bytes  # compressed bytes, or raw pixel bytes for Image
    width: int = 0  # raw images only
    height: int = 0


@dataclass
class CameraInfo:
    t_ns: int
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    D: np.ndarray  # distortion coefficients
    distortion_model: str = "plumb_bob"


@dataclass
class Dive:
    """All streams of a dive, sorted by stamp. ``skipped`` lists messages that were dropped."""

    mag: MagSamples
    imu: ImuSamples
    images: list[ImageFrame] = field(default_factory=list)
    camera_info: CameraInfo | None = None
    pressure: PressureSamples | None = None
    source: str = "<memory>"
    skipped: list[str] = field(default_factory=list)
    stamps: dict = field(default_factory=dict)  # kind -> emfusion.io.stamps.StampReport (file order)

    @property
    def t0_ns(self) -> int:
        """First magnetometer stamp: the origin of dive-relative time."""
        return int(self.mag.t_ns[0])

    @property
    def duration_s(self) -> float:
        return float(self.mag.t_ns[-1] - self.mag.t_ns[0]) * 1e-9
