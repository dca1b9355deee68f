"""``emfusion lockin DIVE.mcap -o OUT.mcap``: the lock-in front end's outputs as MCAP.

Per coil K (1-based), geometry_msgs/msg/Vector3Stamped (x, y, z = handshake-frame axes):
``/lockin/coilK/amplitude`` |Z| [T] (Eq. 16), ``/lockin/coilK/phase`` arg Z [rad]
(Eq. 17), ``/lockin/coilK/signed`` the projection onto the tracked carrier,
Re(Z exp(-i psi)) [T] (sign per coil fixed up to one overall sign; the sign logic fixes it
at the handshake). ``/lockin/frequency`` x, y, z = tracked frequency of coils 1..3 [Hz];
``/lockin/validity`` x = 1 if valid else 0, y = flag bits (see
``emfusion.frontend.lockin.FLAGS``), z = number of coils whose carrier track is locked.
frame_id is ``handshake`` when the samples were rotated into the handshake frame (vision
or ``--init-position`` handshake plus gyro integration), else ``magnetometer``.
Output rate: ``frontend.output_rate_hz`` (default 20 Hz), ``--full-rate`` for every sample.
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.frontend.handshake import add_init_arguments

    p.add_argument("dive", help="dive MCAP file")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("-o", "--output", required=True, help="output MCAP file")
    p.add_argument("--full-rate", action="store_true", help="write every magnetometer sample")
    p.add_argument("--no-track", action="store_true", help="no carrier-frequency tracking")
    p.add_argument("--sensor-frame", action="store_true",
                   help="do not rotate into the handshake frame (stay in frame M)")
    add_init_arguments(p)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from emfusion.config import load_config
    from emfusion.errors import EstimationError
    from emfusion.frontend.attitude import handshake_rotations
    from emfusion.frontend.lockin import lockin_batch
    from emfusion.geometry import rpy_to_matrix
    from emfusion.io.dive_mcap import read_dive
    from emfusion.io.mcap_writer import RosMcapWriter, header_f64_messages

    cfg = load_config(args.config)
    dive = read_dive(args.dive, cfg.topics)
    mag = dive.mag
    R_HM, frame = None, "magnetometer"
    if not args.sensor_frame:
        from emfusion.frontend.handshake import handshake_from_args

        try:
            hs = handshake_from_args(args, dive, cfg)
            if len(dive.imu.t_ns) < 2:
                raise EstimationError("no IMU samples to integrate the attitude")
            R_BM = rpy_to_matrix(*np.radians(cfg.magnetometer.misalignment_rpy_deg))
            R_HM = handshake_rotations(mag.t_ns, dive.imu.t_ns, dive.imu.gyro, hs.R_DB,
                                       hs.t_ns, R_BM)
            frame = "handshake"
        except EstimationError as e:
            log.warning("no handshake (%s): lock-in outputs stay in the magnetometer frame", e)
    out = lockin_batch(cfg, mag.t_ns, mag.field, R_HM, t0_ns=dive.t0_ns,
                       track=not args.no_track)
    if not args.full_rate:
        out = out.decimate(max(1, round(len(mag.t_ns) / max(dive.duration_s, 1e-9)
                                        / cfg.frontend.output_rate_hz)))
    V3 = "geometry_msgs/msg/Vector3Stamped"
    streams = []
    for k in range(out.z.shape[1]):
        base = f"/lockin/coil{k + 1}"
        streams += [(f"{base}/amplitude", out.amplitude[:, k]), (f"{base}/phase", out.phase[:, k]),
                    (f"{base}/signed", out.signed[:, k])]
    nc = out.z.shape[1]
    freq = np.zeros((len(out), 3))
    freq[:, :min(nc, 3)] = out.freq_hz[:, :3]
    streams.append(("/lockin/frequency", freq))
    streams.append(("/lockin/validity", np.stack(
        [out.valid.astype(float), out.flags.astype(float), out.locked.sum(axis=1)], axis=1)))
    with RosMcapWriter(args.output) as w:
        for topic, values in tqdm(streams, desc="writing", unit="topic", leave=False):
            for t, data in zip(out.t_ns.tolist(), header_f64_messages(out.t_ns, frame, values),
                               strict=True):
                w.write_cdr(topic, V3, data, t)
    log.info("%d lock-in outputs (%s frame, %.1f%% valid) -> %s", len(out), frame,
             100.0 * out.valid.mean(), args.output)
    return 0
