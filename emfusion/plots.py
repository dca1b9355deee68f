"""Plots of estimates against ground truth (matplotlib, Agg backend, PNG files).

Reusable axes helpers: :func:`top_view` (trajectory or points in the dock frame's x-y
plane), :func:`error_vs_time`, :func:`error_vs_range`. Figure builders for the
reproduction (:mod:`emfusion.reproduce`): :func:`static_figure`, :func:`dynamic_figure`,
:func:`range_figure`. Positions in metres (dock frame D), errors in centimetres on the axes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = {"printed": "tab:red", "lagcomp": "tab:blue", "truth": "black"}
LABELS = {"printed": "baseline (as printed)", "lagcomp": "baseline (lag-compensated)"}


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
