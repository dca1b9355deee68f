"""Causal (Kalman) and smoothing (RTS) Cramér-Rao bounds of r on the simulated docking dive.

Writes benchmarks/causal_bound.md: the bounds of :mod:`emfusion.calibration.errorstate`
(independent of the smoother and GTSAM) along the true path of seeds 1-6 (calm water, fixed
dock; and the heaving dock), beside the measured RMSE of the online and batch smoothers on the
same dives, a sensitivity table and the model's validation checks. Camera covariance and
sighting times from emfusion.smoother.feed.sight_markers on the dive's frames (>= 0.25 s
apart, as the online smoother). Run: python benchmarks/causal_bound.py [--no-measured]
[--seeds 1 2 ...] (a few minutes with the smoother runs).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from emfusion.calibration.bound_report import pos_std, rms, rmse_spread, summary
from emfusion.calibration.crlb import fisher, position_bound
from emfusion.calibration.errorstate import (
    ALL,
    SEGMENTS,
    G,
    Sensors,
    TruthPath,
    field_jacobian,
    hold_extended,
    path_from_truth,
    run,
    scaled_horizontal,
)
from emfusion.config import Config
from emfusion.geometry import so3_exp


# ---------------------------------------------------------------- dives and measured RMSE
def dive(seed: int, cfg: Config, waves: bool = False, speed_m_s: float = 0.1):
    from emfusion.simulation.simulate import SimOptions, simulate
    from emfusion.simulation.trajectory import NO_WAVES, ScenarioOptions

    sc = ScenarioOptions(speed_m_s=speed_m_s) if waves else ScenarioOptions(waves=NO_WAVES, speed_m_s=speed_m_s)
    opts = SimOptions(scenario=sc)
    return simulate("docking", cfg, seed=seed, options=opts)


def camera_sightings(dv, truth, cfg: Config, min_interval_s: float = 0.25):
    """Times [s after the handshake], mean covariance and errors against the truth (N, 6: r [m],
    rotation [rad] in D) of the sightings the online smoother takes (frames >= min_interval_s
    apart, as aruco_min_interval_s)."""
    from emfusion.geometry import quat_to_matrix
    from emfusion.smoother.feed import sight_markers

    t_hs = int(truth.meta.get("t_handshake_ns", truth.t_ns[0]))
    times, covs, errs, last = [], [], [], None
    for fr in dv.images:
        if last is not None and fr.t_ns - last < min_interval_s * 1e9:
            continue
        b = sight_markers(fr, cfg, dv.camera_info)
        if b is None:
            continue
        last = fr.t_ns
        times.append((int(fr.t_ns) - t_hs) * 1e-9)
        covs.append(b.cov)
        i = min(int(np.searchsorted(truth.t_ns, fr.t_ns)), len(truth.t_ns) - 1)
        dR = b.R_DB @ quat_to_matrix(truth.q_DB[i]).T
        w = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
        errs.append(np.r_[b.r_D - truth.interp_r(np.array([fr.t_ns]))[0], w])
    return np.array(times), np.mean(covs, axis=0), np.array(errs)


SMOOTHER_VARIANTS = {"no field model floor": {"field_rel_floor": 0.0}, "no robust kernel": {"robust": None},
                     "neither": {"field_rel_floor": 0.0, "robust": None}}


def _score(e, truth, t_hs: int) -> dict:
    """RMSE, RMS reported std (sqrt trace) [m] within 1.5 m, per segment, and series."""
    r = truth.interp_r(e.t_ns)
    m = (np.linalg.norm(r, axis=1) < 1.5) & e.valid
    t = (e.t_ns[m] - t_hs) * 1e-9
    err = np.linalg.norm(e.position[m] - r[m], axis=1)
    std = np.sqrt(np.trace(e.cov[m][:, :3, :3], axis1=1, axis2=2))
    d = (t >= 10.0) & (t < 27.0)
    return {"rmse": rms(err), "std": rms(std), "seg": {nm: rms(err[(t >= a) & (t < b)]) for nm, a, b in SEGMENTS},
            "descent std": rms(std[d]), "series": (t, err, std)}


def measured(seed: int, dv, truth, cfg0: Config, variants: bool = False) -> dict:
    """The lead's measurement: online and batch smoother RMSE [m] within 1.5 m, fixed mount;
    with ``variants`` also the online smoother under SMOOTHER_VARIANTS (SmootherParams)."""
    from emfusion.compare import with_data
    from emfusion.frontend.handshake import find_handshake
    from emfusion.frontend.pipeline import smoother_measurements
    from emfusion.smoother.batch import replay, smooth
    from emfusion.smoother.online import OnlineSmoother
    from emfusion.smoother.params import SmootherParams

    cfg = cfg0.replace(dock=dataclasses.replace(cfg0.dock, mount="fixed"))
    hs = find_handshake(dv, cfg)
    fm = with_data(smoother_measurements(dv, cfg, hs))
    grid = (int(fm.t_ns[0]), int(np.median(np.diff(fm.t_ns))))
    t_hs = int(truth.meta.get("t_handshake_ns", truth.t_ns[0]))

    def online(params=None):
        sm = OnlineSmoother(cfg, hs, params, measurement_grid=grid, camera_info=dv.camera_info,
                            aruco_min_interval_s=0.25)
        replay(sm, dv, fm, use_images=True)
        return _score(sm.estimates(), truth, t_hs)

    ft = (fm.t_ns - t_hs) * 1e-9
    out = {"field std": float(np.median(np.sqrt(np.einsum("wnii->wni", fm.cov))[(ft > 10) & (ft < 27)]))}
    for name, sc in (("online", online()), ("batch", _score(smooth(dv, cfg, hs, fm, use_images=True).estimates(),
                                                           truth, t_hs))):
        out[name], out[name + " std"], out[name + " seg"] = sc["rmse"], sc["std"], sc["seg"]
        out[name + " series"], out[name + " descent std"] = sc["series"], sc["descent std"]
    if variants:
        out["variants"] = {k: online(SmootherParams(**kw)) for k, kw in SMOOTHER_VARIANTS.items()}
    return out


# ---------------------------------------------------------------- validation
def _static_path(T: float, dt: float) -> TruthPath:
    t = np.arange(0.0, T + 1e-9, dt)
    return TruthPath(t, np.tile([1.27, 0.59, 0.0], (len(t), 1)), np.tile(np.eye(3), (len(t), 1, 1)),
                 np.tile([0.0, 0.0, G], (len(t), 1)))


def validate(cfg: Config, s: Sensors) -> list[str]:
    """Closed-form and CRLB checks of the model; returns report lines (raises if off)."""
    lines = []
    path = _static_path(20.0, 0.05)
    z = {"accel_nd": 0.0, "gyro_nd": 0.0, "accel_rw": 0.0, "gyro_rw": 0.0, "accel_b0": 0.0,
         "gyro_b0": 0.0}
    tt = path.t[-1]
    cases = (("accel white noise: sqrt(q t^3/3)", {"accel_nd": s.accel_nd}, 0,
              math.sqrt(s.accel_nd**2 * tt**3 / 3)),
             ("accel bias: b t^2/2", {"accel_b0": s.accel_b0}, 0, s.accel_b0 * tt**2 / 2),
             ("accel bias walk: q t^5/20", {"accel_rw": s.accel_rw}, 0,
              math.sqrt(s.accel_rw**2 * tt**5 / 20)),
             ("gyro bias (tilt): g b t^3/6", {"gyro_b0": s.gyro_b0}, 1, G * s.gyro_b0 * tt**3 / 6),
             ("gyro white noise (tilt): g sqrt(q t^5/20)", {"gyro_nd": s.gyro_nd}, 1,
              G * math.sqrt(s.gyro_nd**2 * tt**5 / 20)))
    for name, kw, ax, want in cases:
        si = dataclasses.replace(s, **{**z, **kw})
        P0 = np.diag(np.r_[np.zeros(9), np.full(3, si.accel_b0**2), np.full(3, si.gyro_b0**2), 1.0])
        got = pos_std(path, run(path, si, cfg, use=frozenset(), smooth=False, P0=P0)["Pf"], si)[-1, ax]
        lines.append(f"- IMU only, static level, t = {tt:g} s, {name}: model {got * 1e3:.4g} mm, "
                     f"closed form {want * 1e3:.4g} mm")
        assert abs(got / want - 1) < 1e-6, name
    # one field window, flat position prior, attitude known: crlb.position_bound

    for r in (np.array([1.2688, 0.5917, 0.0]), np.array([1.2688, 0.5917, -0.5]), np.array([0.3, 0.15, -0.5])):
        one = TruthPath(np.array([0.0, s.window_s / 2]), np.tile(r, (2, 1)),
                    np.tile(path.R[0], (2, 1, 1)), np.tile([0, 0, G], (2, 1)))
        si = dataclasses.replace(s, flat=10.0, **z)  # no IMU noise between prior and window
        P0 = np.diag(np.r_[np.full(3, 100.0), np.zeros(3), np.full(3, 1e-20), np.zeros(6), 1.0])
        got = np.linalg.norm(pos_std(one, run(one, si, cfg, use=frozenset({"field"}), smooth=False,
                                              P0=P0)["Pf"], si)[-1])
        want = position_bound(fisher(r, cfg, s.field_sigma), prior=np.full(3, 10.0))
        yaw = position_bound(fisher(r, cfg, s.field_sigma, ("position", "yaw")))
        lines.append(f"- one field window at r = {np.round(r, 3).tolist()} m ({np.linalg.norm(r):.2f} m), "
                     f"flat prior, attitude known: model {got * 1e3:.3f} mm, crlb.position_bound "
                     f"{want * 1e3:.3f} mm (with yaw unknown: {yaw * 1e3:.1f} mm)")
        assert abs(got / want - 1) < 1e-5, (got, want)
    # analytic field Jacobian against central differences (rotated body)
    rng = np.random.default_rng(0)
    r, R = np.array([1.1, 0.5, -0.4]), so3_exp(rng.normal(0, 0.5, 3))
    H = field_jacobian(r, R, cfg)[1]
    Hn, h = np.zeros_like(H), 1e-6
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        bp = field_jacobian(r + e[:3], so3_exp(e[3:]) @ R, cfg)[0]
        bm = field_jacobian(r - e[:3], so3_exp(-e[3:]) @ R, cfg)[0]
        Hn[:, j] = (bp - bm) / (2 * h)
    err = np.max(np.abs(H - Hn)) / np.max(np.abs(H))
    lines.append(f"- field Jacobian d b/d[dp, dtheta] vs central differences: max rel. error {err:.1e}")
    assert err < 1e-6
    return lines


# ---------------------------------------------------------------- benchmark
HUBER_W = 0.8214  # E[min(1, 1.345 / |e|)], |e| ~ chi(3): GTSAM's Robust weight on a 3-D factor


def sensitivity(cfg: Config, path: TruthPath, s: Sensors, field_std: float | None = None,
                fast: TruthPath | None = None) -> list[tuple[str, dict, dict]]:
    """(variant, causal summary, smoothing summary) for IMU / hold / range / sensor variants."""
    def acc(k):
        return dataclasses.replace(s, accel_nd=s.accel_nd / k, accel_rw=s.accel_rw / k, accel_b0=s.accel_b0 / k)

    def gyr(k):
        return dataclasses.replace(s, gyro_nd=s.gyro_nd / k, gyro_rw=s.gyro_rw / k, gyro_b0=s.gyro_b0 / k)

    def hold(extra):
        cam = np.concatenate([np.arange(0.0, extra - 1e-9, 0.3), s.cam_times + extra])
        return hold_extended(path, extra), dataclasses.replace(s, cam_times=cam)

    variants = [("as configured (VN-100 class)", path, s),
                ("accel noise + bias (init, walk) 3x better", path, acc(3)),
                ("accel noise + bias 10x better", path, acc(10)),
                ("gyro noise + bias 3x better", path, gyr(3)),
                ("gyro noise + bias 10x better", path, gyr(10)),
                ("perfect accelerometer (no noise, no bias)", path, acc(1e6)),
                ("perfect gyro (no noise, no bias)", path, gyr(1e6)),
                ("accel and gyro 10x better", path, dataclasses.replace(acc(10), gyro_nd=s.gyro_nd / 10,
                                                                       gyro_rw=s.gyro_rw / 10, gyro_b0=s.gyro_b0 / 10)),
                ("camera hold 20 s (10 s longer)", *hold(10.0)),
                ("camera hold 30 s", *hold(20.0)),
                *([("moves at 0.15 m/s (the speed limit) instead of 0.1 (simulated path)", fast, s)]
                  if fast is not None else []),
                *((f"handshake + descent at {d:.1f} m (path x, y scaled {d:.1f}/1.4)",
                   scaled_horizontal(path, d / 1.4), s) for d in (1.2, 1.1, 1.0)),
                ("field noise / 2 (magnetometer 2x quieter)", path, dataclasses.replace(s, field_sigma=s.field_sigma / 2)),
                ("no field windows (IMU + camera + depth)", path, s, frozenset({"cam", "depth", "dock0"})),
                ("no depth", path, s, frozenset({"cam", "field", "dock0"})),
                ((f"field std as the front end reports it ({(field_std or s.field_sigma) * 1e7:.3f} mG)"
                  " + the smoother's 1 % model floor"), path,
                 dataclasses.replace(s, field_sigma=field_std or s.field_sigma, field_rel_floor=0.01)),
                (("... and Huber k = 1.345 on each coil's 3-D whitened residual (mean weight "
                 f"{HUBER_W:.3f} at Gaussian residuals)"), path,
                 dataclasses.replace(s, field_sigma=(field_std or s.field_sigma) / math.sqrt(HUBER_W),
                                     field_rel_floor=0.01 / math.sqrt(HUBER_W)))]
    out = []
    for name, p, si, *use in variants:
        res = run(p, si, cfg, use=use[0] if use else ALL)
        shift = p.t[-1] - path.t[-1]  # hold variants: report on the original clock
        q = TruthPath(p.t - shift, p.p, p.R, p.f)
        out.append((name, summary(q, res, si, "Pf"), summary(q, res, si, "Ps")))
    return out


def mm(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x * 1e3:.1f}"


def _q(xs) -> float:  # RMS over seeds of per-seed RMS values
    xs = [x for x in xs if not math.isnan(x)]
    return rms(np.asarray(xs)) if xs else float("nan")


FINDINGS = """
(Written from the tables above; the computation is deterministic.)

