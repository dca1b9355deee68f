"""The result of a hardware calibration (coil moment scales, magnetometer misalignment, coil
frequencies, with 1-sigma marginals) and the calibrated configuration it gives."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from emfusion.config import Config, config_to_toml
from emfusion.smoother.output import Estimate, to_pose_estimates


@dataclass
class CalibrationResult:
    """Estimated hardware parameters with marginal uncertainties (1 sigma)."""

    scales: np.ndarray  # (n,) moment scale per coil (true moment / configured)
    scale_cov: np.ndarray  # (n, n)
    R_BM: np.ndarray  # (3, 3)
    misalignment_rpy_deg: np.ndarray  # (3,)
    misalignment_cov_rad: np.ndarray  # (3, 3) in Q's tangent (rad^2)
    frequencies_hz: np.ndarray  # (n,)
    frequency_std_hz: np.ndarray  # (n,)
    rows: list[Estimate] = field(default_factory=list)
    iterations: int = 0
    error_initial: float = float("nan")
    error_final: float = float("nan")
    n_field_factors: int = 0
    nominal_rows: list[Estimate] = field(default_factory=list)
    rest: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (K,) ZUPT keyframes
    t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (K,) keyframe stamps

    @property
    def scale_std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.scale_cov))

    @property
    def misalignment_std_deg(self) -> np.ndarray:
        return np.degrees(np.sqrt(np.diag(self.misalignment_cov_rad)))

    def common_scale(self) -> tuple[float, float]:
        """Geometric mean of the scales and its std (linearised)."""
        n = len(self.scales)
        g = float(np.exp(np.mean(np.log(self.scales))))
        a = g / (n * self.scales)
        return g, float(math.sqrt(a @ self.scale_cov @ a))

    def relative_scales(self) -> tuple[np.ndarray, np.ndarray]:
        """Scales over their geometric mean and the std of that ratio."""
        n = len(self.scales)
        g, _ = self.common_scale()
        rel = self.scales / g
        std = np.empty(n)
        for i in range(n):
            a = -rel[i] / (n * self.scales)
            a[i] += 1.0 / g
            std[i] = math.sqrt(max(a @ self.scale_cov @ a, 0.0))
        return rel, std

    def estimates(self, label: str = "calibrated"):
        return to_pose_estimates(self.rows, label)

    def summary(self) -> dict:
        g, gs = self.common_scale()
        rel, rs = self.relative_scales()
        return {"moment_scale": self.scales.tolist(), "moment_scale_std": self.scale_std.tolist(),
                "common_scale": g, "common_scale_std": gs, "relative_scale": rel.tolist(),
                "relative_scale_std": rs.tolist(),
                "misalignment_rpy_deg": self.misalignment_rpy_deg.tolist(),
                "misalignment_std_deg": self.misalignment_std_deg.tolist(),
                "frequencies_hz": self.frequencies_hz.tolist(),
                "frequency_std_hz": self.frequency_std_hz.tolist(),
                "iterations": self.iterations, "error_initial": self.error_initial,
                "error_final": self.error_final, "field_factors": self.n_field_factors}


def calibrated_config(cfg: Config, res: CalibrationResult, frequencies: bool = True) -> Config:
    """``cfg`` with the estimated moments, misalignment (and frequencies) in it, and their
    marginal std as the online calibration's priors (``moment_sigma`` relative to the new
    moment, ``misalignment_sigma_deg``; the coils' correlation, i.e. that their common
    scale is the uncertain part, is not kept: independent priors are looser on the ratios)."""
    coils = []
    sd = np.nan_to_num(res.scale_std / res.scales, nan=cfg.beacon.coils[0].moment_sigma)
    for i, c in enumerate(cfg.beacon.coils):
        ch = {"moment_am2": float(c.moment * res.scales[i]), "moment_sigma": float(sd[i])}
        if frequencies and np.isfinite(res.frequency_std_hz[i]):
            ch["frequency_hz"] = float(res.frequencies_hz[i])
        coils.append(dataclasses.replace(c, **ch))
    beacon = dataclasses.replace(cfg.beacon, coils=tuple(coils))
    mag = dataclasses.replace(cfg.magnetometer,
                              misalignment_rpy_deg=tuple(map(float, res.misalignment_rpy_deg)),
                              misalignment_sigma_deg=tuple(map(float, res.misalignment_std_deg)))
    return cfg.replace(beacon=beacon, magnetometer=mag)


def calibrated_toml(cfg: Config, res: CalibrationResult, source: str = "", frequencies: bool = True,
                    tool: str = "emfusion calibrate") -> str:
    """TOML text of :func:`calibrated_config` with a comment header giving the uncertainties."""
    new = calibrated_config(cfg, res, frequencies)
    g, gs = res.common_scale()
    rel, rs = res.relative_scales()
    head = [f"# Calibrated by `{tool}` from {source or 'a dive'} (base config {cfg.source}).",
            "# 1-sigma marginal uncertainties of the estimated hardware parameters:"]
    for i, c in enumerate(new.beacon.coils):
        fs = res.frequency_std_hz[i]
        fpart = (f"; frequency {c.frequency_hz:.5f} +- {fs:.5f} Hz" if np.isfinite(fs)
                 else "; frequency: configured value (not tracked)")
        sd = c.moment_am2 / res.scales[i] * res.scale_std[i]
        head.append(f"#   coil {i + 1}: moment_am2 {c.moment_am2:.5g} +- {sd:.2g}"
                    f" (scale {res.scales[i]:.4f} +- {res.scale_std[i]:.4f}; relative "
                    f"{rel[i]:.4f} +- {rs[i]:.4f}){fpart}")
    head.append(f"#   common moment scale {g:.4f} +- {gs:.4f} (pinned only by absolute distances)")
    ms = res.misalignment_std_deg
    head.append("#   magnetometer misalignment_rpy_deg " + ", ".join(
        f"{a:.3f} +- {s:.3f}" for a, s in zip(res.misalignment_rpy_deg, ms)))
    head.append("")
    return "\n".join(head) + config_to_toml(new)
