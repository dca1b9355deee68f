"""Enumerations of emfusion's fixed choices.

Each is a :class:`enum.StrEnum` whose values are the strings used in the TOML config, the
MCAP readers and the JSON outputs, so a member compares equal to its string
(``FieldModel.DIPOLE == "dipole"``) and ``FieldModel("dipole")`` parses one (ValueError for
anything else). :class:`Health` is an :class:`enum.IntFlag`: the health bits of an estimate.
"""

from __future__ import annotations

from enum import IntFlag, StrEnum


class RecordKind(StrEnum):
    """Kind of a dive record (:func:`emfusion.io.dive_mcap.iter_dive`) pushed into an
    online estimator with ``push(kind, record)``."""

    IMU = "imu"  # ImuSample: gyro rad/s, specific force m/s^2, frame B
    MAG = "mag"  # magnetometer sample: field T, frame M
    PRESSURE = "pressure"  # pressure Pa
    IMAGE = "image"  # camera frame
    CAMERA_INFO = "camera_info"  # camera intrinsics


class Frame(StrEnum):
    """Frame of signed coil fields (:class:`emfusion.frontend.measurements.FieldMeasurements`)."""

    M = "M"  # magnetometer
    H = "H"  # the handshake's body frame, levelled by the front end's attitude
    W = "W"  # world (dock frame at the handshake)


class FieldModel(StrEnum):
    """Coil field model (``[beacon] model``)."""

    DIPOLE = "dipole"  # point dipole (the paper's Eq. 1)
    LOOP = "loop"  # finite circular current loop (elliptic integrals)


class DockMount(StrEnum):
    """How the dock is mounted (``[dock] mount``)."""

    HANGING = "hanging"  # on a wire from a surface platform: heave oscillator, slow yaw
    FIXED = "fixed"  # rigidly mounted (a tank): the dock does not move


class Health(IntFlag):
    """Health bits of an :class:`~emfusion.smoother.output.Estimate` (0: healthy)."""

    IMU_ONLY = 1  # no field update for the field timeout
    SATURATED = 2  # magnetometer saturated within the last second
    LARGE_COV = 4  # position std above valid_max_std_m (the estimate is not valid)
    NONFINITE = 8  # non-finite position or covariance (not valid)
