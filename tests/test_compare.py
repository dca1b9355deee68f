"""emfusion compare on a short simulated dive: files, table numbers, evo agreement."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from emfusion.campaign import truth_handshake
from emfusion.compare import ESTIMATORS, compare_dive, mutual_stats, write_outputs
from emfusion.config import load_config
from emfusion.evaluation import error_stats, phase_stats, position_errors, range_bin_stats
from emfusion.io.estimates import list_estimate_topics, read_estimates
from emfusion.io.tum import read_tum
from emfusion.simulation.simulate import SimOptions, simulate

CFG = load_config()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    dive, truth = simulate("dynamic", CFG, seed=3, options=SimOptions(camera=False, duration_s=12.0))
    hs = truth_handshake(truth, seed=3)
    res = compare_dive(dive, CFG, hs, truth)
    out = tmp_path_factory.mktemp("cmp")
    write_outputs(res, out, dive.t0_ns)
    return dive, truth, res, out


def test_files_exist(run):
    _, _, res, out = run
    assert set(res.estimates) == set(ESTIMATORS)
    for name in ("report.md", "report.html", "summary.json", "estimates.mcap", "truth.tum",
                 "trajectories.png", "errors.png", "covariance.png", "heave.png", "lockin.png"):
        assert (out / name).stat().st_size > 0, name
    for k in ESTIMATORS:
        assert (out / f"{k}.tum").stat().st_size > 0
    topics = list_estimate_topics(out / "estimates.mcap")
    assert topics == sorted(f"/emfusion/{k}/pose" for k in (*ESTIMATORS, "truth"))


def test_table_equals_evaluation(run):
    """Numbers in summary.json and report.md are emfusion.evaluation's, on the files."""
    _, truth, res, out = run
    summary = json.loads((out / "summary.json").read_text())
    md = (out / "report.md").read_text()
    for k in ESTIMATORS:
        est = read_estimates(out / "estimates.mcap", f"/emfusion/{k}/pose")  # valid ones only
        ref = error_stats(position_errors(est, truth))
        got = summary["stats"][k]["all"]
        assert got["n"] == ref.n
        assert got["rmse_m"] == pytest.approx(ref.rmse_m, rel=1e-12)
        assert got["p95_m"] == pytest.approx(ref.p95_m, rel=1e-12)
        assert f"{100 * ref.rmse_m:.2f}" in md
        ph = phase_stats(res.estimates[k], truth)
        # the phases partition the estimates: counts add up, pooled MSE is the total's
        parts = [s for p, s in ph.items() if p != "all"]
        assert sum(s.n for s in parts) == ph["all"].n
        mse = sum(s.n * s.rmse_m**2 for s in parts) / ph["all"].n
        assert np.sqrt(mse) == pytest.approx(ph["all"].rmse_m, rel=1e-9)


def test_range_bins_beside_their_bounds(run):
    """report.md / summary.json carry RMSE per range bin (evaluation.range_bin_stats) and each
    bin's causal and smoothing bounds (smoothing <= causal: the RTS covariance never exceeds
    the filter's)."""
    _, truth, res, out = run
    summary = json.loads((out / "summary.json").read_text())
    md = (out / "report.md").read_text()
    assert "RMSE per range bin" in md and "causal bound (Kalman)" in md
    for k in ESTIMATORS:
        ref = range_bin_stats(res.estimates[k], truth, exclude_phases=("handshake",))
        for (lo, hi), st in ref.items():
            got = summary["range_bins"][k][f"{lo:g}-{hi:g}"]
            assert got["n"] == st.n
            if st.n:
                assert got["rmse_m"] == pytest.approx(st.rmse_m, rel=1e-12)
    filled = [b for b, st in range_bin_stats(res.estimates["batch"], truth).items() if st.n]
    assert filled
    for lo, hi in filled:
        b = summary["range_bounds_m"][f"{lo:g}-{hi:g}"]
        assert 0 < b["smoothing"] <= b["causal"] * (1 + 1e-9)
        # the default config has calibration priors: that bound too, never below the known one
        p = summary["range_bounds_priors_m"][f"{lo:g}-{hi:g}"]
        assert p["causal"] >= b["causal"] * (1 - 1e-12)
        assert p["smoothing"] >= b["smoothing"] * (1 - 1e-12)
    assert "causal bound, hardware within priors" in md


def _evo_rmse(*cmd: str) -> float:
    p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=60,
                       env={"MPLBACKEND": "Agg", **dict(__import__("os").environ)})
    assert p.returncode == 0, p.stderr[-2000:]
    m = re.search(r"rmse\s+([0-9.eE+-]+)", p.stdout)
    assert m, p.stdout
    return float(m.group(1))


@pytest.mark.skipif(shutil.which("evo_ape") is None, reason="evo (test extra) not installed")
def test_evo_agrees(run):
    """evo's translation APE (no alignment) on our TUM and MCAP files = our RMSE.

    The truth here is on the magnetometer stamps, so every estimate stamp is on the truth
    grid and evo's default nearest-stamp association is exact; evo prints 6 decimals."""
    _, truth, res, out = run
    for k in ("batch", "baseline"):
        ours = res.stats[k]["all"].rmse_m
        assert _evo_rmse("evo_ape", "tum", str(out / "truth.tum"), str(out / f"{k}.tum")) \
            == pytest.approx(ours, abs=6e-7)
    t, _, _ = read_tum(out / "batch.tum")
    assert np.all(np.isin(t, truth.t_ns))
    ours = res.stats["filter"]["all"].rmse_m
    assert _evo_rmse("evo_ape", "mcap", str(out / "estimates.mcap"), "/emfusion/truth/pose",
                     "/emfusion/filter/pose", "--sync_method", "interpolation") \
        == pytest.approx(ours, abs=6e-7)


def test_without_truth(run, tmp_path):
    dive, truth, _, _ = run
    hs = truth_handshake(truth, seed=3)
    res = compare_dive(dive, CFG, hs, None, estimators=("filter", "online"))
    assert res.stats == {} and res.reference == "online" and set(res.mutual) == {"filter"}
    ref = mutual_stats(res.estimates, "online")["filter"]
    assert res.mutual["filter"].rmse_m == ref.rmse_m and np.isfinite(ref.rmse_m)
    write_outputs(res, tmp_path, dive.t0_ns, plots=False)
    md = (tmp_path / "report.md").read_text()
    assert "Difference to the online smoother" in md and f"{100 * ref.rmse_m:.2f}" in md
    assert not (tmp_path / "truth.tum").exists()


def test_report_says_what_the_reader_found(run, tmp_path):
    """Stamp anomalies and skipped messages reach report.md / report.html / summary.json."""
    from emfusion.io.stamps import check_stamps
    from emfusion.simulation import faults as F

    dive, truth, _res, _ = run
    d, _ = F.clock_jump(dive, truth, 6.0, 0.5)
    d.stamps = {"mag": check_stamps(d.mag.t_ns, CFG.topics.mag)}
    d.skipped = ["topic /imu/mag, stamp 1 ns: NaN field"]
    res = compare_dive(d, CFG, truth_handshake(truth, seed=3), truth, estimators=("filter",))
    write_outputs(res, tmp_path, d.t0_ns)
    md = (tmp_path / "report.md").read_text()
    assert "## Input" in md and "gap(s) in the stamps" in md and "1 message(s) skipped" in md
    assert "gap(s) in the stamps" in (tmp_path / "report.html").read_text()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["input"]["stamps"]["mag"]["gaps"] == 1
    assert abs(s["input"]["stamps"]["mag"]["longest_gap_s"] - 0.505) < 0.006
