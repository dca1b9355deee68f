"""Smooth, analytic vehicle and dock trajectories for the paper's scenarios.

Frames: W = the dock frame D at dive start (t = 0, the handshake for ``docking``), so
p_WD(0) = 0 and R_WD(0) = I; z up. Every quantity is an analytic function of the
dive-relative time t [s], so sensors can be sampled at any instant without interpolation.

Vehicle path: piecewise segments with smooth profiles (minimum-jerk moves, smoothstep
speed ramps, constant-speed cruises, holds), so position, velocity and acceleration are
continuous. Attitude: constant base yaw facing the beacon plus small roll/pitch/yaw
sinusoids (:class:`Attitude`). Dock: heave z_WD(t) = sum_k A_k [sin(w_k t + phi_k) -
sin(phi_k)], roll/pitch A sin(w t), yaw drifting at a constant rate (:class:`Waves`).

Scenarios (positions in W, metres; choices not fixed by the paper are ours):
- ``static``: 4 x 4 grid at 10 cm spacing in the horizontal plane z = 0.35 m, centred at
  (0.45, 0.30, 0.35), distances 0.49-0.83 m (centre 0.64 m, matching the paper's 3.1 mm
  RMSE at 2 mG noise); visited in snake order, ``dwell_s`` (8 s: 2.7 s lock-in settling
  + 600 solutions at 200 Hz + margin) at each point, 10 cm hops at <= ``speed``.
- ``dynamic``: straight line from (0.75, 0.35, -0.25) to (-0.20, 0.35, -0.25) at a constant
  0.1 m/s (smooth ramps at the ends), range 0.43-0.87 m; a 5 s hold first; with a longer
  ``duration`` the line is driven back and forth.
- ``range``: 13 points at 0.3, 0.4, ..., 1.5 m along the ray at azimuth 30 deg, elevation
  -15 deg, from the far end inward, ``dwell_s`` at each.
- ``docking``: hold at the handshake (1.4 m from the beacon at azimuth ``azimuth_deg``, at the
  dock's depth, facing the markers) for ``handshake_s``; descend 0.5 m; approach
  horizontally to 0.10 m horizontal offset (within the paper's 15 cm margin; ``contact_offset_m``);
  rise on buoyancy to 0.2 m below the beacon (contact with the housing; ``contact_below_m``:
  0.1 m rises through the magnetometer's saturation radius), following the dock's
  heave once in contact. A ``duration`` longer than the manoeuvre adds seeded loiter
  waypoints at 0.5 m below the dock (0.4-1.3 m off the axis) before the final approach.
- ``wander``: a path nobody drew, for tests on unseen motion: seeded random waypoints
  0.35-1.2 m from the beacon (any bearing, z in [-0.6, 0.3] m), joined by minimum-jerk
  moves at <= ``speed`` with 0-3 s holds, from a 3 s hold at the first; 60 s by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emfusion.geometry import rpy_to_matrix_batch
from emfusion.simulation.truth import PHASES

SCENARIOS = ("static", "dynamic", "range", "docking", "wander")
WANDER_RANGE_M = (0.35, 1.2)
WANDER_Z_M = (-0.6, 0.3)
_PH = {name: k for k, name in enumerate(PHASES)}
HOLD, MINJERK, RAMP_UP, CRUISE, RAMP_DOWN = range(5)
STATIC_CENTRE = (0.45, 0.30, 0.35)
DYNAMIC_LINE = ((0.75, 0.35, -0.25), (-0.20, 0.35, -0.25))
RANGE_AZ_EL_DEG = (30.0, -15.0)
ACCEL_MAX = 0.05  # m/s^2, peak acceleration of a move (a slow AUV)


@dataclass(frozen=True)
class Waves:
    """Dock motion: heave sinusoids [m, s], roll/pitch amplitude [deg], yaw drift [deg/s]."""

    heave_amplitudes_m: tuple[float, ...] = (0.05, 0.03)
    heave_periods_s: tuple[float, ...] = (7.0, 5.0)
    tilt_deg: float = 0.5
    tilt_period_s: float = 6.0
    yaw_rate_deg_s: float = 0.0


NO_WAVES = Waves(heave_amplitudes_m=(), heave_periods_s=(), tilt_deg=0.0)


@dataclass(frozen=True)
class Attitude:
    """Vehicle attitude oscillation amplitudes [deg] and periods [s] (roll, pitch, yaw)."""

    amplitudes_deg: tuple[float, float, float] = (2.0, 1.5, 1.0)
    periods_s: tuple[float, float, float] = (7.0, 9.0, 11.0)


@dataclass(frozen=True)
class ScenarioOptions:
    dwell_s: float = 8.0
    speed_m_s: float = 0.1  # peak speed of every move (paper: <= 0.1 m/s)
    handshake_s: float = 10.0
    azimuth_deg: float = 25.0  # docking: bearing of the handshake position from the dock
    # docking: the rise ends this far below the beacon [m] at this horizontal offset [m]
    contact_below_m: float = 0.2
    contact_offset_m: float = 0.10
    waves: Waves | None = None  # None: scenario default (waves for docking only)
    attitude: Attitude = Attitude()


def _profile(code: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised profile f(tau) in [0, 1] and its first two derivatives in tau."""
    t2, t3 = tau * tau, tau**3
    u = 1.0 - tau
    f = np.select([code == MINJERK, code == RAMP_UP, code == CRUISE, code == RAMP_DOWN],
                  [10 * t3 - 15 * t2 * t2 + 6 * t3 * t2, 2 * t3 - t2 * t2, tau,
                   1.0 - (2 * u**3 - u**4)], 0.0)
    f1 = np.select([code == MINJERK, code == RAMP_UP, code == CRUISE, code == RAMP_DOWN],
                   [30 * t2 - 60 * t3 + 30 * t2 * t2, 6 * t2 - 4 * t3, np.ones_like(tau),
                    6 * u**2 - 4 * u**3], 0.0)
    f2 = np.select([code == MINJERK, code == RAMP_UP, code == RAMP_DOWN],
                   [60 * tau - 180 * t2 + 120 * t3, 12 * tau - 12 * t2, -(12 * u - 12 * u**2)],
                   0.0)
    return f, f1, f2


