"""Hardware configuration: one TOML file, loaded into frozen, validated dataclasses.

Every value is SI (tesla, metre, second, radian unless a key says ``_deg``). A missing
key, a wrong type or an out-of-range value raises :class:`ConfigError` naming the file
and the dotted key. Keys with defaults may be omitted; unknown keys are errors (they
are usually typos).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from emfusion.errors import ConfigError
from emfusion.tones import window_problem
from emfusion.types import DockMount, FieldModel

MU0 = 4e-7 * math.pi  # T m / A
GAUSS = 1e-4  # T

# The paper's hardware, shipped inside the package (works from a wheel or a zip as well).
DEFAULT_CONFIG = resources.files("emfusion").joinpath("data/paper.toml")
# Foxglove Studio layout for a dive and its estimates (``emfusion config --foxglove-layout``).
FOXGLOVE_LAYOUT = resources.files("emfusion").joinpath("data/foxglove_layout.json")


@dataclass(frozen=True)
class Coil:
    """One beacon coil. Current is the peak amplitude of I sin(w t + phi)."""

    frequency_hz: float
    axis: tuple[float, float, float]
    turns: int = 370
    current_a: float = 1.0
    core_diameter_m: float = 0.12
    # winding length along the axis [m] (model "loop": a solenoid of this length; 0 = one
    # flat loop), and the winding's sections: 0 = turns spread uniformly over length_m; n > 0
    # = n coaxial groups of turns, each at the middle of its share of length_m (docs/method.md)
    length_m: float = 0.0
    sections: int = 0
    moment_am2: float | None = None  # overrides turns * current * area when given
    moment_sigma: float = 0.1  # relative std of the moment (online calibration prior; 0 = fixed)

    @property
    def moment(self) -> float:
        """Peak dipole moment |M_i| = A N I in A m^2 (before mu_r)."""
        if self.moment_am2 is not None:
            return self.moment_am2
        return math.pi * (self.core_diameter_m / 2.0) ** 2 * self.turns * self.current_a

    @property
    def radius_m(self) -> float:
        return self.core_diameter_m / 2.0


@dataclass(frozen=True)
class Beacon:
    coils: tuple[Coil, ...]
    model: FieldModel = FieldModel.DIPOLE  # or LOOP (finite circular loop, elliptic integrals)
    mu_r: float = 1.0

    @property
    def frequencies_hz(self) -> np.ndarray:
        return np.array([c.frequency_hz for c in self.coils])

    @property
    def moments(self) -> np.ndarray:
        """(n_coils, 3) peak moment vectors M_i n_i in the dock frame, A m^2."""
        return np.array([c.moment * np.asarray(c.axis) for c in self.coils])


@dataclass(frozen=True)
class Marker:
    id: int
    position_m: tuple[float, float, float]  # marker centre in the dock frame D
    rpy_deg: tuple[float, float, float]  # R_DMk: marker frame (x right, y up, z out of face)


@dataclass(frozen=True)
class Markers:
    dictionary: str
    size_m: float
    markers: tuple[Marker, ...]


@dataclass(frozen=True)
class Magnetometer:
    rate_hz: float = 200.0
    noise_std_tesla: float = 2e-7  # white noise per axis (paper simulation: 2 mG)
    noise_density_tesla_rthz: float = 1.4e-8  # datasheet, 140 uG/sqrt(Hz)
    resolution_tesla: float = 1.5e-7
    range_tesla: float = 2.5e-4
    misalignment_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # R_BM
    # std per axis of R_BM's tangent (online calibration prior; 0 = held fixed)
    misalignment_sigma_deg: tuple[float, float, float] = (5.0, 5.0, 5.0)
    earth_field_tesla: tuple[float, float, float] = (2e-5, 1.3e-5, -3.5e-5)  # in W


@dataclass(frozen=True)
class Imu:
    rate_hz: float = 200.0
    gyro_noise_density: float = 6.1e-5  # rad/s/sqrt(Hz) (VN-100: 0.0035 deg/s/sqrt(Hz))
    accel_noise_density: float = 1.4e-3  # m/s^2/sqrt(Hz) (VN-100: 0.14 mg/sqrt(Hz))
    gyro_bias_random_walk: float = 1e-5  # rad/s^2/sqrt(Hz)
    accel_bias_random_walk: float = 1e-4  # m/s^3/sqrt(Hz)
    gyro_bias_init: float = 1e-4  # rad/s, std of the constant turn-on bias
    accel_bias_init: float = 5e-3  # m/s^2


@dataclass(frozen=True)
class Camera:
    rate_hz: float = 10.0
    width: int = 1280
    height: int = 960
    fx: float = 1000.0
    fy: float = 1000.0
    cx: float = 640.0
    cy: float = 480.0
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    use_camera_info: bool = True  # prefer the dive's CameraInfo over these intrinsics
    position_m: tuple[float, float, float] = (0.3, 0.0, 0.0)  # p_BC
    rpy_deg: tuple[float, float, float] = (-90.0, 0.0, -90.0)  # R_BC, optical z = body x
    pixel_noise: float = 2.0  # rendered image noise std, grey levels
    blur_px: float = 0.8

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Depth:
    enabled: bool = True
    rate_hz: float = 10.0
    noise_std_pa: float = 20.0  # ~2 mm of water
    water_density: float = 1025.0  # kg/m^3
    atmospheric_pressure_pa: float = 101325.0
    gravity: float = 9.81


@dataclass(frozen=True)
class Limits:
    max_speed_m_s: float = 0.15
    detection_range_m: float = 2.5
    activation_snr: float = 5.0  # lock-in amplitude over its noise std
    activation_threshold_tesla: float = 3e-6  # the paper's printed 0.03 G (--paper-threshold)


@dataclass(frozen=True)
class Topics:
    mag: str = "/imu/mag"
    imu: str = "/imu/data"
    image: str = "/camera/image_raw/compressed"
    camera_info: str = "/camera/camera_info"
    pressure: str = "/depth/pressure"


@dataclass(frozen=True)
class Frontend:
    bandpass_order: int = 2  # scipy N; a band-pass of N=2 is 4th order overall
    bandpass_low_hz: float = 15.0
    bandpass_high_hz: float = 25.0
    lowpass_order: int = 4
    lowpass_hz: float = 0.4
    phase_window: int = 200
    window_s: float = 0.5  # windowed least-squares demodulator window
    track_frequency: bool = True
    output_rate_hz: float = 20.0  # decimated lock-in output rate for consumers
    tracker_time_s: float = 30.0  # memory of the carrier phase/frequency tracker
    ls_poly_order: int = 2  # background polynomial order of the windowed LS demodulator
    ls_amplitude_slope: bool = True  # fit a linear amplitude change per tone within a window
    # refit a window whose residual flags it with a quadratic amplitude change per tone
    ls_amplitude_curvature: bool = True
    # magnetometer impulses removed before the lock-in: residual to the tone model above
    # this many robust (MAD) scales (frontend.impulses; 0: off)
    impulse_k: float = 10.0
    # inside the saturation radius: an M axis keeping this fraction of a window's samples
    # unclipped is fitted on them (its own covariance), below it the axis is lost (at
    # 0.10 m every axis clips 50-80 % of its samples; 0.5 lost them all there: bench seeds
    # 1 / 2 online inside 0.3 m 28 / 164 mm -> 8 / 3 mm)
    min_axis_fill: float = 0.1
    # a coil's window below the sign logic's SNR 3 still feeds the smoothers and the EKF
    # from this debiased amplitude SNR (|a| / sigma) up, if the coil was strong within
    # fusion_hold_s (the carrier phase that signs it is fresh)
    fusion_min_snr: float = 1.0
    fusion_hold_s: float = 2.0
    # window-slope factors (emfusion.factors.field_slope): the fitted amplitude slope ties
    # the window's end keyframe to its start, so the online smoother's newest keyframe gets
    # a field constraint when the window completes (needs ls_amplitude_slope; the batch
    # smoother only with SmootherParams.batch_slope_factors)
    slope_factors: bool = True


@dataclass(frozen=True)
class Dock:
    """How the dock moves (the site and sea state): the estimators' dock model.

    ``mount`` (:class:`~emfusion.types.DockMount`): "hanging" (on a wire from a surface
    platform: heave as a damped oscillator at the wave period with this stationary std,
    horizontal sway as a Gauss-Markov process, slow yaw) or "fixed" (rigidly mounted, e.g.
    a tank: the dock does not move)."""

    mount: DockMount = DockMount.HANGING
    wave_period_s: float = 6.0
    heave_std_m: float = 0.05  # stationary std of the heave about its mean
    heave_damping: float = 0.15  # damping ratio of the heave oscillator
    sway_std_m: float = 0.01  # stationary std of the horizontal position
    sway_time_s: float = 30.0  # correlation time of the horizontal position
    yaw_walk_deg_rt_s: float = 0.1  # yaw random walk, deg/sqrt(s)
    # heave as a sum of oscillators: one period each (overrides wave_period_s); stds and
    # dampings per period or one value for all ([] = heave_std_m / sqrt(K), heave_damping)
    wave_periods_s: tuple[float, ...] = ()
    heave_stds_m: tuple[float, ...] = ()
    heave_dampings: tuple[float, ...] = ()
    fit_sea: bool = True  # batch smoothing: fit the heave oscillators to a first pass


@dataclass(frozen=True)
class Config:
    beacon: Beacon
    markers: Markers
    magnetometer: Magnetometer = field(default_factory=Magnetometer)
    imu: Imu = field(default_factory=Imu)
    camera: Camera = field(default_factory=Camera)
    depth: Depth = field(default_factory=Depth)
    limits: Limits = field(default_factory=Limits)
    topics: Topics = field(default_factory=Topics)
    frontend: Frontend = field(default_factory=Frontend)
    dock: Dock = field(default_factory=Dock)
    source: str = "<defaults>"

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------- loading

_POSITIVE = {
    "frequency_hz", "turns", "current_a", "core_diameter_m", "moment_am2", "mu_r", "size_m",
    "rate_hz", "resolution_tesla", "range_tesla", "width", "height", "fx", "fy",
    "water_density", "gravity", "max_speed_m_s", "detection_range_m", "lowpass_hz",
    "bandpass_low_hz", "bandpass_high_hz", "bandpass_order", "lowpass_order", "phase_window",
    "window_s", "activation_threshold_tesla", "output_rate_hz", "tracker_time_s",
    "wave_period_s", "heave_std_m", "heave_damping", "sway_std_m", "sway_time_s", "yaw_walk_deg_rt_s",
}
_NON_NEGATIVE = {
    "noise_std_tesla", "noise_density_tesla_rthz", "gyro_noise_density", "accel_noise_density",
    "gyro_bias_random_walk", "accel_bias_random_walk", "gyro_bias_init", "accel_bias_init",
    "noise_std_pa", "atmospheric_pressure_pa", "pixel_noise", "blur_px", "activation_snr",
    "cx", "cy", "id", "ls_poly_order", "moment_sigma", "fusion_min_snr", "fusion_hold_s",
    "impulse_k", "length_m", "sections",
}


def _err(src: str, key: str, msg: str) -> ConfigError:
    return ConfigError(f"{src}: key '{key}': {msg}")


_ENUMS = {"FieldModel": FieldModel, "DockMount": DockMount}  # annotation -> enum


def _coerce(src: str, key: str, value: Any, ftype: Any) -> Any:
    """Check and convert one TOML value to the dataclass field's annotated type."""
    t = str(ftype)
    optional = "None" in t
    if value is None and optional:
        return None
    if t.startswith("bool"):
        if not isinstance(value, bool):
            raise _err(src, key, f"expected true/false, got {value!r}")
        return value
    if t.startswith("int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise _err(src, key, f"expected an integer, got {value!r}")
        return value
    if t.startswith("float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _err(src, key, f"expected a number, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # an int beyond float range (possible from a dict, not TOML)
            raise _err(src, key, "number out of range") from None
        if not math.isfinite(v):
            raise _err(src, key, f"must be finite, got {value!r}")
        return v
    if t.startswith("str"):
        if not isinstance(value, str):
            raise _err(src, key, f"expected a string, got {value!r}")
        return value
    if t in _ENUMS:  # a fixed choice: the TOML string, parsed to its enum
        choices = _ENUMS[t]
        if not isinstance(value, str) or value not in {c.value for c in choices}:
            raise _err(src, key, f"must be {' or '.join(repr(str(c)) for c in choices)}, got {value!r}")
        return choices(value)
    if t.startswith("tuple[float"):
        if not isinstance(value, list) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
        ):
            raise _err(src, key, f"expected a list of numbers, got {value!r}")
        try:
            vals = tuple(float(x) for x in value)
        except OverflowError:
            raise _err(src, key, "number out of range") from None
        if not all(math.isfinite(x) for x in vals):
            raise _err(src, key, "values must be finite")
        if "..." not in t and len(vals) != t.count("float"):
            raise _err(src, key, f"expected {t.count('float')} numbers, got {len(vals)}")
        return vals
    raise _err(src, key, f"unsupported field type {t}")  # pragma: no cover


def _build(cls: type, table: Any, src: str, prefix: str) -> Any:
    if not isinstance(table, dict):
        raise _err(src, prefix, f"expected a table, got {type(table).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(table) - set(fields)
    if unknown:
        raise _err(src, f"{prefix}.{min(unknown, key=str)}", f"unknown key (valid: {', '.join(fields)})")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}"
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise _err(src, key, "missing")
            continue
        v = _coerce(src, key, table[name], f.type)
        if v is not None and not isinstance(v, (bool, str, tuple)):
            if name in _POSITIVE and v <= 0:
                raise _err(src, key, f"must be > 0, got {v}")
            if name in _NON_NEGATIVE and v < 0:
                raise _err(src, key, f"must be >= 0, got {v}")
        kwargs[name] = v
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> Config:
    """Build a validated :class:`Config` from a parsed TOML document."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a TOML table at top level")
    known = {f.name for f in dataclasses.fields(Config)} - {"source"}
    unknown = set(data) - known
    if unknown:
        raise _err(source, min(unknown, key=str), f"unknown section (valid: {', '.join(sorted(known))})")
    for required in ("beacon", "markers"):
        if required not in data:
            raise _err(source, required, "missing section")

    b = data["beacon"]
    if not isinstance(b, dict):
        raise _err(source, "beacon", "expected a table")
    coils_raw = b.get("coils")
    if not isinstance(coils_raw, list) or not coils_raw:
        raise _err(source, "beacon.coils", "missing or empty (need [[beacon.coils]] entries)")
    coils = tuple(_build(Coil, c, source, f"beacon.coils[{k}]") for k, c in enumerate(coils_raw))
    for k, c in enumerate(coils):
        n = np.linalg.norm(c.axis)
        if abs(n - 1.0) > 1e-6:
            raise _err(source, f"beacon.coils[{k}].axis", f"must be a unit vector, norm {n:.6f}")
    freqs = [c.frequency_hz for c in coils]
    if len(set(freqs)) != len(freqs):
        raise _err(source, "beacon.coils", f"coil frequencies must be distinct, got {freqs}")
    rest = {k: v for k, v in b.items() if k != "coils"}
    extra = set(rest) - {"model", "mu_r"}
    if extra:
        raise _err(source, f"beacon.{min(extra, key=str)}", "unknown key (valid: coils, model, mu_r)")
    model = _coerce(source, "beacon.model", rest.get("model", "dipole"), "FieldModel")
    mu_r = _coerce(source, "beacon.mu_r", rest.get("mu_r", 1.0), "float")
    if mu_r <= 0:
        raise _err(source, "beacon.mu_r", f"must be > 0, got {mu_r}")
    beacon = Beacon(coils=coils, model=model, mu_r=mu_r)

    m = data["markers"]
    if not isinstance(m, dict):
        raise _err(source, "markers", "expected a table")
    marker_list = m.get("marker", [])
    if not isinstance(marker_list, list):
        raise _err(source, "markers.marker", "expected [[markers.marker]] entries")
    markers_t = tuple(_build(Marker, x, source, f"markers.marker[{k}]") for k, x in enumerate(marker_list))
    ids = [x.id for x in markers_t]
    if len(set(ids)) != len(ids):
        raise _err(source, "markers.marker", f"marker ids must be unique, got {ids}")
    mrest = {k: v for k, v in m.items() if k != "marker"}
    extra = set(mrest) - {"dictionary", "size_m"}
    if extra:
        raise _err(source, f"markers.{min(extra, key=str)}", "unknown key (valid: dictionary, size_m, marker)")
    for key in ("dictionary", "size_m"):
        if key not in mrest:
            raise _err(source, f"markers.{key}", "missing")
    dictionary = _coerce(source, "markers.dictionary", mrest["dictionary"], "str")
    import cv2  # local: keeps `emfusion --help` fast

    if not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        raise _err(source, "markers.dictionary", f"unknown ArUco dictionary {dictionary!r}")
    size = _coerce(source, "markers.size_m", mrest["size_m"], "float")
    if size <= 0:
        raise _err(source, "markers.size_m", f"must be > 0, got {size}")
    markers = Markers(dictionary=dictionary, size_m=size, markers=markers_t)

    sections = {}
    for name, cls in (("magnetometer", Magnetometer), ("imu", Imu), ("camera", Camera),
                      ("depth", Depth), ("limits", Limits), ("topics", Topics),
                      ("frontend", Frontend), ("dock", Dock)):
        if name in data:
            sections[name] = _build(cls, data[name], source, name)
    cfg = Config(beacon=beacon, markers=markers, source=source, **sections)
    _check_sea(cfg.dock, source)
    if min(cfg.magnetometer.misalignment_sigma_deg) < 0:
        raise _err(source, "magnetometer.misalignment_sigma_deg", "values must be >= 0")
    fe = cfg.frontend
    if fe.slope_factors and not fe.ls_amplitude_slope:
        raise _err(source, "frontend.slope_factors", "needs frontend.ls_amplitude_slope = true")
    if not 0.0 < fe.min_axis_fill <= 1.0:
        raise _err(source, "frontend.min_axis_fill", f"must be in (0, 1], got {fe.min_axis_fill}")
    if fe.bandpass_low_hz >= fe.bandpass_high_hz:
        raise _err(source, "frontend.bandpass_low_hz", "must be below frontend.bandpass_high_hz")
    nyq = cfg.magnetometer.rate_hz / 2.0
    if fe.bandpass_high_hz >= nyq:
        raise _err(source, "frontend.bandpass_high_hz", f"must be below Nyquist ({nyq} Hz)")
    for k, c in enumerate(coils):
        if c.frequency_hz >= nyq:
            raise _err(source, f"beacon.coils[{k}].frequency_hz",
                       f"{c.frequency_hz} Hz is above the magnetometer's Nyquist ({nyq} Hz)")
    _check_window(cfg, source)
    return cfg


def _check_window(cfg: Config, source: str) -> None:
    """[frontend] window_s must let the windowed demodulator separate the coils' tones
    (:func:`emfusion.tones.window_problem`)."""
    fe = cfg.frontend
    msg = window_problem([c.frequency_hz for c in cfg.beacon.coils], cfg.magnetometer.rate_hz,
                         fe.window_s, fe.ls_poly_order, fe.ls_amplitude_slope)
    if msg:
        raise _err(source, "frontend.window_s", msg)


def _check_sea(dock: Dock, source: str) -> None:
    """[dock] oscillator lists: positive values; stds and dampings one per period or one."""
    n = len(dock.wave_periods_s)
    for key in ("wave_periods_s", "heave_stds_m", "heave_dampings"):
        vals = getattr(dock, key)
        if any(v <= 0 for v in vals):
            raise _err(source, f"dock.{key}", f"values must be > 0, got {list(vals)}")
        if key != "wave_periods_s" and vals and (n == 0 or len(vals) not in (1, n)):
            raise _err(source, f"dock.{key}", f"needs one value per entry of dock.wave_periods_s "
                       f"({n}) or a single value, got {len(vals)}")


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a hardware TOML file (default: the packaged ``DEFAULT_CONFIG``)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: cannot read config file: {e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {e}") from None
    return config_from_dict(data, source=str(p))


def config_to_toml(cfg: Config) -> str:
    """Serialise a Config back to TOML text (round-trips through :func:`config_from_dict`)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(v)  # pragma: no cover

    def table(obj: Any) -> list[str]:
        return [f"{f.name} = {val(getattr(obj, f.name))}" for f in dataclasses.fields(obj)
                if getattr(obj, f.name) is not None]

    out = ["[beacon]", f"model = {val(cfg.beacon.model)}", f"mu_r = {val(cfg.beacon.mu_r)}", ""]
    for c in cfg.beacon.coils:
        out += ["[[beacon.coils]]", *table(c), ""]
    out += ["[markers]", f"dictionary = {val(cfg.markers.dictionary)}",
            f"size_m = {val(cfg.markers.size_m)}", ""]
    for mk in cfg.markers.markers:
        out += ["[[markers.marker]]", *table(mk), ""]
    for name in ("magnetometer", "imu", "camera", "depth", "limits", "topics", "frontend", "dock"):
        out += [f"[{name}]", *table(getattr(cfg, name)), ""]
    return "\n".join(out)
