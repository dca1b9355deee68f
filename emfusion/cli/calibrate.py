"""``emfusion calibrate DIVE.mcap --config FILE -o calibrated.toml``: self-calibration.

Estimates each coil's moment scale, the magnetometer-to-IMU misalignment and the coils'
true frequencies jointly with the trajectory over the whole dive
(:func:`emfusion.calibration.calibrate.calibrate`) and writes a config with the
estimates, their 1-sigma uncertainties given as comments, that ``run``/``smooth`` can use.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.frontend.handshake import add_init_arguments

    p.add_argument("dive", help="dive MCAP file")
    p.add_argument("--config", help="hardware TOML to start from (default: the paper's)")
    p.add_argument("-o", "--output", required=True, metavar="TOML", help="calibrated config to write")
    p.add_argument("--scale-sigma", type=float, default=0.10,
                   help="prior std of each coil's moment scale (fraction, default 0.10)")
    p.add_argument("--misalignment-sigma", type=float, default=5.0, metavar="DEG",
                   help="prior std of each misalignment angle, deg (default 5)")
    p.add_argument("--no-frequencies", action="store_true", help="keep the configured frequencies")
    p.add_argument("--fixed-dock", action="store_true",
                   help="the beacon is rigidly mounted (tank calibration): no dock sway/heave, so "
                        "the handshake position and IMU displacements pin the common moment "
                        "scale (implied by the config's [dock] mount = \"fixed\")")
    p.add_argument("--init-std", type=float, metavar="M",
                   help="with --init-position: its std per axis, m (default 0.01). The common "
                        "moment scale is pinned to about 3 * std / range by it")
    p.add_argument("--no-zupt", action="store_true", help="no zero-velocity priors at detected dwells")
    p.add_argument("--no-sea", action="store_true",
                   help="keep the configured [dock] heave model (default: fit the sea's heave "
                        "oscillators to this dive and write them into [dock] for online use)")
    p.add_argument("--iterations", type=int, default=15, help="maximum Gauss-Newton iterations")
    p.add_argument("--json", metavar="FILE", help="also write the estimates as JSON")
    add_init_arguments(p)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from emfusion.calibration.calibrate import CalibrationPriors, calibrate
    from emfusion.calibration.result import calibrated_toml
    from emfusion.config import load_config
    from emfusion.errors import ConfigError
    from emfusion.frontend.handshake import handshake_from_args
    from emfusion.io.dive_mcap import read_dive

    if not (args.scale_sigma > 0 and args.misalignment_sigma > 0 and args.iterations > 0):
        raise ConfigError("--scale-sigma, --misalignment-sigma and --iterations must be > 0")
    cfg = load_config(args.config)
    dive = read_dive(args.dive, cfg.topics, progress=True)
    hs = handshake_from_args(args, dive, cfg)
    if args.init_std is not None:
        import math

        from emfusion.frontend.handshake import manual_handshake

        if args.init_position is None or not args.init_std > 0:
            raise ConfigError("--init-std needs --init-position and a value > 0 (m)")
        yaw = None if args.init_yaw is None else math.radians(args.init_yaw)
        hs = manual_handshake(hs.r_D, hs.t_ns, yaw=yaw, position_std_m=args.init_std)
    pri = CalibrationPriors(scale_sigma=args.scale_sigma, misalignment_sigma_deg=args.misalignment_sigma)
    from emfusion.calibration.calibrate import RestParams

    res = calibrate(dive, cfg, hs, priors=pri, max_iter=args.iterations, progress=True, rows=False,
                    rest=None if args.no_zupt else RestParams(), fixed_dock=args.fixed_dock)
    text = calibrated_toml(cfg, res, str(args.dive), frequencies=not args.no_frequencies)
    if not (args.no_sea or args.fixed_dock or cfg.dock.mount == "fixed"):
        text = _with_sea(text, dive, cfg, hs)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    summary = res.summary()
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print("\n".join(line for line in text.splitlines() if line.startswith("#")))
    return 0


def _with_sea(text: str, dive, cfg, hs) -> str:
    """The calibrated TOML ``text`` with the dive's fitted sea in [dock] (unchanged on failure)."""
    import logging
    import tomllib

    from emfusion.calibration.sea import sea_dock
    from emfusion.config import config_from_dict, config_to_toml
    from emfusion.errors import EstimationError
    from emfusion.smoother.batch import fit_dive_sea

    try:
        fit = fit_dive_sea(dive, cfg, hs)
    except EstimationError as exc:
        logging.getLogger(__name__).warning("sea fit failed (%s); [dock] left as configured", exc)
        return text
    if not fit.accepted:
        return _note(text, "#   sea: the fitted oscillators were not better "
                                                          "than the configured [dock] model (kept)")
    head = [line for line in text.splitlines() if line.startswith("#")]
    new = config_from_dict(tomllib.loads(text), source=cfg.source)
    new = new.replace(dock=sea_dock(new.dock, fit))
    comps = ", ".join(f"{T:.2f} s / damping {z:.3f} / std {s * 100:.1f} cm" for T, z, s in fit.components)
    head.append(f"#   sea (dock heave oscillators, fitted to this dive): {comps}")
    return "\n".join(head) + "\n\n" + config_to_toml(new)


def _note(text: str, line: str) -> str:
    """``text`` with the comment ``line`` appended to its header."""
    lines = text.splitlines()
    i = next((k for k, x in enumerate(lines) if not x.startswith("#")), len(lines))
    return "\n".join(lines[:i] + [line] + lines[i:]) + "\n"
