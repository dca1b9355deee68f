"""Speed of the online and batch smoothers with the real (streaming) front end, and accuracy.

Online: ``OnlineSmoother(cfg, hs, frontend="auto")`` fed the raw samples by
``emfusion.smoother.batch.replay`` (what ``emfusion run`` does), timed as a whole
(process CPU and wall), with the per-update CPU p99. Batch: ``smooth(dive, cfg, hs)``
(whole-dive front end + fixed-lag pass + Gauss-Newton + marginals) and its phases.
Accuracy: docking 60 s (seeds 1, 3) within 1.5 m of the beacon, dynamic 40 s (seed 1)
while moving; handshake from truth plus a draw from its covariance (seed = dive seed).

Online keyframes: ``SmootherParams.online_keyframe_dt_s`` (default 0.25 s: the window centres
and ends; estimates at the 0.1 s schedule by IMU prediction from the newest keyframe,
smoother/predict.py);
``--keyframe-dt`` sets that spacing for the online runs (and the batch graph's,
``batch_keyframe_dt_s``, to at most its default 0.25 s); the estimates stay at
``keyframe_dt_s`` = 0.1 s.

Run: python benchmarks/speed.py [--keyframe-dt 0.25 0.5] [--only online|batch|long] [--json OUT] [--write]
(--write replaces the Speed section of benchmarks/smoother.md)
(CPU time via time.process_time is the meaningful figure on a shared machine.)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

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
    est = sm.estimates()
    out_cpu = getattr(sm, "output_cpu_s", None) or [0.0]
    return {"case": f"{scenario} {dur:.0f} s seed {seed}", "span_s": span, "cpu_s": cpu,
            "wall_s": wall, "rtf_cpu": span / cpu, "rtf_wall": span / wall,
            "p99_cpu_ms": float(np.percentile(sm.cpu_s, 99) * 1e3),
            "p99_wall_ms": float(np.percentile(sm.latency_s, 99) * 1e3),
            "max_cpu_ms": float(np.max(sm.cpu_s) * 1e3),
            "updates": len(sm.cpu_s), "estimates": len(est.t_ns),
            "estimate_rate_hz": (len(est.t_ns) - 1) / span,
            "max_gap_s": float(np.max(np.diff(est.t_ns)) * 1e-9),
            "p99_output_cpu_ms": float(np.percentile(out_cpu, 99) * 1e3),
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


NOTES = """\
Before (commit e0a185e, same script and dives, 0.1 s keyframes; CPU times shift +-15 %
with the other jobs' load, so the A/B pairs below ran back to back): online docking 1 /
docking 3 / dynamic 14.5 / 14.1 / 15.5x real time by CPU -> now 17.4 / 19.4 / 20.3x
(a quieter run of the baseline: 16.2 / 16.8 / 18.1x); update p99 CPU 7.3 / 8.2 / 3.7 ms ->
9.0 / 7.3 / 4.5 ms (noise; nothing in the update changed). Batch 10-minute docking, A/B:
44.1 -> 37.5 s CPU (front end 3.2 -> 2.6,
fixed-lag pass 22.5 -> 21.7, Gauss-Newton 9.0 -> 9.3, marginals 9.3 -> 3.9; heavily loaded
machine, a quieter baseline run: 39.0 s, marginals 7.7; the pass marginalises every 2 s
since e0a185e: 16.9 s before that commit). Accuracy unchanged: online 46.7 / 42.9 / 8.4 mm, batch 19.7 / 17.8 / 2.5 mm, 10-minute
batch 11.1 mm; front-end windows equal to 1e-14 (relative), online estimates to 1e-10 m.

What changed: the online front end is fed once per 0.5 s window instead of at every
keyframe (same windows at the same calls; its cost per push is mostly Python overhead:
within the online run 1.31 -> 0.59 s per minute); lock-in tracking vectorised; per-sample
values as Python floats; replay ordered by one lexsort; batch marginals by block-tridiagonal
selected inversion (smoother/marginals.py: every keyframe, equal to gtsam.Marginals to
1e-8; before: every 5th keyframe by Bayes-tree joint queries, reused in between).

Not met: 50x online (at 0.1 s keyframes the floor is iSAM2 itself, ~1 ms update + ~0.5 ms
back-substitution per keyframe = 0.9 s CPU per minute before any Python, against a budget of
1.2 s); even 0.25 s keyframes (window centres and midpoints, estimates at 4 Hz instead of
10 Hz, accuracy on the common 0.5 s grid unchanged: smoother alone 46.1 / 43.0 / 8.3 vs
46.5 / 42.8 / 8.3 mm) give ~30x. The 10-minute batch <= 30 s is met with 0.25 s keyframes
(front end + smoother, MCAP reading excluded), not with 0.1 s. Largest remaining Python costs
(docking, 0.1 s keyframes, per minute): front end 0.5 s (two windowed LS fits and the
lock-in per window), the window gate's scipy least-squares fix (reacquire.window_position)
0.34 s, make_estimate 0.15 s, IMU preintegration loop 0.13 s, GraphBuilder.next 0.2 s
(0.06 s of it Values.insert of the bias: pybind overload resolution, 58 us per call).

The update p99 is the iSAM2 update plus the emit. The whole IMU push that makes a keyframe
(front end on completing a window, window screening, factor creation, update, emit) has a
CPU p99 of ~21 ms both before and after (p50 5.7 -> 3.5 ms; docking 60 s, heavily loaded
machine): the front end now runs once per window (~4 ms) instead of ~1 ms per keyframe.
"""


def _fmt_online(r) -> str:
    return (f"| {r['kf']} | {r['case']} | {r['rtf_cpu']:.1f} / {r['rtf_wall']:.1f} | "
            f"{r['p99_cpu_ms']:.1f} / {r['p99_wall_ms']:.1f} | {r.get('p99_output_cpu_ms', 0):.2f} | "
            f"{r.get('estimate_rate_hz', 0):.1f} | {r['frontend_cpu_s']:.2f} | {r['rmse_mm']:.1f} |")


def _fmt_batch(r) -> str:
    ph = r["phases_cpu_s"]
    return (f"| {r['kf']} | {r['case']} | {r['cpu_s']:.1f} / {r['wall_s']:.1f} | "
            f"{ph.get('frontend', 0):.1f} + {ph.get('online_pass', 0):.1f} + {ph.get('gauss_newton', 0):.1f}"
            f" + {ph.get('marginals', 0):.1f} | {r['iterations']} | {r['rmse_mm']:.1f} |")


def section(results: list[dict], cmd: str) -> str:
    """The Speed section of benchmarks/smoother.md from the runs (one per keyframe spacing)."""
    on = [dict(r, kf=res["keyframe_dt_s"]) for res in results for r in res.get("online", [])]
    ba = [dict(r, kf=res["keyframe_dt_s"]) for res in results for r in res.get("batch", [])]
    ba += [dict(res["long"], kf=res["keyframe_dt_s"]) for res in results if "long" in res]
    lines = ["## Speed", "", (f"Generated by `{cmd}` (2-core VM shared with other jobs: CPU time via "
             "time.process_time is the meaningful figure; wall times include waiting for the other core)."), "",
             ("Online, `OnlineSmoother(cfg, hs, frontend=\"auto\")` fed the raw 200 Hz magnetometer and "
             "IMU samples by `replay` (what `emfusion run` does), front end included:"), "",
             ("| graph keyframes s | dive | x real time CPU / wall | update p99 ms CPU / wall | "
              "predicted estimate p99 ms CPU | estimates Hz | front end alone CPU s | RMSE mm |"),
             "|---|---|---|---|---|---|---|---|", *map(_fmt_online, on), "",
             ("Batch, `smooth(dive, cfg, hs)`: whole-dive front end + fixed-lag pass + Gauss-Newton + "
             "marginals (MCAP reading not included):"), "",
             "| graph keyframes s | dive | CPU / wall s | CPU phases: front end + pass + GN + marginals | GN iterations | RMSE mm |",
             "|---|---|---|---|---|---|", *map(_fmt_batch, ba), "",
             ("RMSE: docking within 1.5 m of the beacon, dynamic while moving (> 0.05 m/s), at every "
             "estimate (the 0.1 s schedule and the window centres)."), "", NOTES.strip(), ""]
    return "\n".join(lines)


def write_section(text: str) -> None:
    """Replace the "## Speed" section of benchmarks/smoother.md (up to the next "## ")."""
    md = Path(__file__).with_name("smoother.md")
    s = md.read_text(encoding="utf-8")
    a = s.index("## Speed")
    b = s.find("\n## ", a + 1)
    md.write_text(s[:a] + text + ("\n" + s[b + 1:] if b >= 0 else ""), encoding="utf-8")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--long", type=float, default=600.0, help="long docking dive [s] (0: skip)")
    ap.add_argument("--only", choices=("online", "batch", "long"))
    ap.add_argument("--keyframe-dt", type=float, nargs="+", default=[0.25],
                    help="graph keyframe spacings [s] (online and batch; estimates stay at 0.1 s)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--write", action="store_true", help="replace the Speed section of smoother.md")
    ap.add_argument("--from-json", metavar="FILE", help="with --write: results of an earlier --json run")
    args = ap.parse_args()
    results = []
    if args.from_json:
        with open(args.from_json, encoding="utf-8") as f:
            results = json.load(f)
        results = results if isinstance(results, list) else [results]
        args.keyframe_dt = [r["keyframe_dt_s"] for r in results]
    for kf in [] if args.from_json else args.keyframe_dt:
        p = SmootherParams(online_keyframe_dt_s=kf, batch_keyframe_dt_s=min(kf, 0.25))
        res: dict = {"keyframe_dt_s": kf}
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
        results.append(res)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results if len(results) > 1 else results[0], f, indent=1, default=float)
    if args.write:
        cmd = "python benchmarks/speed.py --write" + (
            f" --keyframe-dt {' '.join(map(str, args.keyframe_dt))}" if args.keyframe_dt != [0.25] else "")
        write_section(section(results, cmd))


if __name__ == "__main__":
    main()
