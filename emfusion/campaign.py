"""Monte Carlo campaigns on Dask: many seeded dives, every estimator, aggregated statistics.

``campaign(scenario, runs, ...)`` builds one :class:`RunSpec` per run (seed = seed0 + i;
with ``vary`` each run also draws, from its own seed, the dock heave scale, the vehicle's
peak speed and the impairments: coil-moment error, magnetometer misalignment, reference
frequency error and sample jitter, all applied to the truth only), simulates the dive
(no camera: the handshake is the truth at ``HANDSHAKE_S`` plus a draw from its 1 cm /
2 deg covariance), runs the estimators through :func:`emfusion.compare.compare_dive` and
keeps only the numbers (RMSE overall and per phase, heave RMSE, CPU). Runs go to a Dask
cluster (:func:`run_tasks`): a LocalCluster of single-threaded worker processes (GTSAM
holds the GIL) unless a scheduler address is given. :func:`run_tasks` is generic: the
batch smoothing of many recorded dives (``emfusion smooth dives/*.mcap``) uses it too.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.config import Config

log = logging.getLogger(__name__)

HANDSHAKE_S = 3.0  # s after the first sample (inside every scenario's initial hold/dwell)
DEFAULT_ESTIMATORS = ("baseline", "baseline_lagcomp", "filter", "online", "batch")
# ranges drawn per run with ``vary`` (uniform): heave scale, speed m/s, impairment magnitudes
VARY = {"heave_scale": (0.0, 2.0), "speed_m_s": (0.05, 0.15), "moment_error": (0.0, 0.10),
        "misalignment_deg": (0.0, 5.0), "frequency_error": (0.0, 0.007), "jitter_s": (0.0, 2e-4)}


@dataclass(frozen=True)
class RunSpec:
    """One simulated dive of a campaign (impairment magnitudes; signs drawn per coil/axis)."""

    scenario: str
    seed: int
    estimators: tuple[str, ...] = DEFAULT_ESTIMATORS
    duration_s: float | None = None
    heave_scale: float = 1.0
    speed_m_s: float = 0.1
    moment_error: float = 0.0
    misalignment_deg: float = 0.0
    frequency_error: float = 0.0
    jitter_s: float = 0.0


def make_specs(scenario: str, runs: int, seed0: int = 0, vary: bool = False,
               estimators: tuple[str, ...] = DEFAULT_ESTIMATORS,
               duration_s: float | None = None) -> list[RunSpec]:
    """``runs`` specs with seeds seed0.., parameters drawn from VARY when ``vary``."""
    specs = []
    for i in range(runs):
        seed = seed0 + i
        kw: dict[str, Any] = {}
        if vary:
            rng = np.random.default_rng([seed, 777])
            kw = {k: float(rng.uniform(*lim)) for k, lim in VARY.items()}
        specs.append(RunSpec(scenario, seed, tuple(estimators), duration_s, **kw))
    return specs


def simulate_run(spec: RunSpec, cfg: Config):
    """Simulate ``spec`` -> (dive, truth, handshake)."""
    from emfusion.simulation.impairments import Impairments
    from emfusion.simulation.simulate import SimOptions, simulate
    from emfusion.simulation.trajectory import ScenarioOptions, Waves

    waves = None
    if spec.scenario == "docking" or spec.heave_scale != 1.0:
        w = Waves()
        waves = dataclasses.replace(w, heave_amplitudes_m=tuple(spec.heave_scale * a
                                                                for a in w.heave_amplitudes_m))
    opts = SimOptions(camera=False, duration_s=spec.duration_s,
                      scenario=ScenarioOptions(speed_m_s=spec.speed_m_s, waves=waves))
    imp = Impairments(moment_error=spec.moment_error or None,
                      misalignment_deg=spec.misalignment_deg or None,
                      frequency_error=spec.frequency_error or None, jitter_s=spec.jitter_s,
                      seed=spec.seed)
    dive, truth = simulate(spec.scenario, cfg, spec.seed, imp, opts)
    return dive, truth, truth_handshake(truth, spec.seed)


def truth_handshake(truth, seed: int | None, t_s: float = HANDSHAKE_S):
    """Handshake from the truth at ``t_s``, with (unless ``seed`` is None) a seeded draw from
    its covariance (see :func:`emfusion.frontend.handshake.truth_handshake`)."""
    from emfusion.frontend.handshake import truth_handshake as from_truth

    rng = None if seed is None else np.random.default_rng([seed, 100])
    return from_truth(truth, t_s, rng)


def run_one(spec: RunSpec, cfg: Config) -> dict:
    """Simulate and evaluate one run; a failure is recorded (``error``), never raised."""
    from emfusion.compare import compare_dive

    wall = time.perf_counter()
    row: dict[str, Any] = {"spec": dataclasses.asdict(spec), "error": None, "results": {}}
    try:
        dive, truth, hs = simulate_run(spec, cfg)
        res = compare_dive(dive, cfg, hs, truth, spec.estimators)
        for k, s in res.stats.items():
            row["results"][k] = {"rmse_m": {p: st.rmse_m for p, st in s.items()},
                                 "max_m": s["all"].max_m, "p95_m": s["all"].p95_m,
                                 "heave_rmse_m": res.heave_rmse_m.get(k, float("nan")),
                                 "sigma_m": res.sigma_m[k]}
        row["cpu_s"] = res.timings_s
        row["dive_s"] = res.dive_s
    except Exception as exc:  # noqa: BLE001 - a campaign keeps going; the row says why
        log.warning("run %s seed %d failed: %r", spec.scenario, spec.seed, exc)
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - wall
    return row


# ----------------------------------------------------------------------------- Dask

def make_client(scheduler: str | None = None, workers: int | None = None):
    """A dask.distributed Client: to ``scheduler`` if given, else a LocalCluster of
    ``workers`` (default: CPU count) single-threaded processes."""
    from dask.distributed import Client, LocalCluster

    if not log.isEnabledFor(logging.DEBUG):  # dask's INFO chatter would hide the progress bar
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if scheduler:
        return Client(scheduler), None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=logging.WARNING)
    return Client(cluster), cluster


def run_tasks(fn: Callable, items: list, *args, scheduler: str | None = None,
              workers: int | None = None, progress: bool = True, desc: str = "runs") -> list:
    """``[fn(item, *args) for item in items]`` on Dask, results in item order, with a tqdm
    bar over completions."""
    from dask.distributed import as_completed

    if not items:
        return []
    client, cluster = make_client(scheduler, workers)
    try:
        shared = [client.scatter(a, broadcast=True) for a in args]
        futs = [client.submit(fn, it, *shared, pure=False) for it in items]
        index = {f.key: i for i, f in enumerate(futs)}
        out: list = [None] * len(items)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(items), desc=desc, unit="run")
        for f in as_completed(futs):
            out[index[f.key]] = f.result()
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        return out
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ----------------------------------------------------------------------------- aggregate

def _q(x: list[float], q: float) -> float:
    x = [v for v in x if math.isfinite(v)]
    return float(np.percentile(x, q)) if x else float("nan")


def aggregate(rows: list[dict]) -> dict[str, dict]:
    """Per estimator: runs, median / mean / p95 / max of the per-run RMSE (all and per
    phase), median heave RMSE, and the fraction of runs with RMSE < 5 cm."""
    out: dict[str, dict] = {}
    labels = [k for r in rows for k in r["results"]]
    for k in dict.fromkeys(labels):
        res = [r["results"][k] for r in rows if k in r["results"]]
        allr = [x["rmse_m"]["all"] for x in res]
        phases = dict.fromkeys(p for x in res for p in x["rmse_m"] if p != "all")
        fin = [v for v in allr if math.isfinite(v)]
        out[k] = {"runs": len(res), "median_rmse_m": _q(allr, 50),
                  "mean_rmse_m": float(np.mean(fin)) if fin else float("nan"),
                  "p95_rmse_m": _q(allr, 95), "max_rmse_m": _q(allr, 100),
                  "below_5cm": float(np.mean([v < 0.05 for v in fin])) if fin else float("nan"),
                  "median_heave_rmse_m": _q([x["heave_rmse_m"] for x in res], 50),
                  "median_phase_rmse_m": {p: _q([x["rmse_m"].get(p, float("nan")) for x in res],
                                                50) for p in phases}}
    return out


@dataclass
class CampaignResult:
    scenario: str
    rows: list[dict]
    summary: dict[str, dict]
    wall_s: float
    workers: int | None
    files: list[Path] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return sum(r["error"] is not None for r in self.rows)


def campaign(scenario: str, runs: int, cfg: Config | None = None, seed0: int = 0,
             vary: bool = False, estimators: tuple[str, ...] = DEFAULT_ESTIMATORS,
             duration_s: float | None = None, scheduler: str | None = None,
             workers: int | None = None, out_dir: str | Path | None = None,
             progress: bool = True) -> CampaignResult:
    """Run a campaign on Dask; write campaign.md / campaign.json to ``out_dir`` if given."""
    from emfusion.config import load_config

    cfg = cfg or load_config()
    specs = make_specs(scenario, runs, seed0, vary, estimators, duration_s)
    wall = time.perf_counter()
    rows = run_tasks(run_one, specs, cfg, scheduler=scheduler, workers=workers,
                     progress=progress, desc=f"campaign {scenario}")
    res = CampaignResult(scenario, rows, aggregate(rows), time.perf_counter() - wall, workers)
    if out_dir is not None:
        write_campaign(res, out_dir)
    return res


def _cm(x: float) -> str:
    return f"{100 * x:.2f}" if math.isfinite(x) else "-"


def write_campaign(res: CampaignResult, out_dir: str | Path) -> list[Path]:
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    js = d / "campaign.json"
    js.write_text(json.dumps({"scenario": res.scenario, "wall_s": res.wall_s, "summary": res.summary,
                              "rows": res.rows}, indent=1, default=float) + "\n", encoding="utf-8")
    phases = list(dict.fromkeys(p for s in res.summary.values() for p in s["median_phase_rmse_m"]))
    lines = [(f"# Campaign: {res.scenario}, {len(res.rows)} runs ({res.failed} failed), "
              f"{res.wall_s:.0f} s wall"), "",
             "Per-run position RMSE [cm] (all estimates after the handshake), statistics over runs.",
             "", "| estimator | runs | median | mean | p95 | max | runs < 5 cm | "
             + " | ".join(f"median {p}" for p in phases) + " | median heave |",
             "|" + "---|" * (8 + len(phases))]
    for k, s in res.summary.items():
        lines.append(f"| {k} | {s['runs']} | {_cm(s['median_rmse_m'])} | {_cm(s['mean_rmse_m'])} | "
                     f"{_cm(s['p95_rmse_m'])} | {_cm(s['max_rmse_m'])} | {100 * s['below_5cm']:.0f} % | "
                     + " | ".join(_cm(s["median_phase_rmse_m"].get(p, float("nan"))) for p in phases)
                     + f" | {_cm(s['median_heave_rmse_m'])} |")
    errs = [r for r in res.rows if r["error"]]
    if errs:
        lines += ["", "Failed runs:", ""] + [f"- seed {r['spec']['seed']}: {r['error']}" for r in errs]
    md = d / "campaign.md"
    md.write_text("\n".join(lines) + "\n", encoding="utf-8")
    res.files = [md, js]
    return res.files
