"""Campaigns on a Dask LocalCluster, and batch smoothing of several dives the same way."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from emfusion.campaign import aggregate, campaign, make_specs, run_one, write_campaign
from emfusion.config import load_config

CFG = load_config()
EST = ("baseline_lagcomp", "filter")


def test_specs_seeded_and_varied():
    a = make_specs("docking", 3, seed0=5, vary=True)
    assert [s.seed for s in a] == [5, 6, 7]
    assert a == make_specs("docking", 3, seed0=5, vary=True)  # same seeds, same draws
    assert len({s.heave_scale for s in a}) == 3
    assert all(0.05 <= s.speed_m_s <= 0.15 and 0 <= s.moment_error <= 0.1 for s in a)
    assert make_specs("static", 1)[0].moment_error == 0.0  # nominal without --vary


def test_two_run_campaign(tmp_path):
    res = campaign("dynamic", 2, CFG, seed0=11, vary=True, estimators=EST, duration_s=9.0,
                   workers=2, out_dir=tmp_path, progress=False)
    assert res.failed == 0, [r["error"] for r in res.rows]
    assert [r["spec"]["seed"] for r in res.rows] == [11, 12]  # item order, not completion
    for k in EST:
        rmse = [r["results"][k]["rmse_m"]["all"] for r in res.rows]
        s = res.summary[k]
        assert s["runs"] == 2 and all(math.isfinite(x) for x in rmse)
        assert s["median_rmse_m"] == pytest.approx(sum(rmse) / 2, rel=1e-12)
        assert s["max_rmse_m"] == max(rmse)
    # a worker's result is the same as running the spec here (seeded, process-independent)
    local = run_one(make_specs("dynamic", 1, 11, True, EST, 9.0)[0], CFG)
    assert local["results"]["filter"]["rmse_m"] == res.rows[0]["results"]["filter"]["rmse_m"]
    md = (tmp_path / "campaign.md").read_text()
    assert "| filter | 2 |" in md
    assert json.loads((tmp_path / "campaign.json").read_text())["summary"].keys() == set(EST)


def test_failed_run_is_recorded(tmp_path):
    rows = [{"spec": {"seed": 1}, "error": "EstimationError: boom", "results": {}},
            {"spec": {"seed": 2}, "error": None,
             "results": {"filter": {"rmse_m": {"all": 0.02, "rise": 0.03}, "max_m": 0.1,
                                    "p95_m": 0.05, "heave_rmse_m": float("nan"),
                                    "sigma_m": 0.01}}}]
    from emfusion.campaign import CampaignResult

    res = CampaignResult("docking", rows, aggregate(rows), 1.0, 1)
    write_campaign(res, tmp_path)
    assert res.failed == 1 and res.summary["filter"]["below_5cm"] == 1.0
    assert "seed 1: EstimationError: boom" in (tmp_path / "campaign.md").read_text()


def test_smooth_several_dives(tmp_path):
    """``emfusion smooth a.mcap b.mcap -o OUT`` on a 1-worker LocalCluster: one output
    directory per dive, identical to smoothing the dive alone."""
    from emfusion.cli import main
    from emfusion.simulation.simulate import SimOptions, simulate, write_simulation

    paths = []
    for seed in (1, 2):
        dive, truth = simulate("dynamic", CFG, seed=seed,
                               options=SimOptions(camera=False, duration_s=6.0))
        write_simulation(tmp_path / f"d{seed}", dive, truth, CFG)
        paths.append(str(tmp_path / f"d{seed}" / "dive.mcap"))
    from emfusion.geometry import matrix_to_rpy, quat_to_matrix

    r0, yaw = truth.r_D[0], np.degrees(matrix_to_rpy(quat_to_matrix(truth.q_DB[0]))[2])
    init = ["--init-position", ",".join(f"{x:.4f}" for x in r0), "--init-yaw", f"{yaw:.2f}",
            "--no-camera"]
    assert main(["smooth", *paths, "-o", str(tmp_path / "out"), "--workers", "1", *init]) == 0
    rows = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [r["dive"] for r in rows] == paths
    assert main(["smooth", paths[0], "-o", str(tmp_path / "single"), *init]) == 0
    multi = (tmp_path / "out" / "d1" / "estimates.tum").read_text()
    assert multi == (tmp_path / "single" / "estimates.tum").read_text()
    assert (tmp_path / "out" / "d2" / "estimates.mcap").exists()
