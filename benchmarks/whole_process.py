"""The whole-process benchmark of ``python benchmarks/speed.py --whole`` (benchmarks/speed.md):
``emfusion run`` and ``emfusion smooth`` as fresh processes, the stages in one process, the
peak memory of ``run`` and cProfiles of the online replay and the batch smoother. What each
measures: the docstring of benchmarks/speed.py.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from emfusion.config import load_config
from emfusion.smoother.batch import smooth
from emfusion.smoother.online import OnlineSmoother
from emfusion.smoother.params import SmootherParams

CFG = load_config()

def _child(cmd: list[str], pythonpath: str | None) -> dict:
    """Run ``cmd`` (in the directory ``pythonpath`` when given: ``python -m`` puts the
    working directory ahead of PYTHONPATH, so the tree must be both); its wall time, CPU
    (user + system) and peak RSS (MB)."""
    import subprocess

    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    t = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, cwd=pythonpath or None, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {err[-2000:]}")
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "rss_mb": ru.ru_maxrss / 1024}


def _median(runs: list[dict]) -> dict:
    out = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    out["runs"] = runs
    return out


def whole_process(dive: Path, repeats: int, base: str | None, out: Path) -> dict:
    """``emfusion run`` / ``emfusion smooth`` on ``dive`` as fresh processes (this tree, and
    ``base`` alternating with it when given)."""
    import sys

    trees = {"this": str(Path(__file__).resolve().parents[1])}
    if base:
        trees["base"] = str(Path(base).resolve())
    res: dict = {}
    for cmd in ("run", "smooth"):
        runs: dict[str, list] = {k: [] for k in trees}
        for r in range(repeats):
            for name, tree in trees.items():
                o = out / f"{cmd}_{name}_{r}"
                runs[name].append(_child([sys.executable, "-m", "emfusion", cmd, str(dive),
                                          "-o", str(o)], tree))
                print(cmd, name, runs[name][-1], flush=True)
        res[cmd] = {k: _median(v) for k, v in runs.items()}
        if base:  # the trees' estimates side by side
            res[cmd]["same_estimates"] = _tum_difference(out / f"{cmd}_this_0" / "estimates.tum",
                                                         out / f"{cmd}_base_0" / "estimates.tum")
    return res


def _tum_difference(a: Path, b: Path) -> str:
    """'identical', the largest position difference of two TUM files of the same stamps, or
    what differs."""
    if a.read_bytes() == b.read_bytes():
        return "identical"
    ta, tb = np.loadtxt(a, ndmin=2), np.loadtxt(b, ndmin=2)
    if ta.shape != tb.shape or not np.array_equal(ta[:, 0], tb[:, 0]):
        return f"DIFFERENT ({len(ta)} against {len(tb)} rows or other stamps)"
    d = float(np.abs(ta[:, 1:4] - tb[:, 1:4]).max())
    return f"positions within {d:.1e} m, {len(ta)} rows"


def _cpu_median(fn, repeats: int):
    runs, out = [], None
    for _ in range(repeats):
        c = time.process_time()
        out = fn()
        runs.append(time.process_time() - c)
    return float(np.median(runs)), out


def stages(dive_path: Path, repeats: int, work: Path) -> dict:
    """CPU of each stage in this process (median of ``repeats``)."""
    from mcap.reader import make_reader

    from emfusion.cli.run import write_outputs
    from emfusion.frontend.handshake import find_handshake
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.io.bags import convert_mcap
    from emfusion.io.dive_reader import read_dive
    from emfusion.io.dive_stream import DiveIterator, iter_dive

    def bare():
        with open(dive_path, "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages())

    out: dict = {}
    out["read_bare_mcap_s"], n_msgs = _cpu_median(bare, repeats)
    out["messages"] = n_msgs
    out["read_dive_s"], dive = _cpu_median(lambda: read_dive(dive_path, CFG.topics), repeats)
    out["iter_dive_s"], _ = _cpu_median(lambda: list(iter_dive(dive_path, CFG.topics)), repeats)
    out["groups_s"], recs = _cpu_median(
        lambda: list(DiveIterator(dive_path, CFG.topics).groups()), repeats)
    for fmt, path in (("db3", work / "dive_db3"), ("bag", work / "dive.bag")):
        if not path.exists():
            convert_mcap(dive_path, path, ros1=fmt == "bag")
        out[f"read_dive_{fmt}_s"], _ = _cpu_median(lambda p=path: read_dive(p, CFG.topics), repeats)
    out["dive_s"] = dive.duration_s
    hs = find_handshake(dive, CFG)
    out["frontend_s"], fm = _cpu_median(lambda: smoother_measurements(dive, CFG, hs), repeats)

    def online():
        return _replay(hs, dive, recs)

    out["online_s"], sm = _cpu_median(online, repeats)
    out["update_p99_ms"] = float(np.percentile(sm.latency_s, 99) * 1e3)
    est = sm.estimates("online")
    out["batch_s"], _ = _cpu_median(lambda: smooth(dive, CFG, hs, fm, use_images=True), repeats)
    out["output_s"], _ = _cpu_median(lambda: write_outputs(work / "out", est, {}), repeats)
    out["_replay"] = (hs, dive, recs, fm)
    return out


def _replay(hs, dive, groups) -> OnlineSmoother:
    """The online smoother fed the reader's groups as ``emfusion run`` feeds them
    (:class:`~emfusion.smoother.stream.RecordBatcher`; frames after the handshake)."""
    from emfusion.smoother.stream import RecordBatcher

    sm = OnlineSmoother(CFG, hs, SmootherParams(), frontend="auto", camera_info=dive.camera_info)
    b = RecordBatcher(sm)
    for g in groups:
        b.push_group(g, keep=lambda kind, rec: kind != "image" or rec.t_ns > hs.t_ns)
    b.flush()
    sm.finish()
    return sm


def profile(hs, dive, recs, fm, top: int = 25) -> dict[str, list]:
    """cProfile of the online replay (records read, pushed as run does) and of the batch smoother: the
    functions with the most own CPU time, as (function, own s, cumulative s, calls)."""
    import cProfile
    import pstats

    def rows(pr) -> list:
        st = pstats.Stats(pr)
        total = sum(v[2] for v in st.stats.values())
        items = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:top]
        return [(f"{Path(f).name}:{ln}({fn})", tt, ct, nc, tt / total)
                for (f, ln, fn), (_, nc, tt, ct, _) in items]

    out = {}
    pr = cProfile.Profile(time.process_time)  # CPU, not wall: the VM is shared
    pr.enable()
    _replay(hs, dive, recs)
    pr.disable()
    out["online"] = rows(pr)
    pr = cProfile.Profile(time.process_time)
    pr.enable()
    smooth(dive, CFG, hs, fm, use_images=True)
    pr.disable()
    out["batch"] = rows(pr)
    return out


def whole_section(res: dict, cmd: str, commit: str, base_commit: str | None) -> str:
    """benchmarks/speed.md from the results of :func:`whole_process` and :func:`stages`."""
    st, span = res["stages"], res["stages"]["dive_s"]
    lines = ["# Whole-process speed", "",
             (f"Generated by `{cmd}` on {time.strftime('%Y-%m-%d')} at commit {commit} "
             f"({os.cpu_count()}-core VM shared with other jobs: CPU = user + system time of the "
             "process, the meaningful figure; wall includes waiting for a core). Dive: "
             f"{res['dive']} ({span:.0f} s, {st['messages']} messages, "
             f"{res['dive_mb']:.1f} MB MCAP)."), "",
             "## Whole process (file on disk to estimates on disk)", "",
             ("| command | tree | wall s (median) | CPU s (median) | x real time by CPU | "
             "peak RSS MB | runs: CPU s |"), "|---|---|---|---|---|---|---|"]
    for c in ("run", "smooth"):
        for tree, r in res["whole"][c].items():
            if tree == "same_estimates":
                continue
            name = "this" if tree == "this" else f"base {base_commit}"
            lines.append(f"| emfusion {c} | {name} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | "
                         f"{span / r['cpu_s']:.0f} | {r['rss_mb']:.0f} | "
                         + ", ".join(f"{x['cpu_s']:.2f}" for x in r["runs"]) + " |")
    same = {c: res["whole"][c].get("same_estimates") for c in ("run", "smooth")}
    if any(v is not None for v in same.values()):
        lines += ["", "Estimates (estimates.tum) of this tree and the base: "
                  + ", ".join(f"{c} {v}" for c, v in same.items())
                  + "."]
    lines += ["", ("Targets: run >= 100x real time (<= 6 s), smooth <= 10 s, reading "
              ">= 300x real time (<= 2 s), peak memory <= 1 GB, bounded for run."), "",
              "## Stages (CPU s in one process, median)", "",
              "| stage | CPU s | x real time |", "|---|---|---|"]
    names = [("read: mcap library's bare iteration (reference)", "read_bare_mcap_s"),
             ("read: read_dive (MCAP)", "read_dive_s"),
             ("read: DiveIterator, every record (MCAP)", "iter_dive_s"),
             ("read: DiveIterator.groups, every record (MCAP, as run)", "groups_s"),
             ("read: read_dive (rosbag2 sqlite3 .db3)", "read_dive_db3_s"),
             ("read: read_dive (ROS 1 .bag)", "read_dive_bag_s"),
             ("front end: smoother_measurements (smooth's)", "frontend_s"),
             ("online smoother incl. its streaming front end (run's, records read, pushed as run pushes them)", "online_s"),
             ("batch smoother: smooth(dive, fm) (smooth's)", "batch_s"),
             ("output: estimates.mcap + .tum + summary (run's)", "output_s")]
    for label, k in names:
        lines.append(f"| {label} | {st[k]:.2f} | {span / st[k]:.0f} |")
    lines += ["", f"Online update p99: {st['update_p99_ms']:.1f} ms (wall).", ""]
    if "short" in res:
        sh = res["short"]
        lines += ["## Memory of `emfusion run`", "",
                  (f"Peak RSS of `emfusion run`: {sh['rss_mb']:.0f} MB on a {sh['dive_s']:.0f} s "
                  f"dive, {res['whole']['run']['this']['rss_mb']:.0f} MB on the {span:.0f} s "
                  "dive (the reader holds one chunk and the reorder window; what grows is the "
                  "estimate history and the stamp record of the reader's report, ~0.5 MB a "
                  "minute)."), ""]
    for what, title in (("online", "online replay (run's smoother, records read)"),
                        ("batch", "batch smoother (smooth's, front end done)")):
        lines += [f"## Profile: {title}", "", ("cProfile (its overhead inflates per-call costs "
                  "of small Python functions), by own time:"), "",
                  "| function | own s | cumulative s | calls | share of own time |",
                  "|---|---|---|---|---|"]
        for fn, tt, ct, nc, share in res["profile"][what]:
            lines.append(f"| `{fn}` | {tt:.2f} | {ct:.2f} | {nc} | {100 * share:.1f} % |")
        lines.append("")
    lines += [NOTES_WHOLE.strip(), ""]
    return "\n".join(lines)


NOTES_WHOLE = """\
## Notes

