"""Shared fixtures: the smoother tests' dynamic dive and its batch solution (per module)."""

from __future__ import annotations

import pytest
from smoother_dive import CFG, dynamic_dive

from emfusion.smoother.batch import smooth


@pytest.fixture(scope="module")
def dyn():
    """(dive, truth, windows, handshake): see :mod:`smoother_dive`."""
    return dynamic_dive()


@pytest.fixture(scope="module")
def batch(dyn):
    """Batch with the configured dock model (no sea fit: the online smoother's graph; the
    sea fit has its own tests in test_heave_sea.py)."""
    dive, _truth, fm, hs = dyn
    return smooth(dive, CFG, hs, fm, fit_sea=False)
