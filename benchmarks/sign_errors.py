"""Sign-error rates of the paper's phase-sign logic and the carrier-phase tracker.

Synthetic lock-in outputs Z (N, 3, 3) in the handshake frame (= D): the dipole fields of
the paper's beacon along a path, times each coil's carrier phasor e^{i phi_i(t)}, passed
through the lock-in's causal 4th-order 0.4 Hz Butterworth low-pass (the lag), plus the
lock-in's output noise (white magnetometer noise demodulated and low-passed the same way).
Truth is the sign of the low-passed true component (what the lock-in carries); errors are
counted where |truth| > 3 noise std ("significant"), and also over all samples.

Run: python benchmarks/sign_errors.py  ->  benchmarks/signs.md
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np
from scipy.signal import butter, lfilter, lfilter_zi

from emfusion.config import load_config
from emfusion.frontend.sectors import octant_sector
from emfusion.frontend.signs import (
    CarrierSignTracker,
    PaperSignTracker,
    lockin_noise_std,
    track_batch,
)
from emfusion.geometry import rpy_to_matrix
from emfusion.physics.dipole import dipole_field

FS = 200.0


def waypoint_path(points, speed=0.1, dwell_s=5.0, fs=FS):
    """Piecewise-linear path through points (m) at speed (m/s), dwelling dwell_s at the start."""
    pts = np.asarray(points, dtype=float)
    segs = [np.repeat(pts[:1], int(dwell_s * fs), axis=0)]
    for a, b in itertools.pairwise(pts):
        n = max(2, int(np.linalg.norm(b - a) / speed * fs))
        segs.append(a + (b - a) * (np.arange(n)[:, None] / n))
    segs.append(pts[-1:])
    return np.concatenate(segs)


def handshake_path(fs=FS, seed=0):
    """Hover at 1.4 m with z ~ 0 (heave +-3 cm), then descend 0.5 m and approach."""
    t = np.arange(int(40 * fs)) / fs
    hover = np.column_stack([np.full_like(t, 1.30), np.full_like(t, 0.52),
                             0.005 + 0.03 * np.sin(2 * np.pi * t / 8.0)])
    rest = waypoint_path([hover[-1], [1.30, 0.52, -0.5], [0.05, 0.52, -0.5], [0.05, 0.03, -0.5]],
                         dwell_s=0.0, fs=fs)
    return np.concatenate([hover, rest])


PATHS = {
    # each leg crosses one coordinate plane (x = 0, y = 0, z = 0, then x = 0 again)
    "planes": lambda: waypoint_path([[0.5, 0.35, 0.3], [-0.5, 0.35, 0.3], [-0.5, -0.35, 0.3],
                                     [-0.5, -0.35, -0.3], [0.5, -0.35, -0.3]]),
    # vertical leg crosses the z- and x-cones twice each, the y leg the y-cone twice
    "cones": lambda: waypoint_path([[0.45, 0.15, 0.7], [0.45, 0.15, -0.7], [0.2, 0.15, -0.7],
                                    [0.2, 0.7, -0.7], [0.2, -0.7, -0.7]]),
    "handshake z~0": handshake_path,
}


def synth_lockin(r, moments, phases, mag_noise, freq_err_hz=0.0, noise_scale=None, seed=0,
                 lowpass_hz=0.4, order=4, fs=FS):
    """Lock-in outputs Z (N, n, 3), low-passed true signed amplitudes (N, n, 3), true (N, n, 3)."""
    rng = np.random.default_rng(seed)
    n = len(r)
    a = np.stack([dipole_field(r, m) for m in moments], axis=1)
    t = np.arange(n) / fs
    phi = np.asarray(phases)[None, :] + 2 * np.pi * np.atleast_1d(freq_err_hz)[None, :] * t[:, None]
    b, c = butter(order, lowpass_hz, fs=fs)
    zi = lfilter_zi(b, c)

    def lp(x):
        return lfilter(b, c, x, axis=0, zi=zi[:, None, None] * x[:1])[0]

    z = lp(a * np.exp(1j * phi)[:, :, None])
    a_lp = lp(a)
    s = np.sqrt(2.0) * mag_noise * (np.ones(n) if noise_scale is None else noise_scale)
    white = (rng.normal(size=a.shape) + 1j * rng.normal(size=a.shape)) * s[:, None, None]
    z = z + lfilter(b, c, white, axis=0)
    return z, a_lp, a


def run_lengths(mask):
    """Longest run of True in a 1-D boolean array."""
    if not mask.any():
        return 0
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return int(np.max(np.flatnonzero(d == -1) - np.flatnonzero(d == 1)))


def evaluate(series, truth, sigma, start):
    """Error rates (significant, overall) and max error run [s] after sample start."""
    v = series.vectors[start:]
    tr = truth[start:]
    sig = np.abs(tr) > 3 * sigma
    err = np.sign(v) != np.sign(tr)
    e_sig = err & sig
    runs = max(run_lengths(e_sig[:, i, j]) for i in range(3) for j in range(3))
    return e_sig.sum() / max(sig.sum(), 1), err.mean(), runs / FS


def lockin_delay_samples(lowpass_hz=0.4, order=4, fs=FS):
    """DC group delay of the lock-in low-pass (centroid of its impulse response), samples."""
    imp = np.zeros(int(20 * fs))
    imp[0] = 1.0
    h = lfilter(*butter(order, lowpass_hz, fs=fs), imp)
    return round(float(np.sum(np.arange(len(h)) * h) / np.sum(h)))


def sector_accuracy(series, r, start, margin=0.05):
    """Fraction right against the octant of r delayed by the lock-in's group delay."""
    lag = lockin_delay_samples()
    rl = np.concatenate([np.repeat(r[:1], lag, axis=0), r[:-lag]])[start:]
    ok = np.all(np.abs(rl) > margin, axis=1)
    return float(np.mean(series.sector[start:][ok] == octant_sector(rl[ok])))


