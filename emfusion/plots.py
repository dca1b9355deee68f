"""Plots of estimates against ground truth (matplotlib, Agg backend, PNG files).

Reusable axes helpers: :func:`top_view` (trajectory or points in the dock frame's x-y
plane), :func:`error_vs_time`, :func:`error_vs_range`. Figure builders for the
reproduction (:mod:`emfusion.reproduce`): :func:`static_figure`, :func:`dynamic_figure`,
:func:`range_figure`. Positions in metres (dock frame D), errors in centimetres on the axes.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

COLORS = {"printed": "tab:red", "lagcomp": "tab:blue", "truth": "black",
          "baseline": "tab:red", "baseline_lagcomp": "tab:blue", "filter": "tab:green",
          "baseline_tracked": "tab:cyan",
          "online": "tab:orange", "batch": "tab:purple"}
LABELS = {"printed": "baseline (as printed)", "lagcomp": "baseline (lag-compensated)",
          "baseline": "baseline (as printed)", "baseline_lagcomp": "baseline (lag-compensated)",
          "baseline_tracked": "baseline LM, carrier signs", "filter": "EKF", "online": "online smoother", "batch": "batch smoother"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def top_view(ax, truth_xy: np.ndarray | None, estimates: dict[str, np.ndarray],
             points: np.ndarray | None = None, title: str = "") -> None:
    """x-y top view in D: truth path (line), dwell points (crosses), estimates (dots)."""
    for label, xy in estimates.items():
        ax.plot(xy[:, 0], xy[:, 1], ".", ms=1.5, alpha=0.5, color=COLORS.get(label),
                label=LABELS.get(label, label))
    if truth_xy is not None and len(truth_xy):
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], "-", lw=1.0, color="black", label="truth")
    if points is not None and len(points):
        ax.plot(points[:, 0], points[:, 1], "x", ms=7, mew=1.5, color="black", label="true points")
    ax.plot(0.0, 0.0, "k*", ms=10)
    ax.set_xlabel("x_D [m]")
    ax.set_ylabel("y_D [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_title(title, fontsize=9)


def error_vs_time(ax, series: dict[str, tuple[np.ndarray, np.ndarray]], title: str = "") -> None:
    """|error| [cm] against time [s] for each labelled (t, err) series."""
    for label, (t, e) in series.items():
        ax.plot(t, 100.0 * np.asarray(e), lw=0.8, color=COLORS.get(label),
                label=LABELS.get(label, label))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("|error| [cm]")
    ax.grid(True, alpha=0.3)
    ax.set_title(title, fontsize=9)


def error_vs_range(ax, series: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                   limits: tuple[tuple[float, float], ...] = (), title: str = "") -> None:
    """Mean |error| with +-std bars [cm] against range [m]; ``limits`` = ((range, max err), ...)
    drawn as a step (e.g. the paper's < 4 cm to 0.9 m, < 10 cm to 1.5 m)."""
    for k, (label, (d, mean, std)) in enumerate(series.items()):
        ax.errorbar(np.asarray(d) + 0.008 * (k - 0.5), 100.0 * np.asarray(mean),
                    yerr=100.0 * np.asarray(std), fmt="o-", ms=4, capsize=3,
                    color=COLORS.get(label), label=LABELS.get(label, label))
    lo = 0.0
    for k, (rng, lim) in enumerate(limits):
        ax.plot([lo, rng], [100 * lim] * 2, "k--", lw=1.0, label="paper's bound" if k == 0 else None)
        lo = rng
    ax.set_xlabel("range |r| [m]")
    ax.set_ylabel("|error| [cm]")
    ax.grid(True, alpha=0.3)
    ax.set_title(title, fontsize=9)


def _save(fig, path: Path) -> Path:
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def static_figure(runs, path: str | Path) -> Path:
    """One top-view panel per static case: the dwell points and the evaluated estimates."""
    plt = _plt()
    static = [r for r in runs if r.case.scenario == "static"]
    fig, axes = plt.subplots(1, len(static), figsize=(4.2 * len(static), 4.2), squeeze=False)
    for ax, run in zip(axes[0], static):
        est = {k: run.est[k][1][run.eval_mask[k], :2] for k in run.est}
        rmse = {row.estimator: row.rmse_m for row in run.rows}
        top_view(ax, None, est, run.points,
                 f"{run.case.title}\nRMSE {100 * rmse['printed']:.2f} cm (printed), "
                 f"{100 * rmse['lagcomp']:.2f} cm (lag-comp.)")
    axes[0][0].legend(fontsize=7, loc="best", markerscale=4)
    return _save(fig, path)


def dynamic_figure(runs, path: str | Path) -> Path:
    """Top row: path and estimates per dynamic case; bottom row: |error| against time."""
    plt = _plt()
    dyn = [r for r in runs if r.case.scenario == "dynamic"]
    fig, axes = plt.subplots(2, len(dyn), figsize=(4.4 * len(dyn), 7.5), squeeze=False)
    for j, run in enumerate(dyn):
        rmse = {row.estimator: row.rmse_m for row in run.rows}
        top_view(axes[0][j], run.truth_r[:, :2], {k: v[1][:, :2] for k, v in run.est.items()},
                 title=f"{run.case.title}\nRMSE {100 * rmse['printed']:.1f} cm (printed), "
                       f"{100 * rmse['lagcomp']:.1f} cm (lag-comp.)")
        error_vs_time(axes[1][j], {k: (v[0], v[2]) for k, v in run.est.items()})
        t_eval = run.est["printed"][0][run.eval_mask["printed"]]
        if len(t_eval):
            axes[1][j].axvspan(t_eval[0], t_eval[-1], color="0.9", zorder=0)
    axes[0][0].legend(fontsize=7, loc="best", markerscale=4)
    axes[1][0].legend(fontsize=7, loc="best")
    return _save(fig, path)


def range_figure(range_rows, limits, path: str | Path) -> Path:
    """Mean |error| +- std against range for both baseline rows, with the paper's bounds."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    series = {}
    for name in ("printed", "lagcomp"):
        rows = sorted((r for r in range_rows if r.estimator == name), key=lambda r: r.distance_m)
        if rows:
            series[name] = (np.array([r.distance_m for r in rows]), np.array([r.mean_m for r in rows]),
                            np.array([r.std_m for r in rows]))
    error_vs_range(ax, series, limits, "Range test: 13 points, 600 solutions each")
    ax.legend(fontsize=8)
    return _save(fig, path)


# ----------------------------------------------------------------------------- comparison

def _rel_s(t_ns: np.ndarray, t0_ns: int) -> np.ndarray:
    return (np.asarray(t_ns, dtype=np.int64) - int(t0_ns)).astype(float) * 1e-9


def _shade_phases(ax, truth, t0_ns: int) -> None:
    """Light bands for the truth's manoeuvre phases, named at the top."""
    from emfusion.simulation.truth import PHASES

    ph = np.asarray(truth.phase)
    t = _rel_s(truth.t_ns, t0_ns)
    edges = np.concatenate([[0], np.flatnonzero(np.diff(ph)) + 1, [len(ph)]])
    for k, (a, b) in enumerate(itertools.pairwise(edges)):
        ax.axvspan(t[a], t[b - 1], color="0.92" if k % 2 else "0.97", zorder=0)
        ax.text(0.5 * (t[a] + t[b - 1]), 1.0, PHASES[ph[a]], transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=7)


def _range_bins(r_true: np.ndarray, err: np.ndarray, width: float = 0.1):
    d = np.linalg.norm(r_true, axis=1)
    e = np.linalg.norm(err, axis=1)
    k = np.floor(d / width).astype(int)
    ks = [b for b in np.unique(k) if np.sum(k == b) >= 3]
    return (np.array([(b + 0.5) * width for b in ks]), np.array([e[k == b].mean() for b in ks]),
            np.array([e[k == b].std() for b in ks]))


def compare_figures(res, out_dir: str | Path, t0_ns: int) -> list[Path]:
    """PNG figures of a :class:`emfusion.compare.CompareResult`; returns their paths."""
    plt = _plt()
    d = Path(out_dir)
    files = []
    est, truth = res.estimates, res.truth
    valid = {k: e for k, e in est.items() if e.valid.any()}
    # 3-D trajectories and top view
    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    for k, e in valid.items():
        p = e.position[e.valid]
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], ".", ms=1.0, alpha=0.5, color=COLORS.get(k),
                 label=LABELS.get(k, k))
    if truth is not None:
        ax3.plot(*truth.r_D.T, "-", lw=1.2, color="black", label="truth")
    ax3.plot([0], [0], [0], "k*", ms=10)
    ax3.set_xlabel("x_D [m]")
    ax3.set_ylabel("y_D [m]")
    ax3.set_zlabel("z_D [m]")
    ax3.set_title("trajectories in the dock frame", fontsize=9)
    ax = fig.add_subplot(1, 2, 2)
    top_view(ax, truth.r_D[:, :2] if truth is not None else None,
             {k: e.position[e.valid, :2] for k, e in valid.items()}, title="top view")
    ax.legend(fontsize=7, markerscale=4)
    files.append(_save(fig, d / "trajectories.png"))
    # errors (with truth) or differences to the reference (without)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    series, rng = {}, {}
    for k, e in valid.items():
        m = e.valid
        if truth is not None:
            m = m & (e.t_ns >= truth.t_ns[0]) & (e.t_ns <= truth.t_ns[-1])
            rt = truth.interp_r(e.t_ns[m])
            err = e.position[m] - rt
            rng[k] = _range_bins(rt, err)
        elif k != res.reference:
            from emfusion.evaluation import interp_positions

            ref = est[res.reference]
            rv = ref.t_ns[ref.valid]
            m = m & (e.t_ns >= rv[0]) & (e.t_ns <= rv[-1])
            err = e.position[m] - interp_positions(ref, e.t_ns[m])
            rng[k] = _range_bins(interp_positions(ref, e.t_ns[m]), err)
        else:
            continue
        series[k] = (_rel_s(e.t_ns[m], t0_ns), np.linalg.norm(err, axis=1))
    what = "error" if truth is not None else f"difference to {res.reference}"
    error_vs_time(axes[0], series, f"|{what}| against time")
    axes[0].set_yscale("log")
    if truth is not None:
        _shade_phases(axes[0], truth, t0_ns)
    axes[0].legend(fontsize=7)
    error_vs_range(axes[1], rng, title=f"mean |{what}| +- std against range (0.1 m bins)")
    axes[1].legend(fontsize=7)
    files.append(_save(fig, d / "errors.png"))
    # reported std against time
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for k, e in valid.items():
        s = np.sqrt(np.trace(e.cov[e.valid, :3, :3], axis1=1, axis2=2))
        ax.plot(_rel_s(e.t_ns[e.valid], t0_ns), 100 * s, lw=0.8, color=COLORS.get(k),
                label=LABELS.get(k, k))
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("reported σ = sqrt(trace P_pos) [cm]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    files.append(_save(fig, d / "covariance.png"))
    # dock heave
    heave = {k: e for k, e in valid.items() if e.dock_z is not None}
    if heave:
        fig, ax = plt.subplots(figsize=(8, 3.6))
        for k, e in heave.items():
            ax.plot(_rel_s(e.t_ns[e.valid], t0_ns), 100 * e.dock_z[e.valid], lw=0.9,
                    color=COLORS.get(k), label=LABELS.get(k, k))
        if truth is not None:
            ax.plot(_rel_s(truth.t_ns, t0_ns), 100 * truth.p_WD[:, 2], "k-", lw=1.2, label="truth")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("dock heave z_WD [cm]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        files.append(_save(fig, d / "heave.png"))
    # lock-in amplitudes, signed components and sign flips
    lo = res.lockin
    if lo is not None:
        n = lo.signed.shape[1]
        fig, axes = plt.subplots(n, 1, figsize=(10, 2.4 * n), sharex=True, squeeze=False)
        step = max(1, len(lo.t_s) // 4000)
        for i in range(n):
            ax = axes[i][0]
            ax.plot(lo.t_s[::step], 1e6 * lo.amplitude[::step, i], "k-", lw=1.0, label="|Z|")
            for j, c in enumerate("xyz"):
                ax.plot(lo.t_s[::step], 1e6 * lo.signed[::step, i, j], lw=0.7, label=f"signed {c}")
                for tf in lo.flips[i][j]:
                    ax.axvline(tf, color=f"C{j}", lw=0.6, ls=":")
            ax.set_yscale("symlog", linthresh=0.5)
            ax.set_ylabel(f"coil {i + 1} [µT]")
            ax.grid(True, alpha=0.3)
            ax.set_title(f"coil {i + 1}: sign flips (dotted) {lo.flip_counts()[i]}", fontsize=8)
        axes[0][0].legend(fontsize=7, ncol=4)
        axes[-1][0].set_xlabel("time [s]")
        files.append(_save(fig, d / "lockin.png"))
    return files