**15 mm online is not reachable reliably on this path with this IMU.** The causal bound is
15.6 mm on every seed (the path is the same), and it is optimistic: linearised at the truth,
misalignment, moment scales and dock pose known, camera sightings independent and unbiased.
One dive of an estimator AT the bound scatters 9.4-20.4 mm (5-95 %, median 14.5 mm; the
descent error is slow, so a dive has few independent looks): even an optimal causal estimator
meets 15 mm on only about half of the dives. The smoothing bound is 5.4 mm.

**Where:** the descent at 1.40-1.49 m (10-27 s): 28.2 mm RMS, peaking at 36 mm around
20-22 s, horizontal (x/y 17.6/22.1 mm at 1.3-1.5 m; z 0.9 mm, the depth sensor pins it). One
0.5 s window at 1.40 m fixes r to 66.6 mm sqrt(trace) (30/41/43 mm per axis; 154 mm with the
yaw unknown); the hold costs 0.8 mm, the near field 1.7 mm.

**The online smoother holds less information than the sensors carry** (this run: after the
weak coils, 2026-12-14): 19.7 mm RMS over the seeds, 1.26x the bound (it was 21.2 mm, 1.36x,
while coil windows below the sign logic's SNR 3 were dropped: a fifth of them in the descent,
correctly signed by the carrier phase; now fused under a consistency check); seeds 4 and 6
(24.1, 26.4 mm) lie above the optimal dive's 95 % quantile. Its own reported std (20.3 mm
RMS; 44-47 mm at 18-24 s against 34-36 mm) says the same. Part is deliberate modelling: the
front end's field std (0.301 vs 0.289 mG) with the 1 % model floor gives a bound of 16.2 mm,
adding GTSAM's Huber k = 1.345 on each coil's 3-D whitened residual (mean weight 0.82 at
Gaussian residuals) 17.5 mm. Measured (the variants table, seeds 1-3): with the Huber kernel
off the reported std drops 20.4 -> 18.7 mm (descent 36.2 -> 33.2 mm) at an unchanged RMSE
(15.8 -> 15.6 mm); the floor changes nothing measurable. With both off, the descent std
(33.1 mm) is still 1.13x the bound for the front-end field std (29.2 mm): a residual loss
inside the smoother, not isolated (candidates: windows attached to the 0.25 s keyframes,
relinearisation and marginalisation in the fixed lag). In absolute terms the loss is in the
descent (34.5 vs 28.2 mm) and the approach 27-33 s (23.5 vs 15.7 mm); relatively in the near
field (3.7 vs 1.7 mm: there |B| ~ 8e-6 T makes the 1 % floor (0.08 uT) dominate the 0.03 uT
noise) and in the hold (1.8 vs 0.8 mm; the sightings carry a systematic ~1 mm / 0.03 deg-yaw
error, see the note above, that the bound cannot see). The batch smoother: 7.1 mm measured
(was 8.4), 1.31x its 5.4 mm bound (reported std 6.1 mm).

