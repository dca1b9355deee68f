"""Speed of the online and batch smoothers with the real (streaming) front end, and accuracy.

Online: ``OnlineSmoother(cfg, hs, frontend="auto")`` fed the raw samples by
``emfusion.smoother.batch.replay`` (what ``emfusion run`` does), timed as a whole
(process CPU and wall), with the per-update CPU p99. Batch: ``smooth(dive, cfg, hs)``
(whole-dive front end + fixed-lag pass + Gauss-Newton + marginals) and its phases.
Accuracy: docking 60 s (seeds 1, 3) within 1.5 m of the beacon, dynamic 40 s (seed 1)
while moving; handshake from truth plus a draw from its covariance (seed = dive seed).

Run: python benchmarks/speed.py [--long 600] [--only online|batch|long] [--json OUT]
(CPU time via time.process_time is the meaningful figure on a shared machine.)
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from emfusion.config import load_config
from emfusion.frontend.handshake import truth_handshake
from emfusion.frontend.pipeline import FieldFrontend
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.graph import SmootherParams
from emfusion.smoother.online import OnlineSmoother

CFG = load_config()
CASES = (("docking", 60.0, 1), ("docking", 60.0, 3), ("dynamic", 40.0, 1))


def _mask(scenario, truth, t_ns):
    if scenario == "docking":
        return np.linalg.norm(truth.interp_r(t_ns), axis=1) < 1.5
    i = np.searchsorted(truth.t_ns, t_ns).clip(0, len(truth.t_ns) - 1)
    return np.linalg.norm(truth.v_WB[i], axis=1) > 0.05


def _rmse_mm(scenario, truth, est) -> float:
    m = _mask(scenario, truth, est.t_ns)
    e = est.position[m] - truth.interp_r(est.t_ns[m])
    return 1e3 * float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def frontend_only(dive, hs, chunk: int = 100) -> float:
    """CPU [s] of the streaming front end alone, fed ``chunk``-sample pushes (one 0.5 s
    window of 200 Hz samples, as the online smoother's feed does)."""
    fe = FieldFrontend(CFG)
    t0 = FieldFrontend.start_ns(CFG, hs, fe.pre_ns)
    mi = np.flatnonzero(dive.mag.t_ns >= t0 - fe.pre_ns)
    imu = dive.imu
    c = time.process_time()
    j = int(np.searchsorted(imu.t_ns, dive.mag.t_ns[mi[0]]))
    started = False
    for a in range(0, len(mi), chunk):
        idx = mi[a:a + chunk]
        t_end = dive.mag.t_ns[idx[-1]]
        j2 = int(np.searchsorted(imu.t_ns, t_end, side="right"))
        fe.push_imu(imu.t_ns[j:j2], imu.gyro[j:j2])
        j = j2
        if not started and t_end >= hs.t_ns:
            fe.set_handshake(hs)
            started = True
        fe.push_mag(dive.mag.t_ns[idx], dive.mag.field[idx])
    fe.flush()
    return time.process_time() - c


def online(scenario, dur, seed, params: SmootherParams | None = None) -> dict:
    dive, truth = simulate(scenario, CFG, seed=seed, options=SimOptions(duration_s=dur, camera=False))
    hs = truth_handshake(truth, 0.0, np.random.default_rng(seed))
    t, c = time.perf_counter(), time.process_time()
    sm = OnlineSmoother(CFG, hs, params, frontend="auto")
    replay(sm, dive)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    span = (dive.imu.t_ns[-1] - hs.t_ns) * 1e-9
    return {"case": f"{scenario} {dur:.0f} s seed {seed}", "span_s": span, "cpu_s": cpu,
            "wall_s": wall, "rtf_cpu": span / cpu, "rtf_wall": span / wall,
            "p99_cpu_ms": float(np.percentile(sm.cpu_s, 99) * 1e3),
            "p99_wall_ms": float(np.percentile(sm.latency_s, 99) * 1e3),
            "max_cpu_ms": float(np.max(sm.cpu_s) * 1e3),
            "frontend_cpu_s": frontend_only(dive, hs),
            "rmse_mm": _rmse_mm(scenario, truth, sm.estimates())}


def batch(scenario, dur, seed, params: SmootherParams | None = None) -> dict:
    dive, truth = simulate(scenario, CFG, seed=seed, options=SimOptions(duration_s=dur, camera=False))
    hs = truth_handshake(truth, 0.0, np.random.default_rng(seed))
    t, c = time.perf_counter(), time.process_time()
    res = smooth(dive, CFG, hs, params=params)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    out = {"case": f"{scenario} {dur:.0f} s seed {seed}", "cpu_s": cpu, "wall_s": wall,
           "iterations": res.iterations, "fallback": res.fallback,
           "phases_cpu_s": {k[:-4]: round(v, 2) for k, v in res.time_s.items() if k.endswith("_cpu")},
           "rmse_mm": _rmse_mm(scenario, truth, res.estimates())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--long", type=float, default=600.0, help="long docking dive [s] (0: skip)")
    ap.add_argument("--only", choices=("online", "batch", "long"))
    ap.add_argument("--keyframe-dt", type=float, default=0.1, help="keyframe spacing [s]")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    p = SmootherParams(keyframe_dt_s=args.keyframe_dt)
    res: dict = {"keyframe_dt_s": args.keyframe_dt}
    if args.only in (None, "online"):
        res["online"] = []
        for c in CASES:
            res["online"].append(online(*c, params=p))
            print(json.dumps(res["online"][-1]), flush=True)
    if args.only in (None, "batch"):
        res["batch"] = []
        for c in CASES:
            res["batch"].append(batch(*c, params=p))
            print(json.dumps(res["batch"][-1]), flush=True)
    if args.only in (None, "long") and args.long > 0:
        res["long"] = batch("docking", args.long, 5, params=p)
        print(json.dumps(res["long"]), flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
