"""Speed and memory of the whole process and of every pipeline stage, side by side in one
run: ``bench(out_md)``.

The headline is the whole process as a user runs it: ``emfusion run`` and ``emfusion
smooth`` on the simulated dive file, each a fresh process (wall, CPU = user + system time,
peak RSS; median of ``BenchSpec.repeats``). Then each stage runs in its own fresh interpreter (multiprocessing "spawn"), one after the
other, so its peak resident memory (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its
own: the table gives the process's peak RSS and the growth during the stage over what
the untimed set-up (imports, reading the dive, the stage's inputs) already held. CPU is
process time of the stage alone; "x real time" = dive seconds / CPU seconds (> 1: faster
than real time). Stages: the simulator (simulate + write the dive), the two front ends
(windowed measurements for the filter and smoothers; the paper's lock-in chain for the
baseline), the baseline LM, the EKF, the online smoother and the batch smoother. Inputs
for the estimators come from the simulator stage's files; the handshake is the truth's.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import platform
import resource
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

STAGES = ("simulator", "read", "frontend_windowed", "frontend_lockin", "baseline", "filter",
          "online", "batch", "output")
COMMANDS = ("run", "smooth")  # whole-process rows


@dataclass(frozen=True)
class BenchSpec:
    scenario: str = "docking"
    seed: int = 1
    duration_s: float | None = None
    handshake_s: float = 3.0  # docking: length of the handshake hold (as the sample dive)
    camera: bool = True
    truth_rate_hz: float | None = 50.0
    config: str | None = None
    repeats: int = 3  # whole-process runs per command (median)


@dataclass
class StageResult:
    stage: str
    cpu_s: float
    wall_s: float
    peak_rss_mb: float
    stage_rss_mb: float
    dive_s: float
    note: str = ""

    @property
    def x_real_time(self) -> float:
        return self.dive_s / self.cpu_s if self.cpu_s > 0 else float("inf")


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _inputs(stage: str, d: Path, spec: BenchSpec):
    """Untimed set-up of a stage: (callable running the stage, dive seconds, note)."""
    from emfusion.campaign import truth_handshake
    from emfusion.config import load_config
    from emfusion.io.dive_mcap import read_dive
    from emfusion.simulation.truth import Truth

    cfg = load_config(spec.config)
    dive = read_dive(d / "dive.mcap", cfg.topics)
    truth = Truth.load(d / "truth.npz")
    hs = truth_handshake(truth, None, 0.2)
    span = (int(dive.imu.t_ns[-1]) - int(hs.t_ns)) * 1e-9
    from emfusion.frontend import pipeline

    if stage == "read":
        return lambda: read_dive(d / "dive.mcap", cfg.topics), span, "read_dive, MCAP"
    if stage == "frontend_windowed":
        return lambda: pipeline.smoother_measurements(dive, cfg, hs), span, ""
    if stage == "frontend_lockin":
        return lambda: pipeline.baseline_measurements(dive, cfg, hs), span, ""
    if stage == "baseline":
        from emfusion.baseline.dive import run_baseline_dive

        bm = pipeline.baseline_measurements(dive, cfg, hs)
        return lambda: run_baseline_dive(dive, cfg, hs, measurements=bm), span, "both rows"
    from emfusion.compare import with_data

    fm = with_data(pipeline.smoother_measurements(dive, cfg, hs))
    if stage == "filter":
        from emfusion.filter.dive import run_filter

        return lambda: run_filter(dive, cfg, hs, measurements=fm), span, ""
    if stage == "online":
        from emfusion.compare import online_estimates
        from emfusion.smoother.params import SmootherParams

        return lambda: online_estimates(dive, cfg, hs, fm, SmootherParams(), False), span, "0.1 s keyframes"
    if stage == "batch":
        from emfusion.smoother.batch import smooth

        return lambda: smooth(dive, cfg, hs, fm), span, "incl. its online pass + marginals"
    if stage == "output":
        from emfusion.cli.run import write_outputs
        from emfusion.compare import online_estimates
        from emfusion.smoother.graph import SmootherParams

        est = online_estimates(dive, cfg, hs, fm, SmootherParams(), False)
        out = d / "bench_output"
        return lambda: write_outputs(out, est, {}), span, "estimates.mcap, .tum, summary"
    raise ValueError(f"unknown stage {stage!r}")


def _simulator(d: Path, spec: BenchSpec):
    from emfusion.config import load_config
    from emfusion.simulation.simulate import SimOptions, simulate, write_simulation
    from emfusion.simulation.trajectory import ScenarioOptions

    cfg = load_config(spec.config)
    opts = SimOptions(duration_s=spec.duration_s, camera=spec.camera,
                      truth_rate_hz=spec.truth_rate_hz,
                      scenario=ScenarioOptions(handshake_s=spec.handshake_s))
    out = {}

    def run():
        dive, truth = simulate(spec.scenario, cfg, spec.seed, None, opts)
        write_simulation(d, dive, truth, cfg)
        out["dive_s"] = dive.duration_s
    return run, out


def _child(stage: str, d: str, spec: BenchSpec, q) -> None:
    try:
        d = Path(d)
        if stage == "simulator":
            fn, box = _simulator(d, spec)
            note = f"{spec.scenario}, seed {spec.seed}, camera {'on' if spec.camera else 'off'}"
        else:
            fn, span, note = _inputs(stage, d, spec)
        rss0 = _rss_mb()
        c, w = time.process_time(), time.perf_counter()
        fn()
        cpu, wall = time.process_time() - c, time.perf_counter() - w
        peak = _rss_mb()
        if stage == "simulator":
            span = box["dive_s"]
        q.put(StageResult(stage, cpu, wall, peak, peak - rss0, span, note))
    except Exception as exc:  # noqa: BLE001 - reported in the table
        q.put(StageResult(stage, float("nan"), float("nan"), float("nan"), float("nan"),
                          float("nan"), f"failed: {exc!r}"))


@dataclass
class WholeResult:
    command: str
    wall_s: float
    cpu_s: float
    peak_rss_mb: float
    dive_s: float
    runs_cpu_s: tuple[float, ...] = ()

    @property
    def x_real_time(self) -> float:
        return self.dive_s / self.cpu_s if self.cpu_s > 0 else float("inf")


def _command(args: list[str]) -> tuple[float, float, float]:
    """(wall s, CPU s, peak RSS MB) of ``python -m emfusion ARGS`` in a fresh process."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    t = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "emfusion", *args], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode:
        raise RuntimeError(f"emfusion {' '.join(args)} exited with {p.returncode}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0


def whole_process(d: Path, spec: BenchSpec, dive_s: float) -> list[WholeResult]:
    """``emfusion run`` and ``emfusion smooth`` on d/dive.mcap: median of spec.repeats."""
    import numpy as np

    out = []
    cfg = ["--config", spec.config] if spec.config else []
    for cmd in COMMANDS:
        runs = [_command([cmd, str(d / "dive.mcap"), "-o", str(d / f"whole_{cmd}"), *cfg])
                for _ in range(max(spec.repeats, 1))]
        wall, cpu = (float(np.median([r[i] for r in runs])) for i in range(2))
        out.append(WholeResult(cmd, wall, cpu, max(r[2] for r in runs), dive_s,
                               tuple(r[1] for r in runs)))
    return out


def bench(out_md: str | Path | None = "benchmarks/results.md", spec: BenchSpec | None = None,
          stages=STAGES, progress: bool = True, work_dir: str | Path | None = None,
          ) -> list[StageResult]:
    """Run ``stages`` one after another, each in a fresh process; write the table to out_md."""
    spec = spec or BenchSpec()
    ctx = mp.get_context("spawn")
    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="emfusion-bench-")
        work_dir = tmp.name
    d = Path(work_dir)
    order = ["simulator"] + [s for s in stages if s != "simulator"]
    if "simulator" not in stages and (d / "dive.mcap").exists():
        order = list(stages)
    results: list = []
    it = order
    if progress:
        from tqdm import tqdm

        it = tqdm(order, desc="bench", unit="stage")
    try:
        for stage in it:
            q = ctx.Queue()
            p = ctx.Process(target=_child, args=(stage, str(d), spec, q))
            p.start()
            res = q.get()
            p.join()
            if stage in stages:
                results.append(res)
            log.info("%s: %.2f s CPU, peak %.0f MB", stage, res.cpu_s, res.peak_rss_mb)
        sim = next((r for r in results if r.stage == "simulator"), None)
        span = sim.dive_s if sim is not None else next((r.dive_s for r in results), float("nan"))
        whole = whole_process(d, spec, span)
    finally:
        if tmp is not None:
            tmp.cleanup()
    if out_md is not None:
        write_results(results, spec, out_md, whole)
    return whole + results


