"""Fault injection: take a simulated (Dive, Truth), return a faulted copy of the Dive and a
:class:`Fault` describing what was done (for test corpora and benchmarks).

Times ``t0_s`` are dive-relative seconds (from the first magnetometer stamp), durations in
seconds; the input dive is never modified (faulted arrays are copies). Signal faults act on
the magnetometer samples in M (tesla); stamp faults on the int64 ns stamps of one stream.

Beacon-signal faults (``leave_range``, ``coil_failure``) need the beacon's part of the
field: :func:`beacon_component` recomputes it from the truth (true coil phases,
frequencies, moment scales, misalignment and field model in ``truth.meta``) exactly as the
simulator did, without noise, Earth field, quantisation or clipping. Leaving the detection
range is modelled by attenuating that component by (r / r_far)^3 (a dipole's fall-off) while
the vehicle's truth stays where it was: the estimator sees what it would see at r_far, and
the truth still scores it. (No simulator scenario drives the vehicle out and back; this
keeps every other stream and the noise identical to the unfaulted dive.)

File faults: :func:`truncate_file` and :func:`corrupt_file` damage an MCAP file on disk.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from emfusion.config import Config, load_config
from emfusion.dive import Dive, ImuSamples, MagSamples
from emfusion.errors import ConfigError
from emfusion.physics.beacon import coil_fields
from emfusion.physics.magnetometer import excitation, ideal_field_body


@dataclass(frozen=True)
class Fault:
    """What was injected: name, one-line description, stream and the interval [ns] it spans."""

    name: str
    description: str
    stream: str = "mag"  # "mag" | "imu" | "camera" | "camera_info" | "file"
    t_start_ns: int | None = None
    t_end_ns: int | None = None

    @property
    def duration_s(self) -> float:
        if self.t_start_ns is None or self.t_end_ns is None:
            return 0.0
        return (self.t_end_ns - self.t_start_ns) * 1e-9


# ---------------------------------------------------------------------------- helpers

def _copy(dive: Dive, note: str) -> Dive:
    """Shallow copy of the dive with copied magnetometer and IMU arrays."""
    d = copy.copy(dive)
    d.mag = MagSamples(dive.mag.t_ns.copy(), dive.mag.field.copy())
    imu = dive.imu
    d.imu = ImuSamples(imu.t_ns.copy(), imu.gyro.copy(), imu.accel.copy(),
                       None if imu.orientation is None else imu.orientation.copy())
    d.images = list(dive.images)
    d.skipped = list(dive.skipped)
    d.source = f"{dive.source}+{note}"
    return d


def _window(t_ns: np.ndarray, t0_ns: int, t0_s: float, dur_s: float) -> tuple[np.ndarray, int, int]:
    if not dur_s > 0:
        raise ConfigError(f"fault duration must be > 0 s, got {dur_s}")
    a = int(t0_ns) + round(t0_s * 1e9)
    b = a + round(dur_s * 1e9)
    return (t_ns >= a) & (t_ns < b), a, b


def _stream(dive: Dive, stream: str) -> tuple[np.ndarray, list[np.ndarray]]:
    if stream == "mag":
        return dive.mag.t_ns, [dive.mag.field]
    if stream == "imu":
        return dive.imu.t_ns, [dive.imu.gyro, dive.imu.accel]
    raise ConfigError(f"fault stream must be 'mag' or 'imu', got {stream!r}")


def _set_stream(dive: Dive, stream: str, t: np.ndarray, arrays: list[np.ndarray]) -> None:
    if stream == "mag":
        dive.mag = MagSamples(t, arrays[0])
    else:
        orient = dive.imu.orientation
        dive.imu = ImuSamples(t, arrays[0], arrays[1], orient if orient is None or len(orient) == len(t)
                              else None)


# ---------------------------------------------------------------------- signal faults

def dropout(dive: Dive, truth, t0_s: float, dur_s: float, stream: str = "mag") -> tuple[Dive, Fault]:
    """No samples of ``stream`` in [t0, t0 + dur) (a sensor or driver outage)."""
    d = _copy(dive, "dropout")
    t, arrs = _stream(d, stream)
    m, a, b = _window(t, d.t0_ns, t0_s, dur_s)
    _set_stream(d, stream, t[~m], [x[~m] for x in arrs])
    return d, Fault("dropout", f"{stream}: {int(m.sum())} samples missing for {dur_s:g} s", stream, a, b)


def nan_burst(dive: Dive, truth, t0_s: float, dur_s: float, stream: str = "mag",
              value: float = np.nan) -> tuple[Dive, Fault]:
    """Samples of ``stream`` in [t0, t0 + dur) replaced by ``value`` (NaN, +inf, -inf)."""
    d = _copy(dive, "nonfinite")
    t, arrs = _stream(d, stream)
    m, a, b = _window(t, d.t0_ns, t0_s, dur_s)
    for x in arrs:
        x[m] = value
    return d, Fault("nan_burst" if np.isnan(value) else "inf_values",
                    f"{stream}: {int(m.sum())} samples set to {value}", stream, a, b)


def inf_values(dive: Dive, truth, t0_s: float, dur_s: float, stream: str = "mag") -> tuple[Dive, Fault]:
    """Alternating +inf / -inf on one axis of the samples in [t0, t0 + dur)."""
    d = _copy(dive, "inf")
    t, arrs = _stream(d, stream)
    m, a, b = _window(t, d.t0_ns, t0_s, dur_s)
    idx = np.flatnonzero(m)
    arrs[0][idx, 1] = np.where(np.arange(len(idx)) % 2 == 0, np.inf, -np.inf)
    return d, Fault("inf_values", f"{stream}: {len(idx)} samples with +-inf on y", stream, a, b)


def spikes(dive: Dive, truth, rate_hz: float = 2.0, amplitude_t: float = 1e-4, seed: int = 0,
           t0_s: float = 0.0, dur_s: float | None = None) -> tuple[Dive, Fault]:
    """Single-sample spikes of +-``amplitude_t`` [T] on a random axis, Poisson at ``rate_hz``."""
    d = _copy(dive, "spikes")
    rng = np.random.default_rng(seed)
    t = d.mag.t_ns
    m, a, b = _window(t, d.t0_ns, t0_s, dur_s if dur_s is not None else d.duration_s - t0_s + 1.0)
    idx = np.flatnonzero(m)
    p = rate_hz * d.duration_s / max(len(t), 1)
    hit = idx[rng.random(len(idx)) < p]
    axis = rng.integers(0, 3, len(hit))
    d.mag.field[hit, axis] += amplitude_t * rng.choice([-1.0, 1.0], len(hit))
    return d, Fault("spikes", f"mag: {len(hit)} spikes of {amplitude_t:g} T", "mag", a, b)


def isolated_spikes(dive: Dive, truth, amplitude_t: float, interval_s: float = 1.0, seed: int = 0,
                    t0_s: float = 0.0) -> tuple[Dive, Fault]:
    """One single-sample spike of +-``amplitude_t`` [T] (random sign, random axis) at a random
    sample of every ``interval_s`` from ``t0_s`` [s, dive-relative]: isolated impulses at a
    fixed rate, for judging spike rejection against size."""
    d = _copy(dive, "isolated_spikes")
    rng = np.random.default_rng(seed)
    t = d.mag.t_ns
    slot = np.floor((t - d.t0_ns) * 1e-9 / interval_s - t0_s / interval_s).astype(np.int64)
    hit = []
    for s in np.unique(slot[slot >= 0]):
        idx = np.flatnonzero(slot == s)
        hit.append(int(idx[rng.integers(len(idx))]))
    hit = np.asarray(hit, dtype=np.int64)
    axis = rng.integers(0, 3, len(hit))
    d.mag.field[hit, axis] += amplitude_t * rng.choice([-1.0, 1.0], len(hit))
    a = int(t[hit[0]]) if len(hit) else d.t0_ns
    b = int(t[hit[-1]]) if len(hit) else d.t0_ns
    return d, Fault("isolated_spikes", f"mag: {len(hit)} spikes of {amplitude_t:g} T, one per "
                    f"{interval_s:g} s", "mag", a, b)


def stuck(dive: Dive, truth, t0_s: float, dur_s: float) -> tuple[Dive, Fault]:
    """The magnetometer repeats its last value for [t0, t0 + dur) (a frozen driver)."""
    d = _copy(dive, "stuck")
    m, a, b = _window(d.mag.t_ns, d.t0_ns, t0_s, dur_s)
    idx = np.flatnonzero(m)
    if len(idx):
        d.mag.field[idx] = d.mag.field[max(idx[0] - 1, 0)]
    return d, Fault("stuck", f"mag: value frozen for {len(idx)} samples", "mag", a, b)


def saturate(dive: Dive, truth, t0_s: float, dur_s: float, cfg: Config | None = None) -> tuple[Dive, Fault]:
    """Clip the samples in [t0, t0 + dur) at the sensor's range, as near the coils: the
    beacon component is scaled up 20x (as if 2.7x closer) before clipping."""
    cfg = cfg or load_config()
    d = _copy(dive, "saturated")
    m, a, b = _window(d.mag.t_ns, d.t0_ns, t0_s, dur_s)
    bc = beacon_component(truth, cfg, d.mag.t_ns[m])
    rng_t = cfg.magnetometer.range_tesla
    d.mag.field[m] = np.clip(d.mag.field[m] + 19.0 * bc, -rng_t, rng_t)
    n = int(np.any(np.abs(d.mag.field[m]) >= rng_t, axis=1).sum())
    return d, Fault("saturation", f"mag: {n} samples clipped at +-{rng_t:g} T", "mag", a, b)


def interference_burst(dive: Dive, truth, t0_s: float, dur_s: float, amplitude_t: float = 2e-6,
                       freq_hz: float = 19.0, seed: int = 0) -> tuple[Dive, Fault]:
    """Thruster interference: a sinusoid of ``amplitude_t`` [T] at ``freq_hz`` (in the
    beacon's band by default) on a random direction, plus broadband noise of the same rms."""
    d = _copy(dive, "interference")
    rng = np.random.default_rng(seed)
    m, a, b = _window(d.mag.t_ns, d.t0_ns, t0_s, dur_s)
    t = (d.mag.t_ns[m] - d.t0_ns).astype(float) * 1e-9
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    tone = amplitude_t * np.sin(2 * np.pi * freq_hz * t + rng.uniform(0, 2 * np.pi))
    d.mag.field[m] += tone[:, None] * u[None] + rng.normal(0.0, amplitude_t / np.sqrt(2), (len(t), 3))
    return d, Fault("interference", f"mag: {amplitude_t:g} T at {freq_hz:g} Hz + broadband for "
                    f"{dur_s:g} s", "mag", a, b)


def beacon_component(truth, cfg: Config, t_ns: np.ndarray | None = None,
                     coils: np.ndarray | None = None) -> np.ndarray:
    """The beacon's field (N, 3) [T] in M at the truth stamps ``t_ns`` (default all), as
    simulated (without Earth field, noise, quantisation); ``coils`` selects coils (bool mask)."""
    meta = truth.meta
    t_ns = truth.t_ns if t_ns is None else np.asarray(t_ns, np.int64)
    idx = np.searchsorted(truth.t_ns, t_ns)
    if np.any(idx >= len(truth.t_ns)) or np.any(truth.t_ns[np.minimum(idx, len(truth.t_ns) - 1)] != t_ns):
        raise ConfigError("beacon_component: stamps must lie on the truth grid (simulate with the "
                          "default truth rate and no jitter)")
    n = len(cfg.beacon.coils)
    scale = np.asarray(meta.get("moment_scale", np.ones(n)), float)
    if coils is not None:
        scale = scale * np.asarray(coils, float)
    peak = coil_fields(truth.r_D[idx], cfg.beacon, meta.get("field_model", cfg.beacon.model))
    peak = peak * scale[None, :, None]
    t = (t_ns - int(meta.get("t0_ns", truth.t_ns[0]))).astype(float) * 1e-9
    exc = excitation(t, 2 * np.pi * np.asarray(meta["true_frequencies_hz"]), np.asarray(meta["coil_phases_rad"]))
    R_WD = Rotation.from_quat(truth.q_WD[idx]).as_matrix()
    R_WB = Rotation.from_quat(truth.q_WB[idx]).as_matrix()
    R_BM = np.asarray(meta.get("R_BM", np.eye(3)), float)
    return ideal_field_body(peak, exc, R_WD, R_WB, R_BM, np.zeros(3))


def _ramp(t_ns: np.ndarray, a: int, b: int, ramp_ns: int) -> np.ndarray:
    """1 outside [a, b], 0 inside, smoothstep edges of ``ramp_ns`` (fraction of the signal kept)."""
    def ss(x):
        x = np.clip(x, 0.0, 1.0)
        return x * x * (3 - 2 * x)
    r = max(ramp_ns, 1)
    down = ss((t_ns - a).astype(float) / r)
    up = ss((t_ns - (b - r)).astype(float) / r)
    return 1.0 - down + up


def leave_range(dive: Dive, truth, t0_s: float, dur_s: float, r_far_m: float = 3.0,
                ramp_s: float = 1.0, cfg: Config | None = None) -> tuple[Dive, Fault]:
    """The beacon signal fades to what it would be at ``r_far_m`` (x (r / r_far)^3) over
    ``ramp_s``, stays there, and returns over ``ramp_s`` ending at t0 + dur."""
    cfg = cfg or load_config()
    d = _copy(dive, "out_of_range")
    t = d.mag.t_ns
    a = d.t0_ns + round(t0_s * 1e9)
    b = a + round(dur_s * 1e9)
    bc = beacon_component(truth, cfg, t)
    r = np.linalg.norm(truth.interp_r(t), axis=1)
    far = np.minimum((r / r_far_m) ** 3, 1.0)
    keep = _ramp(t, a, b, round(ramp_s * 1e9))
    gain = keep + (1.0 - keep) * far
    d.mag.field = d.mag.field - ((1.0 - gain)[:, None] * bc)
    return d, Fault("leave_range", f"mag: beacon signal faded to its level at {r_far_m:g} m for "
                    f"{dur_s:g} s ({ramp_s:g} s ramps)", "mag", a, b)


def coil_failure(dive: Dive, truth, coil: int, t0_s: float, cfg: Config | None = None,
                 dur_s: float | None = None) -> tuple[Dive, Fault]:
    """Beacon coil ``coil`` (0-based) stops transmitting at t0 (for ``dur_s``, default: for good)."""
    cfg = cfg or load_config()
    n = len(cfg.beacon.coils)
    if not 0 <= coil < n:
        raise ConfigError(f"coil index must be in 0..{n - 1}, got {coil}")
    d = _copy(dive, f"coil{coil + 1}_failure")
    dur = dur_s if dur_s is not None else d.duration_s - t0_s + 1.0
    m, a, b = _window(d.mag.t_ns, d.t0_ns, t0_s, dur)
    sel = np.zeros(n, bool)
    sel[coil] = True
    d.mag.field[m] -= beacon_component(truth, cfg, d.mag.t_ns[m], sel)
    return d, Fault("coil_failure", f"coil {coil + 1} off from t = {t0_s:g} s", "mag", a, b)


# ----------------------------------------------------------------------- stamp faults

def jitter(dive: Dive, truth, std_s: float = 2e-3, stream: str = "mag", seed: int = 0) -> tuple[Dive, Fault]:
    """Stamps (not the signal) of ``stream`` jittered by N(0, std^2); re-sorted, as a
    driver stamping at arrival would deliver them."""
    d = _copy(dive, "jitter")
    t, arrs = _stream(d, stream)
    rng = np.random.default_rng(seed)
    tj = t + np.round(rng.normal(0.0, std_s * 1e9, len(t))).astype(np.int64)
    o = np.argsort(tj, kind="stable")
    _set_stream(d, stream, tj[o], [x[o] for x in arrs])
    return d, Fault("jitter", f"{stream}: stamps jittered by {std_s * 1e3:g} ms rms", stream)


def duplicate_stamps(dive: Dive, truth, fraction: float = 0.02, stream: str = "mag",
                     seed: int = 0) -> tuple[Dive, Fault]:
    """A ``fraction`` of the samples of ``stream`` delivered twice (same stamp and value)."""
    d = _copy(dive, "duplicates")
    t, arrs = _stream(d, stream)
    rng = np.random.default_rng(seed)
    rep = np.where(rng.random(len(t)) < fraction, 2, 1)
    _set_stream(d, stream, np.repeat(t, rep), [np.repeat(x, rep, axis=0) for x in arrs])
    return d, Fault("duplicate_stamps", f"{stream}: {int((rep - 1).sum())} samples duplicated", stream)


def out_of_order(dive: Dive, truth, fraction: float = 0.02, stream: str = "mag",
                 seed: int = 0) -> tuple[Dive, Fault]:
    """A ``fraction`` of adjacent sample pairs of ``stream`` swapped in delivery order."""
    d = _copy(dive, "out_of_order")
    t, arrs = _stream(d, stream)
    rng = np.random.default_rng(seed)
    o = np.arange(len(t))
    i = np.flatnonzero(rng.random(len(t) - 1) < fraction)
    i = i[np.concatenate([[True], np.diff(i) > 1])] if len(i) else i  # non-overlapping pairs
    o[i], o[i + 1] = o[i + 1], o[i].copy()
    _set_stream(d, stream, t[o], [x[o] for x in arrs])
    return d, Fault("out_of_order", f"{stream}: {len(i)} adjacent pairs swapped", stream)


def clock_jump(dive: Dive, truth, t0_s: float, jump_s: float, stream: str = "mag") -> tuple[Dive, Fault]:
    """Stamps of ``stream`` from t0 on shifted by ``jump_s`` (a clock step; negative: back
    in time, so stamps repeat earlier ones)."""
    d = _copy(dive, "clock_jump")
    t, arrs = _stream(d, stream)
    a = d.t0_ns + round(t0_s * 1e9)
    tj = np.where(t >= a, t + round(jump_s * 1e9), t)
    _set_stream(d, stream, tj, arrs)
    return d, Fault("clock_jump", f"{stream}: clock jumps by {jump_s:+g} s at t = {t0_s:g} s",
                    stream, a, a + abs(round(jump_s * 1e9)))


# ---------------------------------------------------------------------- camera faults

def drop_camera(dive: Dive, truth, t0_s: float | None = None, dur_s: float | None = None) -> tuple[Dive, Fault]:
    """Remove camera frames: all of them, or those in [t0, t0 + dur)."""
    d = _copy(dive, "no_camera")
    if t0_s is None:
        n = len(d.images)
        d.images = []
        return d, Fault("drop_camera", f"camera: all {n} frames removed", "camera")
    a = d.t0_ns + round(t0_s * 1e9)
    b = a + round((dur_s or 0.0) * 1e9)
    keep = [f for f in d.images if not a <= f.t_ns < b]
    n = len(d.images) - len(keep)
    d.images = keep
    return d, Fault("drop_camera", f"camera: {n} frames removed", "camera", a, b)


def drop_camera_info(dive: Dive, truth) -> tuple[Dive, Fault]:
    """No CameraInfo message (the intrinsics come from the config then)."""
    d = _copy(dive, "no_camera_info")
    d.camera_info = None
    return d, Fault("drop_camera_info", "camera_info: removed", "camera_info")


# ------------------------------------------------------------------------ file faults

def truncate_file(src: str | Path, dst: str | Path, fraction: float = 0.6) -> Fault:
    """Copy the first ``fraction`` of the bytes of MCAP ``src`` to ``dst`` (an interrupted recording)."""
    data = Path(src).read_bytes()
    Path(dst).write_bytes(data[: int(len(data) * fraction)])
    return Fault("truncated_file", f"{dst}: first {fraction:.0%} of {len(data)} bytes", "file")


def corrupt_file(src: str | Path, dst: str | Path, n_bytes: int = 64, seed: int = 0,
                 start_fraction: float = 0.3) -> Fault:
    """Copy ``src`` to ``dst`` with ``n_bytes`` random bytes overwritten after ``start_fraction``."""
    data = bytearray(Path(src).read_bytes())
    rng = np.random.default_rng(seed)
    lo = int(len(data) * start_fraction)
    pos = rng.integers(lo, len(data) - 1, n_bytes)
    for p, v in zip(pos.tolist(), rng.integers(0, 256, n_bytes).tolist(), strict=True):
        data[p] = v
    Path(dst).write_bytes(bytes(data))
    return Fault("corrupt_file", f"{dst}: {n_bytes} bytes overwritten", "file")
