"""Lock-in chain: filters, theory figures, gain correction, stamps, streaming == batch,
output noise vs theory, independent looks, frequency tracking, bad input, attitude."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from emfusion.config import load_config
from emfusion.frontend import lockin as L
from emfusion.frontend.attitude import integrate_gyro, interpolate_rotations, so3_exp_batch
from emfusion.frontend.bandpass import design_bandpass, design_lowpass, sos_response
from emfusion.frontend.theory import (
    autocorrelation,
    chain_theory,
    enbw_hz,
    group_delay_s,
    step_settling_s,
)
from emfusion.geometry import rot_z, so3_exp
from emfusion.physics.beacon import coil_fields
from emfusion.physics.magnetometer import digitise, excitation

CFG = load_config()
FS = 200.0
T0 = 1_700_000_000_123_456_789  # absolute stamps: float64 seconds would lose phase
R_POS = np.array([[0.8, 0.5, 0.3]])
PHASES = np.array([0.3, 1.0, -2.0])


def static_dive(duration_s, seed=0, freq_scale=1.0, noise=True, jitter_ns=0, beacon=True,
                t_ns=None):
    """Static magnetometer at R_POS: beacon + Earth field (+ 2 mG noise, quantised).

    Samples are taken at the true instants t_ns (default a 200 Hz grid, optionally
    jittered); without noise nothing is quantised (undithered 1.5 mG steps would dominate).
    """
    rng = np.random.default_rng(seed)
    if t_ns is None:
        n = int(duration_s * FS)
        t_ns = T0 + np.arange(n, dtype=np.int64) * 5_000_000
        if jitter_ns:
            t_ns = t_ns + rng.integers(-jitter_ns, jitter_ns + 1, n)
    n = len(t_ns)
    t = (t_ns - T0) * 1e-9
    B = coil_fields(R_POS, CFG.beacon)[0]
    f = CFG.beacon.frequencies_hz * freq_scale
    b = np.tile(np.asarray(CFG.magnetometer.earth_field_tesla), (n, 1))
    if beacon:
        b = b + excitation(t, 2 * np.pi * f, PHASES) @ B
    if noise:
        b = b + rng.normal(0.0, CFG.magnetometer.noise_std_tesla, (n, 3))
        mag = CFG.magnetometer
        b, _ = digitise(b, mag.resolution_tesla, mag.range_tesla)
    return t_ns, b, B * np.exp(1j * PHASES)[:, None]


def gappy_stamps(n, gaps):
    """200 Hz stamps with extra delays {index: ns} inserted before the given samples."""
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    for k, d in gaps.items():
        t[k:] += d
    return t


# ----------------------------------------------------------------- filters and theory
def test_bandpass_is_fourth_order_with_edges_at_15_and_25_hz():
    sos = design_bandpass(CFG.frontend, FS)
    _, p, _ = signal.sos2zpk(sos)
    assert len(p) == 4  # scipy N=2 band-pass = 4th order
    h = sos_response(sos, np.array([15.0, 20.0, 25.0]), FS)
    np.testing.assert_allclose(np.abs(h[[0, 2]]), 2**-0.5, atol=1e-9)
    # independent check of sos_response against scipy's sosfreqz
    _, hs = signal.sosfreqz(sos, worN=[15.0, 20.0, 25.0], fs=FS)
    np.testing.assert_allclose(h, hs, atol=1e-12)
    assert abs(np.degrees(np.angle(h[2])) + 90) < 1.0  # large phase shift at the 25 Hz coil


def test_lowpass_delay_settling_enbw_match_analog_butterworth():
    lp = design_lowpass(CFG.frontend, FS)
    wc, n = 2 * np.pi * CFG.frontend.lowpass_hz, CFG.frontend.lowpass_order
    tau_analog = sum(np.sin((2 * k - 1) * np.pi / (2 * n)) for k in range(1, n + 1)) / wc
    assert group_delay_s(lp, FS) == pytest.approx(tau_analog, rel=2e-3)  # 1.04 s
    assert tau_analog == pytest.approx(1.04, abs=0.01)
    b, a = signal.butter(n, wc, analog=True)
    ts = np.linspace(0, 20, 200001)
    _, y = signal.step((b, a), T=ts)
    settle = ts[np.nonzero(np.abs(y - 1) > 0.05)[0][-1] + 1]
    assert step_settling_s(lp, FS) == pytest.approx(settle, abs=0.01)  # ~2.7 s
    assert settle == pytest.approx(2.7, abs=0.1)
    enbw_analog = CFG.frontend.lowpass_hz * (np.pi / (2 * n)) / np.sin(np.pi / (2 * n))
    assert enbw_hz(lp, FS) == pytest.approx(enbw_analog, rel=2e-3)
    th = chain_theory(CFG)
    assert th.looks_per_s == pytest.approx(0.82, abs=0.01)
    assert 10.0 / th.looks_per_s == pytest.approx(12.2, abs=0.2)  # 10 Hz counts info ~12x


# ----------------------------------------------------------------- accuracy
def test_amplitude_and_phase_recovered_with_bandpass_gain_divided_out():
    t_ns, b, ztrue = static_dive(30.0, noise=False)
    out = L.lockin_batch(CFG, t_ns, b, track=False)
    z = out.z[out.valid][-200:].mean(axis=0)
    np.testing.assert_allclose(z, ztrue, atol=2e-3 * np.abs(ztrue).max())
    # the uncorrected 25 Hz coil would read 0.707 of its amplitude
    raw = z[2] * sos_response(out_bp := design_bandpass(CFG.frontend, FS), 25.0, FS)
    assert np.abs(raw).max() / np.abs(ztrue[2]).max() == pytest.approx(2**-0.5, rel=5e-3)
    assert out_bp.shape == (2, 6)
    # Eq. 16/17 views
    np.testing.assert_allclose(out.amplitude, np.abs(out.z))
    assert np.all(np.abs(out.phase_paper) <= np.pi / 2)


def test_stamps_rate_error_followed_and_jitter_not_doubled():
    """References follow the stamps (a 199.5 Hz sensor clock) but not per-sample jitter."""
    n = int(60 * FS)
    t_ns = T0 + (np.arange(n) * (1e9 / 199.5)).astype(np.int64)
    t_ns, b, ztrue = static_dive(0, noise=False, t_ns=t_ns)
    scale = np.abs(ztrue).max()
    good = L.lockin_batch(CFG, t_ns, b, track=False, fs_hz=FS, t0_ns=T0)
    count = T0 + np.arange(n, dtype=np.int64) * 5_000_000  # time from the sample count
    bad = L.lockin_batch(CFG, count, b, track=False, fs_hz=FS, t0_ns=T0)
    assert np.abs(good.z[-2000:] - ztrue).max() / scale < 0.02
    assert np.abs(bad.z[-2000:] - ztrue).max() / scale > 0.5
    # +-1 ms uniform sampling jitter (stamps = instants). The uniform-grid band-pass turns it
    # into noise of std A w sigma / sqrt(2) per sample: at 25 Hz, sigma = 0.58 ms, the X/Y
    # noise is 0.0058 A; raw-stamp references would add the jitter a second time.
    t_ns, b, ztrue = static_dive(30.0, noise=False, jitter_ns=1_000_000)
    err = {}
    for mem in (200.0, 1.0):  # smoothed stamps (default) / raw stamps
        o = L.lockin_batch(CFG, t_ns, b, track=False, fs_hz=FS, t0_ns=T0, stamp_memory=mem)
        err[mem] = np.abs(o.z[o.valid][-2000:] - ztrue).max() / scale
    assert err[200.0] < 5 * 0.0058 and err[200.0] < 0.8 * err[1.0]


# ----------------------------------------------------------------- streaming == batch
def test_streaming_chunks_equal_batch_with_rotation_tracking_and_bad_input():
    n = int(60 * FS)
    t_ns = gappy_stamps(n, {3000: 50_000_000, 6000: 3_000_000_000})  # bridged, reset
    t_ns, b, _ = static_dive(0, seed=3, freq_scale=0.994, t_ns=t_ns)
    b[1000] = np.nan
    b[2000:2003] = CFG.magnetometer.range_tesla
    t_ns[8000] = t_ns[7990]  # out of order
    R = rot_z(0.2) @ so3_exp_batch(np.outer(np.arange(n) * 1e-5, [0.1, 0.2, 1.0]))
    batch = L.lockin_batch(CFG, t_ns, b, R, fs_hz=FS, track=True)
    li = L.LockIn(CFG, fs_hz=FS, track=True)
    rng = np.random.default_rng(7)
    parts, k = [], 0
    while k < n:
        m = 1 if rng.random() < 0.3 else int(rng.integers(2, 700))
        parts.append(li.push(t_ns[k:k + m], b[k:k + m], R[k:k + m]))
        k += m
    s = L.LockInOutput.concatenate(parts)
    for f in ("z", "freq_hz", "carrier_phase"):
        np.testing.assert_allclose(getattr(s, f), getattr(batch, f), rtol=0, atol=1e-12 * (
            np.abs(getattr(batch, f)).max()))
    np.testing.assert_array_equal(s.flags, batch.flags)
    np.testing.assert_array_equal(s.decimate(10).t_ns, batch.decimate(10).t_ns)
    assert np.isfinite(batch.z).all()


# ----------------------------------------------------------------- bad input
def test_bad_input_is_flagged_and_bridged_without_nan():
    n = int(40 * FS)
    t_ns, b, ztrue = static_dive(0, noise=False, t_ns=gappy_stamps(n, {6000: 100_000_000}))
    b[4000:4003] = np.nan
    b[5000] = CFG.magnetometer.range_tesla
    t_ns[7000] = t_ns[6999]  # duplicate stamp
    out = L.lockin_batch(CFG, t_ns, b, track=False, fs_hz=FS)
    assert np.isfinite(out.z).all()
    assert out.flags[4000] & L.FLAG_NAN and out.flags[5000] & L.FLAG_SATURATED
    assert out.flags[6000] & L.FLAG_GAP and not out.flags[6000] & L.FLAG_RESET
    assert out.flags[7000] & L.FLAG_OUT_OF_ORDER
    np.testing.assert_array_equal(out.z[7000], out.z[6999])
    assert not out.valid[4001] and not out.valid[6001]
    assert out.flags[6001] & L.FLAG_SETTLING
    assert L.flag_names(out.flags[4000]) == ["nan", "settling"]
    # valid again after settling, and still right
    assert out.valid[-1]
    np.testing.assert_allclose(out.z[-1], ztrue, atol=5e-3 * np.abs(ztrue).max())
    # a long gap restarts the low-pass and flags the reason
    t2, b2, _ = static_dive(0, noise=False, t_ns=gappy_stamps(n, {6000: 5_000_000_000}))
    out2 = L.lockin_batch(CFG, t2, b2, track=False, fs_hz=FS)
    assert out2.flags[6000] & L.FLAG_RESET and not out2.valid[6000 + int(3 * FS)]


# ----------------------------------------------------------------- noise statistics
def test_output_noise_matches_theory_on_static_dive():
    th = chain_theory(CFG)
    t_ns, b, ztrue = static_dive(150.0, seed=5)
    out = L.lockin_batch(CFG, t_ns, b, track=False, fs_hz=FS)
    e = (out.z - ztrue[None])[int(10 * FS):]
    x = np.concatenate([e.real.reshape(len(e), -1), e.imag.reshape(len(e), -1)], axis=1)
    measured = np.sqrt(np.mean(x**2))
    # 18 channels x 140 s x 0.82 looks/s ~ 2070 independent looks: std of std ~ 1.6 %
    assert measured == pytest.approx(th.xy_noise_std_t, rel=0.07)


def test_independent_looks_per_second_in_simulation():
    """Variance of 10 s means of pure-noise lock-in outputs gives the looks per second."""
    th = chain_theory(CFG)
    t_ns, b, _ = static_dive(400.0, seed=6, beacon=False)
    out = L.lockin_batch(CFG, t_ns, b, track=False, fs_hz=FS)
    z = out.z[int(10 * FS):]
    x = np.concatenate([z.real.reshape(len(z), -1), z.imag.reshape(len(z), -1)], axis=1)
    blk = int(10 * FS)
    nb = len(x) // blk
    means = x[: nb * blk].reshape(nb, blk, -1).mean(axis=1)
    looks = np.var(x) / (np.mean(means**2) * 10.0)
    # 39 blocks x 18 channels = 700 block means: std of the variance ~ 5.3 %
    assert looks == pytest.approx(th.looks_per_s, rel=0.2)
    # consecutive 200 Hz outputs are nearly identical; 0.1 s apart (10 Hz) still rho > 0.95
    assert autocorrelation(design_lowpass(CFG.frontend, FS), FS, [0.1])[0] > 0.95


# ----------------------------------------------------------------- frequency tracking
def test_tracking_follows_0p6_percent_offset_for_ten_minutes():
    t_ns, b, ztrue = static_dive(600.0, seed=8, freq_scale=1 - 0.006)
    out = L.lockin_batch(CFG, t_ns, b, fs_hz=FS, track=True)
    keep = (np.arange(len(out)) > 30 * FS) & out.valid
    f_true = CFG.beacon.frequencies_hz * (1 - 0.006)
    np.testing.assert_allclose(out.freq_hz[keep].mean(0), f_true, atol=2e-4)
    zt = out.z_tracked[keep][::20]
    tt = (out.t_ns[keep][::20] - T0) * 1e-9
    for i in range(3):
        c = int(np.argmax(np.abs(ztrue[i])))
        ph = np.angle(zt[:, i, c] * np.sign(zt[0, i, c].real))  # overall sign is free
        assert np.max(np.abs(ph)) < 0.3  # no 180 deg flips, ever
        assert np.std(ph) < 0.06
        slope = np.polyfit(tt, ph, 1)[0]
        assert abs(slope * 570.0) < 0.05  # drift over the 10 minutes [rad]
        # every component keeps the sign of the true field (one overall sign per coil)
        s = np.sign(out.signed[keep][:, i] * np.sign(zt[0, i, c].real))
        np.testing.assert_array_equal(s[:, c], np.sign(np.abs(ztrue[i, c])))
    # without tracking the phase runs away (the paper's Fig. "phase_drift")
    raw = L.lockin_batch(CFG, t_ns[: int(120 * FS)], b[: int(120 * FS)], fs_hz=FS, track=False)
    ph = np.unwrap(np.angle(raw.z[int(10 * FS):, 0, 0]))
    assert abs(ph[-1] - ph[0]) > 2 * np.pi * 0.096 * 100


# ----------------------------------------------------------------- attitude
def test_gyro_integration_matches_sequential_and_rotation_into_handshake_frame():
    n = 4000
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    g = np.stack([0.1 * np.sin(np.arange(n) * 1e-3), np.full(n, 0.05), np.full(n, 0.3)], 1)
    R0 = rot_z(0.4)
    R = integrate_gyro(t, g, R0, t[1000])
    seq = R0.copy()
    for k in range(1000, 3000):
        seq = seq @ so3_exp(0.5 * (g[k] + g[k + 1]) * 0.005)
    np.testing.assert_allclose(R[3000], seq, atol=1e-12)
    seq = R0.copy()
    for k in range(999, 499, -1):
        seq = seq @ so3_exp(0.5 * (g[k] + g[k + 1]) * 0.005).T
    np.testing.assert_allclose(R[500], seq, atol=1e-12)
    Ri = interpolate_rotations(t[::4], R[::4], t[: 4 * (n // 4) - 3])
    np.testing.assert_allclose(Ri, R[: len(Ri)], atol=1e-6)
    # a yawing vehicle: rotated samples give the field in H
    t_ns, b, ztrue = static_dive(30.0, noise=False)
    yaw = np.arange(len(t_ns)) / FS * 0.1
    R_HM = np.stack([rot_z(a) for a in yaw])
    b_M = np.einsum("nji,nj->ni", R_HM, b)  # R_HM^T b_H
    out = L.lockin_batch(CFG, t_ns, b_M, R_HM, track=False, fs_hz=FS)
    np.testing.assert_allclose(out.z[-1], ztrue, atol=0.02 * np.abs(ztrue).max())


# ----------------------------------------------------------------- CLI
def test_cli_lockin_writes_foxglove_topics(tmp_path):
    from mcap_ros2.reader import read_ros2_messages

    from emfusion.cli import main
    from emfusion.dive import Dive, ImuSamples, MagSamples
    from emfusion.io.dive_mcap import write_dive

    t_ns, b, ztrue = static_dive(20.0, seed=9)
    n = len(t_ns)
    imu = ImuSamples(t_ns.copy(), np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1)))
    path, out = tmp_path / "dive.mcap", tmp_path / "lockin.mcap"
    write_dive(path, Dive(mag=MagSamples(t_ns, b), imu=imu))
    assert main(["lockin", str(path), "-o", str(out), "--init-position", "0.8,0.5,0.3",
                 "--init-yaw", "0"]) == 0
    topics: dict[str, list] = {}
    for m in read_ros2_messages(str(out)):
        topics.setdefault(m.channel.topic, []).append(m.ros_msg)
    assert {"/lockin/coil1/amplitude", "/lockin/coil3/signed", "/lockin/validity",
            "/lockin/frequency"} <= set(topics)
    amp = topics["/lockin/coil2/amplitude"]
    assert len(amp) == n // 10 and amp[-1].header.frame_id == "handshake"
    v = amp[-1].vector
    np.testing.assert_allclose([v.x, v.y, v.z], np.abs(ztrue[1]), atol=6e-8)  # ~4 sigma
    assert topics["/lockin/validity"][-1].vector.x == 1.0


def test_sos_filter_kernel_equals_public_sosfilt(monkeypatch):
    """SosFilter's direct kernel call (chunked, reset to a steady state) == the public
    scipy.signal.sosfilt path it falls back to, bit for bit."""
    from emfusion.frontend import bandpass
    from emfusion.frontend.bandpass import SosFilter

    assert bandpass._sosfilt is not None  # (this scipy has the kernel)
    sos = design_lowpass(CFG.frontend, FS)
    x = np.random.default_rng(4).normal(size=(700, 5))
    outs = []
    for kernel in (bandpass._sosfilt, None):
        monkeypatch.setattr(bandpass, "_sosfilt", kernel)
        f = SosFilter(sos, 5)
        f.reset(x[0])
        outs.append((np.concatenate([f.process(x[a:a + 123]) for a in range(0, 700, 123)]), f.zi))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
