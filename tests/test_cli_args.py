"""CLI habits: negative option values in the space form, version, output-path misuse.

argparse alone refuses ``--init-position -0.15,-0.15,-0.45`` ("expected one argument");
every command with coordinate or angle options must take it as ``--opt=VALUE`` does.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emfusion.cli import main, parse_args

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample_dive"
POS = "-0.15,-0.15,-0.45"

# command -> its arguments before the handshake options
HANDSHAKE_COMMANDS = {
    "handshake": ["d.mcap"],
    "lockin": ["d.mcap", "-o", "o.mcap"],
    "baseline": ["d.mcap", "-o", "o"],
    "run": ["d.mcap", "-o", "o"],
    "smooth": ["d.mcap", "-o", "o"],
    "filter": ["d.mcap", "-o", "o"],
    "calibrate": ["d.mcap", "-o", "o.toml"],
    "compare": ["d.mcap", "-o", "o"],
}


@pytest.mark.parametrize("command", sorted(HANDSHAKE_COMMANDS))
@pytest.mark.parametrize("form", ["space", "equals"])
def test_negative_handshake_values(command, form):
    pairs = [("--init-position", POS), ("--init-yaw", "-30"), ("--init-time", "-1.5e-1")]
    opts = [f"{k}={v}" for k, v in pairs] if form == "equals" else [t for p in pairs for t in p]
    _, args = parse_args([command, *HANDSHAKE_COMMANDS[command], *opts])
    assert args.init_position == (-0.15, -0.15, -0.45)
    assert args.init_yaw == -30.0
    assert args.init_time == -0.15


@pytest.mark.parametrize("form", ["space", "equals"])
def test_negative_simulate_values(form):
    pairs = [("--moment-error", "-0.1,0.05,-0.02"), ("--misalignment-deg", "-5"),
             ("--frequency-error", "-.006"), ("--azimuth-deg", "-30")]
    opts = [f"{k}={v}" for k, v in pairs] if form == "equals" else [t for p in pairs for t in p]
    _, args = parse_args(["simulate", "docking", "-o", "o", *opts])
    assert args.moment_error == (-0.1, 0.05, -0.02)
    assert args.misalignment_deg == -5.0
    assert args.frequency_error == -0.006
    assert args.azimuth_deg == -30.0


def test_negative_value_abbreviated_option_and_flags_untouched():
    _, args = parse_args(["run", "d.mcap", "-o", "o", "--init-pos", POS, "--no-camera"])
    assert args.init_position == (-0.15, -0.15, -0.45) and args.no_camera
    # A non-numeric token after an option is still an option (argparse's own error).
    with pytest.raises(SystemExit):
        parse_args(["run", "d.mcap", "-o", "o", "--init-position", "-x"])


def test_simulate_end_to_end_with_negative_values(tmp_path):
    out = tmp_path / "dive"
    assert main(["simulate", "dynamic", "-o", str(out), "--duration", "2", "--seed", "3",
                 "--moment-error", "-0.1,0.05,-0.02", "--misalignment-deg", "-5"]) == 0
    opts = json.loads((out / "meta.json").read_text())["cli_options"]
    assert opts["moment_error"] == [-0.1, 0.05, -0.02] and opts["misalignment_deg"] == -5.0


def test_handshake_end_to_end_with_negative_values(tmp_path):
    out = tmp_path / "hs.json"
    assert main(["handshake", str(SAMPLE / "dive.mcap"), "--init-position", POS,
                 "--init-yaw", "-30", "-o", str(out)]) == 0
    hs = json.loads(out.read_text())
    assert hs["source"] == "manual"
    assert hs["position_m"] == pytest.approx([-0.15, -0.15, -0.45])
    assert hs["body_yaw_in_dock_deg"] == pytest.approx(-30.0)


def test_version(capsys):
    from emfusion._version import __version__

    with pytest.raises(SystemExit) as ex:
        main(["--version"])
    assert ex.value.code == 0
    assert capsys.readouterr().out.strip() == f"emfusion {__version__}"


def test_config_command_writes_the_packaged_files(tmp_path):
    from emfusion.config import DEFAULT_CONFIG, load_config

    out = tmp_path / "sub" / "mine.toml"
    assert main(["config", "-o", str(out)]) == 0
    assert out.read_text() == DEFAULT_CONFIG.read_text()
    assert load_config(out).beacon == load_config().beacon
    lay = tmp_path / "layout.json"
    assert main(["config", "--foxglove-layout", "-o", str(lay)]) == 0
    assert "configById" in json.loads(lay.read_text())


# command -> arguments with {dir} / {file} where an output directory / file goes
OUTPUT_CASES = {
    "simulate": (["simulate", "static", "-o", "{dir}"], "dir"),
    "run": (["run", "{dive}", "-o", "{dir}"], "dir"),
    "smooth": (["smooth", "{dive}", "-o", "{dir}"], "dir"),
    "compare": (["compare", "{dive}", "-o", "{dir}"], "dir"),
    "baseline": (["baseline", "{dive}", "-o", "{dir}"], "dir"),
    "filter": (["filter", "{dive}", "-o", "{dir}"], "dir"),
    "reproduce": (["reproduce", "-o", "{dir}"], "dir"),
    "campaign": (["campaign", "static", "-o", "{dir}"], "dir"),
    "lockin": (["lockin", "{dive}", "-o", "{file}"], "file"),
    "calibrate": (["calibrate", "{dive}", "-o", "{file}"], "file"),
    "handshake": (["handshake", "{dive}", "-o", "{file}"], "file"),
    "crlb": (["crlb", "--plot", "{file}"], "file"),
    "bench": (["bench", "-o", "{file}"], "file"),
    "config": (["config", "-o", "{file}"], "file"),
}


@pytest.mark.parametrize("command", sorted(OUTPUT_CASES))
def test_output_path_misuse_is_one_line(command, tmp_path, capsys):
    template, kind = OUTPUT_CASES[command]
    a_file = tmp_path / "existing.txt"
    a_file.write_text("x")
    # A directory output given an existing file, or a file output given a directory; and
    # either below an existing file.
    misuse = [str(a_file) if kind == "dir" else str(tmp_path), str(a_file / "below")]
    for bad in misuse:
        argv = [t.format(dir=bad, file=bad, dive=SAMPLE / "dive.mcap") for t in template]
        assert main(argv) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"emfusion {command}: error: ")
        assert bad in err[0] and "Traceback" not in err[0]
    assert a_file.read_text() == "x"


def test_calibrated_config_path_checked(tmp_path, capsys):
    argv = ["run", str(SAMPLE / "dive.mcap"), "-o", str(tmp_path / "o"), "--calibrate",
            "--calibrated-config", str(tmp_path)]
    assert main(argv) == 1
    assert "--calibrated-config" in capsys.readouterr().err


@pytest.mark.parametrize("command, flags, want", [
    ("smooth", [], True), ("smooth", ["--no-calibrate"], False), ("smooth", ["--calibrate"], True),
    ("run", [], True), ("run", ["--no-calibrate"], False), ("compare", [], True)])
def test_calibration_defaults(command, flags, want):
    """The smoothers calibrate moments and misalignment by default wherever the config has
    priors (the paper's: 10 % moments, 5 deg misalignment); --no-calibrate turns it off."""
    import dataclasses

    from emfusion.cli.run import params_from_args
    from emfusion.config import load_config
    from emfusion.smoother.params import resolve

    cfg = load_config()
    _, args = parse_args([command, "d.mcap", "-o", "o", *flags])
    assert resolve(params_from_args(args), cfg).calibrate is want
    if not flags:  # nothing to calibrate: a config without priors
        coils = tuple(dataclasses.replace(c, moment_sigma=0.0) for c in cfg.beacon.coils)
        bare = cfg.replace(beacon=dataclasses.replace(cfg.beacon, coils=coils),
                           magnetometer=dataclasses.replace(cfg.magnetometer,
                                                            misalignment_sigma_deg=(0.0, 0.0, 0.0)))
        assert resolve(params_from_args(args), bare).calibrate is False
