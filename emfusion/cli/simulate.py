"""``emfusion simulate SCENARIO -o DIR``: simulate a dive and its ground truth.

Writes DIR/dive.mcap (ROS 2, docs/data-contract.md), DIR/truth.npz, DIR/truth.tum (r_D, q_DB),
DIR/truth_dock.tum and DIR/meta.json. Same seed and options, same dive.
"""

from __future__ import annotations

import argparse


def _values(text: str) -> float | tuple[float, ...]:
    """'0.1' -> 0.1 (magnitude, random signs); '0.1,-0.05,0.08' -> explicit per coil/axis."""
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or a comma list, got {text!r}") from None
    return parts[0] if len(parts) == 1 else tuple(parts)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.simulation.trajectory import SCENARIOS

    p.add_argument("scenario", choices=SCENARIOS, help="paper scenario to simulate")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="random seed of the dive (default 0)")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("--model", choices=("dipole", "loop"),
                   help="field model of the truth (default: the config's beacon.model)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="dive length in s (docking/dynamic: extended; others: cut or padded)")
    imp = p.add_argument_group("impairments (truth only; a single value gets random signs "
                               "per coil/axis from --impairment-seed)")
    imp.add_argument("--moment-error", type=_values, metavar="E",
                     help="relative coil moment error, e.g. 0.1 (paper: 10 %%)")
    imp.add_argument("--misalignment-deg", type=_values, metavar="DEG",
                     help="magnetometer misalignment per axis, e.g. 5 (paper: 5 deg)")
    imp.add_argument("--frequency-error", type=_values, metavar="E",
                     help="relative coil frequency error, e.g. 0.006 (lab: 0.56-0.7 %%)")
    imp.add_argument("--jitter-ms", type=float, default=0.0, metavar="MS",
                     help="std of the magnetometer's sample-time jitter, ms")
    imp.add_argument("--impairment-seed", type=int, help="seed of the impairments (default: --seed)")
    s = p.add_argument_group("scenario and sensors")
    s.add_argument("--no-depth", action="store_true", help="omit the pressure stream")
    s.add_argument("--no-camera", action="store_true", help="omit the camera frames")
    s.add_argument("--no-noise", action="store_true", help="ideal sensors (no noise or biases)")
    s.add_argument("--no-waves", action="store_true", help="dock without heave or tilt")
    s.add_argument("--heave", type=_values, metavar="M",
                   help="heave amplitudes in m, e.g. 0.05,0.03 (turns waves on in any scenario)")
    s.add_argument("--heave-periods", type=_values, metavar="S", default=(7.0, 5.0),
                   help="heave periods in s (default 7,5)")
    s.add_argument("--dwell", type=float, default=8.0, metavar="S",
                   help="dwell per point in static/range (default 8 s)")
    s.add_argument("--handshake", type=float, default=10.0, metavar="S",
                   help="docking: handshake hold (default 10 s)")
    s.add_argument("--azimuth-deg", type=float, default=25.0,
                   help="docking: bearing of the handshake point from the dock (default 25)")
    s.add_argument("--dock-depth", type=float, default=1.5, metavar="M",
                   help="depth of the dock below the surface at dive start (default 1.5 m)")
    s.add_argument("--jpeg-quality", type=int, default=80, help="JPEG quality of the frames")
    s.add_argument("--truth-rate", type=float, metavar="HZ",
                   help="truth grid rate (default: the magnetometer's stamps)")


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import logging
    import time

    import numpy as np

    from emfusion.config import load_config
    from emfusion.errors import ConfigError
    from emfusion.simulation.impairments import Impairments
    from emfusion.simulation.simulate import SimOptions, simulate, write_simulation
    from emfusion.simulation.trajectory import NO_WAVES, ScenarioOptions, Waves

    log = logging.getLogger("emfusion.simulate")
    cfg = load_config(args.config)
    waves = None
    if args.no_waves:
        waves = NO_WAVES
    elif args.heave is not None:
        amps = tuple(np.atleast_1d(args.heave).tolist())
        periods = tuple(np.atleast_1d(args.heave_periods).tolist())
        if len(periods) != len(amps):
            raise ConfigError(f"--heave has {len(amps)} amplitudes but --heave-periods "
                              f"{len(periods)} periods")
        waves = dataclasses.replace(Waves(), heave_amplitudes_m=amps, heave_periods_s=periods)
    for name in ("dwell", "handshake", "duration", "truth_rate"):
        v = getattr(args, name)
        if v is not None and v <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    if not 1 <= args.jpeg_quality <= 100:
        raise ConfigError(f"--jpeg-quality must be in 1..100, got {args.jpeg_quality}")
    imp = Impairments(moment_error=args.moment_error, misalignment_deg=args.misalignment_deg,
                      frequency_error=args.frequency_error, jitter_s=args.jitter_ms * 1e-3,
                      seed=args.seed if args.impairment_seed is None else args.impairment_seed)
    opts = SimOptions(
        model=args.model, depth=False if args.no_depth else None, camera=not args.no_camera,
        noise=not args.no_noise, duration_s=args.duration, dock_depth_m=args.dock_depth,
        jpeg_quality=args.jpeg_quality, truth_rate_hz=args.truth_rate, progress=True,
        scenario=ScenarioOptions(dwell_s=args.dwell, handshake_s=args.handshake,
                                 azimuth_deg=args.azimuth_deg, waves=waves),
    )
    t0 = time.perf_counter()
    dive, truth = simulate(args.scenario, cfg, args.seed, imp, opts)
    t_sim = time.perf_counter() - t0
    options = {k: v for k, v in sorted(vars(args).items()) if k not in ("command", "verbose", "output")}
    out = write_simulation(args.output, dive, truth, cfg, progress=True, extra_meta={
        "config": args.config or "default (emfusion/data/paper.toml)", "cli_options": options})
    log.info("wrote %s (%.1f s dive, %d frames): simulated in %.1f s, %.1f s in all", out,
             dive.duration_s, len(dive.images), t_sim, time.perf_counter() - t0)
    return 0
