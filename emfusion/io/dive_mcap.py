"""Dive files: a :class:`~emfusion.dive.Dive` as ROS 2 messages in an MCAP file.

Topics and types follow the input contract of docs/data-contract.md: MagneticField
(tesla, frame M, frame_id ``mag``), Imu (rad/s and m/s^2 specific force, frame B,
frame_id ``base_link``; orientation used only when ``orientation_covariance[0] != -1``),
CompressedImage (``jpeg``/``png``) or Image on the image topic, CameraInfo, and
FluidPressure (Pa) when the dive has a depth sensor.

Stamps are header stamps (integer ns). Files written here carry log time = publish
time = header stamp, in stamp order. Foreign files may be ordered by log (receive) time
instead: :func:`read_dive` sorts every stream by header stamp, :func:`iter_dive` reorders
within a window and reports what it had to drop. Every dropped or undecodable message is
reported as one line naming the file, topic, stamp and reason.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.config import Topics
from emfusion.dive import CameraInfo, Dive, ImageFrame
from emfusion.errors import DiveError
from emfusion.io.dive_reader import read_dive
from emfusion.io.dive_stream import DiveIterator, iter_dive
from emfusion.io.mcap_writer import RosMcapWriter, header, header_f64_messages
from emfusion.io.records import (
    COMPRESSED_FORMATS,
    FRAME_IDS,
    WRITE_RANK,
    ImuMsg,
    MagMsg,
    PressureMsg,
    Record,
)

__all__ = ["DiveIterator", "ImuMsg", "MagMsg", "PressureMsg", "Record", "iter_dive",
           "read_dive", "write_dive"]

logger = logging.getLogger(__name__)


# ------------------------------------------------------------------------- writing

def _cov(std: float | None) -> list[float]:
    v = 0.0 if std is None else float(std) ** 2  # all zero = "covariance unknown" in ROS
    return [v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v]


def _camera_info_msg(t: int, c: CameraInfo) -> dict[str, Any]:
    K = np.asarray(c.K, dtype=np.float64).reshape(3, 3)
    P = np.hstack([K, np.zeros((3, 1))])
    return {"header": header(t, FRAME_IDS["camera_info"]), "height": int(c.height),
            "width": int(c.width), "distortion_model": c.distortion_model,
            "d": np.asarray(c.D, dtype=np.float64).ravel().tolist(), "k": K.ravel().tolist(),
            "r": np.eye(3).ravel().tolist(), "p": P.ravel().tolist(), "binning_x": 0,
            "binning_y": 0, "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                                    "do_rectify": False}}


def _image_msg(f: ImageFrame) -> tuple[str, dict[str, Any]]:
    hdr = header(f.t_ns, FRAME_IDS["image"])
    if f.format in COMPRESSED_FORMATS:
        return "sensor_msgs/msg/CompressedImage", {"header": hdr, "format": f.format,
                                                   "data": bytes(f.data)}
    if f.height <= 0 or f.width <= 0 or len(f.data) % f.height:
        raise DiveError(f"raw image at stamp {f.t_ns} ns: {len(f.data)} bytes do not make "
                        f"{f.height} rows of width {f.width}")
    return "sensor_msgs/msg/Image", {
        "header": hdr, "height": int(f.height), "width": int(f.width), "encoding": f.format,
        "is_bigendian": 0, "step": len(f.data) // f.height, "data": bytes(f.data)}


def _float_streams(dive: Dive, orient: np.ndarray | None, mag_std: float | None,
                   gyro_std: float | None, accel_std: float | None,
                   p_std: float | None) -> dict[str, tuple[str, list[bytes]]]:
    """CDR bytes of the mag, IMU and pressure messages (Header + float64 fields)."""
    mag, imu = dive.mag, dive.imu
    n = len(imu.t_ns)
    ones = np.ones((len(mag.t_ns), 1))
    mag_vals = np.hstack([mag.field, ones * _cov(mag_std)])
    q = np.zeros((n, 4)) if orient is None else orient.copy()
    q_cov = np.zeros((n, 9))
    missing = ~np.all(np.isfinite(q), axis=1) if orient is not None else np.ones(n, bool)
    q[missing] = 0.0
    q_cov[missing, 0] = -1.0  # ROS: orientation not provided
    ones = np.ones((n, 1))
    imu_vals = np.hstack([q, q_cov, imu.gyro, ones * _cov(gyro_std), imu.accel,
                          ones * _cov(accel_std)])
    out = {"mag": ("sensor_msgs/msg/MagneticField",
                   header_f64_messages(mag.t_ns, FRAME_IDS["mag"], mag_vals)),
           "imu": ("sensor_msgs/msg/Imu",
                   header_f64_messages(imu.t_ns, FRAME_IDS["imu"], imu_vals))}
    if dive.pressure is not None:
        p = np.asarray(dive.pressure.pressure_pa, dtype=np.float64).reshape(-1, 1)
        var = 0.0 if p_std is None else float(p_std) ** 2
        out["pressure"] = ("sensor_msgs/msg/FluidPressure", header_f64_messages(
            dive.pressure.t_ns, FRAME_IDS["pressure"], np.hstack([p, np.full_like(p, var)])))
    return out


def write_dive(path: str | Path, dive: Dive, topics: Topics | None = None, *,
               mag_noise_std: float | None = None, gyro_noise_std: float | None = None,
               accel_noise_std: float | None = None, pressure_noise_std: float | None = None,
               chunk_size: int = 1024 * 1024, compression: str = "zstd",
               enable_crcs: bool = True, progress: bool = False, arrival_order: bool = False) -> None:
    """Write ``dive`` to an MCAP file of ROS 2 messages, all streams in stamp order.

    ``arrival_order``: instead, each stream's messages in their array order, logged at the
    running maximum of their stamps (as a recorder receives a stream whose clock steps
    back: header stamps go back, log times do not).

    Noise standard deviations (T, rad/s, m/s^2, Pa) fill the diagonal covariances; left
    None the covariance is all zero ("unknown"). IMU rows whose orientation is missing
    (``dive.imu.orientation`` None or a non-finite row) get ``orientation_covariance[0] =
    -1``. CameraInfo is written with every image (same stamp) and once at its own stamp
    when that is not an image stamp, so reading back gives the earliest of them. Compressed
    frames ('jpeg'/'png') become CompressedImage, other formats raw Image with that
    encoding. ``chunk_size``, ``compression`` ('zstd', 'lz4', 'none') and ``enable_crcs``
    go to the MCAP writer; smaller chunks lose less to a truncation. The file appears
    atomically (written to ``<path>.part`` first).
    """
    topics = topics or Topics()
    path = Path(path)
    mag, imu = dive.mag, dive.imu
    n_mag, n_imu = len(mag.t_ns), len(imu.t_ns)
    if np.shape(mag.field) != (n_mag, 3) or np.shape(imu.gyro) != (n_imu, 3) \
            or np.shape(imu.accel) != (n_imu, 3):
        raise DiveError(f"{path}: dive arrays have inconsistent shapes")
    orient = None if imu.orientation is None else np.asarray(imu.orientation, np.float64)
    if orient is not None and orient.shape != (n_imu, 4):
        raise DiveError(f"{path}: imu.orientation has shape {orient.shape}, expected ({n_imu}, 4)")
    kinds = {"camera_info": topics.camera_info, "image": topics.image}
    if len({topics.mag, topics.imu, topics.image, topics.camera_info, topics.pressure}) < 5:
        raise DiveError(f"{path}: two streams share one topic in {topics}")

    images = list(dive.images)
    info_stamps: list[int] = []
    if dive.camera_info is not None:
        info_stamps = sorted({int(f.t_ns) for f in images} | {int(dive.camera_info.t_ns)})
    streams = [("camera_info", np.array(info_stamps, np.int64)),
               ("image", np.array([f.t_ns for f in images], np.int64)),
               ("imu", np.asarray(imu.t_ns, np.int64)), ("mag", np.asarray(mag.t_ns, np.int64))]
    if dive.pressure is not None:
        streams.append(("pressure", np.asarray(dive.pressure.t_ns, np.int64)))
    t_all = np.concatenate([s for _, s in streams])
    kind_all = np.concatenate([np.full(len(s), WRITE_RANK[k]) for k, s in streams])
    idx_all = np.concatenate([np.arange(len(s)) for _, s in streams])
    log_all = t_all
    if arrival_order:
        log_all = np.concatenate([np.maximum.accumulate(st) if len(st) else st for _, st in streams])
    order = np.lexsort((idx_all, kind_all, log_all))
    by_rank = {WRITE_RANK[k]: k for k, _ in streams}

    cdr = _float_streams(dive, orient, mag_noise_std, gyro_noise_std, accel_noise_std,
                         pressure_noise_std)
    tmp = path.with_name(path.name + ".part")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(order), desc=f"write {path.name}", unit="msg", leave=False)
    try:
        with RosMcapWriter(tmp, chunk_size, compression, enable_crcs) as w:
            for j in order:
                kind, i, t = by_rank[int(kind_all[j])], int(idx_all[j]), int(t_all[j])
                lt = int(log_all[j])
                if kind in cdr:
                    msgtype, data = cdr[kind]
                    w.write_cdr(getattr(topics, kind), msgtype, data[i], lt)
                elif kind == "image":
                    msgtype, msg = _image_msg(images[i])
                    w.write(kinds["image"], msgtype, msg, lt)
                else:
                    w.write(kinds["camera_info"], "sensor_msgs/msg/CameraInfo",
                            _camera_info_msg(t, dive.camera_info), lt)
                if bar is not None:
                    bar.update()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    logger.info("%s: wrote %d messages", path, len(order))
