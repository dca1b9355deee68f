"""Cramér-Rao lower bound of the beacon position fix from one epoch of signed coil fields.

Measurement model of one epoch (9 numbers for 3 coils), in the frame of the dock at the
handshake: b_i = s_i Rz(psi) B_i(r) + n_i, n_i ~ N(0, sigma^2 I), with B_i the configured
field model (:func:`emfusion.physics.beacon.coil_fields`, analytic Jacobians from
:func:`coil_field_jacobians`). Parameters: the position r (3) [m], optionally the dock's
relative yaw psi [rad] and the coil moment scales s_i. Fisher information
F = sum_i J_i^T J_i / sigma^2 with J_i = d b_i / d theta at psi = 0, s_i = 1.

Noise of one epoch:

* ``lockin``: one output of the paper's lock-in (std of each of X, Y from
  :func:`emfusion.frontend.theory.lockin_noise_std` with the configured low-pass); its
  outputs carry :func:`~emfusion.frontend.theory.independent_looks_per_s` (0.82 for the
  paper's 0.4 Hz filter) independent looks per second;
* ``window``: one windowed least-squares window of n = window_s * fs samples,
  sigma sqrt(2 / n) (the background polynomial's few extra columns are neglected), and
  1 / window_s windows per second.

Both carry the same information per second (fs / (2 s^2) per component for white noise
s): the lock-in is not lossy, it is slow and correlated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from emfusion.config import Config
from emfusion.physics.beacon import coil_field_jacobians, coil_fields

PARAMS = ("position", "yaw", "scales")


def epoch_jacobian(r: np.ndarray, cfg: Config, params: tuple[str, ...] = ("position",),
                   model: str | None = None) -> np.ndarray:
    """d b / d theta (3 n, p) at r (3,) [m] in D, psi = 0, s = 1 (rows: coil-major)."""
    bad = set(params) - set(PARAMS)
    if bad:
        raise ValueError(f"unknown CRLB parameters {sorted(bad)}; use {PARAMS}")
    rr = np.asarray(r, dtype=float).reshape(1, 3)
    B = coil_fields(rr, cfg.beacon, model)[0]  # (n, 3)
    J = coil_field_jacobians(rr, cfg.beacon, model)[0]  # (n, 3, 3)
    n = len(B)
    cols = []
    if "position" in params:
        cols.append(J.reshape(3 * n, 3))
    if "yaw" in params:  # d/dpsi Rz(psi) B at 0 = e_z x B
        cols.append(np.cross([0.0, 0.0, 1.0], B).reshape(3 * n, 1))
    if "scales" in params:
        S = np.zeros((n, 3, n))
        S[np.arange(n), :, np.arange(n)] = B
        cols.append(S.reshape(3 * n, n))
    return np.hstack(cols)


def fisher(r: np.ndarray, cfg: Config, sigma: float, params: tuple[str, ...] = ("position",),
           model: str | None = None, looks: float = 1.0) -> np.ndarray:
    """Fisher information (p, p) of ``looks`` independent epochs at r with field std sigma [T]."""
    A = epoch_jacobian(r, cfg, params, model)
    return looks * (A.T @ A) / sigma**2


def position_bound(F: np.ndarray, prior: np.ndarray | None = None) -> float:
    """sqrt(trace) of the position block (first 3) of F^-1 [m]; inf if F is singular.

    ``prior`` (p,) adds independent prior information 1 / std^2 per parameter (0: none).
    """
    F = np.array(F, dtype=float)
    if prior is not None:
        pr = np.asarray(prior, dtype=float)
        F += np.diag(np.where(pr > 0, 1.0 / np.where(pr > 0, pr, 1.0) ** 2, 0.0))
    w = np.linalg.eigvalsh(F)
    if w[0] <= 1e-12 * w[-1]:
        return math.inf
    return float(math.sqrt(np.trace(np.linalg.inv(F)[:3, :3])))


@dataclass(frozen=True)
class EpochNoise:
    """Field std [T] of one epoch and independent epochs per second, per source."""

    lockin_sigma: float
    lockin_looks_per_s: float
    window_sigma: float
    window_per_s: float

    @classmethod
    def from_config(cls, cfg: Config) -> EpochNoise:
        from emfusion.frontend.bandpass import design_lowpass
        from emfusion.frontend.theory import independent_looks_per_s, lockin_noise_std

        mag = cfg.magnetometer
        fs = mag.rate_hz
        lp = design_lowpass(cfg.frontend, fs)
        s = math.hypot(mag.noise_std_tesla, mag.resolution_tesla / math.sqrt(12.0))
        n = max(cfg.frontend.window_s * fs, 1.0)
        return cls(lockin_noise_std(mag.noise_std_tesla, mag.resolution_tesla, lp, fs),
                   independent_looks_per_s(lp, fs), s * math.sqrt(2.0 / n),
                   1.0 / cfg.frontend.window_s)


def common_scale_bound(r0_m: float, position_std_m: float, range_m: float | None = None
                       ) -> tuple[float, float]:
    """Bound of the common moment scale k from one absolute position reference.

    The dipole field is homogeneous of degree -3 in r, so (k, r) -> (c^3 k, c r) leaves
    every field unchanged: with noiseless fields held at r0 (a dwell) the only information
    on k is the position prior (std ``position_std_m`` per axis, radial part) at range
    ``r0_m``: std(ln k) = 3 sigma_p / r0. Returns (that std, the radial position std it
    implies at ``range_m`` (default r0): sigma_p range / r0) [-, m]."""
    if not (r0_m > 0 and position_std_m > 0):
        raise ValueError("r0_m and position_std_m must be > 0")
    r = r0_m if range_m is None else range_m
    return 3.0 * position_std_m / r0_m, position_std_m * r / r0_m


def default_directions(cfg: Config, handshake_azimuth_deg: float = 25.0) -> dict[str, np.ndarray]:
    """Unit bearings in D: on coil 1's axis, off-axis (1, 1, 1)/sqrt 3, the docking handshake
    bearing (azimuth 25 deg, level) and straight below (the final approach)."""
    a = math.radians(handshake_azimuth_deg)
    return {"on-axis x": np.array([1.0, 0.0, 0.0]),
            "off-axis (1,1,1)": np.ones(3) / math.sqrt(3.0),
            "handshake bearing": np.array([math.cos(a), math.sin(a), 0.0]),
            "below": np.array([0.0, 0.0, -1.0])}


@dataclass
class CRLBTable:
    """Position bounds [m] per direction, case and range (ranges [m])."""

    ranges_m: np.ndarray
    noise: EpochNoise
    bounds: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    CASES = ("lockin", "lockin+yaw", "window", "window+yaw", "per s", "per s+yaw")

    def markdown(self) -> str:
        n = self.noise
        lines = [(f"Noise: lock-in output std {n.lockin_sigma * 1e7:.3f} mG per component "
                  f"({n.lockin_looks_per_s:.3f} independent looks/s); windowed-LS window "
                  f"{n.window_sigma * 1e7:.3f} mG ({n.window_per_s:g} windows/s)."), ""]
        for d, rows in self.bounds.items():
            lines += [f"### {d}", "", "| range m | " + " | ".join(self.CASES) + " |",
                      "|---" * (len(self.CASES) + 1) + "|"]
            for j, rng in enumerate(self.ranges_m):
                cells = " | ".join(f"{rows[c][j] * 100:.2f}" for c in self.CASES)
                lines.append(f"| {rng:.2f} | {cells} |")
            lines.append("")
        lines.append("Values in cm: sqrt(trace) of the position CRLB; '+yaw' also estimates "
                     "the dock's relative yaw; 'per s' is one second of data (either source).")
        return "\n".join(lines)


def crlb_table(cfg: Config, ranges_m: np.ndarray, directions: dict[str, np.ndarray] | None = None,
               model: str | None = None) -> CRLBTable:
    """Position CRLB along ``directions`` at ``ranges_m`` for the configured noise."""
    noise = EpochNoise.from_config(cfg)
    dirs = directions or default_directions(cfg)
    out = CRLBTable(np.asarray(ranges_m, dtype=float), noise)
    per_s = noise.window_per_s / noise.window_sigma**2  # information rate, 1/T^2/s
    for name, u in dirs.items():
        u = np.asarray(u, float) / np.linalg.norm(u)
        rows = {c: np.empty(len(out.ranges_m)) for c in CRLBTable.CASES}
        for j, rng in enumerate(out.ranges_m):
            r = u * rng
            for yaw, suf in ((False, ""), (True, "+yaw")):
                p = ("position", "yaw") if yaw else ("position",)
                A = epoch_jacobian(r, cfg, p, model)
                G = A.T @ A
                rows["lockin" + suf][j] = position_bound(G / noise.lockin_sigma**2)
                rows["window" + suf][j] = position_bound(G / noise.window_sigma**2)
                rows["per s" + suf][j] = position_bound(G * per_s)
        out.bounds[name] = rows
    return out


def plot_table(table: CRLBTable, path: str) -> None:
    """Bounds against range, one panel per direction (log scale, cm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(table.bounds)
    fig, axes = plt.subplots(1, k, figsize=(4 * k, 3.6), sharey=True)
    for ax, (name, rows) in zip(np.atleast_1d(axes), table.bounds.items()):
        for c in CRLBTable.CASES:
            ax.semilogy(table.ranges_m, rows[c] * 100, ("--" if "yaw" in c else "-"), label=c)
        ax.set_title(name)
        ax.set_xlabel("range [m]")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("position CRLB [cm]")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
