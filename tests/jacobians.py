"""Shared test helper: a factor's analytic Jacobians against GTSAM's numerical ones."""

from __future__ import annotations

import gtsam
import numpy as np


def check_jacobians(factor, args, numdiffs, rtol=1e-6):
    """Whitened analytic Jacobians (from linearize) against numerical ones, per key."""
    keys = list(factor.keys())

    def h(*xs):
        v = gtsam.Values()
        for k, x in zip(keys, xs):
            v.insert(k, x)
        return factor.whitenedError(v)

    v = gtsam.Values()
    for k, x in zip(keys, args):
        v.insert(k, x)
    A, _ = factor.linearize(v).jacobian()
    col = 0
    for nd in numdiffs:
        Hn = nd(h, *args)
        Ha = A[:, col:col + Hn.shape[1]]
        col += Hn.shape[1]
        scale = max(np.abs(Hn).max(), 1e-12)
        assert np.abs(Ha - Hn).max() <= rtol * scale, (Ha, Hn)
    assert col == A.shape[1]
