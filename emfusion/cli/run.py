"""``emfusion run DIVE.mcap -o OUT``: online replay of a dive through the iSAM2 smoother.

Samples are pushed in header-stamp order (as they would arrive), an estimate with
covariance is emitted every --keyframe-dt (and at every window centre) from data stamped
<= its time (the newest graph keyframe predicted with the IMU). OUT (a directory)
gets estimates.mcap (pose, dock heave, velocity), estimates.tum and summary.json (counts,
speed, update-latency percentiles, and RMSE when --truth is given).
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)

def add_common(p: argparse.ArgumentParser) -> None:
    from emfusion.frontend.handshake import add_init_arguments

    p.add_argument("dive", help="dive MCAP file")
    p.add_argument("--config", help="hardware TOML (default: the paper's; see emfusion config)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output directory")
    p.add_argument("--truth", metavar="TRUTH", help="truth.npz (or its directory) of a simulated dive")
    p.add_argument("--lag", type=float, default=5.0, metavar="S", help="fixed lag, s (default 5)")
    p.add_argument("--keyframe-dt", type=float, default=0.1, metavar="S",
                   help="estimate spacing, s (default 0.1; the graph's keyframes: the window "
                        "centres, SmootherParams.online_keyframe_dt_s)")
    p.add_argument("--no-camera", action="store_true", help="ignore marker sightings after the handshake")
    p.add_argument("--calibrate", action="store_true", default=None,
                   help="estimate the coil moment scales and the magnetometer misalignment in the "
                        "graph (priors: beacon.coils[].moment_sigma, magnetometer.misalignment_sigma_deg; "
                        "the estimates with their std go into summary.json; default: on wherever "
                        "the config gives a prior)")
    p.add_argument("--no-calibrate", action="store_false", dest="calibrate",
                   help="keep the configured moments and misalignment fixed")
    p.add_argument("--calibrated-config", metavar="TOML",
                   help="with --calibrate: write the config with the estimates (and their std as "
                        "the next priors) to TOML")
    add_init_arguments(p)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p)


def params_from_args(args):
    """SmootherParams from the options; without --calibrate / --no-calibrate the smoothers
    calibrate wherever the config has priors (SmootherParams.calibrate None)."""
    from emfusion.errors import EstimationError
    from emfusion.smoother.params import SmootherParams

    calibrate = getattr(args, "calibrate", None)
    if getattr(args, "calibrated_config", None) and calibrate is False:
        raise EstimationError("--calibrated-config needs the calibration (not --no-calibrate)")
    if not args.lag > 0 or not args.keyframe_dt > 0:
        raise EstimationError(f"--lag and --keyframe-dt must be > 0, got {args.lag}, {args.keyframe_dt}")
    return SmootherParams(lag_s=args.lag, keyframe_dt_s=args.keyframe_dt, calibrate=calibrate)


def summarise(est, truth_path, extra: dict) -> dict:
    """Summary dict: counts, validity, and position RMSE against truth when given."""
    import numpy as np

    s = {"estimates": len(est.t_ns), "valid": int(est.valid.sum()), **extra}
    if truth_path:
        from emfusion.simulation.truth import Truth

        truth = Truth.load(truth_path)
        from emfusion.evaluation import error_stats

        e = est.position - truth.interp_r(est.t_ns)
        ok = est.valid
        st = error_stats(e[ok])
        s["rmse_m"] = st.rmse_m if ok.any() else None
        s["max_error_m"] = st.max_m if ok.any() else None
        s["mean_error_m"] = [float(x) for x in e[ok].mean(axis=0)] if ok.any() else None
        dz = truth.p_WD[:, 2]
        t = (truth.t_ns - truth.t_ns[0]).astype(float)
        zt = np.interp((est.t_ns - truth.t_ns[0]).astype(float), t, dz)
        s["dock_z_rmse_m"] = float(np.sqrt(np.mean((est.dock_z[ok] - zt[ok]) ** 2))) if ok.any() else None
    return s


def write_calibrated(args, cfg, cal) -> None:
    """``--calibrated-config``: the config with the estimates ``cal`` (or nothing if None)."""
    path = getattr(args, "calibrated_config", None)
    if path and cal is None:
        log.warning("--calibrated-config %s not written: nothing was calibrated (no prior in "
                    "the config, --no-calibrate, or the batch fell back)", path)
    if not path or cal is None:
        return
    from pathlib import Path

    from emfusion.calibration.result import calibrated_toml

    dive = args.dive if isinstance(args.dive, str) else args.dive[0]
    tool = f"emfusion {'smooth' if isinstance(args.dive, list) else 'run'} --calibrate"
    Path(path).write_text(calibrated_toml(cfg, cal.result(cfg), str(dive), frequencies=False, tool=tool),
                          encoding="utf-8")


def write_outputs(out_dir, est, summary: dict) -> None:
    import json
    from pathlib import Path

    from emfusion.io.estimates import write_estimates
    from emfusion.io.tum import write_tum

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    write_estimates(d / "estimates.mcap", est)
    ok = est.valid
    write_tum(d / "estimates.tum", est.t_ns[ok], est.position[ok], est.quat_DB[ok])
    (d / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")


class _Early:
    """The records of a dive before its handshake is known (a growing partial Dive)."""

    def __init__(self, source: str) -> None:
        import numpy as np

        from emfusion.dive import Dive, ImuSamples, MagSamples

        self.records: list = []
        self.dive = Dive(MagSamples(np.zeros(0, np.int64), np.zeros((0, 3))),
                         ImuSamples(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))),
                         source=source)
        self.search_from: int | None = None  # frames before this stamp showed no markers

    def add(self, kind: str, rec) -> None:
        import numpy as np

        self.records.append((kind, rec))
        if kind == "image":
            self.dive.images.append(rec)
        elif kind == "camera_info" and self.dive.camera_info is None:
            self.dive.camera_info = rec
        elif kind == "mag" and not len(self.dive.mag.t_ns):
            self.dive.mag.t_ns = np.array([rec.t_ns], np.int64)
            self.dive.mag.field = rec.field[None]

    def handshake(self, args, cfg, kind: str, final: bool = False, n_frames: int = 5,
                  max_span_s: float = 1.0):
        """The handshake if the records so far decide it (as on the whole dive), else None.

        Manual: at the first magnetometer sample (the origin of --init-time). ArUco: after a
        new frame, once the averaged run of frames is complete (``n_frames`` frames, or a
        frame later than the run's span); ``final``: at the end of the file, or raise.
        """
        from emfusion.errors import EstimationError
        from emfusion.frontend.handshake import find_handshake, handshake_from_args

        if not len(self.dive.mag.t_ns):
            return None
        if final or getattr(args, "init_position", None) is not None \
                or getattr(args, "init_yaw", None) is not None:  # (yaw alone: its error)
            return handshake_from_args(args, self.dive, cfg, n_frames=n_frames)
        if kind != "image":
            return None
        t_min = self._t_min(args)
        if self.search_from is not None:
            t_min = self.search_from if t_min is None else max(t_min, self.search_from)
        try:
            hs = find_handshake(self.dive, cfg, n_frames=n_frames, max_span_s=max_span_s,
                                t_min_ns=t_min)
        except EstimationError:
            self.search_from = int(self.dive.images[-1].t_ns) + 1  # none of these frames
            return None
        if hs.n_frames >= n_frames or self.dive.images[-1].t_ns > hs.t_ns + max_span_s * 1e9:
            return hs
        return None

    def _t_min(self, args) -> int | None:
        t_rel = getattr(args, "init_time", None)
        return None if t_rel is None else self.dive.t0_ns + round(float(t_rel) * 1e9)


def replay_file(args, cfg, params):
    """One causal pass over the file: records stream in header-stamp order; those before
    the handshake is decided are held, then everything goes to the smoother as it arrives.

    Returns (smoother, handshake, records pushed, the DiveIterator).
    """
    from emfusion.io.dive_stream import DiveIterator
    from emfusion.smoother.online import OnlineSmoother
    from emfusion.smoother.stream import RecordBatcher

    it = DiveIterator(args.dive, cfg.topics)
    early = _Early(str(it.path))
    sm = hs = batcher = None
    n = 0

    def keep(kind, rec):
        return not (kind == "image" and (args.no_camera or rec.t_ns <= hs.t_ns))

    def push(kind, rec):
        if not keep(kind, rec):
            return 0
        batcher.push(kind, rec)  # samples in chunks, with the effect of sm.push per record
        return 1

    def start(hs):
        sm = OnlineSmoother(cfg, hs, params, frontend="auto", camera_info=early.dive.camera_info)
        return sm, RecordBatcher(sm)

    for g in it.groups():  # the reader's groups of records: no record object per sample
        if sm is not None:
            n += batcher.push_group(g, keep=keep)
            continue
        for i in range(len(g)):
            kind, rec = g.kind(i), g.record(i)
            early.add(kind, rec)
            hs = early.handshake(args, cfg, kind)
            if hs is not None:
                sm, batcher = start(hs)
                n += sum(push(k, r) for k, r in early.records)
                early = None
                n += batcher.push_group(g, i + 1, keep=keep)
                break
    if sm is None:
        hs = early.handshake(args, cfg, "", final=True)
        sm, batcher = start(hs)
        n += sum(push(k, r) for k, r in early.records)
    batcher.flush()
    sm.finish()
    return sm, hs, n, it


def run(args: argparse.Namespace) -> int:
    import json
    import time

    import numpy as np

    from emfusion.compare import reader_summary
    from emfusion.config import load_config

    cfg = load_config(args.config)
    params = params_from_args(args)
    wall = time.perf_counter()
    sm, hs, n, it = replay_file(args, cfg, params)
    wall = time.perf_counter() - wall
    est = sm.estimates("online")
    lat = np.array(sm.latency_s)
    span = (est.t_ns[-1] - est.t_ns[0]) * 1e-9 if len(est.t_ns) else 0.0
    extra = {"mode": "online", "dive": str(args.dive), "config": cfg.source,
             "handshake": hs.to_dict(), "messages": n, "wall_s": wall,
             "real_time_factor": span / wall if wall > 0 else None,
             "update_ms_p50": float(np.percentile(lat, 50) * 1e3),
             "update_ms_p99": float(np.percentile(lat, 99) * 1e3),
             "counts": dict(sm.counts), "lag_s": params.lag_s}
    if sm.p.calibrate:
        from emfusion.smoother.calibration import online_estimate

        cal = online_estimate(sm)
        extra["calibration"] = cal.summary(cfg)
        write_calibrated(args, cfg, cal)
    extra["input"] = reader_summary(str(it.path), it.stamps, it.skipped)
    summary = summarise(est, args.truth, extra)
    write_outputs(args.output, est, summary)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("handshake", "counts")}, indent=2))
    return 0
