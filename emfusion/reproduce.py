"""Reproduce the paper's simulation table and range test with the LM baseline.

``run_reproduction(cfg, quick=False, seed=0) -> ReproductionResult`` simulates the six
cases of Table "Summery of the simulation results" (static, static with 10 % moment error,
static with 5 deg misalignment, dynamic at 0.1 m/s, and the two impaired dynamic cases),
one extra diagnostic case (static with the configured VN-100 gyro bias, which a gyro-only
attitude integrates into a roll/pitch drift the paper's simulation did not have) and the
range test (13 points, 1.5 m down to 0.3 m), runs both baseline rows (as printed,
lag-compensated) on each; :func:`emfusion.reproduce_report.reproduce` also writes
OUT/reproduction.md, OUT/reproduction.csv and PNG plots.

Definitions (positions are the magnetometer's r in the dock frame D, metres):

- handshake: manual, at ``HANDSHAKE_S`` after the first magnetometer sample, with the true
  r and R_DB there (the paper's lab test was "initialised from its first measurement
  point"); the lock-in has run from t = 0, so its filters have settled by then;
- static RMSE: per dwell point the ``SOLUTIONS`` (600) solutions stamped from ``SETTLE_S``
  after the dwell starts (the lock-in low-pass needs 2.7 s to 5 % after a hop), pooled
  over the points; the range test uses the same windows, reported per point;
- dynamic RMSE: over the estimates stamped while the truth moves (speed > 1 mm/s);
- ``systematic``: the LM's error on the noise-free impaired field at the true positions
  (what the impairment alone costs); ``bound``: RMS over the true positions of
  sqrt(trace) of one LM solution's covariance (J^T J)^-1 with the theoretical lock-in
  output noise (Cramer-Rao-like: the noise part a correct model predicts; the 50-solution
  average spans 0.25 s, far shorter than the ~1 s noise correlation, so it barely helps);
  ``reported``: the same from the covariance the baseline itself outputs.

Truth and estimator use the point dipole, as the paper did. The estimator always keeps the
nominal config; the truth gets the impairments and, for
the paper's cases, an IMU without gyro bias (the paper simulated a known attitude R_B).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emfusion.config import Config, load_config
from emfusion.simulation.impairments import Impairments

HANDSHAKE_S = 4.5  # s after the first sample (inside the first dwell / the initial hold)
SETTLE_S = 4.5  # s after a dwell starts before its solutions count
SOLUTIONS = 600  # solutions per point (paper); 3 s at 200 Hz
MOVING_MPS = 1e-3  # truth speed above which the dynamic path counts as moving
MOMENT_ERROR = (-0.10, -0.10, -0.10)  # true moments 10 % below the modelled ones, all coils
MISALIGNMENT_DEG = (5.0, 5.0, 5.0)  # roll, pitch, yaw of the magnetometer in the body
RANGE_LIMITS = ((0.9, 0.04), (1.5, 0.10))  # paper: < 4 cm up to 0.9 m, < 10 cm up to 1.5 m
ROWS = ("printed", "lagcomp")


@dataclass(frozen=True)
class Case:
    name: str
    scenario: str
    title: str
    paper_rmse_m: float | None
    moment_error: tuple[float, ...] | None = None
    misalignment_deg: tuple[float, float, float] | None = None
    gyro_bias: bool = False  # keep the configured IMU gyro bias in the truth


CASES = (
    Case("static", "static", "Static", 0.0031),
    Case("static_moment", "static", "Static, 10 % moment error", 0.0252, moment_error=MOMENT_ERROR),
    Case("static_misalign", "static", "Static, 5 deg misalignment", 0.052,
         misalignment_deg=MISALIGNMENT_DEG),
    Case("dynamic", "dynamic", "Dynamic 0.1 m/s", 0.13),
    Case("dynamic_moment", "dynamic", "Dynamic, 10 % moment error", 0.148, moment_error=MOMENT_ERROR),
    Case("dynamic_misalign", "dynamic", "Dynamic, 5 deg misalignment", 0.144,
         misalignment_deg=MISALIGNMENT_DEG),
    Case("static_gyro", "static", "Static, VN-100 gyro bias (extra)", None, gyro_bias=True),
    Case("range", "range", "Range test, 13 points to 1.5 m", None),
)


@dataclass
class Row:
    """One table row: a case and a baseline row (``printed`` or ``lagcomp``)."""

    case: str
    title: str
    estimator: str
    rmse_m: float
    median_m: float
    max_m: float
    systematic_m: float
    bound_m: float
    reported_m: float
    n: int
    paper_rmse_m: float | None

    @property
    def ratio(self) -> float:
        return self.rmse_m / self.paper_rmse_m if self.paper_rmse_m else float("nan")


@dataclass
class RangeRow:
    distance_m: float
    estimator: str
    mean_m: float
    rmse_m: float
    std_m: float
    systematic_m: float
    bound_m: float
    reported_m: float
    n: int


@dataclass
class CaseRun:
    """Everything one case produced (arrays for the plots)."""

    case: Case
    rows: list[Row]
    range_rows: list[RangeRow]
    truth_t: np.ndarray  # (M,) s, dive-relative
    truth_r: np.ndarray  # (M, 3)
    points: np.ndarray  # (P, 3) dwell points (static/range) or empty
    est: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # row -> (t s, r (N,3), |err| (N,))
    eval_mask: dict[str, np.ndarray]  # row -> (N,) bool, the solutions the RMSE uses
    meta: dict
    seconds: float


@dataclass
class ReproductionResult:
    rows: list[Row]
    range_rows: list[RangeRow]
    runs: list[CaseRun] = field(repr=False)
    geometry: dict
    seconds: float
    quick: bool
    files: list[Path]
    seed: int = 0
    jobs: int = 1

    def row(self, case: str, estimator: str = "printed") -> Row:
        return next(r for r in self.rows if r.case == case and r.estimator == estimator)


# ----------------------------------------------------------------------------- one case

def _sim_config(cfg: Config, case: Case) -> Config:
    if case.gyro_bias:
        return cfg
    return cfg.replace(imu=dataclasses.replace(cfg.imu, gyro_bias_init=0.0, gyro_bias_random_walk=0.0))


def _sim_options(case: Case, quick: bool):
    from emfusion.simulation.simulate import SimOptions

    duration = None
    if quick:
        duration = {"static": 22.0, "range": 24.0, "dynamic": None}[case.scenario]
    return SimOptions(camera=False, duration_s=duration)


def lockin_sigma(cfg: Config) -> float:
    """Theoretical std [T] of each lock-in output component (white noise + quantisation)."""
    from emfusion.frontend.bandpass import design_lowpass
    from emfusion.frontend.theory import lockin_noise_std

    m, fs = cfg.magnetometer, cfg.magnetometer.rate_hz
    return lockin_noise_std(m.noise_std_tesla, m.resolution_tesla, design_lowpass(cfg.frontend, fs), fs)


def noise_bounds(cfg: Config, r_D: np.ndarray) -> np.ndarray:
    """sqrt(trace) [m] of one LM solution's position covariance (J^T J)^-1 at the true
    positions r_D (N, 3), with the theoretical lock-in noise: a Cramer-Rao-like bound."""
    from emfusion.baseline.lm import DipoleLM
    from emfusion.physics.beacon import coil_fields

    lm = DipoleLM(cfg.beacon.moments, cfg.beacon.mu_r, cfg.limits.detection_range_m)
    s = lockin_sigma(cfg)
    B = coil_fields(r_D, cfg.beacon, "dipole")
    return np.array([np.sqrt(np.trace(lm.covariance(np.r_[r, 0.0], b, s)[:3, :3]))
                     for r, b in zip(r_D, B)])


def systematic_errors(cfg: Config, r_D: np.ndarray, R_DB: np.ndarray, meta: dict) -> np.ndarray:
    """LM error (N, 3) [m] on the noise-free impaired field at true positions r_D (N, 3).

    The field the baseline sees in H (= D at the handshake, static dock) is
    R_DB R_BM,cfg R_BM,true^T R_DB^T sum_i s_i B_i(r) with the true moment scales s_i.
    """
    from emfusion.baseline.lm import DipoleLM
    from emfusion.frontend.pipeline import config_R_BM
    from emfusion.physics.beacon import coil_fields

    lm = DipoleLM(cfg.beacon.moments, cfg.beacon.mu_r, cfg.limits.detection_range_m)
    B = coil_fields(r_D, cfg.beacon, meta.get("field_model")) * np.asarray(meta["moment_scale"])[None, :, None]
    A = config_R_BM(cfg) @ np.asarray(meta["R_BM"]).T
    sigma = cfg.magnetometer.noise_std_tesla
    out = np.empty_like(r_D)
    for k, (r, Rd, Bk) in enumerate(zip(r_D, R_DB, B)):
        b = (Rd @ A @ Rd.T @ Bk.T).T
        out[k] = lm.solve(b, np.r_[r, 0.0], sigma).x[:3] - r
    return out


def _windows(truth, est_t_ns: np.ndarray) -> np.ndarray:
    """Segment id of each stamp inside a dwell's evaluation window, else -1."""
    seg_of = np.full(len(est_t_ns), -1)
    for s, a, _ in truth.segments():
        t0 = int(truth.t_ns[a]) + round(SETTLE_S * 1e9)
        idx = np.flatnonzero(est_t_ns >= t0)[:SOLUTIONS]
        seg_of[idx] = s
    return seg_of


