"""The independent bench: every estimator per range bin against its Cramér-Rao bound.

Dives from :mod:`emfusion.simulation.independent` (fields from magpylib's finite coils, not
the project's model; manoeuvre, sea, hardware errors, marker layout, camera mount and depth
sensor drawn per seed), run the way a user runs ``emfusion compare``: the dive is written
to dive.mcap with a config.toml of the NOMINAL hardware, read back with that config, the
ArUco handshake is found from the frames, and one shared front end feeds the paper's
baseline (as printed), the EKF, the online and the batch smoother (camera sightings on).

Per seed and range bin (|r_true|; estimates after the camera hold): RMSE, mean NEES, and
the causal (Kalman) and smoothing (RTS) bounds of :mod:`emfusion.calibration.errorstate`
along the true path (:func:`emfusion.calibration.dive_bound.dive_bounds`): the estimators'
dock model (nominal ``[dock]``), per-axis saturation at the magnetometer's range judged per
sample (a clipped axis of a sample carries nothing, the other axes and samples still do),
camera sightings as the online smoother takes them, the depth sensor if fitted, the truth's
coil moments with the finite-loop field ("loop"), the hardware either known (the truth's
moments, no misalignment) or within its priors (the moment scales and the misalignment as
unknown constants under the priors the estimators calibrate them with online,
``dive_bounds(hardware="both")``: the fair bound for estimators given the nominal config).
The report gives per estimator and bin the median over seeds and the worst seed, each beside
its bound (causal for the online smoother, EKF and baseline; smoothing for the batch smoother)
and as a ratio, against both bounds.

Variants ``gains``, ``drift`` and ``thrusters`` (real-hardware effects, no target) run on
``--variant-seeds``. Per-seed results are cached as JSON under out/independent/ (resumable;
``--force`` recomputes; ``--cache`` elsewhere). Run: ``python benchmarks/independent.py [--seeds 1-20] [--jobs 2]``
-> benchmarks/independent.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import datetime
import json
import logging
import math
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CACHE = HERE.parent / "out" / "independent"
EST = ("online", "online_fixed", "batch", "batch_fixed", "filter", "baseline")
TITLE = {"online": "online smoother", "online_fixed": "online smoother, hardware fixed",
         "batch": "batch smoother", "batch_fixed": "batch smoother, hardware fixed",
         "filter": "EKF", "baseline": "baseline (paper, as printed)"}
# 0 causal, 1 smoothing
BOUND = {"online": 0, "online_fixed": 0, "filter": 0, "baseline": 0, "batch": 1, "batch_fixed": 1}


def _label(b) -> str:
    return f"{b[0]:.1f}-{b[1]:.1f} m"


def bounds(dive, truth, cfg, sc) -> tuple[dict, dict]:
    """({bin label: [causal, smoothing]} [m] after the camera hold, known hardware; the same
    within the priors), for the TRUE coil moments with the finite-loop field (the information
    the dive carries; the rest is nominal). Within the priors, the scales are relative to the
    true moments: the nominal prior N(1, sigma^2) on true / nominal has the std
    sigma / (1 + e) on the scale relative to the truth (1 + e = true / nominal)."""
    from emfusion.calibration.dive_bound import dive_bounds

    coils = tuple(dataclasses.replace(c, current_a=c.current_a * (1.0 + e),
                                      moment_sigma=c.moment_sigma / (1.0 + e))
                  for c, e in zip(cfg.beacon.coils, sc.moment_error))
    true_hw = cfg.replace(beacon=dataclasses.replace(cfg.beacon, coils=coils, model="loop"))
    known, priors = dive_bounds(dive, truth, true_hw, hardware="both")
    return ({_label(k): list(v) for k, v in known.items()},
            {_label(k): list(v) for k, v in priors.items()})


def run_seed(seed: int, variant: str) -> dict:
    """One dive: write it, run the estimators the CLI's way, score per range bin."""
    logging.disable(logging.INFO)
    from emfusion.compare import compare_dive
    from emfusion.config import load_config
    from emfusion.evaluation import RANGE_BINS_M, phase_stats, range_bin_nees, range_bin_stats
    from emfusion.frontend.handshake import find_handshake
    from emfusion.io.dive_mcap import read_dive
    from emfusion.simulation.independent import draw_scenario, write_bench_dive
    from emfusion.simulation.truth import Truth
    from emfusion.smoother.params import SmootherParams

    sc = draw_scenario(seed, variant)
    tmp = Path(tempfile.mkdtemp(prefix=f"bench{seed}_"))
    try:
        c0 = time.process_time()
        d = write_bench_dive(tmp, sc)
        sim_s = time.process_time() - c0
        cfg = load_config(d / "config.toml")
        dive = read_dive(d / "dive.mcap", cfg.topics)
        truth = Truth.load(d)
        out = {"seed": seed, "variant": variant, "sim_cpu_s": sim_s, "depth": sc.depth,
               "duration_s": truth.meta["duration_s"], "hold_s": sc.hold_s,
               "heave_m": sum(sc.heave_amplitudes_m), "saturated": truth.meta["saturated_samples"],
               "markers": len(sc.markers)}
        try:
            hs = find_handshake(dive, cfg)
        except Exception as e:  # noqa: BLE001 - a failed handshake is a result of the bench
            out["error"] = f"handshake: {e}"
            return out
        res = compare_dive(dive, cfg, hs, truth, ("baseline", "filter", "online", "batch"),
                           use_images=True)
        out["cpu_s"] = {k: v for k, v in res.timings_s.items()}
        # the smoothers again with the configured hardware held fixed (--no-calibrate; by
        # default they calibrate the moments and the misalignment within the config's priors)
        fixed = compare_dive(dive, cfg, hs, truth, ("online", "batch"),
                             params=SmootherParams(calibrate=False), use_images=True)
        out["cpu_s"].update({f"{k}_fixed": fixed.timings_s[k] for k in ("online", "batch")})
        ests = dict(res.estimates, **{f"{k}_fixed": e for k, e in fixed.estimates.items()})
        ex = ("handshake",)
        out["est"] = {}
        for k, e in ests.items():
            st = range_bin_stats(e, truth, RANGE_BINS_M, ex)
            ne = range_bin_nees(e, truth, RANGE_BINS_M, ex)
            whole = phase_stats(e, truth)
            out["est"][k] = {"bins": {_label(b): {"rmse": st[b].rmse_m, "n": st[b].n,
                                                 "nees": ne[b]} for b in RANGE_BINS_M},
                             "all": whole["all"].rmse_m}
        c1 = time.process_time()
        out["bounds"], out["bounds_priors"] = bounds(dive, truth, cfg, sc)
        out["bound_cpu_s"] = time.process_time() - c1
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _cached(seed: int, variant: str, force: bool, cache: Path = CACHE) -> dict:
    p = Path(cache) / variant / f"seed_{seed}.json"
    if p.exists() and not force:
        return json.loads(p.read_text())
    r = run_seed(seed, variant)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(r, indent=1, allow_nan=True))
    return r


