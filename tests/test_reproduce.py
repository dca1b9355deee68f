"""emfusion reproduce --quick: files, rows, finite numbers, and physically grounded checks.

One quick run (~25 s) shared by the tests through a module fixture. Checks derived from
theory, not from the paper's numbers:
- nominal static: the dipole model is exact (systematic 0), so the RMSE is the noise of
  one LM solution, whose std the Cramer-Rao-like bound (J^T J)^-1 with the theoretical
  lock-in noise predicts; 2 points x 600 correlated solutions (~1 s correlation time:
  ~2 x 3 x 3 = 18 looks) give the RMSE to about +-25 % (chi-square, 95 %), so [0.6, 1.6];
- impaired static: the error is the model error, which the noise-free LM solve predicts;
  the noise adds ~0.1 cm in quadrature to ~2-3 cm, so within 15 %;
- dynamic: the printed row trails the vehicle by the low-pass group delay (1.04 s) plus
  half the 50-solution window (0.125 s) at 0.1 m/s: the median error away from the sign
  flips is that lag, ~11.7 cm (+-2 cm for the speed ramps), and the lag-compensated row's
  median is far below it.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from emfusion.cli import main
from emfusion.reproduce import CASES, ROWS, lockin_sigma, noise_bounds


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--quick", "-o", str(out)]) == 0
    with (out / "reproduction.csv").open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    return out, rows


def _row(rows, case, estimator="printed"):
    return next(r for r in rows if r["case"] == case and r["estimator"] == estimator)


def test_files_exist(quick):
    out, _ = quick
    for name in ("reproduction.md", "reproduction.csv", "static.png", "dynamic.png", "range.png"):
        p = out / name
        assert p.exists() and p.stat().st_size > 500, name
    assert (out / "static.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table_has_all_rows_and_finite_numbers(quick):
    out, rows = quick
    for case in CASES:
        for est in ROWS:
            r = _row(rows, case.name, est)
            for k in ("rmse_m", "median_m", "max_m", "systematic_m", "bound_m", "reported_m"):
                assert math.isfinite(float(r[k])), (case.name, est, k)
            assert int(r["n"]) > 0
            if case.paper_rmse_m is not None:
                assert float(r["paper_rmse_m"]) == case.paper_rmse_m
    md = (out / "reproduction.md").read_text(encoding="utf-8")
    for case in CASES:
        assert case.title in md
    points = [r for r in rows if r["case"] == "range_point"]
    assert points and all(math.isfinite(float(r["rmse_m"])) for r in points)


def test_static_rmse_matches_noise_bound(quick):
    _, rows = quick
    r = _row(rows, "static")
    assert float(r["systematic_m"]) < 1e-5
    ratio = float(r["rmse_m"]) / float(r["bound_m"])
    assert 0.6 < ratio < 1.6, ratio


def test_impaired_static_is_the_model_error(quick):
    _, rows = quick
    for case in ("static_moment", "static_misalign"):
        r = _row(rows, case)
        sys_m = float(r["systematic_m"])
        assert sys_m > 10 * float(r["bound_m"])
        assert abs(float(r["rmse_m"]) / sys_m - 1.0) < 0.15, case


def test_dynamic_lag(quick):
    _, rows = quick
    lag_m = 0.1 * (1.04 + 0.125)
    p, c = _row(rows, "dynamic"), _row(rows, "dynamic", "lagcomp")
    assert abs(float(p["median_m"]) - lag_m) < 0.02
    assert float(c["median_m"]) < 0.3 * float(p["median_m"])


def test_noise_bound_scales_as_r4():
    """The bound (field ~ r^-3, gradient ~ r^-4) grows ~ r^4 along a ray; sigma > 0."""
    from emfusion.config import load_config

    cfg = load_config()
    assert 0 < lockin_sigma(cfg) < cfg.magnetometer.noise_std_tesla
    u = np.array([0.8, 0.5, -0.33])
    u /= np.linalg.norm(u)
    b = noise_bounds(cfg, np.array([0.5 * u, 1.0 * u]))
    assert 2**4 * 0.9 < b[1] / b[0] < 2**4 * 1.1
