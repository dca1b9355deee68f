"""The fast decoders of emfusion.io.cdr against mcap_ros2's and rosbags' generic decoders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from emfusion.config import Topics
from emfusion.io.cdr import (
    HEADER_F64,
    Truncated,
    decode_header_f64,
    decode_sequential,
    layout_matches,
)
from emfusion.io.dive_mcap import iter_dive, read_dive
from emfusion.io.mcap_writer import RosMcapWriter, msgdef

ROS2 = get_typestore(Stores.ROS2_JAZZY)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
TYPES = (*HEADER_F64, "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo")
FRAMES = ("", "m", "ab", "mag", "base", "abcde", "camera", "frame_7", "base_link")  # 0..9 chars
T0 = 1_700_000_000_123_456_789


def random_msg(ts, name: str, rng: np.random.Generator, frame: str):
    """A message of type ``name`` with random values (rosbags classes)."""
    kwargs = {}
    for field, (kind, arg) in ts.fielddefs[name][1]:
        k = kind.name
        if k == "NAME":
            kwargs[field] = random_msg(ts, arg, rng, frame)
        elif k == "BASE":
            t = arg[0]
            kwargs[field] = (frame if field == "frame_id" else "jpeg" if field == "format"
                             else "plumb_bob" if t == "string"
                             else float(rng.normal()) if t == "float64"
                             else int(rng.integers(0, 999_999_999)) if t in ("uint32", "int32")
                             else bool(rng.integers(2)) if t == "bool"
                             else int(rng.integers(0, 2**31)))
        else:
            elem = arg[0][1][0]
            n = arg[1] if k == "ARRAY" else int(rng.integers(0, 9))
            if elem == "uint8":
                kwargs[field] = rng.integers(0, 256, size=n + 1, dtype=np.uint8)
            else:
                kwargs[field] = rng.normal(size=n)
    return ts.types[name](**kwargs)


def float64s(ts, name: str, msg) -> list[float]:
    """The float64 fields of ``msg`` after its header, flattened in definition order."""
    out: list[float] = []
    for field, (kind, arg) in ts.fielddefs[name][1]:
        v = getattr(msg, field)
        if field == "header":
            continue
        if kind.name == "NAME":
            out += float64s(ts, arg, v)
        elif kind.name == "BASE":
            out.append(float(v))
        else:
            out += [float(x) for x in v]
    return out


def mcap_ros2_decoder(msgtype: str):
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    schema = Schema(id=1, name=msgtype, encoding="ros2msg", data=msgdef(msgtype).encode())
    return DecoderFactory().decoder_for("cdr", schema)


def batch(payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    buf = np.frombuffer(b"".join(payloads), np.uint8)
    size = np.array([len(p) for p in payloads], np.int64)
    return buf, np.concatenate([[0], np.cumsum(size)[:-1]]).astype(np.int64), size


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("msgtype", TYPES)
def test_fast_decoders_equal_mcap_ros2(msgtype: str, little: bool) -> None:
    rng = np.random.default_rng(3)
    msgs = [random_msg(ROS2, msgtype, rng, f) for f in FRAMES]
    data = [bytes(ROS2.serialize_cdr(m, msgtype, little_endian=little)) for m in msgs]
    assert data[0][:2] == (b"\x00\x01" if little else b"\x00\x00")
    ref = [mcap_ros2_decoder(msgtype)(d) for d in data]
    if msgtype in HEADER_F64:
        res = decode_header_f64(*batch(data), HEADER_F64[msgtype])
        assert res.ok.all() and res.bad == []
        for i, r in enumerate(ref):
            assert res.t_ns[i] == r.header.stamp.sec * 10**9 + r.header.stamp.nanosec
            assert res.values[i].tolist() == float64s(ROS2, msgtype, r)
        return
    for d, r, frame in zip(data, ref, FRAMES, strict=True):
        got = decode_sequential(msgtype, d)
        assert got.header.frame_id == r.header.frame_id == frame
        assert (got.header.stamp.sec, got.header.stamp.nanosec) == (r.header.stamp.sec,
                                                                    r.header.stamp.nanosec)
        if msgtype.endswith("CompressedImage"):
            assert (got.format, got.data) == (r.format, bytes(r.data))
        else:
            for f in ("height", "width", "distortion_model", "d", "k", "r", "p"):
                assert got.__dict__[f] == list(getattr(r, f)) if f in "dkrp" else \
                    got.__dict__[f] == getattr(r, f)


@pytest.mark.parametrize("msgtype", TYPES)
def test_fast_decoders_equal_rosbags_ros1(msgtype: str) -> None:
    rng = np.random.default_rng(4)
    for frame in FRAMES:
        m = random_msg(ROS1, msgtype, rng, frame)
        d = bytes(ROS1.serialize_ros1(m, msgtype))
        r = ROS1.deserialize_ros1(d, msgtype)
        if msgtype in HEADER_F64:
            res = decode_header_f64(*batch([d]), HEADER_F64[msgtype], ros1=True)
            assert res.ok.all()
            assert res.t_ns[0] == r.header.stamp.sec * 10**9 + r.header.stamp.nanosec
            assert res.values[0].tolist() == float64s(ROS1, msgtype, r)
            continue
        got = decode_sequential(msgtype, d, ros1=True)
        assert got.header.frame_id == frame
        if msgtype.endswith("CompressedImage"):
            assert got.data == bytes(r.data)
        else:
            assert got.k == list(r.K) and got.d == list(r.D) and got.p == list(r.P)


@pytest.mark.parametrize("msgtype", TYPES)
def test_truncated_payloads_name_the_field(msgtype: str) -> None:
    """Every cut of a payload fails in both decoders; ours says which field did not fit."""
    rng = np.random.default_rng(5)
    full = bytes(ROS2.serialize_cdr(random_msg(ROS2, msgtype, rng, "abc"), msgtype))
    cuts = [full[:n] for n in range(len(full))]
    generic = mcap_ros2_decoder(msgtype)
    if msgtype in HEADER_F64:
        cuts = cuts[4:]  # the encapsulation header at least
        res = decode_header_f64(*batch(cuts), HEADER_F64[msgtype])
        assert not res.ok.any() and len(res.bad) == len(cuts)
        for _, why in res.bad:
            assert "header" in why or "float64 field" in why, why
    else:
        for c in cuts:
            with pytest.raises(Truncated) as err:
                decode_sequential(msgtype, c)
            assert err.value.args[0]
    for c in cuts[4:]:  # the reference fails too, or (a uint8 sequence) returns it cut short
        out = _decoded_or_none(generic, c)
        if out is not None:
            assert msgtype.endswith("CompressedImage")
            assert len(out.data) < len(generic(full).data)


def _decoded_or_none(decoder, data: bytes):
    try:
        return decoder(data)
    except Exception:  # noqa: BLE001 struct.error, IndexError, ...: the reference's own errors
        return None


def test_layout_check_follows_the_fields_not_the_text() -> None:
    for t in TYPES:
        text = msgdef(t)
        assert layout_matches(t, text)
        assert layout_matches(t, "# recorded by a driver\n" + text.replace(
            "header\n", "header  # stamped at capture\n\n"))
        assert layout_matches(t, ROS1.generate_msgdef(t, ros_version=1)[0], ros1=True)
        assert not layout_matches(t, ROS1.generate_msgdef(t, ros_version=1)[0])
    other = msgdef("sensor_msgs/msg/MagneticField").replace("float64 x", "float32 x")
    assert not layout_matches("sensor_msgs/msg/MagneticField", other)
    assert not layout_matches("sensor_msgs/msg/MagneticField", "not a message definition ][")


def test_foreign_layout_falls_back_to_the_generic_decoder(tmp_path: Path) -> None:
    """A MagneticField schema with float32 fields is decoded by mcap_ros2, not the fast path."""
    from mcap_ros2.writer import Writer

    text = msgdef("sensor_msgs/msg/MagneticField").replace(
        "geometry_msgs/Vector3 magnetic_field", "Vec32 magnetic_field") + (
        "\n================================================================================\n"
        "MSG: sensor_msgs/Vec32\nfloat32 x\nfloat32 y\nfloat32 z\n")
    path = tmp_path / "f32.mcap"
    topics = Topics()
    with open(path, "wb") as f:
        w = Writer(f)
        s_mag = w.register_msgdef("sensor_msgs/msg/MagneticField", text)
        s_imu = w.register_msgdef("sensor_msgs/msg/Imu", msgdef("sensor_msgs/msg/Imu"))
        for i in range(5):
            t = T0 + i * 5_000_000
            hdr = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "mag"}
            w.write_message(topics.mag, s_mag, {"header": hdr, "magnetic_field": {
                "x": 0.5 * i, "y": 1.0, "z": -2.0}, "magnetic_field_covariance": [0.0] * 9},
                log_time=t, publish_time=t)
            w.write_message(topics.imu, s_imu, {"header": dict(hdr, frame_id="base_link"),
                                                "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                                                "orientation_covariance": [-1.0] + [0.0] * 8,
                                                "angular_velocity": {"x": 0, "y": 0, "z": 0},
                                                "angular_velocity_covariance": [0.0] * 9,
                                                "linear_acceleration": {"x": 0, "y": 0, "z": 9.8},
                                                "linear_acceleration_covariance": [0.0] * 9},
                            log_time=t, publish_time=t)
        w.finish()
    dive = read_dive(path, topics)
    assert dive.skipped == []
    np.testing.assert_array_equal(dive.mag.field[:, 0], 0.5 * np.arange(5))
    np.testing.assert_array_equal(dive.mag.field[:, 2], -2.0)
    assert dive.imu.orientation is None


def test_truncated_and_big_endian_messages_in_a_file(tmp_path: Path) -> None:
    """In a dive file: a cut payload is dropped with a line naming file, topic and field;
    a big-endian one is read like a little-endian one."""
    rng = np.random.default_rng(6)
    topics = Topics()
    path = tmp_path / "mixed.mcap"
    fields = []
    with RosMcapWriter(path) as w:
        for i in range(6):
            t = T0 + i * 5_000_000
            m = random_msg(ROS2, "sensor_msgs/msg/MagneticField", rng, "mag")
            m.header.stamp.sec, m.header.stamp.nanosec = t // 10**9, t % 10**9
            data = bytes(ROS2.serialize_cdr(m, m.__msgtype__, little_endian=i % 2 == 0))
            if i == 3:
                data = data[:-5]
            else:
                fields.append([m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z])
            w.write_cdr(topics.mag, "sensor_msgs/msg/MagneticField", data, t)
            imu = random_msg(ROS2, "sensor_msgs/msg/Imu", rng, "base_link")
            imu.header.stamp.sec, imu.header.stamp.nanosec = t // 10**9, t % 10**9
            w.write_cdr(topics.imu, "sensor_msgs/msg/Imu",
                        bytes(ROS2.serialize_cdr(imu, imu.__msgtype__)), t)
    dive = read_dive(path, topics)
    np.testing.assert_array_equal(dive.mag.field, fields)
    assert len(dive.skipped) == 1
    line = dive.skipped[0]
    assert str(path) in line and topics.mag in line and "float64 field 11 of 12" in line
    it = iter_dive(path, topics)
    np.testing.assert_array_equal([r.field for k, r in it if k == "mag"], fields)
    assert it.skipped == dive.skipped


def test_known_schema_texts_are_the_writers_and_match_by_the_full_comparison() -> None:
    """KNOWN_SCHEMAS (recognised without parsing) hold exactly the schema texts the writer
    stores, and each of those passes the full field comparison; a changed text does not
    take the shortcut (a field renamed: no match)."""
    import hashlib

    from emfusion.io.cdr import HEADER_F64, KNOWN_SCHEMAS, SEQUENTIAL, compare_layout
    from emfusion.io.mcap_writer import msgdef

    assert set(KNOWN_SCHEMAS) == set(HEADER_F64) | set(SEQUENTIAL)
    for t, h in KNOWN_SCHEMAS.items():
        text = msgdef(t)
        assert hashlib.sha256(text.encode()).hexdigest() == h
        assert compare_layout(t, text) and layout_matches(t, text)
    bad = msgdef("sensor_msgs/msg/Imu").replace("angular_velocity", "angular_rate")
    assert not layout_matches("sensor_msgs/msg/Imu", bad)
