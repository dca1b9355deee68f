"""Impulse rejection before the lock-in (emfusion.frontend.impulses): spikes from 20 sigma
up are removed against the running MAD scale (smaller ones are the demodulator's, whose
window fit sees them against sigma), clean samples pass untouched, any chunking gives the
same result."""

from __future__ import annotations

import numpy as np

from emfusion.config import load_config
from emfusion.frontend.impulses import ImpulseFilter
from emfusion.physics.beacon import coil_fields
from emfusion.physics.magnetometer import digitise, excitation

CFG = load_config()


def _samples(r, seconds=20.0, seed=0):
    rng = np.random.default_rng(seed)
    n = int(seconds * 200)
    t_ns = 10**18 + np.arange(n, dtype=np.int64) * 5_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    B = coil_fields(np.tile(r, (n, 1)), CFG.beacon)
    b = np.einsum("nij,ni->nj", B, excitation(t, 2 * np.pi * CFG.beacon.frequencies_hz,
                                               np.array([0.3, 1.0, -2.0])))
    b = b + np.asarray(CFG.magnetometer.earth_field_tesla)
    b = b + rng.normal(0.0, CFG.magnetometer.noise_std_tesla, (n, 3))
    return t_ns, digitise(b, CFG.magnetometer.resolution_tesla, CFG.magnetometer.range_tesla)[0]


def test_spikes_removed_clean_samples_kept_and_chunking_irrelevant():
    sigma = CFG.magnetometer.noise_std_tesla
    for r in (np.array([1.0, 0.8, -0.5]), np.array([0.2, 0.15, -0.2])):
        t_ns, b = _samples(r)
        clean = ImpulseFilter(CFG).push(t_ns, b)
        assert np.isfinite(clean).all()  # no false alarm on 4000 clean samples
        rng = np.random.default_rng(1)
        hit = np.arange(300, len(b), 200) + rng.integers(0, 50, len(np.arange(300, len(b), 200)))
        ax = rng.integers(0, 3, len(hit))
        for k in (20.0, 100.0, 1000.0):
            bs = b.copy()
            bs[hit, ax] += k * sigma * rng.choice([-1.0, 1.0], len(hit))
            out = ImpulseFilter(CFG).push(t_ns, bs)
            lost = ~np.isfinite(out).all(axis=1)
            # a spike reaching the sensor's range is a clipped sample (the lock-in holds, the
            # demodulator drops it from that axis), not the filter's
            inside = hit[(np.abs(bs[hit]) < CFG.magnetometer.range_tesla - 1e-9).all(axis=1)]
            assert len(inside) >= len(hit) - 2
            np.testing.assert_array_equal(np.flatnonzero(lost), inside)
            np.testing.assert_array_equal(out[~lost], bs[~lost])
        # chunks of any size: the same decisions
        f = ImpulseFilter(CFG)
        cuts = np.cumsum(rng.integers(1, 150, 200))
        cuts = cuts[cuts < len(b)]
        parts = [f.push(tt, bb) for tt, bb in zip(np.split(t_ns, cuts), np.split(bs, cuts), strict=True)]
        np.testing.assert_array_equal(np.concatenate(parts), out)