See the report text above the tables of the previous commit for what changed; this file is
regenerated by the command at its top.
"""


def main_whole(args) -> None:
    import subprocess
    import tempfile

    dive = (Path(args.whole) / "dive.mcap").resolve()
    if args.from_json:
        with open(args.from_json, encoding="utf-8") as f:
            res = json.load(f)
        cmd, commit = res["cmd"], res["commit"]
        text = whole_section(res, cmd, commit, args.base_commit)
        Path(__file__).with_name("speed.md").write_text(text, encoding="utf-8")
        print(text)
        return
    with tempfile.TemporaryDirectory(prefix="emfusion-speed-") as tmp:
        work = Path(tmp)
        res: dict = {"dive": str(dive), "dive_mb": dive.stat().st_size / 2**20}
        res["whole"] = whole_process(dive, args.repeats, args.base, work)
        if args.short:
            import sys

            from emfusion.io.dive_reader import read_dive

            short = (Path(args.short) / "dive.mcap").resolve()
            r = _child([sys.executable, "-m", "emfusion", "run", str(short), "-o",
                        str(work / "short")], str(Path(__file__).resolve().parents[1]))
            res["short"] = dict(r, dive_s=read_dive(short, CFG.topics).duration_s)
        st = stages(dive, args.repeats, work)
        hs, d, recs, fm = st.pop("_replay")
        res["stages"] = st
        res["profile"] = profile(hs, d, recs, fm)
    here = Path(__file__).resolve().parents[1]
    commit = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"],
                            check=True, capture_output=True, text=True).stdout.strip()
    cmd = (f"python benchmarks/speed.py --whole {args.whole} --repeats {args.repeats}"
           + (f" --base {args.base}" if args.base else "")
           + (f" --short {args.short}" if args.short else ""))
    res["cmd"], res["commit"] = cmd, commit
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=1, default=float)
    text = whole_section(res, cmd, commit, args.base_commit)
    Path(__file__).with_name("speed.md").write_text(text, encoding="utf-8")
    print(text)
