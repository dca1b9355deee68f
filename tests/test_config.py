"""Hardware configuration: the shipped paper config, round trips, and every bad-input path."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emfusion.config import (
    DEFAULT_CONFIG,
    GAUSS,
    Config,
    config_from_dict,
    config_to_toml,
    load_config,
)
from emfusion.errors import ConfigError

PAPER_TEXT = DEFAULT_CONFIG.read_text(encoding="utf-8")
PAPER_DICT = tomllib.loads(PAPER_TEXT)


@pytest.fixture(scope="module")
def paper() -> Config:
    return load_config()


# ------------------------------------------------------------------ shipped config


def test_paper_beacon_matches_table(paper):
    # Table "Transmitting beacon properties": 120 mm core, 370 turns, 1.53/1.3/1.4 A, 16/20/25 Hz
    b = paper.beacon
    assert b.model == "loop" and b.mu_r == 1.0  # (finite coils by default; the paper: dipole)
    np.testing.assert_array_equal(b.frequencies_hz, [16.0, 20.0, 25.0])
    assert [c.current_a for c in b.coils] == [1.53, 1.3, 1.4]
    assert all(c.turns == 370 for c in b.coils)
    assert all(c.core_diameter_m == 0.12 and c.radius_m == 0.06 for c in b.coils)
    np.testing.assert_array_equal([c.axis for c in b.coils], np.eye(3))
    # M_i = A N I n_i, A = pi (0.06 m)^2
    expected = np.pi * 0.06**2 * 370 * np.array([1.53, 1.3, 1.4])
    np.testing.assert_allclose(b.moments, np.diag(expected), rtol=1e-15)


def test_paper_magnetometer_matches_table(paper):
    # Table "Magnetometer properties" (VN100/VN300): 200 Hz, +-2.5 G, 1.5 mG, 140 uG/sqrt(Hz);
    # simulation: 2 mG white noise, Earth field [0.2, 0.13, 0.35] G (vertical negative, z up)
    m = paper.magnetometer
    assert m.rate_hz == 200.0
    assert math.isclose(m.range_tesla, 2.5 * GAUSS)
    assert math.isclose(m.resolution_tesla, 1.5e-3 * GAUSS)
    assert math.isclose(m.noise_density_tesla_rthz, 140e-6 * GAUSS)
    assert math.isclose(m.noise_std_tesla, 2e-3 * GAUSS)
    np.testing.assert_allclose(m.earth_field_tesla, np.array([0.2, 0.13, -0.35]) * GAUSS)
    assert paper.source == str(DEFAULT_CONFIG)


def test_paper_markers(paper):
    mk = paper.markers
    assert mk.dictionary == "DICT_4X4_50" and mk.size_m > 0
    assert sorted(x.id for x in mk.markers) == [0, 1, 2, 3]


# ------------------------------------------------------------------ round trips


def roundtrip(cfg: Config) -> Config:
    return config_from_dict(tomllib.loads(config_to_toml(cfg)), source=cfg.source)


def test_config_to_toml_round_trips(paper):
    assert roundtrip(paper) == paper


def test_round_trip_non_default_values(paper):
    d = copy.deepcopy(PAPER_DICT)
    d["beacon"]["model"] = "loop"
    d["beacon"]["mu_r"] = 1.000_01
    d["beacon"]["coils"][1]["moment_am2"] = 2.3456789012345
    d["beacon"]["coils"][2]["axis"] = [0.6, 0.0, 0.8]
    d["magnetometer"]["misalignment_rpy_deg"] = [0.1, -0.2, 1e-3]
    d["camera"]["distortion"] = [0.01, -0.002, 1e-4, 0.0]
    d["topics"]["mag"] = '/a "quoted" \\ topic'
    cfg = config_from_dict(d, source="x.toml")
    assert roundtrip(cfg) == cfg
    assert cfg.beacon.coils[1].moment == 2.3456789012345


def test_defaults_fill_omitted_sections():
    d = {"beacon": copy.deepcopy(PAPER_DICT["beacon"]), "markers": copy.deepcopy(PAPER_DICT["markers"])}
    cfg = config_from_dict(d)
    assert cfg.magnetometer.rate_hz == 200.0 and cfg.topics.mag == "/imu/mag"


# ------------------------------------------------------------------ bad configs


def write_variant(tmp_path: Path, old: str, new: str) -> Path:
    assert PAPER_TEXT.count(old) >= 1, old
    p = tmp_path / "bad.toml"
    p.write_text(PAPER_TEXT.replace(old, new, 1), encoding="utf-8")
    return p


BAD = [
    # (id, text to replace, replacement, dotted key expected in the message, message fragment)
    ("missing key", "frequency_hz = 16.0\n", "", "beacon.coils[0].frequency_hz", "missing"),
    ("wrong type", "rate_hz = 200.0\nnoise_std", 'rate_hz = "fast"\nnoise_std', "magnetometer.rate_hz",
     "expected a number"),
    ("wrong int type", "turns = 370", "turns = 370.5", "beacon.coils[0].turns", "integer"),
    ("negative rate", "[imu]                   # VN-100 class MEMS IMU\nrate_hz = 200.0",
     "[imu]\nrate_hz = -200.0", "imu.rate_hz", "> 0"),
    ("negative current", "current_a = 1.53", "current_a = -1.53", "beacon.coils[0].current_a", "> 0"),
    ("non-unit axis", "axis = [0.0, 1.0, 0.0]", "axis = [0.0, 1.0, 1.0]", "beacon.coils[1].axis",
     "unit vector"),
    ("axis length", "axis = [0.0, 1.0, 0.0]", "axis = [0.0, 1.0]", "beacon.coils[1].axis", "3 numbers"),
    ("duplicate frequencies", "frequency_hz = 20.0", "frequency_hz = 16.0", "beacon.coils",
     "distinct"),
    ("unknown key", "range_tesla = 2.5e-4", "range_tesla = 2.5e-4\nrange = 2.5", "magnetometer.range",
     "unknown key"),
    ("unknown section", "[depth]", "[dpeth]", "dpeth", "unknown section"),
    ("unknown model", 'model = "loop"', 'model = "sphere"', "beacon.model", "dipole"),
    ("above Nyquist", "frequency_hz = 25.0", "frequency_hz = 150.0", "beacon.coils[2].frequency_hz",
     "Nyquist"),
    ("band-pass above Nyquist", "rate_hz = 200.0\nnoise_std", "rate_hz = 40.0\nnoise_std",
     "frontend.bandpass_high_hz", "Nyquist"),
    ("unknown dictionary", 'dictionary = "DICT_4X4_50"', 'dictionary = "DICT_9X9_1"',
     "markers.dictionary", "ArUco"),
    ("duplicate marker id", "id = 1", "id = 0", "markers.marker", "unique"),
    ("infinite value", "gravity = 9.81", "gravity = inf", "depth.gravity", "finite"),
    ("unknown dock mount", 'mount = "hanging"', 'mount = "floating"', "dock.mount", "fixed"),
    ("zero wave period", "wave_period_s = 6.0", "wave_period_s = 0.0", "dock.wave_period_s", "> 0"),
    ("negative sections", "sections = 0", "sections = -2", "beacon.coils[0].sections", ">= 0"),
    ("fractional sections", "sections = 0", "sections = 1.5", "beacon.coils[0].sections",
     "integer"),
]


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_config_names_file_and_key(tmp_path, case):
    _, old, new, key, fragment = case
    p = write_variant(tmp_path, old, new)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg
    assert f"'{key}'" in msg
    assert fragment in msg


def test_above_nyquist_with_consistent_band(tmp_path):
    # 60 Hz sampling: Nyquist 30 Hz is above the 25 Hz band edge, but coil 3 at 35 Hz is not
    p = write_variant(tmp_path, "rate_hz = 200.0\nnoise_std", "rate_hz = 60.0\nnoise_std")
    p.write_text(p.read_text().replace("frequency_hz = 25.0", "frequency_hz = 35.0"))
    with pytest.raises(ConfigError, match=r"beacon\.coils\[2\]\.frequency_hz.*Nyquist \(30\.0 Hz\)"):
        load_config(p)


def test_invalid_toml(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[beacon\nmodel = ", encoding="utf-8")
    with pytest.raises(ConfigError, match="invalid TOML") as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="not found") as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_not_utf8(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(b"[beacon]\nmodel = \"\xe9\"\n")
    with pytest.raises(ConfigError, match="cannot read") as e:
        load_config(p)
    assert str(p) in str(e.value)


@pytest.mark.parametrize("section", ["beacon", "markers"])
def test_missing_required_section(section):
    d = copy.deepcopy(PAPER_DICT)
    del d[section]
    with pytest.raises(ConfigError, match=f"'{section}': missing section"):
        config_from_dict(d, source="s.toml")


def test_dict_only_inputs_raise_config_error():
    # values TOML cannot produce but a dict can: huge ints, non-string keys (found by fuzzing)
    d = copy.deepcopy(PAPER_DICT)
    d["beacon"]["coils"][0]["frequency_hz"] = 10**400
    with pytest.raises(ConfigError, match=r"beacon\.coils\[0\]\.frequency_hz.*out of range"):
        config_from_dict(d)
    d = copy.deepcopy(PAPER_DICT)
    d["beacon"]["coils"][0]["axis"] = [10**400, 0, 0]
    with pytest.raises(ConfigError, match="out of range"):
        config_from_dict(d)
    d = copy.deepcopy(PAPER_DICT)
    d["magnetometer"].update({1: 2, "zz": 3})
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict(d)
    with pytest.raises(ConfigError, match="top level"):
        config_from_dict([1, 2])  # type: ignore[arg-type]


# ------------------------------------------------------------------ fuzz

_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(min_value=2**1000, max_value=2**1100),
    st.floats(), st.text(max_size=6),
    st.sampled_from(["dipole", "loop", "DICT_4X4_50", "DICT_", "/imu/mag", ""]),
)
_key = st.one_of(st.text(max_size=6), st.integers(-3, 3), st.sampled_from(
    ["beacon", "markers", "coils", "marker", "magnetometer", "frequency_hz", "axis", "id", "rate_hz"]))
_value = st.recursive(
    _leaf,
    lambda ch: st.one_of(st.lists(ch, max_size=4), st.dictionaries(_key, ch, max_size=4)),
    max_leaves=8,
)


def _paths(node, prefix=()):
    """Every (container path, key) in the paper dict, to mutate realistic configs."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


