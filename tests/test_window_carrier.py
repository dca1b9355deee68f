"""The window-rate carrier tracker (Kalman phase/frequency with the reference as input)
against the fixed-bandwidth loop, on synthetic windows with a known carrier."""

from __future__ import annotations

import numpy as np

from emfusion.config import load_config
from emfusion.frontend.pipeline import WINDOW_TRACKER
from emfusion.frontend.signs import CarrierSignTracker
from emfusion.frontend.window_carrier import WindowCarrierTracker
from emfusion.physics.dipole import dipole_field

CFG = load_config()
MOMENTS = CFG.beacon.moments
DT = 0.5  # window spacing [s]
R0 = np.array([0.9, -0.8, 0.3])  # handshake position [m]
T0 = 1_700_000_000_000_000_000


def windows(n, dw, sigma, psi_fn, seed=0):
    """n windows: Z_i = b_i e^{i (phi_i(t) - psi_i(t))} + complex noise (E|n|^2 = sigma^2 per
    component); phi_i = phi0_i + dw_i t. Returns t_ns, Z, psi, the true residual phase."""
    rng = np.random.default_rng(seed)
    b = np.stack([dipole_field(R0[None], m)[0] for m in MOMENTS])  # (3, 3) signed
    t = np.arange(n) * DT
    phi = rng.uniform(-np.pi, np.pi, 3)[None] + np.asarray(dw)[None] * t[:, None]
    psi = psi_fn(t)
    res = phi - psi
    noise = (rng.normal(size=(n, 3, 3)) + 1j * rng.normal(size=(n, 3, 3))) * sigma / np.sqrt(2)
    Z = b[None] * np.exp(1j * res)[:, :, None] + noise
    return T0 + (t * 1e9).astype(np.int64), Z, psi, res


def run(tracker, t_ns, Z, psi, sigma, kalman):
    out = []
    tracker.handshake(R0, int(t_ns[0]))
    for k in range(len(t_ns)):
        if kalman:
            tracker.update(Z[k], int(t_ns[k]), psi_c=psi[k], noise_var=np.full((3, 3), sigma**2))
        else:
            tracker.update(Z[k], int(t_ns[k]))
        out.append(tracker.carrier_phase.copy())
    return np.array(out)


def phase_error_deg(est, res):
    """|error| (N, 3) [deg] modulo pi (the sign is the tracker's handshake business)."""
    return np.degrees(np.abs(np.angle(np.exp(2j * (est - res))) / 2))


def lagged_psi(dw, start_s=5.0, lag_s=1.0):
    """The lock-in tracker's psi: flat while its filters settle, then the carrier delayed
    by the low-pass lag (a step of dw (start - lag) and the true slope)."""
    dw = np.asarray(dw)
    return lambda t: np.where(t[:, None] < start_s, 0.0, dw[None] * (t[:, None] - lag_s))


def test_acquires_a_frequency_offset_the_fixed_loop_trails():
    # 0.5 % at 16 / 20 / 25 Hz; SNR |b| / sigma ~ 30-100 at 1.2 m
    dw = 2 * np.pi * 0.005 * np.array([-16.0, 20.0, 25.0])
    sigma = 2e-3 * np.linalg.norm(dipole_field(R0[None], MOMENTS[0])[0])
    t_ns, Z, psi, res = windows(80, dw, sigma, lagged_psi(dw))
    kf = phase_error_deg(run(WindowCarrierTracker(MOMENTS, sigma, WINDOW_TRACKER), t_ns, Z, psi,
                             sigma, True), res)
    fixed = phase_error_deg(run(CarrierSignTracker(MOMENTS, sigma, WINDOW_TRACKER), t_ns, Z, psi,
                                sigma, False), res)
    settled = np.arange(len(t_ns)) * DT >= 2.0
    assert kf[settled].max() < 3.0, kf[settled].max(axis=0)  # through the psi step at 5 s too
    assert fixed[settled].max() > 20.0  # the fixed 0.05 Hz loop trails the ramp


def test_reported_phase_variance_covers_the_error():
    # steady state, moderate SNR: the filter's theta variance P00 matches its error
    dw = 2 * np.pi * 0.003 * np.array([16.0, -20.0, 25.0])
    b = np.linalg.norm(np.stack([dipole_field(R0[None], m)[0] for m in MOMENTS]), axis=1)
    sigma = b.min() / 8.0  # SNR 8-20 per window
    t_ns, Z, psi, res = windows(3000, dw, sigma, lagged_psi(dw), seed=3)
    tr = WindowCarrierTracker(MOMENTS, sigma, WINDOW_TRACKER)
    tr.handshake(R0, int(t_ns[0]))
    e2, p = [], []
    for k in range(len(t_ns)):
        tr.update(Z[k], int(t_ns[k]), psi_c=psi[k], noise_var=np.full((3, 3), sigma**2))
        if k >= 100:
            e = np.angle(np.exp(1j * (tr.theta - 2 * res[k])))
            e2.append(e**2)
            p.append(tr.P[:, 0, 0])
    nees = np.mean(np.array(e2) / np.array(p), axis=0)
    assert np.all((nees > 0.7) & (nees < 1.4)), nees


def test_signs_and_projection_follow_the_handshake():
    # the projection Re(Z e^{-i phi_c}) returns the signed dipole field after the handshake
    dw = np.zeros(3)
    sigma = 1e-3 * np.linalg.norm(dipole_field(R0[None], MOMENTS[0])[0])
    t_ns, Z, psi, _ = windows(20, dw, sigma, lambda t: np.zeros((len(t), 3)), seed=5)
    tr = WindowCarrierTracker(MOMENTS, sigma, WINDOW_TRACKER)
    phi = run(tr, t_ns, Z, psi, sigma, True)
    b = np.stack([dipole_field(R0[None], m)[0] for m in MOMENTS])
    v = np.real(Z[-1] * np.exp(-1j * phi[-1])[:, None])
    np.testing.assert_allclose(v, b, atol=5 * sigma)
