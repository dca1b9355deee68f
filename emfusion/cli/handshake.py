"""``emfusion handshake DIVE.mcap``: print the handshake (vision or manual) as JSON.

The first frames in which the dock's ArUco markers are seen give the magnetometer's
position in the dock frame, the body attitude and the dock yaw, with covariance (ROS
order x, y, z, rot x, rot y, rot z; rotations perturb R_DB in the dock frame).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from emfusion.frontend.handshake import add_init_arguments

    p.add_argument("dive", help="dive MCAP file")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("--frames", type=int, default=5, metavar="N",
                   help="average up to N consecutive good frames (default 5)")
    p.add_argument("-o", "--output", help="also write the JSON to this file")
    add_init_arguments(p)


def run(args: argparse.Namespace) -> int:
    import json
    import re
    from pathlib import Path

    from emfusion.config import load_config
    from emfusion.errors import EstimationError
    from emfusion.frontend.handshake import handshake_from_args
    from emfusion.io.dive_mcap import read_dive

    cfg = load_config(args.config)
    if args.frames < 1:
        raise EstimationError(f"--frames must be >= 1, got {args.frames}")
    dive = read_dive(args.dive, cfg.topics)
    hs = handshake_from_args(args, dive, cfg, n_frames=args.frames)
    out = {"dive": str(args.dive), "config": cfg.source, **hs.to_dict(dive.t0_ns)}
    # One line per number list (the covariance prints as six rows).
    text = re.sub(r"\[\s+([-0-9.eE+,\s]+?)\s+\]",
                  lambda m: "[" + " ".join(m.group(1).split()) + "]", json.dumps(out, indent=2))
    print(text)
    if args.output:
        Path(args.output).write_text(text + "\n", encoding="utf-8")
    return 0