def run_case(case: Case, cfg: Config, seed: int = 0, quick: bool = False,
             progress: bool = False) -> CaseRun:
    """Simulate one case, run both baseline rows, evaluate them (see the module docstring)."""
    from scipy.spatial.transform import Rotation

    from emfusion.baseline.dive import run_baseline_dive
    from emfusion.evaluation import error_stats, truth_index
    from emfusion.frontend.handshake import manual_handshake
    from emfusion.simulation.simulate import simulate

    wall = time.perf_counter()
    imp = Impairments(moment_error=case.moment_error, misalignment_deg=case.misalignment_deg, seed=seed)
    dive, truth = simulate(case.scenario, _sim_config(cfg, case), seed, imp, _sim_options(case, quick))
    k = int(np.searchsorted(truth.t_ns, truth.t_ns[0] + round(HANDSHAKE_S * 1e9)))
    R_DB = Rotation.from_quat(truth.q_DB).as_matrix()
    hs = manual_handshake(truth.r_D[k], int(truth.t_ns[k]), R_DB=R_DB[k])
    printed, lagcomp, _ = run_baseline_dive(dive, cfg, hs, progress=progress)

    static_like = case.scenario in ("static", "range")
    seg_rows = [a for _, a, _ in truth.segments()]
    points = truth.r_D[seg_rows] if static_like else np.zeros((0, 3))
    if static_like:
        sys_idx = np.array(seg_rows, dtype=int)
    else:
        moving = np.flatnonzero(np.linalg.norm(truth.v_WB, axis=1) > MOVING_MPS)
        sys_idx = moving[:: max(1, len(moving) // 200)]
    sys_err = systematic_errors(cfg, truth.r_D[sys_idx], R_DB[sys_idx], truth.meta)
    sys_norm = np.linalg.norm(sys_err, axis=1)
    bound = noise_bounds(cfg, truth.r_D[sys_idx])

    rows, range_rows, est, masks = [], [], {}, {}
    for name, e in zip(ROWS, (printed, lagcomp)):
        inside = e.valid & (e.t_ns >= truth.t_ns[0]) & (e.t_ns <= truth.t_ns[-1])
        t_ns, pos, cov = e.t_ns[inside], e.position[inside], e.cov[inside]
        err = pos - truth.interp_r(t_ns)
        dist = np.linalg.norm(err, axis=1)
        var = np.trace(cov[:, :3, :3], axis1=1, axis2=2)
        if static_like:
            seg = _windows(truth, t_ns)
            mask = seg >= 0
        else:
            seg = np.full(len(t_ns), -1)
            mask = np.linalg.norm(truth.v_WB[truth_index(truth, t_ns)], axis=1) > MOVING_MPS
        est[name] = ((t_ns - dive.t0_ns) * 1e-9, pos, dist)
        masks[name] = mask
        st = error_stats(err[mask])
        rows.append(Row(case.name, case.title, name, st.rmse_m, st.median_m, st.max_m,
                        float(np.sqrt(np.mean(sys_norm**2))), float(np.sqrt(np.mean(bound**2))),
                        float(np.sqrt(np.mean(var[mask]))) if mask.any() else float("nan"),
                        st.n, case.paper_rmse_m))
        if case.scenario == "range":
            for j, (s, _, _) in enumerate(truth.segments()):
                d = dist[seg == s]
                if len(d) == 0:
                    continue
                range_rows.append(RangeRow(
                    float(np.linalg.norm(points[j])), name, float(d.mean()),
                    float(np.sqrt(np.mean(d**2))), float(d.std()), float(sys_norm[j]),
                    float(bound[j]), float(np.sqrt(np.mean(var[seg == s]))), len(d)))
    step = max(1, len(truth) // 4000)
    return CaseRun(case, rows, range_rows, truth.t_s[::step], truth.r_D[::step], points, est,
                   masks, {k: truth.meta[k] for k in ("moment_scale", "misalignment_rpy_deg",
                                                      "duration_s", "saturated_samples")},
                   time.perf_counter() - wall)


def _run_case_job(args: tuple) -> CaseRun:
    return run_case(*args)


# ----------------------------------------------------------------------------- all cases

def geometry_summary() -> dict:
    """The scenario geometry (our choices where the paper gives none)."""
    from emfusion.simulation.trajectory import DYNAMIC_LINE, RANGE_AZ_EL_DEG, STATIC_CENTRE

    c = np.asarray(STATIC_CENTRE)
    pts = np.array([c + [0.1 * (ix - 1.5), 0.1 * (iy - 1.5), 0.0] for ix in range(4) for iy in range(4)])
    d = np.linalg.norm(pts, axis=1)
    a, b = (np.asarray(p) for p in DYNAMIC_LINE)
    u = (b - a) / np.linalg.norm(b - a)
    closest = a + np.clip(-a @ u, 0, np.linalg.norm(b - a)) * u
    return {"static_centre_m": c.tolist(), "static_range_m": [float(d.min()), float(np.median(d)),
                                                              float(d.max())],
            "dynamic_line_m": [a.tolist(), b.tolist()],
            "dynamic_range_m": [float(np.linalg.norm(closest)), float(max(np.linalg.norm(a),
                                                                          np.linalg.norm(b)))],
            "range_azimuth_elevation_deg": list(RANGE_AZ_EL_DEG)}


def run_reproduction(cfg: Config | None = None, quick: bool = False, seed: int = 0,
                     progress: bool = True, jobs: int = 1) -> ReproductionResult:
    """Run every case (``quick``: shortened dives; ``jobs`` processes); no files written
    (:func:`emfusion.reproduce_report.reproduce` writes the table, CSV and plots)."""
    cfg = cfg or load_config()
    # the paper's simulation and solver are the point dipole (its Eq. 1), truth and model
    cfg = cfg.replace(beacon=dataclasses.replace(cfg.beacon, model="dipole"))
    wall = time.perf_counter()
    jobs_args = [(c, cfg, seed, quick, False) for c in CASES]
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs) as ex:
            runs = list(_progress(ex.map(_run_case_job, jobs_args), progress))
    else:
        runs = [_run_case_job(a) for a in _progress(jobs_args, progress)]
    result = ReproductionResult([r for run in runs for r in run.rows],
                                [r for run in runs for r in run.range_rows], runs,
                                geometry_summary(), 0.0, quick, [], seed, jobs)
    result.seconds = time.perf_counter() - wall
    return result


def _progress(it, enabled: bool):
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, total=len(CASES), desc="reproduction cases", unit="case")
