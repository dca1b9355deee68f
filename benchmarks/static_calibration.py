"""Static-grid calibration on the independent bench: ``emfusion calibrate`` then ``smooth``.

Dives from :mod:`emfusion.simulation.independent` with ``manoeuvre="grid"`` (fields from
magpylib's finite coils, not the project's model): a rigidly mounted beacon, the vehicle
holding still at 16 points of a 4 x 4 grid 0.15 m apart, 0.45 m below the beacon (range
0.46-0.55 m), hopping between them at <= 0.05 m/s; per seed the bench's hardware draw:
moments +-10 % per coil, magnetometer misalignment 0-5 deg, coil frequencies +-0.5 %, coil
windings 0-0.12 m of 1-5 loops. The config the tools get (config.toml) states the nominal
hardware with the winding length and ``[dock] mount = "fixed"``; never the errors.

The documented workflow (docs/calibration.md), run through the CLI in subprocesses from
the dive's directory, one at a time:

1. ``emfusion calibrate dive.mcap --config config.toml --init-position=X,Y,Z --init-yaw=DEG
   --init-std 0.002 -o calibrated.toml`` (the handshake at a surveyed point: the true
   magnetometer position and body yaw in D at the first sample, 2 mm std per axis);
2. ``emfusion smooth dive.mcap --config calibrated.toml --init-position=X,Y,Z --init-yaw=DEG
   -o cal --truth .``; for comparison the same with ``--config config.toml`` (nominal).

RMSE: ``smooth``'s own (summary.json: every valid keyframe of the dive against the
truth). Scales: ``calibrate --json``'s moment_scale against 1 + the drawn moment error;
misalignment error: the angle of R_BM,est^T R_BM,true. CPU: user + system time of the
subprocess. On one seed (``--mount-seed``) ``calibrate`` also runs on the same dive with
``mount = "hanging"`` in the config, with ``--fixed-dock`` and without.

Per-seed results are cached as JSON under out/static_calibration/ (``--force`` recomputes).
Run: ``python benchmarks/static_calibration.py [--seeds 1-4]`` -> benchmarks/static_calibration.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import datetime
import json
import math
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from independent import seed_list

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))  # this checkout's package, here and in the subprocesses
CACHE = ROOT / "out" / "static_calibration"
TARGET_M = 0.003
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))


def emfusion(args: list[str], cwd: Path) -> dict:
    """Run ``python -m emfusion ARGS`` in ``cwd`` (this checkout's package); wall and CPU s."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "emfusion", *args], cwd=cwd, env=ENV,
                       capture_output=True, text=True, check=False)
    wall = time.perf_counter() - w0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"emfusion {' '.join(args)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "stdout": p.stdout}


def handshake_args(d: Path) -> list[str]:
    """--init-position / --init-yaw: the true magnetometer position and body yaw in D at the
    first sample (a surveyed handshake point)."""
    from emfusion.geometry import matrix_to_rpy, quat_to_matrix
    from emfusion.simulation.truth import Truth

    truth = Truth.load(d)
    r = truth.r_D[0]
    yaw = math.degrees(matrix_to_rpy(quat_to_matrix(truth.q_DB[0]))[2])
    return ["--init-position=" + ",".join(f"{x:.6f}" for x in r), f"--init-yaw={yaw:.4f}"]


def calibrate(d: Path, hs: list[str], config: str, name: str, extra: tuple[str, ...] = ()) -> dict:
    """``emfusion calibrate`` with the 2 mm handshake; its --json summary and timings."""
    run = emfusion(["calibrate", "dive.mcap", "--config", config, *hs, "--init-std", "0.002",
                    "-o", f"{name}.toml", "--json", f"{name}.json", *extra], d)
    out = json.loads((d / f"{name}.json").read_text())
    return dict(out, wall_s=run["wall_s"], cpu_s=run["cpu_s"])


def smooth(d: Path, hs: list[str], config: str, name: str) -> dict:
    run = emfusion(["smooth", "dive.mcap", "--config", config, *hs, "-o", name, "--truth", "."], d)
    s = json.loads((d / name / "summary.json").read_text())
    return {k: s.get(k) for k in ("rmse_m", "max_error_m", "mean_error_m", "valid", "estimates")
            } | {"wall_s": run["wall_s"], "cpu_s": run["cpu_s"]}


def misalignment_error_deg(rpy_deg, rotvec_true) -> float:
    from emfusion.geometry import rpy_to_matrix, so3_exp, so3_log

    R_est = rpy_to_matrix(*np.radians(rpy_deg))
    return math.degrees(float(np.linalg.norm(so3_log(R_est.T @ so3_exp(np.asarray(rotvec_true))))))