_PATHS = list(_paths(PAPER_DICT))


def _check(data) -> None:
    try:
        cfg = config_from_dict(data, source="fuzz.toml")
    except ConfigError as e:
        assert str(e).startswith("fuzz.toml")
    else:
        assert isinstance(cfg, Config)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(_key, _value, max_size=4))
def test_fuzz_random_documents_only_raise_config_error(data):
    _check(data)


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(_PATHS), st.one_of(_value, st.just("__delete__"))),
                min_size=1, max_size=3))
def test_fuzz_mutated_paper_config_only_raises_config_error(mutations):
    d = copy.deepcopy(PAPER_DICT)
    for path, value in mutations:
        node = d
        try:
            for k in path[:-1]:
                node = node[k]
            if value == "__delete__":
                del node[path[-1]]
            else:
                node[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed or replaced this path
    _check(d)


def test_dock_section_sets_the_estimators_dock_model(tmp_path):
    """[dock] is the site's dock model: its values reach the smoother and the EKF unless the
    caller passes its own; mount = "fixed" holds the dock at the handshake pose."""
    from emfusion.config import Dock
    from emfusion.factors.heave import FIXED_DOCK, heave_from_config
    from emfusion.filter.ekf import FilterParams
    from emfusion.smoother.params import SmootherParams, resolve

    p = write_variant(tmp_path, "wave_period_s = 6.0", "wave_period_s = 9.5")
    cfg = load_config(p)
    assert resolve(None, cfg).heave.wave_period_s == 9.5
    assert resolve(SmootherParams(heave=FIXED_DOCK), cfg).heave is FIXED_DOCK  # caller wins
    h = heave_from_config(Dock(heave_std_m=0.02, sway_std_m=0.003, yaw_walk_deg_rt_s=0.05))
    assert (h.amplitude_m, h.xy_sigma_m) == (0.02, 0.003)
    assert h.yaw_random_walk == pytest.approx(math.radians(0.05))
    fixed = cfg.replace(dock=Dock(mount="fixed"))
    assert heave_from_config(fixed.dock) is FIXED_DOCK
    from emfusion.filter.ekf import ErrorStateEKF
    from emfusion.frontend.handshake import manual_handshake

    assert FilterParams().heave is None
    assert ErrorStateEKF(fixed, manual_handshake([1.0, 0.0, 0.0], 0)).p.heave is FIXED_DOCK


@pytest.mark.parametrize("window, slope, ok", [(0.25, "true", False), (0.1, "true", False),
                                               (0.1, "false", False), (0.25, "false", True),
                                               (0.4, "true", True)])
def test_window_that_cannot_separate_the_tones_is_refused(tmp_path, window, slope, ok):
    """0.25 s at 16/20/25 Hz with amplitude slopes inflates the tone variance ~50x (0.7 m
    errors), 0.1 s is singular: refused with the key and the shortest window that works."""
    p = write_variant(tmp_path, "window_s = 0.5", f"window_s = {window}")
    p.write_text(p.read_text().replace("ls_amplitude_slope = true", f"ls_amplitude_slope = {slope}")
                 .replace("slope_factors = true", f"slope_factors = {slope}"))  # (needs the slope)
    if ok:
        assert load_config(p).frontend.window_s == window
        return
    with pytest.raises(ConfigError, match=r"'frontend\.window_s'.*cannot separate the coil tones"
                       r" 16, 20, 25 Hz.*use window_s >= 0\.(2|35)\b") as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_relinearisation_position_threshold_is_positive_or_none():
    """SmootherParams.relinearize_position_m is > 0 or None (relinearize_threshold for all);
    the iSAM2 parameters build either way."""
    from emfusion.errors import ArgumentError
    from emfusion.factors.heave import FIXED_DOCK
    from emfusion.smoother.params import SmootherParams, isam2_params

    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(ArgumentError, match="relinearize_position_m"):
            SmootherParams(relinearize_position_m=bad)
    for value in (None, 0.005, 0.05):
        assert isam2_params(SmootherParams(heave=FIXED_DOCK, relinearize_position_m=value)).relinearizeSkip == 1


@pytest.mark.parametrize("field", ["stamp_wait_s", "near_iteration_m"])
def test_stamp_wait_and_near_iteration_range_are_not_negative(field):
    from emfusion.errors import ArgumentError
    from emfusion.smoother.params import SmootherParams

    assert getattr(SmootherParams(**{field: 0.0}), field) == 0.0  # 0: off
    for bad in (-0.01, float("nan")):
        with pytest.raises(ArgumentError, match=field):
            SmootherParams(**{field: bad})
