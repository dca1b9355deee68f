"""Marker sighting moved to its stamp by keyframe velocities (emfusion.factors.sighting)."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.utils.numerical_derivative import (
    numericalDerivative41,
    numericalDerivative42,
    numericalDerivative43,
    numericalDerivative44,
)
from jacobians import check_jacobians

from emfusion.factors.sighting import make_sighting_factor


def _pose(rng, s=0.3):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * s), rng.normal(size=3) * s)


def test_sighting_factor_jacobians():
    rng = np.random.default_rng(21)
    f = make_sighting_factor(1, 2, 3, 4, _pose(rng), np.diag([1e-4] * 3 + [1e-6] * 3), 0.05)
    args = [_pose(rng), _pose(rng), rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.05]
    check_jacobians(f, args, [numericalDerivative41, numericalDerivative42, numericalDerivative43,
                              numericalDerivative44], rtol=1e-5)


def test_sighting_factor_zero_at_the_moved_poses():
    """Truth: vehicle at p + v dt, dock heaved by hdot dt at the sighting's stamp."""
    rng = np.random.default_rng(22)
    x, d = _pose(rng), _pose(rng)
    v, h, dt = np.array([0.1, -0.05, 0.02]), np.array([0.08, 0.3, -0.2]), 0.05
    xs = gtsam.Pose3(x.rotation(), x.translation() + v * dt)
    ds = gtsam.Pose3(d.rotation(), d.translation() + np.array([0, 0, h[0] * dt]))
    f = make_sighting_factor(1, 2, 3, 4, ds.between(xs), np.eye(6) * 1e-6, dt)
    vals = gtsam.Values()
    for k, a in zip((1, 2, 3, 4), (d, x, v, h), strict=True):
        vals.insert(k, a)
    np.testing.assert_allclose(f.unwhitenedError(vals), 0.0, atol=1e-12)
    # held still (dt = 0) the same measurement is off by (v - hdot z) dt ~ 5 mm
    f0 = make_sighting_factor(1, 2, 3, 4, ds.between(xs), np.eye(6) * 1e-6, 0.0)
    assert np.linalg.norm(f0.unwhitenedError(vals)[3:]) > 4e-3
