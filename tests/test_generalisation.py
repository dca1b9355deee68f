"""Dives nobody tuned on: a random path (``wander``) and other hardware given as a TOML file.

The estimators were tuned on the paper's hardware (16 / 20 / 25 Hz, 200 Hz sensors) and on
the ``dynamic`` line and ``docking`` paths with seeds 0-5. Here: seeded random waypoints,
seed 21, and coils at 30 / 36 / 43 Hz with 60 % of the paper's moments, a 400 Hz
magnetometer and a 100 Hz IMU, through the user's path (TOML file, `emfusion simulate`,
`emfusion smooth`). benchmarks/generalisation.md has the full table (3 hardware files,
3 seeds, every estimator).
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from emfusion.config import DEFAULT_CONFIG, load_config
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.simulation.trajectory import WANDER_RANGE_M, WANDER_Z_M

CFG = load_config()


def test_wander_is_seeded_random_and_keeps_its_bounds():
    a, ta = simulate("wander", CFG, seed=3, options=SimOptions(duration_s=40.0, camera=False))
    b, tb = simulate("wander", CFG, seed=3, options=SimOptions(duration_s=40.0, camera=False))
    _c, tc = simulate("wander", CFG, seed=4, options=SimOptions(duration_s=40.0, camera=False))
    np.testing.assert_array_equal(ta.p_WB, tb.p_WB)
    np.testing.assert_array_equal(a.mag.field, b.mag.field)
    assert np.abs(ta.p_WB - tc.p_WB).max() > 0.1  # another seed, another path
    d = np.linalg.norm(ta.r_D, axis=1)
    # waypoints in the shell; the moves between them keep clear of the beacon
    assert d.min() >= WANDER_RANGE_M[0] - 0.05 - 1e-6 and d.max() <= WANDER_RANGE_M[1] + 1e-6
    assert WANDER_Z_M[0] - 1e-6 <= ta.p_WB[:, 2].min() and ta.p_WB[:, 2].max() <= WANDER_Z_M[1] + 1e-6
    assert np.linalg.norm(ta.v_WB, axis=1).max() <= 0.1 + 1e-9  # the paper's speed
    assert np.linalg.norm(ta.v_WB, axis=1).mean() > 0.02  # it does move


def _other_hardware(path) -> None:
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    for c, f in zip(d["beacon"]["coils"], (30.0, 36.0, 43.0), strict=True):
        c["frequency_hz"] = f
        c["current_a"] *= 0.6
    d["frontend"]["bandpass_low_hz"], d["frontend"]["bandpass_high_hz"] = 28.0, 46.0
    d["magnetometer"]["rate_hz"] = 400.0
    d["imu"]["rate_hz"] = 100.0
    from emfusion.config import config_from_dict, config_to_toml

    path.write_text(config_to_toml(config_from_dict(d, str(path))))


@pytest.mark.parametrize("command", ["smooth", "run"])
def test_other_hardware_from_a_toml_file(tmp_path, command):
    """One TOML file and two commands: the smoother's dynamic targets hold on hardware and a
    path it was not tuned on (batch <= 1 cm; online <= 1.5 cm, its figure on the tuned
    line being 0.8 cm)."""
    from emfusion.cli import main
    from emfusion.geometry import matrix_to_rpy, quat_to_matrix
    from emfusion.simulation.truth import Truth

    toml = tmp_path / "my_dock.toml"
    _other_hardware(toml)
    sim = tmp_path / "sim"
    assert main(["simulate", "wander", "--config", str(toml), "--seed", "21", "--duration", "30",
                 "--no-camera", "-o", str(sim)]) == 0
    truth = Truth.load(sim / "truth.npz")
    assert truth.meta["true_frequencies_hz"][0] == pytest.approx(30.0)
    # the user measured the start to a centimetre and a degree
    pos = ",".join(f"{x:.2f}" for x in truth.r_D[0])
    yaw = round(float(np.degrees(matrix_to_rpy(quat_to_matrix(truth.q_DB[0]))[2])))
    out = tmp_path / "out"
    assert main([command, str(sim / "dive.mcap"), "--config", str(toml), "-o", str(out),
                 "--truth", str(sim), "--init-position", pos, "--init-yaw", str(yaw)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["valid"] > 0.9 * s["estimates"]
    assert s["rmse_m"] < (0.01 if command == "smooth" else 0.015), s["rmse_m"]