class _Builder:
    """Accumulates path segments (start, duration, start point, displacement, labels)."""

    def __init__(self, start: np.ndarray, vmax: float):
        self.rows: list[tuple] = []
        self.t = 0.0
        self.p = np.asarray(start, dtype=float)
        self.vmax = vmax

    def add(self, T: float, d: np.ndarray, code: int, phase: str, seg: int = -1,
            track: int = 0) -> None:
        if T <= 0:
            return
        self.rows.append((self.t, T, self.p.copy(), np.asarray(d, float), code, _PH[phase], seg, track))
        self.t += T
        self.p = self.p + d

    def hold(self, T: float, phase: str, seg: int = -1, track: int = 0) -> None:
        self.add(T, np.zeros(3), HOLD, phase, seg, track)

    def move(self, target: np.ndarray, phase: str, vmax: float | None = None, track: int = 0) -> None:
        d = np.asarray(target, float) - self.p
        L = float(np.linalg.norm(d))
        if L < 1e-12:
            return
        self.add(_move_s(L, vmax or self.vmax), d, MINJERK, phase, track=track)

    def line(self, target: np.ndarray, speed: float, phase: str, ramp_s: float = 2.0) -> None:
        """Constant-speed line with smoothstep speed ramps at both ends."""
        d = np.asarray(target, float) - self.p
        L = float(np.linalg.norm(d))
        u = d / L
        ramp_len = speed * ramp_s / 2.0
        self.add(ramp_s, u * ramp_len, RAMP_UP, phase)
        self.add((L - 2 * ramp_len) / speed, u * (L - 2 * ramp_len), CRUISE, phase)
        self.add(ramp_s, u * ramp_len, RAMP_DOWN, phase)


@dataclass
class VehicleState:
    p: np.ndarray  # (N, 3) p_WB, m
    v: np.ndarray  # (N, 3) v_WB, m/s
    a: np.ndarray  # (N, 3) a_WB, m/s^2
    R_WB: np.ndarray  # (N, 3, 3)
    omega_B: np.ndarray  # (N, 3) body angular rate in B, rad/s