**What would make it reachable** (sensitivity table; a measured 15 mm with the smoother's
present 1.26x loss needs a bound near 12 mm): the accelerometer alone is NOT the lever (3x /
10x better in noise and bias: 14.9 / 14.7 mm; perfect: 14.5 mm), because the gyro's tilt
drift acts as an acceleration error of the same size (g x tilt: 9.81 m/s^2 per rad, i.e.
6e-4 m/s^2/rtHz from the gyro noise, and ~3e-4 m/s^2 from the ~3e-5 rad/s gyro bias left
after the hold); the gyro matters more (3x / 10x: 13.9 / 12.8 mm; perfect: 11.5 mm); both
10x (tactical grade): 8.6 mm. A longer camera hold (20 / 30 s: 14.4 / 13.4 mm) only
dilutes the average with more hold time; the descent is unchanged (28.0 mm). Moving at the
0.15 m/s speed limit: 13.8 mm. Twice the field SNR (a 2x quieter magnetometer or 2x coil
moments, equivalent for the dipole): 9.1 mm. Handshake and descent at 1.2 / 1.1 / 1.0 m instead
of 1.4 m: 10.3 / 8.2 / 6.4 mm. So: bring the handshake and descent in to <= 1.2 m, or double the
field SNR, or fit a tactical IMU (accel AND gyro), and recover the smoother's own loss (1.26x).
With the heaving dock the bound is 17-19 mm (smoothing 8-9 mm): further from 15 mm.
"""


def _series(rows) -> list[str]:
    """Bound and measured error against time (RMS over seeds) every 2 s to 44 s."""
    if not rows[0][3]:
        return []
    L = ["", "## Against time (RMS over seeds; mm)", "",
         "| t s | range m | causal bound | online error | online std | smoothing bound | batch error |",
         "|---|---|---|---|---|---|---|"]
    tb, cb_, sb = rows[0][1]["series"]
    for tt in np.arange(0.0, 44.1, 2.0):
        k = int(np.argmin(np.abs(tb - tt)))
        cells = []
        for name in ("online", "batch"):
            vals, stds = [], []
            for r in rows:
                t, err, std = r[3][name + " series"]
                if len(t) and np.min(np.abs(t - tt)) < 0.3:
                    j = int(np.argmin(np.abs(t - tt)))
                    vals.append(err[j])
                    stds.append(std[j])
            cells.append((_q(vals) if vals else float("nan"), _q(stds) if stds else float("nan")))
        rng = np.linalg.norm(rows[0][1]["path_p"][k]) if "path_p" in rows[0][1] else float("nan")
        L.append(f"| {tt:.0f} | {rng:.2f} | {mm(cb_[k])} | {mm(cells[0][0])} | {mm(cells[0][1])} | "
                 f"{mm(sb[k])} | {mm(cells[1][0])} |")
    return L


def _variants(rows, sens) -> list[str]:
    """Measured online smoother with its field weighting switched off, beside the bounds."""
    vr = [r for r in rows if "variants" in r[3]]
    if not vr:
        return []
    base = {"rmse": "online", "std": "online std", "descent std": "online descent std"}
    L = ["", (f"## Online smoother with its field weighting switched off (measured, seeds "
              f"{', '.join(str(r[0]) for r in vr)}; RMS over them; mm)"), "",
         "| SmootherParams | RMSE within 1.5 m | reported std within 1.5 m | reported std, descent 10-27 s |",
         "|---|---|---|---|",
         "| default (1 % floor, Huber 1.345) | " + " | ".join(mm(_q([r[3][base[k]] for r in vr]))
                                                      for k in ("rmse", "std", "descent std")) + " |"]
    for name in SMOOTHER_VARIANTS:
        L.append(f"| {name} | " + " | ".join(mm(_q([r[3]["variants"][name][k] for r in vr]))
                                             for k in ("rmse", "std", "descent std")) + " |")
    b = {n: f for n, f, _ in sens}
    base_b = b["as configured (VN-100 class)"]
    fe = next(f for n, f in b.items() if n.startswith("... and Huber"))
    L += ["", (f"Bounds for comparison (seed {rows[0][0]}): causal {mm(base_b['within 1.5 m'])} mm within "
               f"1.5 m, {mm(base_b['descent 10-27 s'])} mm in the descent; with the smoother's field "
               f"weighting (front-end std, 1 % floor, Huber weights) {mm(fe['within 1.5 m'])} / "
               f"{mm(fe['descent 10-27 s'])} mm.")]
    return L


def report(rows, heave, sens, val, s: Sensors, cfg: Config) -> str:
    sd = np.sqrt(np.diag(s.cam_cov))
    L = ["# Causal and smoothing bounds of r on the docking dive", "",
         ("Generated by `python benchmarks/causal_bound.py` (independent of the smoother and GTSAM): "
          "a linear-Gaussian error-state model (position, velocity, attitude, accel and gyro biases, "
         "depth origin; + dock heave/tilt oscillators in the wave case) evaluated along the TRUE "
         "trajectory of the simulated `docking` dive, calm water (NO_WAVES), dock fixed. The Kalman "
         "filter covariance is the posterior Cramer-Rao bound of any causal estimator (data <= t) "
         "with these sensors on this path; the RTS covariance is the bound of any smoother (all "
         "data). Metric: RMS over time of sqrt(trace P_r) where |r| < 1.5 m (the issue's metric; the "
         "measured columns are the RMSE of the lead's online/batch smoother runs on the same dives)."),
         "",
         (f"Sensors: IMU accel {s.accel_nd:g} m/s^2/rtHz, bias walk {s.accel_rw:g}, init {s.accel_b0:g}; "
         f"gyro {s.gyro_nd:g} rad/s/rtHz, walk {s.gyro_rw:g}, init {s.gyro_b0:g} (emfusion/data/paper.toml); "
         f"field windows every {s.window_s:g} s, {s.field_sigma * 1e7:.3f} mG per component; depth "
         f"{s.depth_sigma * 1e3:.2f} mm every {s.depth_dt:g} s (depth origin unknown, flat prior); "
         f"camera sightings (sight_markers on the dive's frames, >= 0.25 s apart: every 0.3 s in "
         f"0-9.9 s) std {', '.join(f'{x * 1e3:.2f}' for x in sd[:3])} mm, "
         f"{', '.join(f'{math.degrees(x):.3f}' for x in sd[3:])} deg (full 6x6 covariance used); "
         f"velocity prior {s.vel0:g} m/s; position/attitude otherwise flat. Grid 0.05 s."), "",
         "## Calm water, fixed dock: bound vs measured (mm, within 1.5 m)", "",
         ("| seed | causal bound | one optimal dive 5 / 50 / 95 % | online measured | online / bound | "
          "online reported std | smoothing bound | batch measured | batch / bound | batch reported std |"),
         "|---|---|---|---|---|---|---|---|---|---|"]
    nan = float("nan")
    for seed, f, sm, meas, _ in rows:
        on, ba = meas.get("online", nan), meas.get("batch", nan)
        L.append(f"| {seed} | {mm(f['within 1.5 m'])} | {' / '.join(mm(x) for x in f['spread'])} | "
                 f"{mm(on)} | {on / f['within 1.5 m']:.2f} | {mm(meas.get('online std', nan))} | "
                 f"{mm(sm['within 1.5 m'])} | {mm(ba)} | {ba / sm['within 1.5 m']:.2f} | "
                 f"{mm(meas.get('batch std', nan))} |")
    cf = _q([r[1]["within 1.5 m"] for r in rows])
    cs = _q([r[2]["within 1.5 m"] for r in rows])
    on, ba, os_, bs = (_q([r[3].get(k, nan) for r in rows]) for k in ("online", "batch", "online std", "batch std"))
    L += [f"| RMS | {mm(cf)} | | {mm(on)} | {on / cf:.2f} | {mm(os_)} | {mm(cs)} | {mm(ba)} | {ba / cs:.2f} | {mm(bs)} |",
          "", ("'one optimal dive': quantiles of ONE dive's RMSE for an estimator attaining the causal "
               "bound (its errors' cross-time covariance from the filter's error transitions; "
               "bound_report.rmse_spread): the per-dive RMSE scatters because the descent error is slow. "
               "'reported std': RMS over time of the smoother's own sqrt(trace) position covariance."), "",
          "## Per segment (RMS over seeds; mm)", "",
          "| segment | causal bound | online measured | smoothing bound | batch measured |", "|---|---|---|---|---|"]
    for name, _, _ in SEGMENTS:
        L.append(f"| {name} | {mm(_q([r[1][name] for r in rows]))} | "
                 f"{mm(_q([r[3].get('online seg', {}).get(name, float('nan')) for r in rows]))} | "
                 f"{mm(_q([r[2][name] for r in rows]))} | "
                 f"{mm(_q([r[3].get('batch seg', {}).get(name, float('nan')) for r in rows]))} |")
    ce = np.vstack([r[4] for r in rows])
    L += ["", (f"Camera sightings' actual errors ({len(ce)} sightings, all seeds): mean "
               f"{', '.join(f'{x * 1e3:.2f}' for x in ce[:, :3].mean(0))} mm, "
               f"{', '.join(f'{math.degrees(x):.4f}' for x in ce[:, 3:].mean(0))} deg; std "
               f"{', '.join(f'{x * 1e3:.2f}' for x in ce[:, :3].std(0))} mm, "
               f"{', '.join(f'{math.degrees(x):.4f}' for x in ce[:, 3:].std(0))} deg (the bound "
               "takes them as independent and unbiased, with the reported covariance).")]
    L += _series(rows)
    ax = "axes 1.3-1.5 m (moving)"
    cx = [_q([r[1][ax][i] for r in rows]) for i in range(3)]
    sx = [_q([r[2][ax][i] for r in rows]) for i in range(3)]
    L += ["", (f"Per axis (D frame) while moving at 1.3-1.5 m (t >= 10 s): causal x/y/z "
               f"{' / '.join(mm(x) for x in cx)} mm, smoothing {' / '.join(mm(x) for x in sx)} mm."), "",
          "## Heaving dock (bounds only; mm, within 1.5 m)", "",
          ("Default sea of the simulator (heave 5 + 3 cm at 7 and 5 s; dock roll/pitch 0.5 deg at 6 "
          "and 7.8 s), each modelled as a damped oscillator (damping 0.02, stationary std "
          "amplitude/sqrt 2), W pinned to the dock at the handshake; field and camera measure "
          "r = R_WD^T (p - p_WD), the depth sensor the vehicle only."), "",
          "| seed | heave: causal | heave: smoothing | heave + tilt: causal | heave + tilt: smoothing | heave+tilt causal descent |",
          "|---|---|---|---|---|---|"]
    for seed, hf, hs, tf, ts in heave:
        L.append(f"| {seed} | {mm(hf['within 1.5 m'])} | {mm(hs['within 1.5 m'])} | "
                 f"{mm(tf['within 1.5 m'])} | {mm(ts['within 1.5 m'])} | {mm(tf['descent 10-27 s'])} |")
    L += ["", f"## Sensitivity (seed {rows[0][0]}, calm, fixed dock; mm)", "",
          "| variant | causal, within 1.5 m | causal, descent 10-27 s | causal, 1.3-1.5 m x/y/z | smoothing, within 1.5 m |",
          "|---|---|---|---|---|"]
    for name, f, sm in sens:
        L.append(f"| {name} | {mm(f['within 1.5 m'])} | {mm(f['descent 10-27 s'])} | "
                 f"{' / '.join(mm(x) for x in f[ax])} | {mm(sm['within 1.5 m'])} |")
    L += _variants(rows, sens)
    L += ["", ("Hold variants: the hold is longer before the same path (segments on the original "
          "clock, the extra hold counted in 'within 1.5 m'); the 0.15 m/s path keeps the same "
          "segment clock, but its descent ends at 17.6 s and its approach at 35.9 s; IMU variants "
          "scale noise density, bias random walk and turn-on bias together."), "", "## Validation of the model", "", *val, "",
          "## Findings", "", FINDINGS.strip(), ""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    import argparse

    from emfusion.config import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--no-measured", action="store_true", help="skip the smoother runs")
    ap.add_argument("--variant-seeds", type=int, nargs="*", default=[1, 2, 3],
                    help="seeds on which to also run the online smoother variants (~40 s each)")
    ap.add_argument("--dt", type=float, default=0.05)
    ap.add_argument("--out", default=str(Path(__file__).with_suffix(".md")))
    args = ap.parse_args(argv)
    cfg = load_config()
    rows, heave, first = [], [], None
    for seed in args.seeds:
        dv, truth = dive(seed, cfg)
        ct, cc, cam_err = camera_sightings(dv, truth, cfg)
        s = Sensors.from_config(cfg, cc, ct)
        path = path_from_truth(truth, args.dt)
        res = run(path, s, cfg)
        f, sm = summary(path, res, s, "Pf"), summary(path, res, s, "Ps")
        f["spread"] = rmse_spread(path, res, s, np.linalg.norm(path.p, axis=1) < 1.5)[1]
        f["path_p"] = path.p
        f["series"] = (path.t, np.linalg.norm(pos_std(path, res["Pf"], s), axis=1),
                       np.linalg.norm(pos_std(path, res["Ps"], s), axis=1))
        meas = {} if args.no_measured else measured(seed, dv, truth, cfg, seed in args.variant_seeds)
        rows.append((seed, f, sm, meas, cam_err))
        if first is None:
            first = (path, s, meas.get("field std"), path_from_truth(dive(seed, cfg, speed_m_s=0.15)[1], args.dt))
        tw = dive(seed, cfg, waves=True)[1]
        m = tw.meta
        pw = path_from_truth(tw, args.dt)
        sh = dataclasses.replace(s, heave=tuple(zip(m["heave_amplitudes_m"], m["heave_periods_s"])))
        a = math.radians(m["dock_tilt_deg"])
        st = dataclasses.replace(sh, tilt=((a, 6.0), (a, 6.0 / 0.77)))  # trajectory.Waves periods
        heave.append((seed, *(summary(pw, run(pw, x, cfg), x, k) for x in (sh, st) for k in ("Pf", "Ps"))))
        print(f"seed {seed}: causal {mm(f['within 1.5 m'])} mm, smoothing {mm(sm['within 1.5 m'])} mm, "
              f"measured {({k: mm(v) for k, v in meas.items() if isinstance(v, float)})}", file=sys.stderr)
    sens = sensitivity(cfg, *first)
    val = validate(cfg, first[1])
    text = report(rows, heave, sens, val, first[1], cfg)
    Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
