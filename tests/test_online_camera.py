"""Camera sightings in the online smoother: real rendered ArUco frames of the docking hold.

The first 5 s of a docking dive (vehicle held at 1.4 m from the beacon, 10 Hz camera):
one field window fixes r only to ~4-7 cm there (Cramér-Rao), a marker sighting to ~1 mm.
"""

from __future__ import annotations

import numpy as np
import pytest

from emfusion.config import load_config
from emfusion.frontend.handshake import find_handshake
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.batch import replay
from emfusion.smoother.online import OnlineSmoother

CFG = load_config()


@pytest.fixture(scope="module")
def hold():
    dive, truth = simulate("docking", CFG, seed=3, options=SimOptions(duration_s=5.0))
    return dive, truth, find_handshake(dive, CFG)


def _fly(hold, use_images: bool):
    dive, truth, hs = hold
    sm = OnlineSmoother(CFG, hs, frontend="auto", camera_info=dive.camera_info)
    replay(sm, dive, use_images=use_images)
    e = sm.estimates()
    t = (e.t_ns - dive.t0_ns) * 1e-9
    err = np.linalg.norm(e.position - truth.interp_r(e.t_ns), axis=1)[t > 1.0]
    return sm, float(np.sqrt(np.mean(err**2)))


def test_sightings_are_decoded_at_the_default_interval_and_hold_the_estimate(hold):
    dive, _truth, hs = hold
    sm, rms = _fly(hold, use_images=True)
    _, rms_fields = _fly(hold, use_images=False)
    # frames after the handshake, at least 0.25 s (the default interval) after the last one
    # taken; every frame of the hold shows the markers
    last, expected = int(hs.t_ns), 0
    for f in dive.images:
        if int(f.t_ns) - last >= 250_000_000:
            last, expected = int(f.t_ns), expected + 1
    assert expected >= 15
    assert sm.counts["aruco"] == expected
    # ~1 mm sightings every 0.3 s: millimetres (measured 4.9 mm); the fields alone at 1.4 m
    # give about a decimetre here (measured 123 mm)
    assert rms < 0.010
    assert rms < rms_fields / 5


def test_shared_sightings_decode_each_frame_once_with_the_same_estimates(hold, monkeypatch):
    """Two smoothers replaying the same frames with one ``sightings`` dict (the batch
    smoother's passes): the second decodes nothing and gives the first one's estimates."""
    from emfusion.smoother import online

    dive, _truth, hs = hold
    calls = []
    real = online.sight_markers
    monkeypatch.setattr(online, "sight_markers", lambda *a: calls.append(1) or real(*a))
    sights: dict = {}
    out = []
    for _ in range(2):
        sm = OnlineSmoother(CFG, hs, frontend="auto", camera_info=dive.camera_info,
                            sightings=sights)
        replay(sm, dive, use_images=True)
        out.append((sm.estimates(), len(calls)))
    (a, n1), (b, n2) = out
    assert n1 >= 15 and n2 == n1 and sm.counts["aruco"] >= 15
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.cov, b.cov)
