"""Dive MCAP, estimate MCAP and TUM I/O: exact round trips and malformed input."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emfusion.config import Topics
from emfusion.dive import CameraInfo, Dive, ImageFrame, ImuSamples, MagSamples, PressureSamples
from emfusion.errors import DiveError
from emfusion.io.dive_mcap import iter_dive, read_dive, write_dive
from emfusion.io.mcap_writer import RosMcapWriter, header
from emfusion.io.records import KINDS, same_record

T0 = 1_700_000_000_123_456_789  # ns; float64 seconds could not hold this exactly
TOPICS = Topics()


def make_dive(seed: int = 0, orientation: bool = True, raw_images: bool = False) -> Dive:
    """20 mag samples at 200 Hz, 10 IMU at 100 Hz, 5 pressure, 2 real encoded frames."""
    rng = np.random.default_rng(seed)
    t_mag = T0 + np.arange(20, dtype=np.int64) * 5_000_000
    t_imu = T0 + 1 + np.arange(10, dtype=np.int64) * 10_000_000
    q = rng.normal(size=(10, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    gray = (rng.random((8, 10)) * 255).astype(np.uint8)
    if raw_images:
        frames = [ImageFrame(int(T0 + 20_000_000), "mono8", gray.tobytes(), 10, 8),
                  ImageFrame(int(T0 + 70_000_000), "mono8", gray[::-1].tobytes(), 10, 8)]
    else:
        png = cv2.imencode(".png", gray)[1].tobytes()
        jpg = cv2.imencode(".jpg", cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR))[1].tobytes()
        frames = [ImageFrame(int(T0 + 20_000_000), "png", png),
                  ImageFrame(int(T0 + 70_000_000), "jpeg", jpg)]
    K = np.array([[512.5, 0.0, 4.75], [0.0, 511.25, 3.5], [0.0, 0.0, 1.0]])
    info = CameraInfo(int(T0 + 20_000_000), 10, 8, K, np.array([0.1, -0.25, 1e-3, -2e-3, 0.01]))
    return Dive(
        mag=MagSamples(t_mag, rng.normal(size=(20, 3)) * 1e-5),
        imu=ImuSamples(t_imu, rng.normal(size=(10, 3)) * 0.1,
                       rng.normal(size=(10, 3)) + [0.0, 0.0, 9.81], q if orientation else None),
        images=frames, camera_info=info,
        pressure=PressureSamples(t_imu[::2].copy(), 101325.0 + rng.normal(size=5) * 1e3))


def assert_dive_equal(a: Dive, b: Dive) -> None:
    np.testing.assert_array_equal(a.mag.t_ns, b.mag.t_ns)
    np.testing.assert_array_equal(a.mag.field, b.mag.field)
    np.testing.assert_array_equal(a.imu.t_ns, b.imu.t_ns)
    np.testing.assert_array_equal(a.imu.gyro, b.imu.gyro)
    np.testing.assert_array_equal(a.imu.accel, b.imu.accel)
    if a.imu.orientation is None or b.imu.orientation is None:
        assert a.imu.orientation is None and b.imu.orientation is None
    else:
        np.testing.assert_array_equal(a.imu.orientation, b.imu.orientation)
    assert a.images == b.images
    assert (a.camera_info is None) == (b.camera_info is None)
    if a.camera_info is not None:
        for f in ("t_ns", "width", "height", "distortion_model"):
            assert getattr(a.camera_info, f) == getattr(b.camera_info, f)
        np.testing.assert_array_equal(a.camera_info.K, b.camera_info.K)
        np.testing.assert_array_equal(a.camera_info.D, b.camera_info.D)
    assert (a.pressure is None) == (b.pressure is None)
    if a.pressure is not None:
        np.testing.assert_array_equal(a.pressure.t_ns, b.pressure.t_ns)
        np.testing.assert_array_equal(a.pressure.pressure_pa, b.pressure.pressure_pa)


# ------------------------------------------------------------------ round trips

@pytest.mark.parametrize("orientation,raw", [(True, False), (False, True)])
def test_dive_round_trip_is_exact(tmp_path: Path, orientation: bool, raw: bool) -> None:
    dive = make_dive(orientation=orientation, raw_images=raw)
    path = tmp_path / "dive.mcap"
    write_dive(path, dive, TOPICS, mag_noise_std=2e-7)
    back = read_dive(path, TOPICS)
    assert back.skipped == []
    assert back.source == str(path)
    assert back.mag.t_ns.dtype == np.int64
    assert_dive_equal(dive, back)
    if not raw:  # the bytes are real images
        assert cv2.imdecode(np.frombuffer(back.images[0].data, np.uint8), 0).shape == (8, 10)


def test_plain_mcap_ros2_reader_decodes_everything(tmp_path: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages

    dive = make_dive(orientation=False)
    path = tmp_path / "dive.mcap"
    write_dive(path, dive, TOPICS, mag_noise_std=2e-7)
    msgs = list(read_ros2_messages(str(path)))
    by_topic: dict[str, list] = {}
    for m in msgs:
        assert re.fullmatch(r"[a-z_]+/msg/[A-Za-z]+", m.schema.name), m.schema.name
        stamp = m.ros_msg.header.stamp
        assert m.log_time_ns == m.publish_time_ns == stamp.sec * 10**9 + stamp.nanosec
        by_topic.setdefault(m.channel.topic, []).append(m)
    assert {t: len(v) for t, v in by_topic.items()} == {
        TOPICS.mag: 20, TOPICS.imu: 10, TOPICS.image: 2, TOPICS.camera_info: 2,
        TOPICS.pressure: 5}
    stamps = [m.log_time_ns for m in msgs]
    assert stamps == sorted(stamps)
    imu = by_topic[TOPICS.imu][0].ros_msg
    assert imu.orientation_covariance[0] == -1 and imu.header.frame_id == "base_link"
    mag = by_topic[TOPICS.mag][0].ros_msg
    assert mag.header.frame_id == "mag"
    assert mag.magnetic_field_covariance[0] == pytest.approx(4e-14, rel=1e-12)
    info = by_topic[TOPICS.camera_info][0]
    assert info.log_time_ns == by_topic[TOPICS.image][0].log_time_ns
    assert list(info.ros_msg.p) == [512.5, 0, 4.75, 0, 0, 511.25, 3.5, 0, 0, 0, 1, 0]
    assert by_topic[TOPICS.image][0].ros_msg.format == "png"


def test_iter_dive_is_stamp_ordered_and_agrees_with_read_dive(tmp_path: Path) -> None:
    dive = make_dive()
    path = tmp_path / "dive.mcap"
    write_dive(path, dive, TOPICS)
    it = iter_dive(path, TOPICS)
    recs = list(it)
    assert it.skipped == []
    stamps = [r.t_ns for _, r in recs]
    assert stamps == sorted(stamps)
    kinds = [k for k, _ in recs]
    assert kinds.index("camera_info") < kinds.index("image")  # intrinsics first
    back = read_dive(path, TOPICS)
    mags = [r for k, r in recs if k == "mag"]
    np.testing.assert_array_equal([r.t_ns for r in mags], back.mag.t_ns)
    np.testing.assert_array_equal([r.field for r in mags], back.mag.field)
    imus = [r for k, r in recs if k == "imu"]
    np.testing.assert_array_equal([r.gyro for r in imus], back.imu.gyro)
    np.testing.assert_array_equal([r.accel for r in imus], back.imu.accel)
    np.testing.assert_array_equal([r.orientation for r in imus], back.imu.orientation)
    assert [r for k, r in recs if k == "image"] == back.images
    np.testing.assert_array_equal([r.pressure_pa for k, r in recs if k == "pressure"],
                                  back.pressure.pressure_pa)


# ------------------------------------------------------------------ hand-made bad files

def write_messages(path: Path, mags: list[tuple[int, list[float]]],
                   imus: list[int] | None = None, log_time: str = "stamp") -> None:
    """Mag messages in the given (file) order; IMU messages at the given stamps."""
    with RosMcapWriter(path) as w:
        for t, f in mags:
            w.write(TOPICS.mag, "sensor_msgs/msg/MagneticField", {
                "header": header(t, "mag"),
                "magnetic_field": {"x": f[0], "y": f[1], "z": f[2]},
                "magnetic_field_covariance": [0.0] * 9}, t)
        for t in imus if imus is not None else [T0 + i for i in range(3)]:
            w.write(TOPICS.imu, "sensor_msgs/msg/Imu", {
                "header": header(t, "base_link"),
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": [0.0] * 9,
                "angular_velocity": {"x": 0.0, "y": 0.0, "z": 0.0},
                "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 9.81},
                "linear_acceleration_covariance": [0.0] * 9}, t)


def test_nan_values_are_dropped_and_reported(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    bad_t = T0 + 10
    write_messages(path, [(T0, [1.0, 2.0, 3.0]), (bad_t, [np.nan, 0.0, 0.0]),
                          (T0 + 20, [np.inf, 0.0, 0.0]), (T0 + 30, [4.0, 5.0, 6.0])])
    dive = read_dive(path, TOPICS)
    np.testing.assert_array_equal(dive.mag.t_ns, [T0, T0 + 30])
    assert len(dive.skipped) == 2
    line = dive.skipped[0]
    assert str(path) in line and TOPICS.mag in line and str(bad_t) in line and "non-finite" in line
    it = iter_dive(path, TOPICS)
    assert [r.t_ns for k, r in it if k == "mag"] == [T0, T0 + 30]
    assert it.skipped == dive.skipped


def test_duplicate_and_out_of_order_stamps(tmp_path: Path) -> None:
    path = tmp_path / "order.mcap"
    mags = [(T0, [1.0, 0, 0]), (T0 + 20, [2.0, 0, 0]), (T0 + 10, [3.0, 0, 0]),
            (T0 + 20, [2.0, 0, 0]), (T0 + 20, [9.0, 0, 0]), (T0 + 30, [4.0, 0, 0])]
    write_messages(path, mags)
    dive = read_dive(path, TOPICS)
    np.testing.assert_array_equal(dive.mag.t_ns, [T0, T0 + 10, T0 + 20, T0 + 30])
    np.testing.assert_array_equal(dive.mag.field[:, 0], [1.0, 3.0, 2.0, 4.0])  # first kept
    text = "\n".join(dive.skipped)
    assert all(str(path) in s and TOPICS.mag in s for s in dive.skipped)
    assert f"stamp {T0 + 10} ns: arrived after stamp {T0 + 20}" in text
    assert text.count(f"stamp {T0 + 20} ns: duplicate") == 2
    assert "identical message" in text and "different values" in text
    # online replay with a reorder window: same records, same reports
    it = iter_dive(path, TOPICS)
    recs = [r for k, r in it if k == "mag"]
    np.testing.assert_array_equal([r.t_ns for r in recs], dive.mag.t_ns)
    np.testing.assert_array_equal([r.field for r in recs], dive.mag.field)
    assert sorted(it.skipped) == sorted(dive.skipped)
    # without a window the late message cannot be replayed: dropped and reported
    seen: list[str] = []
    it0 = iter_dive(path, TOPICS, on_skip=seen.append, reorder_window_ns=0)
    stamps = [r.t_ns for _, r in it0]
    assert stamps == sorted(stamps) and T0 + 10 not in stamps
    assert any(f"stamp {T0 + 10} ns: older than already replayed" in s for s in it0.skipped)
    assert seen == it0.skipped


def test_missing_mag_topic_names_file_topic_and_present_topics(tmp_path: Path) -> None:
    path = tmp_path / "nomag.mcap"
    write_messages(path, [])
    for fn in (lambda: read_dive(path, TOPICS), lambda: list(iter_dive(path, TOPICS))):
        with pytest.raises(DiveError) as err:
            fn()
        msg = str(err.value)
        assert str(path) in msg and TOPICS.mag in msg and TOPICS.imu in msg
        assert "sensor_msgs/msg/Imu" in msg


def test_wrong_type_on_a_topic_is_a_dive_error(tmp_path: Path) -> None:
    path = tmp_path / "wrong.mcap"
    write_messages(path, [(T0, [1.0, 0, 0])])
    swapped = Topics(mag=TOPICS.imu, imu=TOPICS.mag)
    with pytest.raises(DiveError, match="carries sensor_msgs/msg/MagneticField"):
        read_dive(path, swapped)


@pytest.mark.parametrize("content", [b"", b"\x00" * 7, b"garbage bytes, not an mcap" * 10,
                                     b"\x89MCAP0\r\n" + b"\xff" * 40])
def test_garbage_and_empty_files_raise_dive_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(DiveError, match=re.escape(str(path))):
        read_dive(path, TOPICS)
    with pytest.raises(DiveError, match=re.escape(str(path))):
        list(iter_dive(path, TOPICS))


def test_missing_file_raises_dive_error(tmp_path: Path) -> None:
    with pytest.raises(DiveError, match="nothere.mcap"):
        read_dive(tmp_path / "nothere.mcap", TOPICS)


def test_truncated_files_keep_messages_before_the_damage(tmp_path: Path) -> None:
    dive = make_dive()
    full = tmp_path / "full.mcap"
    write_dive(full, dive, TOPICS, chunk_size=256)  # many small chunks
    data = full.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    partial = 0
    for frac in np.linspace(0.02, 0.999, 23):
        cut = int(frac * len(data))
        cut_path.write_bytes(data[:cut])
        try:
            back = read_dive(cut_path, TOPICS)
        except DiveError as exc:
            assert str(cut_path) in str(exc)
            continue
        # whatever survived is an exact prefix-free subset of the original samples
        idx = np.searchsorted(dive.mag.t_ns, back.mag.t_ns)
        np.testing.assert_array_equal(dive.mag.t_ns[idx], back.mag.t_ns)
        np.testing.assert_array_equal(dive.mag.field[idx], back.mag.field)
        if len(back.mag.t_ns) < len(dive.mag.t_ns):
            partial += 1
            assert back.skipped and all(str(cut_path) in s for s in back.skipped)
            assert any("ends early" in s or "truncated" in s for s in back.skipped)
    assert partial >= 3  # a cut in the middle still gives the messages before it


@pytest.fixture(scope="module")
def small_mcaps(tmp_path_factory: pytest.TempPathFactory) -> list[bytes]:
    d = tmp_path_factory.mktemp("fuzz")
    out = []
    for opts in ({}, {"compression": "none", "enable_crcs": False, "chunk_size": 400}):
        p = d / "small.mcap"
        write_dive(p, make_dive(), TOPICS, **opts)
        out.append(p.read_bytes())
    return out


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 1), edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True),
                                                          st.integers(0, 255)),
                                                min_size=1, max_size=6),
       cut=st.one_of(st.none(), st.floats(0, 1)))
def test_fuzzed_files_give_dive_or_dive_error(small_mcaps: list[bytes], tmp_path: Path,
                                              which: int, edits: list, cut: float | None) -> None:
    data = bytearray(small_mcaps[which])
    for pos, val in edits:
        data[int(pos * len(data))] = val
    if cut is not None:
        data = data[: int(cut * len(data))]
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(bytes(data))
    try:
        dive = read_dive(path, TOPICS)
        assert len(dive.mag.t_ns) > 0 and len(dive.imu.t_ns) > 0
        assert np.all(np.diff(dive.mag.t_ns) > 0)
    except DiveError as exc:
        assert str(path) in str(exc)
    try:
        stamps = [r.t_ns for _, r in iter_dive(path, TOPICS)]
        assert stamps == sorted(stamps)
    except DiveError as exc:
        assert str(path) in str(exc)


@pytest.mark.parametrize("frame", ["", "mag", "base_link", "a_frame_of_13"])
def test_fast_cdr_encoder_matches_generic_encoder(tmp_path: Path, frame: str) -> None:
    from mcap.reader import make_reader

    from emfusion.io.mcap_writer import header_f64_messages

    rng = np.random.default_rng(5)
    v = rng.normal(size=40)

    def v3(a):
        return {"x": a[0], "y": a[1], "z": a[2]}

    msgs = {"sensor_msgs/msg/MagneticField": (12, {
                "magnetic_field": v3(v[0:3]), "magnetic_field_covariance": list(v[3:12])}),
            "sensor_msgs/msg/Imu": (37, {
                "orientation": {"x": v[0], "y": v[1], "z": v[2], "w": v[3]},
                "orientation_covariance": list(v[4:13]), "angular_velocity": v3(v[13:16]),
                "angular_velocity_covariance": list(v[16:25]),
                "linear_acceleration": v3(v[25:28]),
                "linear_acceleration_covariance": list(v[28:37])}),
            "sensor_msgs/msg/FluidPressure": (2, {"fluid_pressure": v[0], "variance": v[1]})}
    path = tmp_path / "enc.mcap"
    with RosMcapWriter(path) as w:
        for msgtype, (n, fields) in msgs.items():
            w.write("/generic" + msgtype, msgtype, {"header": header(T0, frame), **fields}, T0)
            w.write_cdr("/fast" + msgtype, msgtype,
                        header_f64_messages([T0], frame, v[None, :n])[0], T0)
    raw: dict[str, bytes] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            raw[channel.topic] = message.data
    for msgtype in msgs:
        assert raw["/fast" + msgtype] == raw["/generic" + msgtype]


KIND_CODE = {k: i for i, k in enumerate(KINDS)}


def _same_records(a: list, b: list) -> None:
    assert [k for k, _ in a] == [k for k, _ in b]
    for (k, r), (_, s) in zip(a, b, strict=True):
        assert r.t_ns == s.t_ns
        if k in ("mag", "imu"):
            cols = ("field",) if k == "mag" else ("gyro", "accel")
            for c in cols:
                np.testing.assert_array_equal(getattr(r, c), getattr(s, c))
        else:
            assert type(r) is type(s) and same_record(r, s)


def test_iterator_groups_hold_the_same_records_and_reports(tmp_path: Path) -> None:
    """DiveIterator.groups() (what emfusion run reads): the records of the iterator, in its
    order, with the same duplicates dropped and the same reports, for a clean dive in many
    small chunks and for duplicate and late stamps, with and without a reorder window."""
    from emfusion.io.dive_stream import DiveIterator

    full = tmp_path / "full.mcap"
    write_dive(full, make_dive(), TOPICS, chunk_size=256)
    order = tmp_path / "order.mcap"
    write_messages(order, [(T0, [1.0, 0, 0]), (T0 + 20, [2.0, 0, 0]), (T0 + 10, [3.0, 0, 0]),
                           (T0 + 20, [2.0, 0, 0]), (T0 + 20, [9.0, 0, 0]), (T0 + 30, [4.0, 0, 0]),
                           (T0 + 30, [5.0, 0, 0]), (T0 + 30, [6.0, 0, 0])])
    for path, window in ((full, 10**9), (order, 10**9), (order, 0)):
        it = DiveIterator(path, TOPICS, reorder_window_ns=window)
        recs = list(it)
        ig = DiveIterator(path, TOPICS, reorder_window_ns=window)
        groups = list(ig.groups())
        got = [(g.kind(i), g.record(i)) for g in groups for i in range(len(g))]
        _same_records(recs, got)
        assert ig.skipped == it.skipped
        assert {k: vars(v) for k, v in ig.stamps.items()} == {k: vars(v) for k, v in it.stamps.items()}
        for g in groups:  # columns gathered by position equal the records' rows
            for code, cols in ((KIND_CODE["mag"], ("field",)), (KIND_CODE["imu"], ("gyro", "accel"))):
                pos = np.flatnonzero(g.code == code)
                if not len(pos):
                    continue
                for c in cols:
                    want = np.array([getattr(g.record(i), c) for i in pos]).reshape(len(pos), -1)
                    np.testing.assert_array_equal(g.column(pos, c).reshape(len(pos), -1), want)
    assert len(groups) >= 1 and sum(s.count("duplicate") for s in it.skipped) == 4