def seed_list(text: list[str]) -> list[int]:
    """Seeds from command-line words: numbers and inclusive ranges ("1-20")."""
    out = []
    for t in text:
        a, _, b = t.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def _mm(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1e3 * x:.1f}"


def _nanmed(x) -> float:
    x = [v for v in x if v is not None and math.isfinite(v)]
    return float(np.median(x)) if x else float("nan")


def _bound(r: dict, key: str, b: str, j: int) -> float:
    """Bound j (0 causal, 1 smoothing) of bin b under ``key`` (nan if the seed lacks it:
    cached before the within-priors bound)."""
    v = r.get(key, {}).get(b)
    return float(v[j]) if v is not None and v[j] is not None else float("nan")


def table(rows: list[dict]) -> list[str]:
    """Per estimator and bin: median and worst seed RMSE, bound, ratio, NEES (mm); the
    known-hardware bound and the within-priors one."""
    from emfusion.evaluation import RANGE_BINS_M

    ok = [r for r in rows if "est" in r]
    L = [("| estimator | range | n seeds | RMSE median | bound median | median ratio | "
          "worst seed: RMSE / bound (ratio) | within-priors bound median | median ratio | "
          "worst ratio | NEES median |"), "|---|---|---|---|---|---|---|---|---|---|---|"]
    for k in EST:
        for b in map(_label, RANGE_BINS_M):
            cells = []
            for r in ok:
                e = r["est"].get(k, {}).get("bins", {}).get(b)
                bound = _bound(r, "bounds", b, BOUND[k])
                bp = _bound(r, "bounds_priors", b, BOUND[k])
                if e and e["n"] and math.isfinite(bound):
                    cells.append((r["seed"], e["rmse"], bound, e["rmse"] / bound, e["nees"], bp,
                                  e["rmse"] / bp))
            if not cells:
                L.append(f"| {TITLE[k]} | {b} | 0 | - | - | - | - | - | - | - | - |")
                continue
            w = max(cells, key=lambda c: c[3])
            wp = [c for c in cells if math.isfinite(c[6])]
            wp = max(wp, key=lambda c: c[6]) if wp else None
            L.append(f"| {TITLE[k]} | {b} | {len(cells)} | {_mm(_nanmed([c[1] for c in cells]))} | "
                     f"{_mm(_nanmed([c[2] for c in cells]))} | "
                     f"{_nanmed([c[3] for c in cells]):.2f} | "
                     f"seed {w[0]}: {_mm(w[1])} / {_mm(w[2])} ({w[3]:.2f}) | "
                     f"{_mm(_nanmed([c[5] for c in cells]))} | "
                     f"{_nanmed([c[6] for c in cells]):.2f} | "
                     + (f"seed {wp[0]}: {wp[6]:.2f}" if wp else "-") + " | "
                     f"{_nanmed([c[4] for c in cells]):.1f} |")
    return L


