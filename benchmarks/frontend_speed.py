"""Front-end benchmark: throughput of the lock-in chain and its statistics.

Run: ``python benchmarks/frontend_speed.py`` (writes benchmarks/frontend.md). One core:
BLAS/OpenMP threads are pinned to 1 before NumPy is imported.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import platform
import time
from pathlib import Path

import numpy as np

from emfusion.config import load_config
from emfusion.frontend.attitude import handshake_rotations
from emfusion.frontend.demodulator import demodulate_windows
from emfusion.frontend.lockin import LockIn, lockin_batch
from emfusion.frontend.theory import chain_theory
from emfusion.physics.beacon import coil_fields
from emfusion.physics.magnetometer import digitise, excitation

CFG = load_config()
FS, DUR = 200.0, 600.0
T0 = 1_700_000_000_123_456_789
PHASES = np.array([0.3, 1.0, -2.0])


def dive(freq_scale=1.0, seed=0, beacon=True):
    rng = np.random.default_rng(seed)
    n = int(DUR * FS)
    t_ns = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    t = (t_ns - T0) * 1e-9
    B = coil_fields(np.array([[0.8, 0.5, 0.3]]), CFG.beacon)[0]
    b = np.asarray(CFG.magnetometer.earth_field_tesla) + rng.normal(0, 2e-7, (n, 3))
    if beacon:
        b = b + excitation(t, 2 * np.pi * CFG.beacon.frequencies_hz * freq_scale, PHASES) @ B
    b, _ = digitise(b, CFG.magnetometer.resolution_tesla, CFG.magnetometer.range_tesla)
    return t_ns, b, B * np.exp(1j * PHASES)[:, None]


def best_of(fn, k=3):
    ts = []
    for _ in range(k):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def main() -> None:
    th = chain_theory(CFG)
    t_ns, b, ztrue = dive(1 - 0.006)
    n = len(t_ns)
    gyro = np.tile([0.0, 0.0, 0.01], (n, 1))
    R = handshake_rotations(t_ns, t_ns, gyro, np.eye(3), int(t_ns[0]))

    def streamed(chunk):
        li = LockIn(CFG, fs_hz=FS, track=True)
        for k in range(0, n, chunk):
            li.push(t_ns[k:k + chunk], b[k:k + chunk], R[k:k + chunk])

    rows = [
        ("lock-in batch (band-pass, rotation, 3 coils, tracking)",
         best_of(lambda: lockin_batch(CFG, t_ns, b, R, fs_hz=FS, track=True))),
        ("lock-in batch, no tracking", best_of(lambda: lockin_batch(CFG, t_ns, b, R, fs_hz=FS,
                                                                    track=False))),
        ("lock-in streaming, 20-sample chunks (10 Hz pushes)", best_of(lambda: streamed(20), 1)),
        ("lock-in streaming, 1-sample pushes (first 60 s, scaled)",
         10 * best_of(lambda: _one_by_one(t_ns[:12000], b[:12000], R[:12000]), 1)),
        ("gyro integration + interpolation to mag stamps",
         best_of(lambda: handshake_rotations(t_ns, t_ns, gyro, np.eye(3), int(t_ns[0])))),
        ("windowed LS demodulator (0.5 s windows)",
         best_of(lambda: demodulate_windows(CFG, t_ns, b, R, t0_ns=T0))),
    ]
    # statistics
    t2, b2, z2 = dive(1.0, seed=1)
    out = lockin_batch(CFG, t2, b2, fs_hz=FS, track=False, t0_ns=T0)
    e = (out.z - z2[None])[int(10 * FS):]
    measured = float(np.sqrt(np.mean(np.concatenate([e.real.ravel(), e.imag.ravel()]) ** 2)))
    t3, b3, _ = dive(1.0, seed=2, beacon=False)
    o3 = lockin_batch(CFG, t3, b3, fs_hz=FS, track=False, t0_ns=T0)
    z3 = o3.z[int(10 * FS):]
    x = np.concatenate([z3.real.reshape(len(z3), -1), z3.imag.reshape(len(z3), -1)], 1)
    blk = int(10 * FS)
    means = x[: len(x) // blk * blk].reshape(-1, blk, x.shape[1]).mean(1)
    looks = float(np.var(x) / (np.mean(means**2) * 10.0))
    trk = lockin_batch(CFG, t_ns, b, fs_hz=FS, track=True, t0_ns=T0)
    keep = (np.arange(n) > 30 * FS) & trk.valid
    tt = (trk.t_ns[keep] - T0) * 1e-9
    track_rows = []
    for i in range(3):
        c = int(np.argmax(np.abs(ztrue[i])))
        zc = trk.z_tracked[keep][:, i, c]
        ph = np.angle(zc * np.sign(zc[0].real))
        slope = np.polyfit(tt, ph, 1)[0]
        f_true = CFG.beacon.frequencies_hz[i] * (1 - 0.006)
        track_rows.append((i + 1, f_true, float(trk.freq_hz[keep][:, i].mean()),
                           float(np.std(ph)), float(slope * (tt[-1] - tt[0])),
                           float(np.max(np.abs(ph)))))
    d = demodulate_windows(CFG, t2, b2, t0_ns=T0)
    ed = d.z - z2[None]
    err = np.stack([ed.real, ed.imag], -1)
    nees = float(np.einsum("wcai,wcaij,wcaj->", err, np.linalg.inv(d.cov_coil), err) / err[..., 0].size)
    write_report(th, rows, n, measured, looks, track_rows, nees)


def _one_by_one(t_ns, b, R):
    li = LockIn(CFG, fs_hz=FS, track=True)
    for k in range(len(t_ns)):
        li.push(t_ns[k:k + 1], b[k:k + 1], R[k:k + 1])


def write_report(th, rows, n, measured, looks, track_rows, nees) -> None:
    dur = n / FS
    lines = [
        "# Front-end benchmark (lock-in chain)", "",
        (f"Machine: {platform.processor() or platform.machine()}, Python "
        f"{platform.python_version()}, NumPy {np.__version__}, one thread. "
        f"Data: {dur:.0f} s of 200 Hz magnetometer ({n} samples), 3 coils, static at "
        "(0.8, 0.5, 0.3) m, 2 mG noise, 1.5 mG quantisation, 0.6 % frequency error."),
        "Generated by `python benchmarks/frontend_speed.py`.", "",
        "## Throughput", "", "| stage | time for 10 min [s] | x real time |", "|---|---:|---:|",
    ]
    lines += [f"| {name} | {t:.3f} | {dur / t:.0f} |" for name, t in rows]
    lines += ["", ("Requirement: >= 200x real time (10 min in <= 3 s) including band-pass and "
              "rotation."), "", "## Chain theory (from the filter coefficients)", "",
              "| quantity | value |", "|---|---:|",
              f"| LPF group delay at DC | {th.group_delay_dc_s:.3f} s |",
              (f"| step settling to 5 % / 1 % | {th.settling_5pct_s:.2f} s / "
              f"{th.settling_1pct_s:.2f} s |"),
              f"| equivalent noise bandwidth | {th.enbw_hz:.4f} Hz |",
              f"| independent looks per second (2 ENBW) | {th.looks_per_s:.3f} /s |",
              f"| same, measured on a noise-only simulation (10 s block means) | {looks:.3f} /s |",
              f"| lag where |rho| < 0.05 | {th.decorrelation_s:.2f} s |",
              f"| X/Y output noise std, predicted | {th.xy_noise_std_t * 1e7:.4f} mG |",
              (f"| X/Y output noise std, measured (static 10 min, 18 channels) | "
              f"{measured * 1e7:.4f} mG |"),
              "| band-pass gain at 16 / 20 / 25 Hz | " + ", ".join(
                  f"{abs(h):.3f} at {np.degrees(np.angle(h)):+.1f} deg" for h in th.bandpass_gain)
              + " |",
              f"| windowed LS demodulator NEES per (Re, Im) pair (expect 2.04) | {nees:.3f} |",
              "", "## Frequency tracking (0.6 % below nominal, 10 min static)", "",
              ("Phase = arg of the strongest component after de-rotation by the tracked carrier "
              "phase, after a 30 s acquisition."), "",
              ("| coil | true f [Hz] | tracked f [Hz] | phase std [rad] | drift over 9.5 min "
              "[rad] | max abs phase [rad] |"), "|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {i} | {ft:.4f} | {fh:.5f} | {s:.4f} | {dr:+.4f} | {mx:.3f} |"
              for i, ft, fh, s, dr, mx in track_rows]
    Path(__file__).with_name("frontend.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