def scenario(name, beacon, mag_noise, sigma, freq_err_hz, noise_scale_fn, seed, rot=None):
    r = PATHS[name]()
    rng = np.random.default_rng(seed + 100)
    phases = rng.uniform(-np.pi, np.pi, 3)
    ns = None if noise_scale_fn is None else noise_scale_fn(len(r))
    z, a_lp, _ = synth_lockin(r, beacon.moments, phases, mag_noise, freq_err_hz, ns, seed)
    if rot is not None:  # handshake frame misaligned from D
        z, a_lp = z @ rot.T, a_lp @ rot.T
    t_ns = (np.arange(len(r)) * (1e9 / FS)).astype(np.int64) + 1_700_000_000_000_000_000
    h = int(5 * FS)
    r0 = r[h] + rng.normal(0, 0.03, 3)  # camera handshake position with 3 cm error
    out = {}
    for label, cls in (("paper", PaperSignTracker), ("carrier", CarrierSignTracker)):
        trk = cls(beacon.moments, sigma)
        trk.handshake(r0, t_ns[h])
        t0 = time.perf_counter()
        s = track_batch(trk, z, t_ns)
        dt = time.perf_counter() - t0
        slips = getattr(trk, "slips_corrected", 0)
        out[label] = (*evaluate(s, a_lp, sigma, h), sector_accuracy(s, r, h), dt / len(r) * 1e6,
                      slips)
    sig = np.abs(a_lp[h:]) > 3 * sigma
    crossings = int(np.sum(np.abs(np.diff(np.sign(a_lp[h:]), axis=0)) > 0))
    return out, sig.mean(), crossings, len(r) / FS


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("signs.md")))
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args(argv)
    cfg = load_config()
    mag = cfg.magnetometer.noise_std_tesla
    sigma = lockin_noise_std(mag, FS, cfg.frontend.lowpass_hz, cfg.frontend.lowpass_order)

    def burst(n):  # 30x noise for 4 s in the middle of the run
        s = np.ones(n)
        s[n // 2: n // 2 + int(4 * FS)] = 30.0
        return s

    rot = rpy_to_matrix(*np.radians([5.0, -5.0, 5.0]))
    conditions = [
        ("nominal (2 mG)", 0.0, None, None),
        ("noise x3", 0.0, lambda n: np.full(n, 3.0), None),
        ("freq. error 0.6 % untracked", np.array([0.096, 0.12, 0.15]), None, None),
        ("4 s noise burst x30", 0.0, burst, None),
        ("frame misaligned 5 deg rpy", 0.0, None, rot),
    ]
    rows = []
    for cname, ferr, nfn, rt in conditions:
        for pname in PATHS:
            acc = []
            for seed in range(args.seeds):
                acc.append(scenario(pname, cfg.beacon, mag, sigma, ferr, nfn, seed, rt))
            rows.append((cname, pname, acc))
            print(cname, pname, "done", file=sys.stderr)
    head = [
        "condition", "path", "significant", "crossings", "paper err@3s", "paper err all",
        "paper max run", "paper sector", "carrier err@3s", "carrier err all",
        "carrier max run", "carrier sector", "carrier slip fixes",
    ]
    lines = [
        "# Sign-error rates: paper phase logic vs carrier-phase tracker",
        "",
        (f"Generated by `benchmarks/sign_errors.py` ({args.seeds} seeds per row; random carrier "
         "phases; handshake at t = 5 s with 3 cm camera error). Lock-in noise std per "
         f"quadrature sigma = {sigma * 1e7:.3f} mG ({sigma:.3e} T) from 2 mG white noise and "
         "a 4th-order 0.4 Hz low-pass."),
        "",
        ("significant: fraction of components with |true| > 3 sigma; crossings: sign changes "
         "of the true components after the handshake; err@3s: sign errors where |true| > "
         "3 sigma; err all: over all samples after the handshake; max run: longest run of "
         "significant errors (s), worst seed; sector: fraction of samples (> 5 cm from every "
         f"plane) in the right octant, against r delayed by the lock-in's "
         f"{lockin_delay_samples() / FS:.2f} s group delay; slip fixes: cross-coil corrections."),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for cname, pname, acc in rows:
        p = np.array([a[0]["paper"] for a in acc])
        c = np.array([a[0]["carrier"] for a in acc])
        lines.append(
            f"| {cname} | {pname} | {np.mean([a[1] for a in acc]):.0%} | "
            f"{int(np.mean([a[2] for a in acc]))} | "
            f"{p[:, 0].mean():.2%} | {p[:, 1].mean():.2%} | {p[:, 2].max():.1f} | {p[:, 3].mean():.0%} | "
            f"{c[:, 0].mean():.2%} | {c[:, 1].mean():.2%} | {c[:, 2].max():.1f} | {c[:, 3].mean():.0%} | "
            f"{int(c[:, 5].sum())} |"
        )
    us = np.mean([a[0]["paper"][4] for _, _, acc in rows for a in acc])
    uc = np.mean([a[0]["carrier"][4] for _, _, acc in rows for a in acc])
    lines += ["", f"Cost per sample (Python update loop): paper {us:.0f} us, carrier {uc:.0f} us.", ""]
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
