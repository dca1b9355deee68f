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

Run: python benchmarks/speed.py [--keyframe-dt 0.25 0.5] [--only online|batch|long] [--repeats 3] [--json OUT] [--write]
(--write replaces the Speed section of benchmarks/smoother.md)

Whole process (the headline, benchmarks/speed.md): ``--whole DIVE_DIR`` times ``emfusion
run`` and ``emfusion smooth`` on DIVE_DIR/dive.mcap as a user runs them, each a fresh
process (wall, CPU = user + system of the child, peak RSS; median of ``--repeats``),
optionally side by side with an older tree (``--base DIR``: a checkout, e.g. from ``git
archive``, alternating per repeat); then the stages in this process (CPU, median of the
repeats): read (the mcap library's bare iteration for reference, read_dive, the streaming
DiveIterator per record and as groups (run's), and a rosbag2 .db3 / ROS 1 .bag copy of the
dive), front end, online smoother (records already read, pushed as run pushes them: chunks
of :class:`~emfusion.smoother.stream.RecordBatcher`), batch smoother, output; the peak RSS of ``emfusion run``
on ``--short`` (a shorter dive of the same kind: bounded memory); and a cProfile of the
online replay and the batch smoother by function. Make the dive first, e.g.
``python -m emfusion simulate docking --duration 600 --seed 1 -o /tmp/dock600``.
(CPU time via time.process_time is the meaningful figure on a shared machine.) That part is
benchmarks/whole_process.py.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the emfusion CLI (emfusion run) sets it

import argparse
import json
import time
from pathlib import Path

import numpy as np
from whole_process import main_whole

from emfusion.config import load_config
from emfusion.frontend.handshake import truth_handshake
from emfusion.frontend.pipeline import FieldFrontend
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay, smooth
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams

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


def online(scenario, dur, seed, params: SmootherParams | None = None, repeats: int = 3) -> dict:
    """One dive replayed ``repeats`` times (identical estimates; CPU time differs run to run
    on a shared VM): x real time of each run, the median run's CPU and wall time."""
    dive, truth = simulate(scenario, CFG, seed=seed, options=SimOptions(duration_s=dur, camera=False))
    hs = truth_handshake(truth, 0.0, np.random.default_rng(seed))
    span = (dive.imu.t_ns[-1] - hs.t_ns) * 1e-9
    runs = []
    for _ in range(max(repeats, 1)):
        t, c = time.perf_counter(), time.process_time()
        sm = OnlineSmoother(CFG, hs, params, frontend="auto")
        replay(sm, dive)
        runs.append((time.process_time() - c, time.perf_counter() - t))
    cpu, wall = sorted(runs)[len(runs) // 2]
    est = sm.estimates()
    out_cpu = getattr(sm, "output_cpu_s", None) or [0.0]
    return {"case": f"{scenario} {dur:.0f} s seed {seed}", "span_s": span, "cpu_s": cpu,
            "wall_s": wall, "rtf_cpu": span / cpu, "rtf_wall": span / wall,
            "rtf_cpu_runs": [span / r[0] for r in runs],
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
**Before / after, side by side** (the streaming front end; commit 06593f1 and this tree,
alternating per process on the shared 2-core VM, CPU by time.process_time; docking 60 s
seed 1 / docking 60 s seed 3 / dynamic 40 s seed 1): front end alone (``frontend_only``,
min of 3 per process, 5 alternations) 0.43-0.44 / 0.43-0.44 / 0.29-0.30 s -> 0.20-0.28 /
0.21-0.27 / 0.13-0.17 s per dive (medians 0.44 / 0.43 / 0.29 -> 0.26 / 0.26 / 0.17: 1.7x);
online x real time by CPU (3 alternations) 34.6-35.7 / 38.1-38.3 / 39.3-40.1 -> 39.7-40.7 /
44.5-46.1 / 45.2-45.8 (+15 %). Estimates equal to 4e-11 m (RMSE unchanged). FieldMeasurements against 06593f1 on the three dives with
regular stamps, 0.3 ms stamp jitter (with and without ``regularise_stamps``), 60 injected
spikes and 37-sample pushes: stamps, validity and flags identical; b within 6e-14 of
max |b| (2e-10 of its sigma), covariances within 3e-11 relative (the rotation's rounding
moves the tracked carrier phase by ~1e-14 rad, and a window's residual variance moves with
it by amplitude / noise ~1e3 times that); the demodulator changes alone were bit-identical.

What changed (front end, emfusion/frontend):
- One factorisation per window for both windowed fits: ``WindowedDemodulator.push_pair``
  fits the H-frame samples (for the carrier sign tracker) and the raw M-frame samples (the
  measurement) with one design matrix and one Householder QR for the six right-hand sides;
  saturation is judged per frame (frames keeping different samples are fitted apart) and
  spikes are removed and refitted per frame. QR by LAPACK (dgeqrf, Q^T y by dormqr, R^-1 by
  dtrtri: no explicit Q, no separate solve); Legendre columns and the MAD median without
  numpy's wrappers. Tests: push_pair == two single-frame fits (regular, jittered and
  regularised stamps, spikes, H-only saturation); every window == a textbook lstsq fit
  (spiked windows: without the spike).
- Lock-in: the compiled kernel of scipy.signal.sosfilt called directly (the public
  wrapper's argument handling cost ~4x the filtering of a 0.5 s chunk; bit-identical, with
  a fallback); the stamp smoother skipped while at rest on grid stamps; the carrier tracker
  on Python numbers; no output reassembly when every sample is processed.
- Attitude: gyro increments of a chunk by prefix products (a scan, not a Python loop);
  R_HM interpolated along each gyro increment, R_HB(t_k) Exp(u phi_k) (the geodesic, no
  log of relative rotations); closed-form Rodrigues. Test: streaming R_HM == the batch
  chain to 1e-12.
- ``FrontendFeed`` buffers array chunks (``SampleBuffer``), not per-sample tuples.

Front end per minute of dive now (docking seed 1, CPU): ~0.25 s: lock-in 0.08 (carrier
tracker 0.025), windowed fits 0.06, sign tracker and projection 0.035, gyro integration
0.03, R_HM 0.02; the rest of the online smoother as before (iSAM2 updates ~0.25 s,
predicted estimates ~0.25, window gate ~0.12, keyframe marginals ~0.12, glue ~0.25).

Then (2026-12-13, later): per-anchor constants in the predictor and leaner estimate and
gate hot paths (bit-identical, ~45 ms CPU less per docking minute), and one BLAS thread:
`emfusion`'s CLI (and this script) set OPENBLAS_NUM_THREADS=1 unless the environment sets
it. OpenBLAS's worker threads spun beside the estimators, whose matrices are small, and
process CPU time counts them (docking 60 s seed 1, fresh processes, alternating: 45.7 /
41.4x with them, 48.8 / 71.8x without). The table above is the first run on a quiet
machine; two repeats right after gave 75.3 / 55.0 / 58.6x and 64.3 / 81.4 / 72.3x (update
p99 2.7-4.1 ms): 48-81x over nine dive runs, median 58.6x, below 50x in two of nine. So
50x is met typically, not in every run; CPU time on this VM varies by +-25 % between
identical runs. Library users embedding OnlineSmoother should set OPENBLAS_NUM_THREADS=1
themselves (before NumPy is imported). The earlier figures in these notes were measured
while other jobs loaded both cores, which inflates CPU time too (the 10-minute batch with
the sea fit: 26.1 s CPU on the loaded machine before the front-end work, 14.7 s above).
The notes of the previous Speed section (sparse keyframes, predicted estimates, NEES) are
in git at 06593f1.

Later (branch speed, from 0056847): Python-side cuts, estimates bit-identical on the three
dives (positions, covariances, velocities, validity: max difference 0). Window gate: the
dipole evaluation at the prediction shared by its NIS and its fit, block-diagonal whitening,
LAPACK dgesv for the 3x3-9x9 solves, moments built once (~560 -> ~380 us per window).
Predictor: IMU rows passed to integrateMeasurement as Python lists (3.7 -> 2.5 us a sample),
interval bookkeeping on Python ints, the three skews in one array and their products in two
matmuls. Anchor marginal read as one fullMatrix (key order checked at run time); finite checks
by a sum first; cached noise models and heave-factor constants; the bias of a new keyframe
inserted by keyword (pybind overload resolution: 38 -> 16 us); saturation scan only when a
chunk's max reaches the range. Side by side (speed.py --only online, the base and this tree
alternating per process, 20 alternations, the other core busy with another job throughout,
load 2-3.6): x real time by CPU, docking 1 / docking 3 / dynamic 1, median 52.1 / 50.3 / 53.2
-> 59.1 / 55.7 / 58.7 (min 42.0 / 42.6 / 45.9 -> 47.9 / 47.2 / 48.3): ~10 % less CPU per dive
(the 25 % aimed at is not reached; on this loaded machine neither tree makes 50x in every run). The floor (py-spy,
docking 60 s): front end 22 %, iSAM2 update in C++ 18 % plus its Python factor callbacks 5 %,
back-substitution at the first estimate read 5 %, joint marginals 4.5 %, integrateMeasurement
5 %, predicted estimates (NumPy per-op overhead of ~40 small operations each) 13 %, gate 7 %,
graph building 8 %, replay and buffers 9 %. Not taken (changes covariances): a fresh joint
marginal only every ``cov_every`` keyframes instead of after every field keyframe cost ~8 %
less CPU with RMSE unchanged (45.21 / 42.03 / 7.54 mm) but position NEES 2.06 / 1.57 / 0.96 ->
1.42 / 1.13 / 0.53 (more conservative).

2026-12-14, main at 1f81c26 with the weak coils and the speed merge, no other job on the machine:
36 online runs of the three dives in four invocations within 40 min (3 replays per dive per
invocation from the second on; the table above is the fourth). First, single runs
alternating with the base 0056847 (docking 1 / docking 3 / dynamic 1): base 57.9,
47.6, 50.1 / 62.2, 53.5, 47.7 / 64.9, 66.5, 47.9; main 50.6, 56.8, 48.6 / 62.4, 48.7, 58.3 /
79.0, 53.1, 66.9. Then main alone: 65.6-82.3 / 76.3-83.0 / 69.8-79.5; 53.1-70.9 / 58.1-65.5 /
55.1-61.0; 77.2-81.7 / 63.7-67.5 / 56.9-73.3. Over the 36 runs of main: 48.6-83.0x, median
about 65x, two runs below 50x (48.6, 48.7, both in the first invocation): the same code's
speed moves by 1.6x with the VM's state.
"""


def _fmt_online(r) -> str:
    x = r.get("rtf_cpu_runs") or [r["rtf_cpu"]]
    return (f"| {r['kf']} | {r['case']} | {r['rtf_cpu']:.1f} ({min(x):.1f}-{max(x):.1f}, {len(x)} runs) / "
            f"{r['rtf_wall']:.1f} | "
            f"{r['p99_cpu_ms']:.1f} / {r['p99_wall_ms']:.1f} | {r.get('p99_output_cpu_ms', 0):.2f} | "
            f"{r.get('estimate_rate_hz', 0):.1f} | {r['frontend_cpu_s']:.2f} | {r['rmse_mm']:.1f} |")


def _fmt_batch(r) -> str:
    ph = r["phases_cpu_s"]
    return (f"| {r['kf']} | {r['case']} | {r['cpu_s']:.1f} / {r['wall_s']:.1f} | "
            f"{ph.get('frontend', 0):.1f} + {ph.get('online_pass', 0):.1f} + {ph.get('gauss_newton', 0):.1f}"
            f" + {ph.get('marginals', 0):.1f} + {ph.get('interpolate', 0):.1f} | {r['iterations']} | {r['rmse_mm']:.1f} |")


def section(results: list[dict], cmd: str) -> str:
    """The Speed section of benchmarks/smoother.md from the runs (one per keyframe spacing)."""
    on = [dict(r, kf=res["keyframe_dt_s"]) for res in results for r in res.get("online", [])]
    ba = [dict(r, kf=res["keyframe_dt_s"]) for res in results for r in res.get("batch", [])]
    ba += [dict(res["long"], kf=res["keyframe_dt_s"]) for res in results if "long" in res]
    lines = ["## Speed", "", (f"Generated by `{cmd}` (2-core VM shared with other jobs: CPU time via "
             "time.process_time is the meaningful figure; wall times include waiting for the other core)."), "",
             ("Online, `OnlineSmoother(cfg, hs, frontend=\"auto\")` fed the raw 200 Hz magnetometer and "
             "IMU samples by `replay` (what `emfusion run` does), front end included:"), "",
             ("| graph keyframes s | dive | x real time CPU, median (worst-best) / wall | update p99 ms CPU / wall | "
              "predicted estimate p99 ms CPU | estimates Hz | front end alone CPU s | RMSE mm |"),
             "|---|---|---|---|---|---|---|---|", *map(_fmt_online, on), "",
             ("Batch, `smooth(dive, cfg, hs)`: whole-dive front end + fixed-lag pass + Gauss-Newton + "
             "marginals (MCAP reading not included):"), "",
             "| graph keyframes s | dive | CPU / wall s | CPU phases: front end + pass + GN + marginals + interpolation | GN iterations | RMSE mm |",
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


# ----------------------------------------------------------------- whole process

def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--whole", metavar="DIVE_DIR",
                    help="whole-process benchmark on DIVE_DIR/dive.mcap -> benchmarks/speed.md")
    ap.add_argument("--base", metavar="DIR", help="with --whole: an older tree, side by side")
    ap.add_argument("--base-commit", default=None, help="with --base: its commit (for the table)")
    ap.add_argument("--short", metavar="DIVE_DIR", help="with --whole: a shorter dive (memory)")
    ap.add_argument("--from-json", metavar="FILE",
                    help="with --write or --whole: results of an earlier --json run")
    ap.add_argument("--long", type=float, default=600.0, help="long docking dive [s] (0: skip)")
    ap.add_argument("--only", choices=("online", "batch", "long"))
    ap.add_argument("--keyframe-dt", type=float, nargs="+", default=[0.25],
                    help="graph keyframe spacings [s] (online and batch; estimates stay at 0.1 s)")
    ap.add_argument("--repeats", type=int, default=3, help="online: replays per dive (median reported)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--write", action="store_true", help="replace the Speed section of smoother.md")
    args = ap.parse_args()
    if args.whole:
        main_whole(args)
        return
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
                res["online"].append(online(*c, params=p, repeats=args.repeats))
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