def write_results(results: list[StageResult], spec: BenchSpec, path: str | Path,
                  whole: list[WholeResult] = ()) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import os

    lines = ["# Stage benchmark", "",
             (f"Generated by `emfusion bench` ({platform.machine()}, {os.cpu_count()} cores, "
              f"Python {platform.python_version()}; shared machine, timings vary). One dive: "
              f"{spec.scenario}, seed {spec.seed}, handshake hold {spec.handshake_s} s "
              "(the sample dive's settings)."), ""]
    if whole:
        lines += ["## Whole process", "",
                  (f"`emfusion run` / `emfusion smooth` on the dive file, each a fresh process, "
                   f"median of {spec.repeats}: wall, CPU (user + system), x real time = dive s "
                   "/ CPU s, peak RSS."), "",
                  "| command | dive s | wall s | CPU s | x real time | peak RSS MB | runs CPU s |",
                  "|---|---|---|---|---|---|---|"]
        for w in whole:
            lines.append(f"| emfusion {w.command} | {w.dive_s:.1f} | {w.wall_s:.2f} | "
                         f"{w.cpu_s:.2f} | {w.x_real_time:.1f} | {w.peak_rss_mb:.0f} | "
                         + ", ".join(f"{c:.2f}" for c in w.runs_cpu_s) + " |")
        lines += ["", "## Stages", ""]
    lines += [("Each stage in a fresh process; CPU = process time of the stage alone; x real "
              "time = dive s / CPU s; peak RSS of the process, and its growth during the stage."),
              "",
              "| stage | dive s | CPU s | wall s | x real time | peak RSS MB | stage RSS MB | note |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.stage} | {r.dive_s:.1f} | {r.cpu_s:.2f} | {r.wall_s:.2f} | "
                     f"{r.x_real_time:.1f} | {r.peak_rss_mb:.0f} | {r.stage_rss_mb:.0f} | {r.note} |")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
