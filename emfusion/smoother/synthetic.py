"""Synthetic field windows from simulated truth (tests and benchmarks of the smoother).

What the windowed demodulator would report, without its signal processing: per window
centre t_c (grid ``t0 + win/2 + w win``), the signed peak field of every coil in the
magnetometer frame, b_M = s_i R_BM^T R_WB^T R_WD B_i(r), plus white Gaussian noise of std
``sigma`` per component (default: 2 mG over 100 samples per 0.5 s window,
~2e-7 sqrt(2/100) = 2.8e-8 T). Windows in which the total field could reach the sensor's
range are marked invalid, as the demodulator flags saturated windows.
"""

from __future__ import annotations

import numpy as np

from emfusion.config import Config
from emfusion.frontend.measurements import FieldMeasurements
from emfusion.geometry import quat_to_matrix
from emfusion.physics.beacon import coil_fields


def default_sigma(cfg: Config) -> float:
    n = cfg.frontend.window_s * cfg.magnetometer.rate_hz
    return cfg.magnetometer.noise_std_tesla * np.sqrt(2.0 / n)


def window_centres(t0_ns: int, t_end_ns: int, window_s: float) -> np.ndarray:
    win = round(window_s * 1e9)
    n = (int(t_end_ns) - int(t0_ns)) // win
    return int(t0_ns) + win // 2 + win * np.arange(n, dtype=np.int64)


def synthetic_measurements(truth, cfg: Config, seed: int = 0, sigma: float | None = None,
                           t0_ns: int | None = None, model: str | None = None) -> FieldMeasurements:
    """Field windows over the whole truth span (see the module docstring)."""
    sigma = default_sigma(cfg) if sigma is None else float(sigma)
    t0 = int(truth.t_ns[0]) if t0_ns is None else int(t0_ns)
    tc = window_centres(t0, int(truth.t_ns[-1]), cfg.frontend.window_s)
    idx = np.clip(np.searchsorted(truth.t_ns, tc), 0, len(truth.t_ns) - 1)
    meta = truth.meta
    model = model or meta.get("field_model", cfg.beacon.model)
    R_WB = np.array([quat_to_matrix(q) for q in truth.q_WB[idx]])
    R_WD = np.array([quat_to_matrix(q) for q in truth.q_WD[idx]])
    R_BM = np.asarray(meta.get("R_BM", np.eye(3)), dtype=float)
    scale = np.asarray(meta.get("moment_scale", np.ones(len(cfg.beacon.coils))), dtype=float)
    Bd = coil_fields(truth.r_D[idx], cfg.beacon, model) * scale[None, :, None]  # (W, n, 3) in D
    R_MD = np.einsum("ji,wkj,wkl->wil", R_BM, R_WB, R_WD)  # R_BM^T R_WB^T R_WD
    b = np.einsum("wij,wnj->wni", R_MD, Bd)
    rng = np.random.default_rng(seed)
    b = b + rng.normal(0.0, sigma, b.shape)
    n = b.shape[1]
    cov = np.broadcast_to(sigma**2 * np.eye(3), (len(tc), n, 3, 3)).copy()
    earth = float(np.linalg.norm(cfg.magnetometer.earth_field_tesla))
    peak = np.linalg.norm(Bd, axis=2).sum(axis=1) + earth
    valid = np.repeat((peak < cfg.magnetometer.range_tesla)[:, None], n, axis=1)
    return FieldMeasurements(tc, b, cov, valid, np.where(valid[:, 0], 0, 2).astype(np.uint16),
                             "M", "synthetic")
