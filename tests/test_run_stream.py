"""``emfusion run``'s one pass: the handshake decided from the records read so far equals
the one from the whole dive, and the smoother gets the same records as before."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from emfusion.cli.run import _Early, replay_file
from emfusion.config import load_config
from emfusion.dive import ImageFrame
from emfusion.errors import EstimationError
from emfusion.frontend.handshake import handshake_from_args
from emfusion.io.dive_mcap import iter_dive, read_dive, write_dive
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.smoother.graph import SmootherParams

CFG = load_config()


@pytest.fixture(scope="module")
def sim():
    return simulate("docking", CFG, seed=1, options=SimOptions(duration_s=6.0))[0]


def _args(**kw) -> argparse.Namespace:
    base = {"init_position": None, "init_yaw": None, "init_time": None, "no_camera": False}
    return argparse.Namespace(**{**base, **kw})


def _blank(dive, n: int):
    """The dive with its first ``n`` frames replaced by a featureless image."""
    img = cv2.imdecode(np.frombuffer(dive.images[0].data, np.uint8), cv2.IMREAD_GRAYSCALE)
    gray = cv2.imencode(".jpg", np.full_like(img, 128))[1].tobytes()
    return dataclasses.replace(dive, images=[ImageFrame(f.t_ns, "jpeg", gray) if i < n else f
                                             for i, f in enumerate(dive.images)])


def _streamed(path: Path, args):
    """(handshake, records held when it was decided) as replay_file decides it."""
    early = _Early(str(path))
    for kind, rec in iter_dive(path, CFG.topics):
        early.add(kind, rec)
        hs = early.handshake(args, CFG, kind)
        if hs is not None:
            return hs, len(early.records)
    return early.handshake(args, CFG, "", final=True), len(early.records)


@pytest.mark.parametrize("case", ["aruco", "init_time", "late_markers", "manual"])
def test_streamed_handshake_equals_the_whole_dive_one(sim, tmp_path: Path, case: str) -> None:
    dive = _blank(sim, 12) if case == "late_markers" else sim
    path = tmp_path / "dive.mcap"
    write_dive(path, dive, CFG.topics)
    args = {"aruco": _args(), "init_time": _args(init_time=1.5), "late_markers": _args(),
            "manual": _args(init_position=(1.2, 0.5, 0.0), init_yaw=10.0)}[case]
    whole = handshake_from_args(args, read_dive(path, CFG.topics), CFG)
    hs, held = _streamed(path, args)
    assert hs.to_dict() == whole.to_dict()
    stamps = [r.t_ns for _, r in iter_dive(path, CFG.topics)]
    # held: the records up to the handshake's frames plus at most the 1 s span and a window
    assert held < len(stamps) and stamps[held - 1] <= whole.t_ns + 2_100_000_000


def test_no_usable_frame_gives_the_whole_dive_error(sim, tmp_path: Path) -> None:
    path = tmp_path / "blank.mcap"
    write_dive(path, _blank(sim, len(sim.images)), CFG.topics)
    with pytest.raises(EstimationError) as whole:
        handshake_from_args(_args(), read_dive(path, CFG.topics), CFG)
    with pytest.raises(EstimationError) as streamed:
        _streamed(path, _args())
    assert str(streamed.value) == str(whole.value)


@pytest.mark.parametrize("faults", [False, True])
def test_one_pass_replay_gets_the_two_pass_estimates(sim, tmp_path: Path, faults: bool) -> None:
    """replay_file == the handshake from read_dive, then every record of iter_dive pushed
    (replay_file pushes the reader's groups in chunks); ``faults``: an IMU outage (the
    magnetometer buffer fills) and non-finite IMU samples (dropped by the reader)."""
    from emfusion.simulation.faults import dropout, nan_burst
    from emfusion.smoother.online import OnlineSmoother

    dive = sim
    if faults:
        dive, _ = dropout(dive, None, 3.0, 1.6, stream="imu")
        dive, _ = nan_burst(dive, None, 1.2, 0.05, stream="imu")
    path = tmp_path / "dive.mcap"
    write_dive(path, dive, CFG.topics)
    args = _args(dive=str(path))
    sm, hs, n, it = replay_file(args, CFG, SmootherParams())
    dive = read_dive(path, CFG.topics)
    ref = OnlineSmoother(CFG, handshake_from_args(args, dive, CFG), SmootherParams(),
                         frontend="auto", camera_info=dive.camera_info)
    m = 0
    for kind, rec in iter_dive(path, CFG.topics):
        if kind != "image" or rec.t_ns > hs.t_ns:
            ref.push(kind, rec)
            m += 1
    ref.finish()
    a, b = sm.estimates(), ref.estimates()
    assert n == m and len(a.t_ns) > 20 and sm.counts == ref.counts
    assert not faults or (len(it.skipped) >= 5 and sm.counts["coast_keyframes"] > 0)
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.cov, b.cov)


def _records(dive):
    """(kind, record) of a dive in stamp order as the reader delivers them, here without
    its re-sorting (samples out of order reach the smoother)."""
    from emfusion.io.records import ImuMsg, MagMsg, PressureMsg

    ev = [(int(t), 1, "imu", ImuMsg(int(t), dive.imu.gyro[i], dive.imu.accel[i]))
          for i, t in enumerate(dive.imu.t_ns)]
    ev += [(int(t), 0, "mag", MagMsg(int(t), dive.mag.field[i])) for i, t in enumerate(dive.mag.t_ns)]
    ev += [(int(t), 2, "pressure", PressureMsg(int(t), float(dive.pressure.pressure_pa[i])))
           for i, t in enumerate(dive.pressure.t_ns)]
    ev += [(int(f.t_ns), 3, "image", f) for f in dive.images]
    ev.sort(key=lambda e: e[:2])
    return [(k, r) for _, _, k, r in ev]


def test_record_batcher_gives_the_per_record_estimates(sim) -> None:
    """Array pushes of the samples between the points where a push does more than buffer
    (RecordBatcher, as emfusion run): bit-identical estimates and the same counts as one
    push per record, with an IMU outage (the magnetometer buffer fills: its own trigger),
    non-finite and out-of-order IMU samples."""
    from emfusion.io.records import ImuMsg
    from emfusion.simulation.faults import dropout, nan_burst
    from emfusion.smoother.online import OnlineSmoother
    from emfusion.smoother.stream import RecordBatcher

    dive, _ = dropout(sim, None, 3.0, 1.6, stream="imu")
    dive, _ = nan_burst(dive, None, 1.2, 0.05, stream="imu")
    recs = _records(dive)
    imu = [i for i, (k, _) in enumerate(recs) if k == "imu"]
    a, b = imu[500], imu[501]  # swapped: the later-stamped sample arrives first
    recs[a], recs[b] = recs[b], recs[a]
    late = recs[imu[700]][1]
    recs.insert(imu[700] + 3, ("imu", ImuMsg(late.t_ns, late.gyro, late.accel)))  # a repeat
    hs = handshake_from_args(_args(), dive, CFG)
    recs = [(k, r) for k, r in recs if k != "image" or r.t_ns > hs.t_ns]
    out = []
    for batched in (False, True):
        sm = OnlineSmoother(CFG, hs, SmootherParams(), frontend="auto", camera_info=dive.camera_info)
        push = RecordBatcher(sm) if batched else sm
        for kind, rec in recs:
            push.push(kind, rec)
        if batched:
            push.flush()
            assert push.n_chunks < len(recs) / 10
        sm.finish()
        out.append(sm)
    ref, got = out
    assert ref.counts == got.counts
    assert ref.counts["imu_bad"] > 0 and ref.counts["imu_out_of_order"] >= 2
    e, f = ref.estimates(), got.estimates()
    assert len(e.t_ns) > 40
    for name in ("t_ns", "position", "quat_DB", "cov", "velocity", "dock_z", "valid"):
        np.testing.assert_array_equal(getattr(f, name), getattr(e, name))