class Trajectory:
    """Analytic vehicle and dock motion; evaluate at any dive-relative times t [s]."""

    def __init__(self, builder: _Builder, yaw0: float, opts: ScenarioOptions, waves: Waves,
                 rng: np.random.Generator, meta: dict):
        builder.hold(1e6, PHASES[builder.rows[-1][5]], track=builder.rows[-1][7])  # rest after
        rows = builder.rows
        self.duration_s = float(rows[-1][0])
        self._t0 = np.array([r[0] for r in rows])
        self._T = np.array([r[1] for r in rows])
        self._p0 = np.array([r[2] for r in rows])
        self._d = np.array([r[3] for r in rows])
        self._code = np.array([r[4] for r in rows])
        self._phase = np.array([r[5] for r in rows])
        self._seg = np.array([r[6] for r in rows])
        self._track = np.array([r[7] for r in rows])
        self.yaw0 = yaw0
        self.att_amp = np.deg2rad(opts.attitude.amplitudes_deg)
        self.att_w = 2 * np.pi / np.asarray(opts.attitude.periods_s)
        self.att_phi = rng.uniform(0, 2 * np.pi, 3)
        self.waves = waves
        self.heave_A = np.asarray(waves.heave_amplitudes_m, float)
        self.heave_w = 2 * np.pi / np.asarray(waves.heave_periods_s, float)
        self.heave_phi = rng.uniform(0, 2 * np.pi, len(self.heave_A))
        self.meta = dict(meta, yaw0_rad=yaw0, attitude_phases_rad=self.att_phi.tolist(),
                         heave_phases_rad=self.heave_phi.tolist(),
                         heave_amplitudes_m=self.heave_A.tolist(),
                         heave_periods_s=list(waves.heave_periods_s),
                         dock_tilt_deg=waves.tilt_deg, dock_yaw_rate_deg_s=waves.yaw_rate_deg_s)

    def _index(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(self._t0, t, side="right") - 1, 0, len(self._t0) - 1)
        tau = np.clip((t - self._t0[i]) / self._T[i], 0.0, 1.0)
        return i, tau

    def heave(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dock heave z_WD(t) [m] and its first two time derivatives; zero at t = 0."""
        arg = t[:, None] * self.heave_w + self.heave_phi
        A, w = self.heave_A, self.heave_w
        z = (A * (np.sin(arg) - np.sin(self.heave_phi))).sum(axis=1)
        return z, (A * w * np.cos(arg)).sum(axis=1), -(A * w * w * np.sin(arg)).sum(axis=1)

    def dock(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dock pose in W: p_WD (N, 3) [m], R_WD (N, 3, 3); identity at t = 0."""
        t = np.asarray(t, float)
        p = np.zeros((len(t), 3))
        p[:, 2] = self.heave(t)[0]
        w = 2 * np.pi / self.waves.tilt_period_s
        a = np.deg2rad(self.waves.tilt_deg)
        rpy = np.column_stack([a * np.sin(w * t), a * np.sin(0.77 * w * t),
                               np.deg2rad(self.waves.yaw_rate_deg_s) * t])
        return p, rpy_to_matrix_batch(rpy)

    def vehicle(self, t: np.ndarray) -> VehicleState:
        """Vehicle state at times t [s]: position, velocity, acceleration in W, attitude, rates."""
        t = np.asarray(t, float)
        i, tau = self._index(t)
        f, f1, f2 = _profile(self._code[i], tau)
        T = self._T[i][:, None]
        d = self._d[i]
        p = self._p0[i] + d * f[:, None]
        v = d * (f1[:, None] / T)
        a = d * (f2[:, None] / T**2)
        # Dock-heave tracking: weight w = 0 (none), min-jerk blend-in (1), or 1 (2).
        track = self._track[i]
        if np.any(track) and len(self.heave_A):
            mj = _profile(np.full_like(track, MINJERK), tau)
            Ti = self._T[i]
            w = np.where(track == 2, 1.0, np.where(track == 1, mj[0], 0.0))
            w1 = np.where(track == 1, mj[1] / Ti, 0.0)
            w2 = np.where(track == 1, mj[2] / Ti**2, 0.0)
            z, z1, z2 = self.heave(t)
            p[:, 2] += w * z
            v[:, 2] += w1 * z + w * z1
            a[:, 2] += w2 * z + 2 * w1 * z1 + w * z2
        arg = t[:, None] * self.att_w + self.att_phi
        rpy = self.att_amp * np.sin(arg)
        rpy[:, 2] += self.yaw0
        rate = self.att_amp * self.att_w * np.cos(arg)
        cr, sr = np.cos(rpy[:, 0]), np.sin(rpy[:, 0])
        cp, sp = np.cos(rpy[:, 1]), np.sin(rpy[:, 1])
        dr, dp, dy = rate.T
        omega = np.column_stack([dr - dy * sp, dp * cr + dy * sr * cp, -dp * sr + dy * cr * cp])
        return VehicleState(p, v, a, rpy_to_matrix_batch(rpy), omega)

    def labels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(segment index or -1, phase code into PHASES) at times t [s]."""
        i, _ = self._index(np.asarray(t, float))
        seg = np.where(np.asarray(t) < self.duration_s, self._seg[i], -1)
        return seg.astype(np.int32), self._phase[i].astype(np.int8)

    def phase_intervals(self) -> list[tuple[str, float, float]]:
        """(phase name, start s, end s) of consecutive phases up to the path's end."""
        out: list[tuple[str, float, float]] = []
        for t0, T, ph in zip(self._t0[:-1], self._T[:-1], self._phase[:-1]):
            name = PHASES[ph]
            if out and out[-1][0] == name:
                out[-1] = (name, out[-1][1], t0 + T)
            else:
                out.append((name, float(t0), float(t0 + T)))
        return out


def _facing(p: np.ndarray) -> float:
    """Yaw that points body x from p horizontally towards the beacon."""
    return float(np.arctan2(-p[1], -p[0]))


def build_trajectory(scenario: str, opts: ScenarioOptions, rng: np.random.Generator,
                     duration_s: float | None = None) -> Trajectory:
    """Trajectory of ``scenario`` (one of :data:`SCENARIOS`); see the module docstring."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; use one of {SCENARIOS}")
    v = opts.speed_m_s
    track = 0
    waves = opts.waves if opts.waves is not None else (Waves() if scenario == "docking" else NO_WAVES)
    if scenario in ("static", "range") and waves.heave_amplitudes_m:
        track = 2  # the grid is fixed to the dock: follow its heave
    meta: dict = {"scenario": scenario}
    if scenario == "static":
        c = np.asarray(STATIC_CENTRE)
        pts = [c + [0.1 * (ix - 1.5), 0.1 * ((iy if ix % 2 == 0 else 3 - iy) - 1.5), 0.0]
               for ix in range(4) for iy in range(4)]
        b = _Builder(pts[0], v)
        for k, q in enumerate(pts):
            b.move(q, "transit", track=track)
            b.hold(opts.dwell_s, "transit", seg=k, track=track)
        meta["points_D"] = np.round(pts, 6).tolist()
        yaw0 = _facing(c)
    elif scenario == "range":
        az, el = np.deg2rad(RANGE_AZ_EL_DEG)
        u = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        dists = np.round(np.arange(1.5, 0.25, -0.1), 3)
        pts = [dd * u for dd in dists]
        b = _Builder(pts[0], v)
        for k, q in enumerate(pts):
            b.move(q, "transit", track=track)
            b.hold(opts.dwell_s, "transit", seg=k, track=track)
        meta["points_D"] = np.round(pts, 6).tolist()
        meta["distances_m"] = dists.tolist()
        yaw0 = _facing(u)
    elif scenario == "dynamic":
        a_pt, b_pt = (np.asarray(x) for x in DYNAMIC_LINE)
        b = _Builder(a_pt, v)
        b.hold(5.0, "transit")
        ends = [b_pt, a_pt]
        k = 0
        while True:
            b.line(ends[k % 2], v, "transit")
            k += 1
            if duration_s is None or b.t >= duration_s:
                break
        meta["line_W"] = [a_pt.tolist(), b_pt.tolist()]
        yaw0 = _facing(0.5 * (a_pt + b_pt))
    elif scenario == "wander":
        b = _Builder(_wander_point(rng), v)
        b.hold(3.0, "transit")
        first = b.p.copy()
        T = 60.0 if duration_s is None else duration_s
        while True:
            wp = _wander_point(rng)
            if _chord_distance(b.p, wp) < WANDER_RANGE_M[0] - 0.05:
                continue  # the straight move would pass next to the beacon
            t_move = _move_s(float(np.linalg.norm(wp - b.p)), v)
            if b.t + t_move > T:
                break
            b.move(wp, "transit")
            b.hold(min(float(rng.uniform(0.0, 3.0)), T - b.t), "transit")
        b.hold(T - b.t, "transit")
        meta["start_W"] = first.tolist()
        yaw0 = _facing(first)
    else:
        az = np.deg2rad(opts.azimuth_deg)
        u = np.array([np.cos(az), np.sin(az), 0.0])
        hs = 1.4 * u
        below = hs + [0.0, 0.0, -0.5]
        final = opts.contact_offset_m * u + [0.0, 0.0, -0.5]
        contact = opts.contact_offset_m * u + [0.0, 0.0, -opts.contact_below_m]
        b = _Builder(hs, v)
        b.hold(opts.handshake_s, "handshake")
        b.move(below, "descent")
        while duration_s is not None:
            ang = az + rng.uniform(-1.0, 1.0)
            rad = rng.uniform(0.4, 1.3)
            wp = np.array([rad * np.cos(ang), rad * np.sin(ang), -0.5])
            t_move = _move_s(float(np.linalg.norm(wp - b.p)), v)
            tail = _docking_tail_s(wp, v, final, contact)
            if b.t + t_move + tail + 1.0 > duration_s:
                break
            b.move(wp, "approach")
            b.hold(min(5.0, duration_s - b.t - tail), "approach")
        if duration_s is not None:
            b.hold(duration_s - b.t - _docking_tail_s(b.p, v, final, contact), "approach")
        b.move(final, "approach")
        b.hold(2.0, "approach")
        b.move(contact, "rise", vmax=0.05, track=1)
        b.hold(5.0, "rise", track=2)
        meta.update(handshake_W=hs.tolist(), contact_W=contact.tolist(), azimuth_deg=opts.azimuth_deg)
        yaw0 = float(az + np.pi)
    return Trajectory(b, yaw0, opts, waves, rng, meta)


def _wander_point(rng: np.random.Generator) -> np.ndarray:
    """A random point in W with |p| in WANDER_RANGE_M and z in WANDER_Z_M [m]."""
    while True:
        p = rng.uniform([-1.2, -1.2, WANDER_Z_M[0]], [1.2, 1.2, WANDER_Z_M[1]])
        if WANDER_RANGE_M[0] <= np.linalg.norm(p) <= WANDER_RANGE_M[1]:
            return p


def _chord_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Closest distance [m] of the segment a -> b to the beacon (the origin)."""
    d = b - a
    u = float(np.clip(-(a @ d) / max(float(d @ d), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(a + u * d))


def _move_s(L: float, vmax: float) -> float:
    """Duration of a minimum-jerk move of length L [m]: peak speed 1.875 L/T <= vmax and
    peak acceleration 5.77 L/T^2 <= ACCEL_MAX, at least 2 s, rounded up to 0.1 s."""
    T = max(1.875 * L / vmax, np.sqrt(5.774 * L / ACCEL_MAX), 2.0)
    return float(np.ceil(10.0 * T - 1e-9) / 10.0)


def _docking_tail_s(start: np.ndarray, vmax: float, final: np.ndarray, contact: np.ndarray) -> float:
    """Duration of the final approach + rise from ``start`` (dry run of the same segments)."""
    tmp = _Builder(start, vmax)
    tmp.move(final, "approach")
    tmp.hold(2.0, "approach")
    tmp.move(contact, "rise", vmax=0.05)
    tmp.hold(5.0, "rise")
    return tmp.t
