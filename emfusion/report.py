"""Markdown / HTML report of a comparison (:class:`emfusion.compare.CompareResult`).

The tables are built once (:func:`tables`: title, header, rows of strings) and rendered as
Markdown or as a self-contained HTML page that shows the PNG plots next to it. Errors in
centimetres; CPU in process seconds; "x real time" = dive seconds / CPU seconds.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

from emfusion.simulation.truth import PHASES

# display titles of the estimators (emfusion.compare.ESTIMATORS) and the truth
TITLES = {"baseline": "baseline (as printed)", "baseline_lagcomp": "baseline (lag-compensated)",
          "baseline_tracked": "baseline LM, carrier sign tracker (lag-compensated)",
          "filter": "EKF (conventional peer)", "online": "online smoother (iSAM2)",
          "batch": "batch smoother", "truth": "truth"}
PHASE_COLUMNS = ("handshake", "descent", "approach", "rise", "transit")


def _cm(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100.0 * x:.2f}"


def _title(label: str) -> str:
    return TITLES.get(label, label)


def tables(res) -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, header, rows) of every table in the report."""
    out = []
    if res.stats:
        phases = [p for p in PHASE_COLUMNS if any(p in s for s in res.stats.values())]
        head = ["estimator", "RMSE all", *[f"RMSE {p}" for p in phases], "median", "p95", "max",
                "reported σ", "heave RMSE"]
        rows = []
        for k, s in res.stats.items():
            a = s["all"]
            rows.append([_title(k), _cm(a.rmse_m), *[_cm(s[p].rmse_m) if p in s else "-"
                                                     for p in phases],
                         _cm(a.median_m), _cm(a.p95_m), _cm(a.max_m), _cm(res.sigma_m.get(k)),
                         _cm(res.heave_rmse_m.get(k))])
        out.append(("Position error against truth [cm]", head, rows))
        head = ["estimator", "phase", "n", "RMSE", "median", "p95", "max"]
        rows = [[_title(k), p, str(st.n), _cm(st.rmse_m), _cm(st.median_m), _cm(st.p95_m),
                 _cm(st.max_m)] for k, s in res.stats.items() for p, st in s.items()]
        out.append(("Per phase [cm]", head, rows))
    if res.range_bins:
        out.append(range_table(res))
    if res.mutual:
        head = ["estimator", "n", "RMS difference", "median", "p95", "max", "reported σ"]
        rows = [[_title(k), str(st.n), _cm(st.rmse_m), _cm(st.median_m), _cm(st.p95_m),
                 _cm(st.max_m), _cm(res.sigma_m.get(k))] for k, st in res.mutual.items()]
        rows.append([_title(res.reference) + " (reference)", "-", "-", "-", "-", "-",
                     _cm(res.sigma_m.get(res.reference))])
        out.append((f"Difference to the {_title(res.reference)} [cm]", head, rows))
    head = ["stage", "CPU s", "x real time"]
    rows = [[k, f"{v:.2f}", f"{res.dive_s / v:.1f}" if v > 0 and k != "total_wall" else "-"]
            for k, v in res.timings_s.items()]
    out.append((f"Run time (dive {res.dive_s:.1f} s from the handshake)", head, rows))
    if res.lockin is not None:
        head = ["coil", "valid %", "sign flips (x, y, z)"]
        rows = [[str(i + 1), f"{100.0 * res.lockin.valid[:, i].mean():.1f}",
                 ", ".join(str(len(f)) for f in coil)] for i, coil in enumerate(res.lockin.flips)]
        out.append(("Lock-in (baseline front end)", head, rows))
    return out


def range_table(res) -> tuple[str, list[str], list[list[str]]]:
    """RMSE per range bin (|r_true|, after the handshake hold) and the bins' causal and
    smoothing Cramér-Rao bounds (:mod:`emfusion.calibration.dive_bound`): hardware known and,
    when computed, within its calibration priors."""
    bins = list(next(iter(res.range_bins.values())))
    head = ["estimator", *[f"{lo:.1f}-{hi:.1f} m" for lo, hi in bins]]
    rows = [[_title(k), *[f"{_cm(s[b].rmse_m)} ({s[b].n})" for b in bins]]
            for k, s in res.range_bins.items()]
    for j, name in enumerate(("causal bound (Kalman)", "smoothing bound (RTS)")):
        if res.range_bounds:
            rows.append([name, *[_cm(res.range_bounds[b][j]) for b in bins]])
    pri = res.range_bounds_priors
    for j, name in enumerate(("causal bound, hardware within priors",
                              "smoothing bound, hardware within priors")):
        if pri:
            rows.append([name, *[_cm(pri[b][j]) for b in bins]])
    return ("RMSE per range bin after the handshake hold [cm] (n estimates), beside the bounds",
            head, rows)


