"""Batch smoothing of a recorded dive: read the MCAP file, smooth it whole, compare to truth.

A short dynamic dive is simulated and written as a dive record (ROS 2 messages in MCAP,
as the vehicle would log it) to a temporary directory, read back with the dive reader,
and smoothed whole (:func:`emfusion.smooth`: a fixed-lag pass, then Gauss-Newton over
the full graph and the marginal of every keyframe). Its position error against the
simulated truth and its reported 1-sigma position std are printed.

    python examples/batch_smooth.py [--duration 20] [--seed 1]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import emfusion
from emfusion.frontend.handshake import truth_handshake
from emfusion.simulation.simulate import write_simulation


def rms_cm(est: emfusion.PoseEstimates, truth) -> float:
    """RMS position error [cm] of the valid estimates against the simulated truth."""
    m = est.valid
    err = est.position[m] - truth.interp_r(est.t_ns[m])
    return 100.0 * float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="dive length, s")
    ap.add_argument("--seed", type=int, default=1, help="simulation seed")
    args = ap.parse_args(argv)

    cfg = emfusion.load_config()
    dive, truth = emfusion.simulate("dynamic", cfg, seed=args.seed,
                                    options=emfusion.SimOptions(duration_s=args.duration,
                                                                camera=False))
    with tempfile.TemporaryDirectory() as tmp:
        path = write_simulation(Path(tmp), dive, truth, cfg) / "dive.mcap"
        dive = emfusion.read_dive(path, cfg.topics)  # what a user does with a logged dive
    hs = truth_handshake(truth, 0.0, np.random.default_rng(args.seed))
    res = emfusion.smooth(dive, cfg, hs)
    batch = res.estimates()
    print(f"batch: {len(batch.t_ns)} estimates, Gauss-Newton {res.iterations} iterations, "
          f"error {res.error_initial:.4g} -> {res.error_final:.4g}"
          + (f" (fell back to the online estimates: {res.fallback})" if res.fallback else ""))
    sig = np.sqrt(np.max(np.diagonal(batch.cov, axis1=1, axis2=2)[:, :3], axis=1))
    print(f"batch RMS error {rms_cm(batch, truth):.2f} cm, "
          f"median sigma {100 * np.median(sig):.2f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