def bound_table(rows: list[dict]) -> list[str]:
    """Per bin: the causal and smoothing bounds over seeds, hardware known and within priors."""
    from emfusion.evaluation import RANGE_BINS_M

    ok = [r for r in rows if "bounds" in r]

    def cell(key: str, b: str, j: int) -> str:
        v = [x for x in (_bound(r, key, b, j) for r in ok) if math.isfinite(x)]
        return f"{_mm(np.median(v))} ({_mm(min(v))}-{_mm(max(v))})" if v else "-"

    L = [("| range | causal bound median (min-max) | smoothing bound median (min-max) | "
          "within priors: causal | within priors: smoothing |"), "|---|---|---|---|---|"]
    for b in map(_label, RANGE_BINS_M):
        if any(math.isfinite(_bound(r, "bounds", b, 0)) for r in ok):
            L.append(f"| {b} | {cell('bounds', b, 0)} | {cell('bounds', b, 1)} | "
                     f"{cell('bounds_priors', b, 0)} | {cell('bounds_priors', b, 1)} |")
    return L


def report(results: dict[str, list[dict]], args) -> list[str]:
    rev = subprocess.run(["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True, check=False).stdout.strip() or "?"
    plain = results.get("plain", [])
    seeds = [r["seed"] for r in plain]
    L = ["# Independent bench: RMSE per range bin against the Cramér-Rao bounds", "",
         (f"Generated {datetime.date.today().isoformat()} at commit {rev} by "
          f"`python benchmarks/independent.py --seeds {args.seeds_text} --jobs {args.jobs}`."),
         "", __doc__.split("\n\n", 1)[1].rsplit("\n\nVariants", 1)[0].strip(), "",
         (f"Seeds {min(seeds)}-{max(seeds)} ({len(seeds)} dives, variant plain). Errors in mm; "
          "'ratio' is a seed's RMSE over its own bound (median over seeds; worst = the seed of "
          "the largest ratio), beside the known hardware's and the within-priors bound; "
          "NEES: mean position NEES in the bin (3 = consistent)."), ""]
    fails = [r for r in plain if "error" in r]
    if fails:
        L += ["Failed: " + ", ".join(f"seed {r['seed']} ({r['error']})" for r in fails) + ".", ""]
    L += ["## Per range bin (variant plain)", "", *table(plain), "",
          "## The bounds over seeds", "", *bound_table(plain), ""]
    ok = [r for r in plain if "cpu_s" in r]
    if ok:
        cpu = {k: _nanmed([r["cpu_s"].get(k, float("nan")) for r in ok])
               for k in ("frontend_lockin", "baseline", "frontend_windowed", "filter", "online",
                         "batch", "online_fixed", "batch_fixed")}
        L += ["## Run time (median CPU s per dive)", "",
              f"Dives {_nanmed([r['duration_s'] for r in ok]):.1f} s (median; "
              f"{min(r['duration_s'] for r in ok):.1f}-{max(r['duration_s'] for r in ok):.1f}); "
              f"simulation + MCAP {_nanmed([r['sim_cpu_s'] for r in ok]):.2f} s, bound "
              f"{_nanmed([r['bound_cpu_s'] for r in ok]):.2f} s, "
              + ", ".join(f"{k} {v:.2f} s" for k, v in cpu.items()) + ".", ""]
        L += ["## Dives", "", ("| seed | s | hold s | heave sum m | depth | markers | clipped "
                               "samples | " + " | ".join(f"{TITLE[k]} all" for k in EST) + " |"),
              "|---|---|---|---|---|---|---|" + "---|" * len(EST)]
        for r in plain:
            e = r.get("est", {})
            L.append(f"| {r['seed']} | {r['duration_s']:.1f} | {r['hold_s']:.1f} | "
                     f"{r['heave_m']:.3f} | "
                     f"{'yes' if r['depth'] else 'no'} | {r['markers']} | {r['saturated']} | "
                     + " | ".join(_mm(e.get(k, {}).get("all")) for k in EST) + " |")
        L.append("")
    for v in [v for v in results if v != "plain"]:
        rows = results[v]
        L += [f"## Variant {v} (no target; seeds {', '.join(str(r['seed']) for r in rows)})", "",
              *table(rows), ""]
    return L


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", nargs="+", default=["1-20"], help="seeds or ranges (1-20)")
    ap.add_argument("--variants", nargs="*", default=["gains", "drift", "thrusters"])
    ap.add_argument("--variant-seeds", nargs="+", default=["1-5"])
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--force", action="store_true", help="recompute cached seeds")
    ap.add_argument("--out", default=str(HERE / "independent.md"))
    ap.add_argument("--cache", default=str(CACHE), help="per-seed JSON directory")
    args = ap.parse_args(argv)
    args.seeds_text = " ".join(args.seeds)
    todo = [(s, "plain") for s in seed_list(args.seeds)]
    todo += [(s, v) for v in args.variants for s in seed_list(args.variant_seeds)]
    results: dict[str, list[dict]] = {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futs = {pool.submit(_cached, s, v, args.force, Path(args.cache)): (s, v)
                for s, v in todo}
        for f in tqdm(as_completed(futs), total=len(futs), desc="independent bench", unit="dive"):
            results.setdefault(futs[f][1], []).append(f.result())
    for rows in results.values():
        rows.sort(key=lambda r: r["seed"])
    from findings import write_keeping_findings

    write_keeping_findings(Path(args.out), report(results, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