def run_seed(seed: int, mount_check: bool) -> dict:
    """One grid dive: write it, run the workflow through the CLI, score it."""
    from emfusion.simulation.independent import draw_scenario, write_bench_dive

    sc = draw_scenario(seed)
    tmp = Path(tempfile.mkdtemp(prefix=f"grid{seed}_"))
    try:
        c0 = time.process_time()
        d = write_bench_dive(tmp / "dive", sc, manoeuvre="grid")
        sim_s = time.process_time() - c0
        meta = json.loads((d / "meta.json").read_text())
        hs = handshake_args(d)
        out = {"seed": seed, "sim_cpu_s": sim_s, "duration_s": meta["duration_s"],
               "handshake": hs, "depth": sc.depth, "saturated": meta["saturated_samples"],
               "moment_true": [1.0 + e for e in sc.moment_error],
               "misalignment_true_deg": math.degrees(float(np.linalg.norm(
                   sc.misalignment_rotvec_rad))),
               "coil_length_m": sc.coil_length_m, "coil_loops": sc.coil_loops}
        cal = calibrate(d, hs, "config.toml", "calibrated")
        cal["misalignment_error_deg"] = misalignment_error_deg(cal["misalignment_rpy_deg"],
                                                               sc.misalignment_rotvec_rad)
        out["calibrate"] = cal
        out["smooth_cal"] = smooth(d, hs, "calibrated.toml", "cal")
        out["smooth_nominal"] = smooth(d, hs, "config.toml", "nominal")
        if mount_check:
            text = (d / "config.toml").read_text()
            assert text.count('mount = "fixed"') == 1
            (d / "hanging.toml").write_text(text.replace('mount = "fixed"', 'mount = "hanging"'))
            out["mount"] = {"flag": calibrate(d, hs, "hanging.toml", "flag", ("--fixed-dock",)),
                            "hanging": calibrate(d, hs, "hanging.toml", "hanging")}
            for v in out["mount"].values():
                v["misalignment_error_deg"] = misalignment_error_deg(
                    v["misalignment_rpy_deg"], sc.misalignment_rotvec_rad)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _cached(seed: int, mount_check: bool, force: bool) -> dict:
    p = CACHE / f"seed_{seed}.json"
    if p.exists() and not force:
        r = json.loads(p.read_text())
        if not mount_check or "mount" in r:
            return r
    r = run_seed(seed, mount_check)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(r, indent=1, allow_nan=True))
    return r


def _pct(xs) -> str:
    return " / ".join(f"{100 * (x - 1):+.2f}" for x in xs)


def _common_err(r: dict, c: dict) -> float:
    """Error of the geometric-mean moment scale [%] (the part the handshake pins)."""
    g_true = float(np.exp(np.mean(np.log(r["moment_true"]))))
    return 100.0 * (c["common_scale"] / g_true - 1.0)


def _rel_err(r: dict, c: dict) -> float:
    """Largest error of a coil's scale relative to the common one [%]."""
    t = np.asarray(r["moment_true"])
    return 100.0 * float(np.max(np.abs(np.asarray(c["relative_scale"]) / (t / np.exp(np.mean(
        np.log(t)))) - 1.0)))


