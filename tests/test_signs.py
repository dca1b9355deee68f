"""Sign patterns, the paper's tables and Algorithm 1, and the two sign trackers."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.signal import butter, lfilter, lfilter_zi

from emfusion.config import load_config
from emfusion.errors import EmfusionError
from emfusion.frontend import sectors as S
from emfusion.frontend.bandpass import design_lowpass
from emfusion.frontend.signs import CarrierSignTracker, PaperSignTracker, track_batch
from emfusion.frontend.theory import lockin_noise_std
from emfusion.physics.dipole import dipole_field

FS = 200.0
CFG = load_config()
MOMENTS = CFG.beacon.moments
MAG = CFG.magnetometer.noise_std_tesla
SIGMA = lockin_noise_std(MAG, 0.0, design_lowpass(CFG.frontend, FS), FS)  # 0.4 Hz, 4th order


def fields(r, moments=MOMENTS):
    return np.stack([dipole_field(r, m) for m in moments], axis=1)


def path(points, speed=0.1, dwell=3.0):
    pts = np.asarray(points, float)
    segs = [np.repeat(pts[:1], int(dwell * FS), axis=0)]
    for a, b in itertools.pairwise(pts):
        n = int(np.linalg.norm(b - a) / speed * FS)
        segs.append(a + (b - a) * (np.arange(n)[:, None] / n))
    return np.concatenate(segs)


def synth(r, seed=0, noise_scale=None, freq_err_hz=0.0):
    """Lock-in-like outputs: low-passed a e^{i phi(t)} + low-passed demodulated white noise."""
    rng = np.random.default_rng(seed)
    a = fields(r)
    n = len(r)
    t = np.arange(n) / FS
    phi = rng.uniform(-np.pi, np.pi, 3)[None] + 2 * np.pi * np.atleast_1d(freq_err_hz) * t[:, None]
    b, c = butter(4, 0.4, fs=FS)
    zi = lfilter_zi(b, c)[:, None, None]

    def lp(x):
        return lfilter(b, c, x, axis=0, zi=zi * x[:1])[0]

    s = np.sqrt(2.0) * MAG * (np.ones(n) if noise_scale is None else noise_scale)
    white = (rng.normal(size=a.shape) + 1j * rng.normal(size=a.shape)) * s[:, None, None]
    z = lp(a * np.exp(1j * phi)[:, :, None]) + lfilter(b, c, white, axis=0)
    t_ns = 1_700_000_000_000_000_000 + (np.arange(n) * 5_000_000).astype(np.int64)
    return z, lp(a), t_ns


def longest_run(mask):
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return int(np.max(np.flatnonzero(d == -1) - np.flatnonzero(d == 1), initial=0))


def run(cls, r, z, t_ns, h=int(3 * FS), **kw):
    trk = cls(MOMENTS, SIGMA, **kw)
    trk.handshake(r[h], t_ns[h])
    return trk, track_batch(trk, z, t_ns)


def sign_errors(series, truth, start):
    sig = np.abs(truth[start:]) > 3 * SIGMA
    err = (np.sign(series.vectors[start:]) != np.sign(truth[start:])) & sig
    runs = max(longest_run(err[:, i, j]) for i in range(3) for j in range(3))
    return err.sum() / sig.sum(), runs / FS


# --- derived sign patterns and the paper's tables -------------------------------------

def test_sign_pattern_equals_model_signs():
    rng = np.random.default_rng(1)
    r = rng.normal(size=(20000, 3)) * rng.uniform(0.1, 2.0, (20000, 1))
    assert np.array_equal(S.sign_pattern(r, MOMENTS), np.sign(fields(r)))
    flipped = MOMENTS * np.array([1.0, -1.0, 1.0])[:, None]  # a coil wound the other way
    assert np.array_equal(S.sign_pattern(r, flipped), np.sign(fields(r, flipped)))
    assert np.array_equal(S.sign_pattern(-r), S.sign_pattern(r))  # B(-r) = B(r)


def test_on_axis_component_flips_on_cone_not_plane():
    # along a vertical line at (0.3, 0.1): B1x changes sign where 3 x^2 = r^2
    z = np.linspace(-1, 1, 2001)
    r = np.column_stack([np.full_like(z, 0.3), np.full_like(z, 0.1), z])
    b1x = fields(r)[:, 0, 0]
    zc = z[np.flatnonzero(np.diff(np.sign(b1x)))]
    assert np.allclose(np.abs(zc), np.sqrt(2 * 0.09 - 0.01), atol=1e-3)


def test_octants_and_reduced_table():
    rng = np.random.default_rng(2)
    for sec, sgn in S.SECTOR_SIGNS.items():
        r = np.abs(rng.normal(size=(500, 3))) * np.array(sgn)
        assert np.all(S.octant_sector(r) == sec)
        pat = S.sign_pattern(r)
        off = S.off_axis_pattern(sec) != 0
        assert np.all(pat[:, off] == S.off_axis_pattern(sec)[off])  # octant fixes off-axis
        assert np.array_equal(S.off_axis_pattern(sec), S.REDUCED_TABLE[S.STATE_OF_SECTOR[sec]])
        assert S.STATE_OF_SECTOR[S.ANTIPODE[sec]] == S.STATE_OF_SECTOR[sec]


def _printed_matches(mapping) -> bool:
    rng = np.random.default_rng(3)
    for sec, row in S.PAPER_TABLE_PRINTED.items():
        r = np.abs(rng.normal(size=(300, 3))) * np.array(S.SECTOR_SIGNS[sec])
        p = S.paper_table_as_coil_pattern(row, mapping)
        mask = p != 0
        if not np.all(S.sign_pattern(r)[:, mask] == p[mask]):
            return False
    return True


def test_printed_table_is_a_cyclic_coil_permutation():
    assert not _printed_matches({1: 1, 2: 2, 3: 3})  # as printed it contradicts Eq. 1
    good = [dict(zip((1, 2, 3), p)) for p in itertools.permutations((1, 2, 3))
            if _printed_matches(dict(zip((1, 2, 3), p)))]
    assert good == [S.PAPER_COLUMN_TO_COIL] == [{1: 3, 2: 1, 3: 2}]
    # with the correction every printed entry is off-axis and the table is the derived one
    for sec, row in S.PAPER_TABLE_PRINTED.items():
        p = S.paper_table_as_coil_pattern(row, S.PAPER_COLUMN_TO_COIL)
        assert np.all(np.diag(p) == 0)
        assert np.array_equal(p, S.off_axis_pattern(sec))
    assert S.PAPER_REDUCED_PRINTED == {s: S.PAPER_TABLE_PRINTED[s] for s in (1, 2, 3, 4)}


# --- Algorithm 1 ---------------------------------------------------------------------

def test_algorithm1_follows_every_plausible_transition():
    for prev, nxt in itertools.product(S.SECTOR_SIGNS, S.SECTOR_SIGNS):
        state = S.STATE_OF_SECTOR[nxt]
        got = S.algorithm1(prev, state)
        assert got == S.nearest_of_pair(prev, state)
        assert got in S.ALLOWED_TRANSITIONS[prev]
        if nxt in S.ALLOWED_TRANSITIONS[prev]:
            assert got == nxt
    assert S.algorithm1(3, 0) == 3


def test_algorithm1_reaches_all_sectors():
    seen, frontier = {1}, [1]
    while frontier:
        s = frontier.pop()
        for t in S.ALLOWED_TRANSITIONS[s]:
            got = S.algorithm1(s, S.STATE_OF_SECTOR[t])
            if got not in seen:
                seen.add(got)
                frontier.append(got)
    assert seen == set(range(1, 9))


def test_algorithm1_as_printed_is_broken():
    for prev, state in itertools.product(S.SECTOR_SIGNS, (1, 2, 3, 4)):
        assert S.algorithm1_as_printed(prev, state) == prev  # tests `sector`: never moves
    reach = {S.algorithm1_as_printed(p, s, substitute_state=True)
             for p in S.SECTOR_SIGNS for s in (1, 2, 3, 4) if p not in (5, 6)}
    assert 5 not in reach and 6 not in reach


# --- trackers ------------------------------------------------------------------------

def test_lockin_noise_std_matches_simulation():
    r = np.tile([[5.0, 5.0, 5.0]], (40000, 1))  # negligible signal
    z, _, _ = synth(r, seed=4)
    est = np.std(z[2000:].real)
    assert abs(est / SIGMA - 1) < 0.1  # ~60 independent 1 s chunks per series, 9 series


PLANES = [[0.45, 0.3, 0.25], [-0.45, 0.3, 0.25], [-0.45, -0.3, 0.25], [-0.45, -0.3, -0.25]]
CONES = [[0.4, 0.12, 0.6], [0.4, 0.12, -0.6]]  # crosses the z- and x-cones twice each


@pytest.mark.parametrize("points", [PLANES, CONES], ids=["planes", "cones"])
def test_trackers_follow_crossings(points):
    r = path(points)
    z, truth, t_ns = synth(r, seed=5)
    h = int(3 * FS)
    assert np.sum(np.abs(np.diff(np.sign(truth[h:]), axis=0)) > 0) >= 6
    _, sc = run(CarrierSignTracker, r, z, t_ns)
    rate, longest = sign_errors(sc, truth, h)
    assert rate < 5e-3 and longest < 0.5  # Gaussian sign error above 3 sigma: 0.13 %
    _, sp = run(PaperSignTracker, r, z, t_ns)
    rate, longest = sign_errors(sp, truth, h)
    assert rate < 0.15 and longest < 2.0  # flips after the 0.5 s confirmation window
    # the corrected Algorithm 1 ends in the true octant
    assert sc.sector[-1] == S.sector_of(r[-1]) and sp.sector[-1] == S.sector_of(r[-1])


def test_handshake_near_z0_and_frequency_error():
    t = np.arange(int(20 * FS)) / FS
    hover = np.column_stack([np.full_like(t, 1.3), np.full_like(t, 0.52),
                             0.005 + 0.03 * np.sin(2 * np.pi * t / 8)])
    r = np.concatenate([hover, path([hover[-1], [1.3, 0.52, -0.5], [0.4, 0.52, -0.5]], dwell=0)])
    z, truth, t_ns = synth(r, seed=6, freq_err_hz=np.array([0.096, 0.12, 0.15]))
    trk, sc = run(CarrierSignTracker, r, z, t_ns)
    rate, longest = sign_errors(sc, truth, int(3 * FS))
    assert rate < 5e-3 and longest < 0.5
    assert np.allclose(trk.rate, 2 * 2 * np.pi * np.array([0.096, 0.12, 0.15]), rtol=0.05)


def test_streaming_equals_batch():
    r = path(CONES)[:3000]
    z, _, t_ns = synth(r, seed=7)
    for cls in (PaperSignTracker, CarrierSignTracker):
        _, batch = run(cls, r, z, t_ns, h=500)
        trk = cls(MOMENTS, SIGMA)
        trk.handshake(r[500], t_ns[500])
        outs = [trk.update(z[k], t_ns[k]) for k in range(len(r))]
        assert np.array_equal(np.array([o.vectors for o in outs]), batch.vectors)
        assert np.array_equal(np.array([o.variance for o in outs]), batch.variance)
        assert np.array_equal(np.array([o.sector for o in outs]), batch.sector)
        assert not batch.valid[:500].any() and batch.sector[499] == 0


def test_noisy_segment_and_slip_do_not_persist():
    r = path(PLANES)
    scale = np.ones(len(r))
    scale[2000:2800] = 30.0  # 4 s of noise at 30x
    z, truth, t_ns = synth(r, seed=8, noise_scale=scale)
    _, sc = run(CarrierSignTracker, r, z, t_ns)
    after = 2800 + int(3 * FS)  # the lock-in's noise decays within ~3 s
    rate, _ = sign_errors(sc, truth, after)
    assert rate < 5e-3
    # force a cycle slip of coil 2 where its pairs (xy, yz) are observable (r ~ (.25, .3, .25)):
    # the cross-coil check must undo it (EWMA tau 1.5 s from +25 to below -4: ~1.3 s)
    z2, truth2, t2 = synth(r[:2000], seed=9)
    k = 1000
    trk = CarrierSignTracker(MOMENTS, SIGMA)
    trk.handshake(r[600], t2[600])
    first = track_batch(trk, z2[:k], t2[:k])
    trk.flip[1] = 1.0 - trk.flip[1]
    second = track_batch(trk, z2[k:], t2[k:])
    assert trk.slips_corrected == 1
    err = np.sign(second.vectors[:, 1]) != np.sign(truth2[k:, 1])
    bad = np.flatnonzero(np.any(err & (np.abs(truth2[k:, 1]) > 3 * SIGMA), axis=1))
    assert bad.size and bad.max() < 2 * FS  # corrected within 2 s
    assert first.valid[-1].all()


def test_misaligned_frame_causes_no_false_corrections():
    from emfusion.geometry import rpy_to_matrix

    R = rpy_to_matrix(*np.radians([5.0, -5.0, 5.0]))  # the paper's 5 deg misalignment
    r = path(PLANES)
    z, truth, t_ns = synth(r, seed=10)
    z, truth = z @ R.T, truth @ R.T  # components seen in a rotated frame
    trk, sc = run(CarrierSignTracker, r, z, t_ns)
    assert trk.slips_corrected == 0
    rate, longest = sign_errors(sc, truth, int(3 * FS))
    assert rate < 5e-3 and longest < 0.5


def test_from_config():
    trk = PaperSignTracker.from_config(CFG)
    assert trk.cfg.window == CFG.frontend.phase_window == 200
    # the lock-in noise of the configured sensor: white noise plus quantisation
    expected = lockin_noise_std(MAG, CFG.magnetometer.resolution_tesla,
                                design_lowpass(CFG.frontend, FS), FS)
    assert trk.noise_std == pytest.approx(expected, rel=1e-12) and trk.noise_std > SIGMA
    assert CarrierSignTracker.from_config(CFG).n == 3


def test_bad_input_raises():
    trk = CarrierSignTracker(MOMENTS, SIGMA)
    with pytest.raises(EmfusionError, match="Z must be"):
        trk.update(np.zeros((3, 2)), 0)
    trk.update(np.zeros((3, 3)), 10)
    with pytest.raises(EmfusionError, match="back in time"):
        trk.update(np.zeros((3, 3)), 5)
    with pytest.raises(EmfusionError, match="handshake"):
        trk.handshake([0.0, 0.0, 0.0])
    with pytest.raises(EmfusionError, match="dock axes"):
        S.sign_pattern(np.ones((1, 3)), np.ones((3, 3)))


def test_paper_tracker_variance_is_not_below_the_lockin_noise():
    """The quadrature estimate of the paper tracker is floored at the theoretical lock-in
    noise (its reference phase absorbs part of the noise), so the baseline's covariance and
    its 4-sigma gate are not overconfident."""
    r = np.tile([[0.5, 0.3, 0.35]], (6000, 1))
    z, _, t_ns = synth(r, seed=8)
    trk = PaperSignTracker(MOMENTS, SIGMA)
    trk.handshake(r[0], int(t_ns[400]))
    s = track_batch(trk, z, t_ns)
    assert np.all(s.variance[500:] >= SIGMA**2)
    measured = np.std(np.abs(z[2000:]) - np.abs(z[2000:]).mean(axis=0), axis=0)
    assert np.all(np.sqrt(s.variance[-1]) > 0.6 * measured)
