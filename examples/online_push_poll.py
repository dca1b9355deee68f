"""Online fusion as a navigation stack drives it: push samples as they arrive, poll at 10 Hz.

A short dynamic dive (hold, then 0.1 m/s along a line past the beacon) is simulated in
memory; its IMU, magnetometer and pressure samples are pushed one at a time in stamp order,
as a sensor driver would deliver them, into the online iSAM2 smoother (or, with
``--estimator filter``, the error-state EKF: the same interface). The streaming front end
(``frontend="auto"``) turns the raw magnetometer samples into field windows. Every 100 ms
of data the newest estimate is polled; once a second its position error against the
simulated truth and its reported 1-sigma position std are printed.

    python examples/online_push_poll.py [--estimator smoother|filter] [--duration 20] [--seed 1]
"""

from __future__ import annotations

import argparse
import heapq

import numpy as np

import emfusion
from emfusion.frontend.handshake import truth_handshake


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimator", choices=("smoother", "filter"), default="smoother")
    ap.add_argument("--duration", type=float, default=20.0, help="dive length, s")
    ap.add_argument("--seed", type=int, default=1, help="simulation seed")
    args = ap.parse_args(argv)

    cfg = emfusion.load_config()  # the shipped hardware description (data/paper.toml)
    dive, truth = emfusion.simulate("dynamic", cfg, seed=args.seed,
                                    options=emfusion.SimOptions(duration_s=args.duration,
                                                                camera=False))
    # the handshake (docking camera or operator): pose of the vehicle in the dock frame at
    # the start, with its uncertainty (1 cm, 2 deg); here drawn from the truth
    hs = truth_handshake(truth, 0.0, np.random.default_rng(args.seed))
    Estimator = emfusion.OnlineSmoother if args.estimator == "smoother" else emfusion.OnlineFilter
    est: emfusion.OnlineEstimator = Estimator(cfg, hs, frontend="auto")

    # what the drivers deliver, merged in stamp order: (t_ns, kind, index)
    K = emfusion.RecordKind
    streams = [((int(t), K.IMU, i) for i, t in enumerate(dive.imu.t_ns)),
               ((int(t), K.MAG, i) for i, t in enumerate(dive.mag.t_ns)),
               ((int(t), K.PRESSURE, i) for i, t in enumerate(dive.pressure.t_ns))]
    poll_ns = 100_000_000  # 10 Hz
    next_poll = hs.t_ns
    errors, stds = [], []
    print(f"{args.estimator}: {args.duration:.0f} s dive, handshake at t = 0")
    print("    t s   error cm   sigma cm   valid")
    for t, kind, i in heapq.merge(*streams):
        if kind is K.IMU:
            est.push_imu(t, dive.imu.gyro[i], dive.imu.accel[i])  # rad/s, m/s^2, frame B
        elif kind is K.MAG:
            est.push_mag(t, dive.mag.field[i])  # T, frame M
        else:
            est.push_pressure(t, dive.pressure.pressure_pa[i])  # Pa
        if t < next_poll:
            continue
        next_poll += poll_ns
        e = est.poll()  # newest Estimate (None before the first)
        if e is None:
            continue
        err = float(np.linalg.norm(e.r_D - truth.interp_r(np.array([e.t_ns]))[0]))
        sigma = float(e.position_std.max())
        errors.append(err)
        stds.append(sigma)
        if len(errors) % 10 == 1:
            print(f"{(e.t_ns - hs.t_ns) * 1e-9:7.1f} {100 * err:10.2f} {100 * sigma:10.2f}   "
                  f"{e.valid}{' ' + ','.join(e.health_names()) if e.health else ''}")
    est.finish()
    errors, stds = np.array(errors), np.array(stds)
    print(f"{len(errors)} polls: RMS error {100 * np.sqrt(np.mean(errors**2)):.2f} cm, "
          f"median sigma {100 * np.median(stds):.2f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