def report(rows: list[dict], args) -> list[str]:
    rev = subprocess.run(["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True, check=False).stdout.strip() or "?"
    L = ["# Static-grid calibration on the independent bench", "",
         (f"Generated {datetime.date.today().isoformat()} at commit {rev} by "
          f"`python benchmarks/static_calibration.py --seeds {args.seeds_text}`."), "",
         __doc__.split("\n\n", 1)[1].rsplit("\n\nPer-seed results", 1)[0].strip(), "",
         "## Per seed", "",
         ("Errors in mm; moment scales as % off nominal per coil (true -> found); 'common': "
          "error of the geometric-mean scale (what the handshake pins, std "
          "`common_scale_std`); 'relative': largest error of a coil's scale relative to the "
          "common one."), "",
         ("| seed | winding | moments true, % | found, % | common, % (std) | relative, % | "
          "misalignment true / error, deg | RMSE nominal | RMSE calibrated | max calibrated | "
          "calibrate CPU / wall s | smooth CPU / wall s |"),
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c, sc, sn = r["calibrate"], r["smooth_cal"], r["smooth_nominal"]
        L.append(f"| {r['seed']} | {100 * r['coil_length_m']:.1f} cm / {r['coil_loops']} | "
                 f"{_pct(r['moment_true'])} | {_pct(c['moment_scale'])} | "
                 f"{_common_err(r, c):+.2f} ({100 * c['common_scale_std']:.2f}) | "
                 f"{_rel_err(r, c):.2f} | "
                 f"{r['misalignment_true_deg']:.2f} / {c['misalignment_error_deg']:.2f} | "
                 f"{1e3 * sn['rmse_m']:.1f} | {1e3 * sc['rmse_m']:.1f} | "
                 f"{1e3 * sc['max_error_m']:.1f} | {c['cpu_s']:.0f} / {c['wall_s']:.0f} | "
                 f"{sc['cpu_s']:.0f} / {sc['wall_s']:.0f} |")
    nom = [r["smooth_nominal"]["rmse_m"] for r in rows]
    cal = [r["smooth_cal"]["rmse_m"] for r in rows]
    worst = max(rows, key=lambda r: r["smooth_cal"]["rmse_m"])
    L += ["", ("| over seeds | RMSE nominal | RMSE calibrated | calibrate CPU / wall s | "
               "smooth CPU / wall s |"), "|---|---|---|---|---|"]
    for name, f in (("median", np.median), ("worst", np.max)):
        L.append(f"| {name} | {1e3 * f(nom):.1f} | {1e3 * f(cal):.1f} | "
                 f"{f([r['calibrate']['cpu_s'] for r in rows]):.0f} / "
                 f"{f([r['calibrate']['wall_s'] for r in rows]):.0f} | "
                 f"{f([r['smooth_cal']['cpu_s'] for r in rows]):.0f} / "
                 f"{f([r['smooth_cal']['wall_s'] for r in rows]):.0f} |")
    ok = max(cal) <= TARGET_M
    L += ["", (f"Target <= {1e3 * TARGET_M:.0f} mm after calibration: "
               f"{'met' if ok else 'NOT met'} on {sum(c <= TARGET_M for c in cal)} of "
               f"{len(cal)} seeds (worst seed {worst['seed']}: "
               f"{1e3 * worst['smooth_cal']['rmse_m']:.1f} mm). Dives "
               f"{rows[0]['duration_s']:.1f} s; simulation + MCAP "
               f"{np.median([r['sim_cpu_s'] for r in rows]):.1f} s CPU (median)."), ""]
    m = [r for r in rows if "mount" in r]
    if m:
        r = m[0]
        base = r["calibrate"]
        L += [f"## `[dock] mount = \"fixed\"` against `--fixed-dock` (seed {r['seed']})", "",
              ("The same dive calibrated three ways; max |difference| to the first row over "
               "the coils' scales and the misalignment angles."), "",
              ("| config / flag | scales found, % | common, % (std) | misalignment error, deg | "
               "max diff scale | max diff misalignment, deg | iterations |"),
              "|---|---|---|---|---|---|---|"]
        for name, c in (('`mount = "fixed"`', base),
                        ('`mount = "hanging"` + `--fixed-dock`', r["mount"]["flag"]),
                        ('`mount = "hanging"`', r["mount"]["hanging"])):
            ds = np.max(np.abs(np.subtract(c["moment_scale"], base["moment_scale"])))
            dm = np.max(np.abs(np.subtract(c["misalignment_rpy_deg"], base["misalignment_rpy_deg"])))
            L.append(f"| {name} | {_pct(c['moment_scale'])} | {_common_err(r, c):+.2f} "
                     f"({100 * c['common_scale_std']:.2f}) | {c['misalignment_error_deg']:.2f} | "
                     f"{ds:.1e} | {dm:.1e} | {c['iterations']} |")
        L.append("")
    return L


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", nargs="+", default=["1-4"], help="seeds or ranges (1-4)")
    ap.add_argument("--mount-seed", type=int, help="seed of the mount check (default: the first)")
    ap.add_argument("--force", action="store_true", help="recompute cached seeds")
    ap.add_argument("--out", default=str(HERE / "static_calibration.md"))
    args = ap.parse_args(argv)
    args.seeds_text = " ".join(args.seeds)
    seeds = seed_list(args.seeds)
    mount_seed = seeds[0] if args.mount_seed is None else args.mount_seed
    check = subprocess.run([sys.executable, "-c", "import emfusion; print(emfusion.__file__)"],
                           cwd=tempfile.gettempdir(), env=ENV, capture_output=True, text=True,
                           check=True)
    if not check.stdout.strip().startswith(str(ROOT)):
        raise RuntimeError(f"subprocesses import emfusion from {check.stdout.strip()}, not {ROOT}")
    rows = []
    for s in seeds:  # one at a time: the calibration is the heavy step
        rows.append(_cached(s, s == mount_seed, args.force))
        r = rows[-1]
        print(f"seed {s}: nominal {1e3 * r['smooth_nominal']['rmse_m']:.1f} mm, calibrated "
              f"{1e3 * r['smooth_cal']['rmse_m']:.1f} mm", file=sys.stderr)
    from findings import write_keeping_findings

    write_keeping_findings(Path(args.out), report(rows, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
