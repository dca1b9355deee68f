"""rosbag2 (sqlite3) and ROS 1 bag dives, written by rosbags' writers from a simulated dive,
give the same dive and the same estimates as the MCAP they were made from."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_io import assert_dive_equal

from emfusion.cli import main
from emfusion.config import load_config
from emfusion.errors import DiveError
from emfusion.io.bags import convert_mcap
from emfusion.io.dive_mcap import iter_dive, read_dive, write_dive
from emfusion.io.records import same_record
from emfusion.simulation.simulate import SimOptions, simulate

CFG = load_config()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bags")
    dive, _ = simulate("docking", CFG, seed=2, options=SimOptions(duration_s=12.0))
    mcap = d / "dive.mcap"
    write_dive(mcap, dive, CFG.topics, mag_noise_std=2e-7)
    return {"mcap": mcap, "db3": convert_mcap(mcap, d / "dive_db3"),
            "bag": convert_mcap(mcap, d / "dive.bag", ros1=True)}


@pytest.mark.parametrize("fmt", ["db3", "bag"])
def test_bag_dive_equals_the_mcap_dive(files: dict[str, Path], fmt: str) -> None:
    ref = read_dive(files["mcap"], CFG.topics)
    path = files[fmt]
    if fmt == "db3":
        assert list(path.glob("*.db3"))
    back = read_dive(path, CFG.topics)
    assert back.skipped == []
    assert back.images and back.camera_info is not None and back.pressure is not None
    assert_dive_equal(ref, back)
    a, b = list(iter_dive(files["mcap"], CFG.topics)), list(iter_dive(path, CFG.topics))
    assert len(a) == len(b) and all(ka == kb and same_record(x, y)
                                    for (ka, x), (kb, y) in zip(a, b, strict=True))


def test_db3_file_inside_its_directory_is_read_too(files: dict[str, Path]) -> None:
    db3 = next(files["db3"].glob("*.db3"))
    assert_dive_equal(read_dive(files["db3"], CFG.topics), read_dive(db3, CFG.topics))


def test_commands_give_the_same_estimates(files: dict[str, Path], tmp_path: Path,
                                          capsys: pytest.CaptureFixture) -> None:
    outs = {}
    for fmt, path in files.items():
        out = tmp_path / fmt
        assert main(["run", str(path), "-o", str(out)]) == 0
        capsys.readouterr()
        outs[fmt] = (out / "estimates.tum").read_text()
        assert json.loads((out / "summary.json").read_text())["estimates"] > 50
    assert outs["db3"] == outs["mcap"] and outs["bag"] == outs["mcap"]
    for fmt in ("mcap", "bag"):
        assert main(["baseline", str(files[fmt]), "-o", str(tmp_path / f"b_{fmt}")]) == 0
    assert (tmp_path / "b_bag" / "baseline.tum").read_text() == \
        (tmp_path / "b_mcap" / "baseline.tum").read_text()


def test_damaged_bags_give_dive_errors(files: dict[str, Path], tmp_path: Path) -> None:
    bad = tmp_path / "bad.bag"
    bad.write_bytes(files["bag"].read_bytes()[:200])
    with pytest.raises(DiveError, match="bad.bag"):
        read_dive(bad, CFG.topics)
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    with pytest.raises(DiveError, match="metadata.yaml"):
        read_dive(empty, CFG.topics)
    cut = tmp_path / "cut.bag"
    data = files["bag"].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    try:
        dive = read_dive(cut, CFG.topics)
    except DiveError as exc:
        assert "cut.bag" in str(exc)
    else:
        assert np.all(np.diff(dive.mag.t_ns) > 0)
