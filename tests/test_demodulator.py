"""Windowed least-squares demodulator: statistics (NEES, independence, covariance vs
scatter), streaming == batch, stamps, no lag, validity flags."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import legendre

from emfusion.config import load_config
from emfusion.frontend import demodulator as D
from emfusion.frontend import windows as W
from emfusion.frontend.lockin import lockin_batch
from emfusion.geometry import rpy_to_matrix_batch
from emfusion.physics.beacon import coil_fields
from emfusion.physics.magnetometer import digitise, excitation

CFG = load_config()
FS = 200.0
T0 = 1_700_000_000_123_456_789
PHASES = np.array([0.3, 1.0, -2.0])
R_POS = np.array([0.8, 0.5, 0.3])


def dive(duration_s, seed=0, noise=True, jitter_ns=0, r_of_t=None):
    rng = np.random.default_rng(seed)
    n = int(duration_s * FS)
    t_ns = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    if jitter_ns:
        t_ns = t_ns + rng.integers(-jitter_ns, jitter_ns + 1, n)
    t = (t_ns - T0) * 1e-9
    r = np.tile(R_POS, (n, 1)) if r_of_t is None else r_of_t(t)
    B = coil_fields(r, CFG.beacon)  # (n, nc, 3)
    exc = excitation(t, 2 * np.pi * CFG.beacon.frequencies_hz, PHASES)
    b = np.einsum("nij,ni->nj", B, exc) + np.asarray(CFG.magnetometer.earth_field_tesla)
    if noise:
        b = b + rng.normal(0.0, CFG.magnetometer.noise_std_tesla, (n, 3))
        b, _ = digitise(b, CFG.magnetometer.resolution_tesla, CFG.magnetometer.range_tesla)
    return t_ns, b, B * np.exp(1j * PHASES)[None, :, None]


def test_covariance_consistent_and_windows_independent_on_static_dive():
    t_ns, b, ztrue = dive(300.0, seed=1)
    d = D.demodulate_windows(CFG, t_ns, b, t0_ns=T0)
    assert len(d) == 600 and d.valid.all()
    np.testing.assert_array_equal(d.t_ns, T0 + 250_000_000 + np.arange(600) * 500_000_000)
    e = d.z - ztrue[0][None]
    err = np.stack([e.real, e.imag], axis=-1)  # (W, nc, 3, 2)
    C = d.cov_coil
    nees = np.einsum("wcai,wcaij,wcaj->wca", err, np.linalg.inv(C), err)
    # residual-based sigma: NEES ~ 2 F(2, n-k), mean 2 (n-k)/(n-k-2) = 2.045 for n-k = 91;
    # 5400 values of variance ~4.4: std of the mean 0.03
    assert nees.mean() == pytest.approx(2 * 91 / 89, abs=0.12)
    # empirical scatter vs predicted variance, per real channel (600 windows: 6 % each)
    ratio = err.var(axis=0) / C[..., [0, 1], [0, 1]].mean(axis=0)
    assert ratio.mean() == pytest.approx(1.0, abs=0.05)
    assert np.all(np.abs(ratio - 1) < 0.3)
    # theory: var(X) = 2 s^2 / n for n samples of white noise of variance s^2
    mag = CFG.magnetometer
    s2 = mag.noise_std_tesla**2 + mag.resolution_tesla**2 / 12
    assert C[..., 0, 0].mean() == pytest.approx(2 * s2 / 100, rel=0.05)
    # consecutive windows uncorrelated: 18 channels x 599 pairs, std of rho ~ 0.01
    x = err.reshape(len(d), -1)
    rho = np.mean([np.corrcoef(x[:-1, j], x[1:, j])[0, 1] for j in range(x.shape[1])])
    assert abs(rho) < 0.04
    # ... unlike lock-in outputs 0.5 s apart
    li = lockin_batch(CFG, t_ns, b, track=False, fs_hz=FS, t0_ns=T0)
    y = (li.z - ztrue[0][None])[int(10 * FS)::100].real.reshape(-1, 9)
    rho_li = np.mean([np.corrcoef(y[:-1, j], y[1:, j])[0, 1] for j in range(9)])
    assert rho_li > 0.5


def test_streaming_equals_batch_with_bad_samples():
    t_ns, b, _ = dive(40.0, seed=2)
    b[500:520] = np.nan
    b[900] = CFG.magnetometer.range_tesla
    t_ns[2000] = t_ns[1990]
    t_ns[3000:] += 2_000_000_000  # gap: empty windows are skipped
    batch = D.demodulate_windows(CFG, t_ns, b, t0_ns=T0)
    dm = D.WindowedDemodulator(CFG, t0_ns=T0)
    rng = np.random.default_rng(3)
    parts, k = [], 0
    while k < len(t_ns):
        m = int(rng.integers(1, 300))
        parts.append(dm.push(t_ns[k:k + m], b[k:k + m]))
        k += m
    parts.append(dm.flush())
    s = W.WindowedDemod.concatenate(parts)
    np.testing.assert_array_equal(s.t_ns, batch.t_ns)
    np.testing.assert_allclose(s.z, batch.z, rtol=0, atol=1e-12 * np.abs(batch.z).max())
    np.testing.assert_allclose(s.cov, batch.cov, rtol=0, atol=1e-12 * np.abs(batch.cov).max())
    np.testing.assert_array_equal(s.flags, batch.flags)
    w = np.floor_divide(np.array([510, 900, 1990]) * 5_000_000, 500_000_000)
    assert batch.flags[w[0]] & W.FLAG_DROPPED and batch.flags[w[1]] & W.FLAG_SATURATED
    # one clipped sample: dropped from its axes' fits, the window stays valid (per-axis saturation)
    assert batch.valid[w[1]] and batch.axes[w[1]].all() and batch.flags[w[2]] & W.FLAG_DROPPED
    assert np.isfinite(batch.z).all()


def test_jittered_stamps_and_rotating_background_are_exact():
    """Noise-free: every stamp used as is, the Earth-field background fitted away."""
    t_ns, b, ztrue = dive(5.0, noise=False, jitter_ns=1_000_000)
    t = (t_ns - T0) * 1e-9
    b = b + np.stack([3e-6 * t, -2e-6 * t**2, 1e-6 * np.sin(0.5 * t)], axis=1)
    d = D.demodulate_windows(CFG, t_ns, b, t0_ns=T0)
    np.testing.assert_allclose(d.z, np.broadcast_to(ztrue[0], d.z.shape),
                               atol=1e-4 * np.abs(ztrue).max())


def test_centre_stamp_has_no_lag_while_lockin_lags_a_second():
    v = np.array([-0.1, 0.0, 0.0])  # 0.1 m/s, from 1.4 m to 0.6 m of the beacon
    r0 = np.array([1.3, 0.5, 0.3])
    t_ns, b, ztrue = dive(10.0, noise=False, r_of_t=lambda t: r0 + t[:, None] * v)
    d = D.demodulate_windows(CFG, t_ns, b, t0_ns=T0)
    k = ((d.t_ns - T0) // 5_000_000).astype(int)
    mid = slice(4, -4)
    rel = np.abs(d.z[mid] - ztrue[k][mid]).max() / np.abs(ztrue).max()
    # the field's curvature over a window, (12 v^2 / r^2) (T/2)^2 / 6 at r = 0.6 m: ~0.3 %,
    # more on small components: < 1 % of the largest
    assert rel < 0.01
    li = lockin_batch(CFG, t_ns, b, track=False, fs_hz=FS, t0_ns=T0)
    j = np.arange(int(8 * FS), len(t_ns))
    lag_err = np.abs(li.z[j] - ztrue[j]).max() / np.abs(ztrue).max()
    lagged = np.abs(li.z[j] - ztrue[j - int(1.04 * FS)]).max() / np.abs(ztrue).max()
    assert lag_err > 20 * rel and lagged < 0.1 * lag_err  # lock-in: ~1.04 s late


def test_residual_and_fill_flags():
    t_ns, b, _ = dive(5.0, seed=4)
    b[250] += 5e-6  # an isolated 50 mG spike: removed and the window refitted
    b[300:320] += 5e-6 * np.sin(np.arange(20))[:, None]  # 20 % of window 3 disturbed
    keep = np.ones(len(t_ns), bool)
    keep[520:600] = False  # window 5 keeps 20 of 100 samples
    d = D.demodulate_windows(CFG, t_ns[keep], b[keep], t0_ns=T0)
    assert d.flags[2] & W.FLAG_OUTLIERS and d.valid[2]
    assert d.flags[3] & W.FLAG_RESIDUAL and not d.valid[3]
    assert d.flags[5] & W.FLAG_FEW and d.n[5] == 20
    assert d.valid[[0, 1, 2, 4, 6]].all()


def test_amplitude_slope_follows_a_vehicle_moving_near_the_beacon():
    """0.1 m/s past the beacon at 0.35-0.5 m: the field changes ~30 % within a 0.5 s window.
    With the amplitude slope the windows are valid and their centre values N(0, 1) against
    their covariance; a constant amplitude averages a linear change to the same centre
    value but leaves it in the residual: the windows are flagged and their covariance,
    from the inflated residual, is larger."""
    import dataclasses

    def r_of_t(t):
        return np.column_stack([0.5 - 0.1 * t, np.full_like(t, 0.3), np.full_like(t, 0.2)])

    t_ns, b, _ = dive(8.0, seed=5, r_of_t=r_of_t)
    results = {}
    for slope in (False, True):
        cfg = CFG.replace(frontend=dataclasses.replace(CFG.frontend, ls_amplitude_slope=slope))
        w = D.demodulate_windows(cfg, t_ns, b, t0_ns=T0)
        full = np.arange(len(w)) < 16  # the complete windows of the 8 s run
        tc = (w.t_ns[full] - T0) * 1e-9
        ztrue = coil_fields(r_of_t(tc), CFG.beacon) * np.exp(1j * PHASES)[None, :, None]
        sd = np.sqrt(np.stack([w.cov_coil[full][:, :, :, 0, 0], w.cov_coil[full][:, :, :, 1, 1]], -1))
        err = np.stack([(w.z[full] - ztrue).real, (w.z[full] - ztrue).imag], -1) / sd
        results[slope] = (err, w.valid[full], sd)
    err, valid, sd = results[True]
    assert valid.all()
    assert np.abs(err).max() < 5.0 and 0.8 < err.std() < 1.25
    _, valid0, sd0 = results[False]
    assert valid0.mean() < 0.5
    assert np.median(sd0 / sd) > 1.5


def _pair_inputs(jitter_ns, seed=11):
    """A moving-vehicle-like stream: tones + Earth field, a slowly turning R_HM, a tracked
    carrier phase psi, one spike per few windows, NaNs, and samples clipped on one raw axis
    (the sensor clips in M: dropped from every H axis, only from that axis in M)."""
    rng = np.random.default_rng(seed)
    t_ns, b, _ = dive(6.0, seed=seed, jitter_ns=jitter_ns)
    t = (t_ns - T0) * 1e-9
    R = rpy_to_matrix_batch(np.column_stack([0.1 * np.sin(0.7 * t), 0.05 * t, 0.3 + 0.2 * t]))
    psi = np.column_stack([0.02 * t, -0.01 * t + 0.3, 0.5 * np.sin(0.2 * t)])
    b[[130, 455, 777]] += np.array([4e-6, -3e-6, 5e-6])  # spikes (one axis each)
    b[610] = np.nan
    rng_m = CFG.magnetometer.range_tesla
    b[905:908, 0] = rng_m  # x clipped
    return t_ns, b, R, psi, rng


@pytest.mark.parametrize("jitter_ns, regularise", [(0, False), (400_000, False), (400_000, True)])
def test_pair_fit_equals_two_separate_fits(jitter_ns, regularise):
    """push_pair (one factorisation for the H and M fits) == two demodulators fed the
    H-frame and the M-frame samples separately (the formulation it replaces), in random
    chunks: same windows, flags and sample counts; values to rounding."""
    t_ns, b, R, psi, rng = _pair_inputs(jitter_ns)
    pair = D.WindowedDemodulator(CFG, t0_ns=T0, regularise_stamps=regularise)
    dH = D.WindowedDemodulator(CFG, t0_ns=T0, regularise_stamps=regularise)
    dM = D.WindowedDemodulator(CFG, t0_ns=T0, regularise_stamps=regularise)
    outs, k = [], 0
    while k < len(t_ns):
        m = int(rng.integers(1, 250))
        s = slice(k, k + m)
        outs.append((*pair.push_pair(t_ns[s], b[s], R[s], psi[s]),
                     dH.push(t_ns[s], b[s], R[s], psi[s]), dM.push(t_ns[s], b[s], None, psi[s])))
        k += m
    outs.append((*pair.flush_pair(), dH.flush(), dM.flush()))
    pH, pM, sH, sM = (W.WindowedDemod.concatenate(list(c)) for c in zip(*outs, strict=True))
    # the clipped window differs between the frames (H drops the samples, M only their x):
    # fitted per frame, and per axis in M
    w_sat = int(np.searchsorted(pH.t_ns, T0 + (t_ns[906] - T0) // 500_000_000 * 500_000_000 + 250_000_000))
    assert pH.flags[w_sat] & W.FLAG_SATURATED and pM.flags[w_sat] & W.FLAG_SATURATED
    assert pH.n[w_sat] == pM.n[w_sat] - 3 and pM.axes[w_sat].all() and pM.valid[w_sat]
    assert np.count_nonzero(pM.flags & W.FLAG_OUTLIERS) >= 3
    for p, s in ((pH, sH), (pM, sM)):
        np.testing.assert_array_equal(p.t_ns, s.t_ns)
        np.testing.assert_array_equal(p.flags, s.flags)
        np.testing.assert_array_equal(p.n, s.n)
        for f in ("z", "cov", "sigma"):
            a, e = getattr(p, f), getattr(s, f)
            np.testing.assert_allclose(a, e, rtol=0, atol=1e-12 * np.abs(e).max())
    with pytest.raises(D.DiveError):
        pair.push(t_ns[:3], b[:3])


def _reference_fit(t_ns, x, psi, tc, keep, order=2):
    """Textbook windowed LS (numpy lstsq, legvander): z (nc, 3), cov (3, m, m)."""
    tt, xx, pp = t_ns[keep], x[keep], psi[keep]
    theta = 2 * np.pi * ((tt - T0) * 1e-9)[:, None] * CFG.beacon.frequencies_hz[None] + pp
    u = (tt - tc) / 250_000_000
    tones = np.empty((len(tt), 6))
    tones[:, 0::2], tones[:, 1::2] = np.sin(theta), np.cos(theta)
    A = np.hstack([tones, tones * u[:, None], legendre.legvander(u, order)])
    coef, *_ = np.linalg.lstsq(A, xx, rcond=None)
    s2 = np.sum((xx - A @ coef) ** 2, axis=0) / (len(tt) - A.shape[1])
    C = np.linalg.inv(A.T @ A)[:6, :6]
    return coef[0:6:2] + 1j * coef[1:6:2], s2[:, None, None] * C[None]


@pytest.mark.parametrize("jitter_ns", [0, 400_000])
def test_fit_equals_textbook_least_squares(jitter_ns):
    """Each window (H and M) against an independent lstsq fit on the same samples; a
    spiked window against the fit without its spike (which the demodulator removed)."""
    t_ns, b, R, psi, _ = _pair_inputs(jitter_ns)
    good = np.isfinite(b).all(axis=1) & (np.arange(len(t_ns)) < 900)  # before the saturation
    t_ns, b, R, psi = t_ns[good], b[good], R[good], psi[good]
    dm = D.WindowedDemodulator(CFG, t0_ns=T0)
    wH, wM = (W.WindowedDemod.concatenate(list(c)) for c in
              zip(dm.push_pair(t_ns, b, R, psi), dm.flush_pair(), strict=True))
    xH = np.einsum("nij,nj->ni", R, b)
    spikes = np.searchsorted(t_ns, dive(6.0, seed=11, jitter_ns=jitter_ns)[0][[130, 455, 777]])
    wid = np.floor_divide(t_ns - T0, 500_000_000)
    for w in range(len(wM)):
        tc = int(wM.t_ns[w])
        keep = wid == (tc - T0) // 500_000_000
        if keep.sum() < 90:  # the partial windows at the ends
            continue
        keep[spikes] = False
        for out, x in ((wH, xH), (wM, b)):
            assert out.n[w] == keep.sum()
            z, cov = _reference_fit(t_ns, x, psi, tc, keep)
            np.testing.assert_allclose(out.z[w], z, rtol=0, atol=1e-9 * np.abs(z).max())
            np.testing.assert_allclose(out.cov[w], cov, rtol=0, atol=1e-9 * np.abs(cov).max())


def test_clipped_axis_is_lost_and_the_others_keep_their_fit():
    """Per-axis saturation: the z axis clipped over most of the window carries nothing, x and
    y are fitted on their own samples with the same accuracy and covariance as unclipped."""
    t_ns, b, ztrue = dive(10.0, seed=7)
    level = CFG.magnetometer.range_tesla
    # the vertical component beyond the range on every sample but a few: offset by the range
    bz = b.copy()
    bz[:, 2] = np.where(np.arange(len(b)) % 10 == 0, bz[:, 2], level)
    ref = D.demodulate_windows(CFG, t_ns, b, t0_ns=T0)
    d = D.demodulate_windows(CFG, t_ns, bz, t0_ns=T0)
    assert ref.axes.all() and ref.valid.all()
    assert (d.flags & W.FLAG_SATURATED).all() and d.valid.all()
    np.testing.assert_array_equal(d.axes, np.tile([True, True, False], (len(d), 1)))
    # x, y: the same fit as without the clipped z (each axis is its own least squares)
    np.testing.assert_allclose(d.z[:, :, :2], ref.z[:, :, :2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(d.cov[:, :2], ref.cov[:, :2], rtol=1e-9)
    assert (d.z[:, :, 2] == 0).all() and (d.cov[:, 2] == 0).all()
    # one axis clipped on a third of its samples keeps a fit from the rest, within its std
    bp = b.copy()
    bp[::3, 1] = level
    dp = D.demodulate_windows(CFG, t_ns, bp, t0_ns=T0)
    assert dp.axes.all() and dp.valid.all()
    e = dp.z[:, :, 1] - ztrue[0][None, :, 1]
    sd = np.sqrt(dp.cov_coil[:, :, 1, 0, 0])
    assert np.all(np.abs(e.real) < 5 * sd)


def test_curvature_refit_keeps_windows_of_a_fast_rise():
    """Rising at 0.05 m/s from 0.25 to 0.12 m: the field grows ~x8; with the u^2 refit the
    windows stay valid and their centre values match the field at the centre stamp (on the
    axes fitted: near 0.12 m some clip)."""
    import dataclasses

    def r_of_t(t):
        return np.stack([0.05 + 0 * t, 0.03 + 0 * t, -0.25 + 0.05 * t / 2.6 * 2.6], axis=1)

    t_ns, b, _ = dive(2.5, seed=8, r_of_t=r_of_t)
    tc = (np.arange(5) + 0.5) * 0.5
    Btc = coil_fields(r_of_t(tc), CFG.beacon) * np.exp(1j * PHASES)[None, :, None]
    on = D.demodulate_windows(CFG, t_ns, b, t0_ns=T0)
    off_cfg = CFG.replace(frontend=dataclasses.replace(CFG.frontend, ls_amplitude_curvature=False))
    off = D.demodulate_windows(off_cfg, t_ns, b, t0_ns=T0)
    assert on.valid.sum() > off.valid.sum()
    v = on.valid
    ax = np.broadcast_to(on.axes[:, None, :], on.z.shape)[v]  # the fitted (unclipped) axes
    assert ax.mean() > 0.5
    rel = np.abs(on.z[v] - Btc[v])[ax].max() / np.abs(Btc[v]).max()
    assert rel < 2e-3


def test_an_impulse_on_a_clipped_reading_is_clipped():
    """A tone sum clipped at the range: the mask is the threshold's, and a single sample
    knocked off the rail between two clipped ones (an impulse on a saturated reading) is
    masked too, while the tones' own excursions (smooth at 200 Hz) are never split so."""
    t = np.arange(400) / 200.0
    x = np.stack([3e-4 * np.sin(2 * np.pi * 16 * t), 2.6e-4 * np.sin(2 * np.pi * 20 * t + 1.0),
                  1e-4 * np.sin(2 * np.pi * 25 * t)], axis=1)
    level = 2.5e-4
    x = np.clip(x, -level, level)
    plain = np.abs(x) >= level
    np.testing.assert_array_equal(D.clipped_samples(x, level), plain)
    k = int(np.flatnonzero(plain[1:-1, 0] & plain[:-2, 0] & plain[2:, 0])[0]) + 1
    for spike in (2e-6, 2e-5, 2e-4):  # 10, 100, 1000 sigma below the rail
        y = x.copy()
        y[k, 0] -= np.sign(y[k, 0]) * spike
        m = D.clipped_samples(y, level)
        assert m[k, 0] and not (np.abs(y[k, 0]) >= level)
        np.testing.assert_array_equal(np.delete(m, k, axis=0), np.delete(plain, k, axis=0))
