"""The push/poll interface of emfusion's online estimators, as a navigation stack drives them.

Both :class:`emfusion.smoother.online.OnlineSmoother` (iSAM2 fixed-lag smoother) and
:class:`emfusion.filter.online.OnlineFilter` (error-state EKF) implement it, so a stack can
swap one for the other. Samples are pushed in arrival order, one at a time (``push_imu``)
or as arrays (``push_imu_batch``); stamps are int64 ns on the dive's clock, units SI,
frames per docs/data-contract.md (IMU in B, magnetometer in M).
:meth:`~OnlineEstimator.poll` returns the newest :class:`~emfusion.smoother.output.Estimate` (pose of B in the dock frame D with its
ROS-order covariance), each made from the data that arrived by its stamp. Bad arguments
raise ValueError, run-time failures :class:`~emfusion.errors.EstimationError`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from emfusion.frontend.measurements import FieldMeasurements
    from emfusion.io.estimates import PoseEstimates
    from emfusion.smoother.output import Estimate
    from emfusion.types import RecordKind


@runtime_checkable
class OnlineEstimator(Protocol):
    """Samples in, estimates out (see the module docstring)."""

    def push(self, kind: RecordKind | str, record) -> None:
        """One :func:`~emfusion.io.dive_mcap.iter_dive` record of the given kind."""

    def push_imu(self, t_ns: int, gyro, accel) -> None:
        """One IMU sample: angular rate (3,) rad/s and specific force (3,) m/s^2, frame B."""

    def push_imu_batch(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        """IMU samples (N,), (N, 3), (N, 3), as N :meth:`push_imu` calls."""

    def push_mag(self, t_ns: int, field) -> None:
        """One magnetometer sample (3,) T, frame M."""

    def push_mag_batch(self, t_ns: np.ndarray, field: np.ndarray) -> None:
        """Magnetometer samples (N,), (N, 3), as N :meth:`push_mag` calls."""

    def push_pressure(self, t_ns: int, pressure_pa: float) -> None:
        """One absolute pressure, Pa."""

    def push_field(self, fm: FieldMeasurements) -> None:
        """Field windows of an external front end, stamped at their centres."""

    def push_image(self, frame, camera_info=None) -> None:
        """One camera frame (ArUco sightings; the EKF does not use them)."""

    def poll(self) -> Estimate | None:
        """The newest estimate, None before the first."""

    def estimates(self, label: str = ...) -> PoseEstimates:
        """Every estimate emitted so far (with ``keep_history``)."""

    def finish(self) -> None:
        """End of data: flush the front end and apply what is pending."""


def dispatch(est: OnlineEstimator, kind, record) -> bool:
    """Push an :func:`~emfusion.io.dive_mcap.iter_dive` record into ``est`` by its kind
    (:class:`~emfusion.types.RecordKind`; ValueError for an unknown kind); False for a
    CameraInfo record, which the caller keeps or ignores."""
    from emfusion.types import RecordKind

    kind = RecordKind(kind)
    if kind is RecordKind.IMU:
        est.push_imu(record.t_ns, record.gyro, record.accel)
    elif kind is RecordKind.MAG:
        est.push_mag(record.t_ns, record.field)
    elif kind is RecordKind.PRESSURE:
        est.push_pressure(record.t_ns, record.pressure_pa)
    elif kind is RecordKind.IMAGE:
        est.push_image(record)
    else:
        return False
    return True