def _md_table(head, rows) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _evo_lines(res) -> list[str]:
    if res.truth is None or not res.estimates:
        return []
    k = "batch" if "batch" in res.estimates else next(iter(res.estimates))
    return [("Check with evo (translation APE, no alignment, truth interpolated at the "
            "estimate stamps, as the table):"), "",
            f"    evo_ape tum truth.tum {k}.tum --sync_method interpolation",
            (f"    evo_ape mcap estimates.mcap /emfusion/truth/pose /emfusion/{k}/pose "
            "--sync_method interpolation"), "",
            ("(the default nearest-stamp matching agrees exactly only for stamps on the truth "
            "grid).")]


def _images(res) -> list[Path]:
    return [Path(f) for f in res.files if str(f).endswith(".png")]


def write_markdown(res, path: str | Path) -> Path:
    path = Path(path)
    parts = [f"# Comparison: {res.source}", "",
             f"Handshake at {res.handshake.get('time_s', float('nan')):.2f} s "
             f"({res.handshake.get('source', '?')}); errors of r (magnetometer in the dock "
             "frame) at each estimator's valid stamps"
             + (" against the interpolated truth." if res.truth is not None else
                "; no truth: estimators against the reference and their reported σ."), ""]
    if res.input_notes:
        parts += ["## Input", "", *[f"- {n}" for n in res.input_notes], ""]
    for title, head, rows in tables(res):
        parts += [f"## {title}", "", _md_table(head, rows), ""]
    evo = _evo_lines(res)
    if evo:
        parts += ["## evo", "", *evo, ""]
    imgs = _images(res)
    if imgs:
        parts += ["## Plots", ""] + [f"![{p.stem}]({p.name})" for p in imgs] + [""]
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def write_html(res, path: str | Path) -> Path:
    path = Path(path)
    e = html.escape
    body = [f"<h1>Comparison: {e(res.source)}</h1>"]
    if res.input_notes:
        body.append("<h2>Input</h2><ul>" + "".join(f"<li>{e(n)}</li>" for n in res.input_notes) + "</ul>")
    for title, head, rows in tables(res):
        body.append(f"<h2>{e(title)}</h2><table><tr>" + "".join(f"<th>{e(h)}</th>" for h in head)
                    + "</tr>" + "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>"
                                        for r in rows) + "</table>")
    evo = _evo_lines(res)
    if evo:
        body.append("<h2>evo</h2><pre>" + e("\n".join(evo)) + "</pre>")
    for p in _images(res):
        body.append(f'<figure><img src="{e(p.name)}" alt="{e(p.stem)}"><figcaption>{e(p.stem)}'
                    "</figcaption></figure>")
    style = ("body{font-family:sans-serif;max-width:1200px;margin:auto}"
             "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:2px 8px;"
             "text-align:right}img{max-width:100%}")
    path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>emfusion compare"
                    f"</title><style>{style}</style></head><body>{''.join(body)}</body></html>\n",
                    encoding="utf-8")
    return path


def summary_dict(res) -> dict:
    """JSON-able numbers of the comparison (metres, seconds)."""
    return {
        "source": res.source, "handshake": res.handshake, "dive_s": res.dive_s,
        "reference": res.reference,
        "stats": {k: {p: st.as_dict() for p, st in s.items()} for k, s in res.stats.items()},
        "mutual": {k: st.as_dict() for k, st in res.mutual.items()},
        "reported_sigma_m": res.sigma_m, "heave_rmse_m": res.heave_rmse_m,
        "cpu_s": res.timings_s,
        "sign_flips": res.lockin.flip_counts() if res.lockin is not None else None,
        "phases": list(PHASES),
        "range_bins": {k: {f"{lo:g}-{hi:g}": st.as_dict() for (lo, hi), st in v.items()}
                       for k, v in res.range_bins.items()},
        "range_bounds_m": {f"{lo:g}-{hi:g}": {"causal": c, "smoothing": sm}
                           for (lo, hi), (c, sm) in res.range_bounds.items()},
        "range_bounds_priors_m": {f"{lo:g}-{hi:g}": {"causal": c, "smoothing": sm}
                                  for (lo, hi), (c, sm) in res.range_bounds_priors.items()},
        "input": {"notes": res.input_notes, "stamps": res.input_stamps},
    }
