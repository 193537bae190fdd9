"""Episode bags: bit-exact round trip, independent decoding, real-rig bags, damaged bags."""
from __future__ import annotations

import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import StoragePlugin, Writer

from dexvitac_lib.io.bag import EpisodeWriter, decode_jpeg, read_episode, require_streams, typestore
from dexvitac_lib.io.drivers.manus import ManusBagSource, ManusTopicSource
from dexvitac_lib.testing.synthetic_source import SyntheticSource
from dexvitac_lib.errors import ConfigError, DexViTacError, RecordingError
from dexvitac_lib.io.streams import (CAMERA_INFO_TOPIC, ERGONOMICS, STREAM_NAMES, STREAMS, Sample, confidence_to_covariance)

from conftest import SYNTHETIC_INTRINSICS

NS = 1_000_000_000


def _samples(duration_s: float = 2.0, seed: int = 3) -> list[Sample]:
    """Synthetic samples of every stream plus edge values, sorted by host stamp."""
    out = [s for n in STREAM_NAMES for s in SyntheticSource(n, duration_s, seed=seed)]
    t = max(s.host_ns for s in out) + 1_000_000
    raw = np.zeros((5, 8, 16), np.uint16)
    raw[0, 0, 0], raw[4, 7, 15] = 4095, 1
    force = np.full((5, 8, 16), np.float32(1e-30))
    force[1, 2, 3] = np.float32(19.999998)
    out.append(Sample("tactile", t, 2**40, {"raw": raw, "force": force, "seq": np.uint32(2**32 - 1), "n_samples": np.uint16(65535)}))
    erg = np.linspace(-40, 120, 20).astype(np.float32)
    erg[3] = np.float32(np.nextafter(np.float32(0), np.float32(1)))
    out.append(Sample("glove", t + 1, 5, {"ergonomics": erg}))
    for c in range(4):
        out.append(Sample("pose", t + 2 + c, t + 9 + c, {
            "position": np.array([1e-300, -0.0, 123456.789]), "orientation": np.array([0.1, 0.2, 0.3, 0.9273618495495703]),
            "linear_velocity": np.array([np.pi, -np.e, 0.5]), "angular_velocity": np.array([1e10, -1e-10, 0.0]),
            "confidence": np.uint8(c)}))
    out.append(Sample("camera", t + 7, None, {"jpeg": b"\xff\xd8 not really a jpeg"}))
    return sorted(out, key=lambda s: (s.host_ns, s.stream))


def _write(bag: Path, samples, intrinsics=SYNTHETIC_INTRINSICS) -> Path:
    with EpisodeWriter(bag, intrinsics) as w:
        for s in samples:
            w.write(s)
    return bag


def _by_stream(samples):
    return {n: [s for s in samples if s.stream == n] for n in STREAM_NAMES}


def test_every_stream_round_trips_bit_exactly(tmp_path):
    samples = _samples()
    ep = read_episode(_write(tmp_path / "ep", samples))
    assert ep.intrinsics == SYNTHETIC_INTRINSICS
    assert not ep.metadata["recovered"] and ep.metadata["ignored_topics"] == []
    for name, expect in _by_stream(samples).items():
        got = ep[name]
        assert len(got) == len(expect) > 0
        assert np.array_equal(got.host_ns, [s.host_ns for s in expect])
        if name == "camera":  # the last camera sample has no device stamp -> no complete device stamps
            assert got.device_ns is None
        else:
            assert np.array_equal(got.device_ns, [s.device_ns for s in expect])
        for field, spec in STREAMS[name].fields.items():
            if spec.dtype == "bytes":
                assert list(got.fields[field]) == [s.data[field] for s in expect]
                continue
            want = np.stack([np.asarray(s.data[field], spec.dtype) for s in expect])
            assert got.fields[field].dtype == np.dtype(spec.dtype)
            assert got.fields[field].shape == (len(expect), *spec.shape)
            assert got.fields[field].tobytes() == want.tobytes(), (name, field)


def test_camera_device_stamps_come_back_from_time_references(synthetic_bag):
    ep = read_episode(synthetic_bag)
    for name in STREAM_NAMES:
        src = list(SyntheticSource(name, 3.0, seed=7))
        assert np.array_equal(ep[name].device_ns, [s.device_ns for s in src])
        assert np.array_equal(ep[name].host_ns, [s.host_ns for s in src])


def test_same_samples_give_the_same_bytes(tmp_path):
    samples = _samples(1.0)
    a, b = _write(tmp_path / "a" / "ep", samples), _write(tmp_path / "b" / "ep", samples)
    assert sorted(p.name for p in a.iterdir()) == ["ep.mcap", "metadata.yaml"]
    for name in ("ep.mcap", "metadata.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes()


def test_independent_mcap_ros2_decoder_reads_our_bag(synthetic_bag):
    ep = read_episode(synthetic_bag)
    seen: dict[str, list] = {}
    with open(synthetic_bag / "episode.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg"
            seen.setdefault(channel.topic, []).append((message.log_time, decoded))
    tactile = seen["/dexvitac/tactile"]
    assert len(tactile) == len(ep["tactile"])
    raw = np.stack([np.asarray(m.raw, np.uint16) for _, m in tactile]).reshape(-1, 5, 8, 16)
    assert np.array_equal(raw, ep["tactile"].fields["raw"])
    assert [t for t, _ in tactile] == ep["tactile"].host_ns.tolist()  # log time == host stamp
    assert [m.header.stamp.sec * NS + m.header.stamp.nanosec for _, m in tactile] == ep["tactile"].host_ns.tolist()
    glove = seen["/manus_glove_0"]
    assert [e.type for e in glove[0][1].ergonomics] == list(ERGONOMICS)
    assert glove[0][1].side == "right" and glove[0][1].glove_id == 0
    assert np.allclose([[e.value for e in m.ergonomics] for _, m in glove], ep["glove"].fields["ergonomics"])
    pose = seen["/camera/odom/sample"]
    assert pose[0][1].pose.covariance[0] == confidence_to_covariance(int(ep["pose"].fields["confidence"][0]))
    assert len(seen["/camera/odom/sample/time_reference"]) == len(pose)
    info = seen[CAMERA_INFO_TOPIC]
    assert len(info) == 1 and info[0][1].distortion_model == "equidistant"
    assert list(info[0][1].d) == list(SYNTHETIC_INTRINSICS.k)
    assert bytes(seen["/gopro/image_raw/compressed"][5][1].data) == ep["camera"].fields["jpeg"][5]


def test_chunks_never_span_more_than_the_flush_interval(synthetic_bag):
    with open(synthetic_bag / "episode.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 5  # 3 s at 0.5 s per chunk
    # a chunk is closed by the first message at or past 0.5 s after its first one
    assert max(c.message_end_time - c.message_start_time for c in chunks) <= 0.5 * NS + NS // 60


def test_camera_frames_decode_to_rgb():
    img = np.zeros((16, 24, 3), np.uint8)
    img[..., 0] = 250  # red in RGB
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    out = decode_jpeg(jpeg.tobytes())
    assert out.shape == (16, 24, 3) and out.dtype == np.uint8
    assert out[..., 0].min() > 240 and out[..., 2].max() < 10
    with pytest.raises(RecordingError, match="not a decodable JPEG"):
        decode_jpeg(b"garbage")


def test_writer_rejects_bad_samples_and_existing_dirs(tmp_path):
    with pytest.raises(RecordingError, match="already exists"):
        EpisodeWriter(tmp_path)
    with EpisodeWriter(tmp_path / "ep") as w:
        with pytest.raises(ConfigError, match="shape"):
            w.write(Sample("glove", 1, None, {"ergonomics": np.zeros(19, np.float32)}))
        with pytest.raises(ConfigError, match="unknown stream"):
            w.write(Sample("sonar", 1, None, {}))
        with pytest.raises(ConfigError, match="lacks field"):
            w.write(Sample("pose", 1, None, {"position": np.zeros(3)}))
        w.write(Sample("glove", 5, None, {"ergonomics": np.zeros(20, np.float32)}))
    assert len(read_episode(tmp_path / "ep")["glove"]) == 1


# ---------------------------------------------------------------------------- real-rig bags
def _ros2_record_bag(path: Path, storage: StoragePlugin, version: int = 9) -> dict:
    """A bag as `ros2 bag record` writes it: rosbags' own writer, no time references,
    ergonomics in another order with extra and missing entries, an extra topic."""
    ts = typestore()
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    hdr = lambda ns, f="": T["std_msgs/msg/Header"](stamp=Time(sec=ns // NS, nanosec=ns % NS), frame_id=f)
    names = ["Left" + n for n in reversed(ERGONOMICS) if n != "RingDIPStretch"] + ["WristFlex"]
    log_times, values = [], []
    with Writer(path, version=version, storage_plugin=storage) as w:
        glove = w.add_connection("/manus_glove_0", "manus_ros2_msgs/msg/ManusGlove", typestore=ts)
        odom = w.add_connection("/camera/odom/sample", "nav_msgs/msg/Odometry", typestore=ts)
        tf = w.add_connection("/tf_static", "std_msgs/msg/String", typestore=ts)
        w.write(tf, 10, ts.serialize_cdr(T["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
        for k in range(30):
            t = 5 * NS + k * 8_333_333
            v = np.arange(len(names), dtype=np.float32) + k
            nodes = [T["manus_ros2_msgs/msg/ManusRawNode"](node_id=j, parent_node_id=j - 1, joint_type="MCP" * j, chain_type="Finger",
                     pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.1 * k, y=0.0, z=0.0),
                                                      orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
                     for j in range(3)]
            msg = T["manus_ros2_msgs/msg/ManusGlove"](
                glove_id=0, side="Left", raw_node_count=3, raw_nodes=nodes, ergonomics_count=len(names),
                ergonomics=[T["manus_ros2_msgs/msg/ManusErgonomics"](type=n, value=float(x)) for n, x in zip(names, v)],
                raw_sensor_orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0), raw_sensor_count=0, raw_sensor=[])
            w.write(glove, t, ts.serialize_cdr(msg, "manus_ros2_msgs/msg/ManusGlove"))
            log_times.append(t)
            values.append(v)
            cov = np.zeros(36)
            cov[::7] = 0.01 * 10 ** (3 - k % 4)
            pose = T["nav_msgs/msg/Odometry"](
                header=hdr(t - 2_000_000, "odom_frame"), child_frame_id="camera_pose_frame",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=float(k), y=0.0, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)), covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)), covariance=cov))
            w.write(odom, t + 1, ts.serialize_cdr(pose, "nav_msgs/msg/Odometry"))
    return {"names": names, "log_times": log_times, "values": np.array(values)}


@pytest.mark.parametrize("storage,version", [(StoragePlugin.MCAP, 9), (StoragePlugin.SQLITE3, 9), (StoragePlugin.SQLITE3, 8)])
def test_reads_bags_recorded_by_ros2_bag_record(tmp_path, storage, version):
    made = _ros2_record_bag(tmp_path / "rig", storage, version)
    ep = read_episode(tmp_path / "rig")
    assert ep.metadata["storage"] == ("mcap" if storage == StoragePlugin.MCAP else "sqlite3")
    assert ep.metadata["ignored_topics"] == ["/tf_static"]
    assert set(ep.streams) == {"glove", "pose"}
    glove = ep["glove"]
    assert glove.device_ns is None  # no time_reference topics on a real rig
    assert glove.host_ns.tolist() == made["log_times"]  # ManusGlove has no header: log time
    erg = glove.fields["ergonomics"]
    assert np.isnan(erg[:, ERGONOMICS.index("RingDIPStretch")]).all()
    for j, name in enumerate(made["names"][:-1]):  # mapped by name, not by position
        assert np.array_equal(erg[:, ERGONOMICS.index(name.removeprefix("Left"))], made["values"][:, j])
    pose = ep["pose"]
    assert pose.device_ns is None
    assert pose.host_ns.tolist() == [t - 2_000_000 for t in made["log_times"]]  # header stamp
    assert pose.fields["confidence"].tolist() == [k % 4 for k in range(30)]
    assert ep.intrinsics is None


def test_sqlite3_bag_of_a_killed_recorder_is_read_from_its_db3(tmp_path):
    made = _ros2_record_bag(tmp_path / "rig", StoragePlugin.SQLITE3)
    (tmp_path / "rig" / "metadata.yaml").unlink()
    with pytest.raises(RecordingError, match="no metadata.yaml"):
        read_episode(tmp_path / "rig", recover=False)
    ep = read_episode(tmp_path / "rig")
    assert ep.metadata["recovered"] and ep.metadata["storage"] == "sqlite3"
    assert ep["glove"].host_ns.tolist() == made["log_times"]


def test_column_decoding_equals_message_by_message_decoding(synthetic_bag, tmp_path):
    """The fast path (one byte layout per topic) and rosbags' deserializer agree exactly."""
    from dexvitac_lib.io import bag as B

    _ros2_record_bag(tmp_path / "rig", StoragePlugin.MCAP)
    for path in (synthetic_bag, tmp_path / "rig"):
        raw = B._read_raw(path, None, recover=False)
        for name in ("tactile", "glove", "pose"):
            td = raw.topics.get(STREAMS[name].topic)
            if td is None:
                continue
            fast = B._DECODERS[name](B._Columns(td.raw, td.msgtype), td, path)
            slow = B._DECODERS[name](B._Decoded(B._deserialize(td, "", name, path)), td, path)
            assert np.array_equal(fast.host_ns, slow.host_ns)
            for k in fast.fields:
                assert fast.fields[k].dtype == slow.fields[k].dtype
                assert np.array_equal(fast.fields[k], slow.fields[k], equal_nan=True), (path, name, k)
    td = B._read_raw(synthetic_bag, None, recover=False).topics["/camera/odom/sample/time_reference"]
    fast = B._Columns(td.raw, td.msgtype)
    assert np.array_equal(B._stamp(fast, "time_ref"), B._stamp(B._Decoded(B._deserialize(td, "", None, synthetic_bag)), "time_ref"))


def test_messages_with_different_layouts_take_the_slow_path(tmp_path):
    """Frame ids of varying length: no shared byte layout, decoded message by message."""
    from dexvitac_lib.io import bag as B

    ts = typestore()
    T = ts.types
    with Writer(tmp_path / "ep", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/camera/odom/sample", "nav_msgs/msg/Odometry", typestore=ts)
        for k in range(6):
            cov = np.full(36, 0.01)
            v3 = T["geometry_msgs/msg/Vector3"](x=0.0, y=float(k), z=0.0)
            msg = T["nav_msgs/msg/Odometry"](
                header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=k, nanosec=7), frame_id="o" * (8 * (k % 2))),
                child_frame_id="c" * (8 - 8 * (k % 2)),
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=float(k), y=2.0, z=3.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)), covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=v3, angular=v3), covariance=cov))
            w.write(c, k, ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
    td = B._read_raw(tmp_path / "ep", None, recover=False).topics["/camera/odom/sample"]
    assert len({len(r) for r in td.raw}) == 1  # same total length, but the layout differs
    with pytest.raises(B._NotUniform):
        B._Columns(td.raw, td.msgtype)
    pose = read_episode(tmp_path / "ep")["pose"]
    assert pose.host_ns.tolist() == [k * NS + 7 for k in range(6)]
    assert pose.fields["position"][:, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert pose.fields["linear_velocity"][:, 1].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert pose.fields["confidence"].tolist() == [3] * 6


def test_manus_bag_source_replays_the_glove_stream(synthetic_bag):
    glove = read_episode(synthetic_bag, ["glove"])["glove"]
    samples = list(ManusBagSource(synthetic_bag))
    assert [s.host_ns for s in samples] == glove.host_ns.tolist()
    assert [s.device_ns for s in samples] == glove.device_ns.tolist()
    assert np.array_equal(np.stack([s.data["ergonomics"] for s in samples]), glove.fields["ergonomics"])


def test_manus_topic_source_without_ros2_says_so(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "rclpy", None)  # import rclpy -> ImportError
    with pytest.raises(DexViTacError, match="rclpy"):
        ManusTopicSource()


# ---------------------------------------------------------------------------- bad input
def _copy(bag: Path, dst: Path) -> Path:
    shutil.copytree(bag, dst)
    return dst


def _chunk_offsets(mcap: Path) -> list[int]:
    with open(mcap, "rb") as f:
        return [c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes]


def _assert_prefix_of(part, full) -> None:
    """Every stream of ``part`` equals the start of the same stream in ``full``."""
    for name, s in part.streams.items():
        n = len(s)
        assert 0 < n <= len(full[name])
        assert np.array_equal(s.host_ns, full[name].host_ns[:n])
        for k, v in s.fields.items():
            assert list(v) == list(full[name].fields[k][:n]) if v.dtype == object else np.array_equal(v, full[name].fields[k][:n])


def test_truncated_bag_recovers_complete_chunks_or_raises(synthetic_bag, tmp_path):
    full = read_episode(synthetic_bag)
    bag = _copy(synthetic_bag, tmp_path / "cut")
    mcap = bag / "episode.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(RecordingError, match="episode.mcap|cut") as err:
        read_episode(bag, recover=False)
    assert "recover=True" in str(err.value)
    ep = read_episode(bag)
    assert ep.metadata["recovered"]
    assert any("truncated" in n or "past the end" in n or "footer" in n for n in ep.metadata["recovery"])
    _assert_prefix_of(ep, full)
    assert 0.3 < len(ep["pose"]) / len(full["pose"]) < 0.7


def test_killed_recorder_bag_without_metadata_or_footer_is_recovered(synthetic_bag, tmp_path):
    full = read_episode(synthetic_bag)
    bag = _copy(synthetic_bag, tmp_path / "killed")
    (bag / "metadata.yaml").unlink()
    mcap = bag / "episode.mcap"
    last_chunk = _chunk_offsets(mcap)[-1]
    mcap.write_bytes(mcap.read_bytes()[:last_chunk])  # everything the dead writer had flushed
    ep = read_episode(bag)
    assert ep.metadata["recovered"] and "no metadata.yaml" in ep.metadata["recovery"][0]
    _assert_prefix_of(ep, full)
    # a chunk spans < 0.5 s, so at most ~0.5 s of the 3 s is missing
    for name in STREAM_NAMES:
        assert full[name].host_ns[-1] - ep[name].host_ns[-1] < 0.6 * NS
    assert ep.intrinsics == SYNTHETIC_INTRINSICS


def test_garbage_inside_a_chunk_drops_only_that_chunk(synthetic_bag, tmp_path):
    full = read_episode(synthetic_bag)
    bag = _copy(synthetic_bag, tmp_path / "garbage")
    mcap = bag / "episode.mcap"
    data = bytearray(mcap.read_bytes())
    offsets = _chunk_offsets(mcap)
    at = offsets[2] + 5000  # inside the third chunk's messages, framing intact
    data[at : at + 64] = np.random.default_rng(0).integers(0, 256, 64, dtype=np.uint8).tobytes()
    mcap.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="checksum|CRC"):
        read_episode(bag, recover=False)
    ep = read_episode(bag)
    assert ep.metadata["recovered"]
    assert any("CRC" in n for n in ep.metadata["recovery"])
    for name in STREAM_NAMES:  # one chunk (< 0.5 s) lost, every surviving message intact
        got, want = ep[name], full[name]
        assert 0.75 * len(want) < len(got) < len(want)
        idx = np.searchsorted(want.host_ns, got.host_ns)
        assert np.array_equal(want.host_ns[idx], got.host_ns)
        if name == "tactile":
            assert np.array_equal(want.fields["raw"][idx], got.fields["raw"])
    assert ep["tactile"].host_ns[-1] == full["tactile"].host_ns[-1]  # later chunks kept


def test_garbage_in_a_record_header_keeps_what_precedes_it(synthetic_bag, tmp_path):
    full = read_episode(synthetic_bag)
    bag = _copy(synthetic_bag, tmp_path / "header")
    mcap = bag / "episode.mcap"
    data = bytearray(mcap.read_bytes())
    at = _chunk_offsets(mcap)[3]
    data[at : at + 9] = b"\x42" + struct.pack("<Q", 2**40)  # bad opcode, absurd length
    mcap.write_bytes(bytes(data))
    # with the summary intact, the chunk index locates the (intact) chunk data: nothing
    # lost, but the damage is reported
    ep = read_episode(bag)
    assert ep.metadata["recovered"] and len(ep["pose"]) == len(full["pose"])
    assert any("resynchronised on the chunk at byte" in n for n in ep.metadata["recovery"])
    # without it (a killed recorder's file), the scan loses the damaged chunk only: it
    # resynchronises on the next valid chunk
    (bag / "metadata.yaml").unlink()
    cut = _chunk_offsets(synthetic_bag / "episode.mcap")[-1]
    mcap.write_bytes(bytes(data[:cut]))
    ep = read_episode(bag)
    assert ep.metadata["recovered"]
    assert any("past the end" in n and "resynchronised" in n for n in ep.metadata["recovery"])
    for name in STREAM_NAMES:
        got, want = ep[name], full[name]
        idx = np.searchsorted(want.host_ns, got.host_ns)
        assert np.array_equal(want.host_ns[idx], got.host_ns)  # every message kept is intact
    assert len(ep["pose"]) < len(full["pose"])
    with open(synthetic_bag / "episode.mcap", "rb") as f:
        damaged_end = make_reader(f).get_summary().chunk_indexes[3].message_end_time
    assert ep["glove"].host_ns[-1] > damaged_end  # chunks after the damage are kept


def test_a_file_of_garbage_is_a_clear_error(tmp_path):
    bag = tmp_path / "noise"
    bag.mkdir()
    (bag / "noise.mcap").write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(RecordingError, match="not an MCAP file") as err:
        read_episode(bag)
    assert "noise" in str(err.value)


def test_empty_bags_are_clear_errors(tmp_path):
    with EpisodeWriter(tmp_path / "empty"):
        pass
    with pytest.raises(RecordingError, match="no messages"):
        read_episode(tmp_path / "empty")
    (tmp_path / "zero").mkdir()
    (tmp_path / "zero" / "zero.mcap").write_bytes(b"")
    with pytest.raises(RecordingError, match="empty"):
        read_episode(tmp_path / "zero")
    (tmp_path / "nothing").mkdir()
    with pytest.raises(RecordingError, match="not a ROS2 bag"):
        read_episode(tmp_path / "nothing")
    with pytest.raises(RecordingError, match="does not exist"):
        read_episode(tmp_path / "absent")


def test_missing_stream_is_named(tmp_path):
    bag = _write(tmp_path / "ep", [s for s in _samples(0.5) if s.stream != "camera"], intrinsics=None)
    ep = read_episode(bag)
    assert set(ep.streams) == {"tactile", "glove", "pose"}
    with pytest.raises(RecordingError, match="camera") as err:
        read_episode(bag, ["tactile", "camera"])
    assert err.value.stream == "camera" and "ep.mcap" in str(err.value)
    with pytest.raises(RecordingError, match="camera"):
        require_streams(ep, ["glove", "camera"])
    require_streams(ep, ["glove", "pose"])
    with pytest.raises(ConfigError, match="unknown stream"):
        read_episode(bag, ["sonar"])


def test_only_requested_streams_are_loaded(synthetic_bag):
    ep = read_episode(synthetic_bag, ["tactile", "pose"])
    assert set(ep.streams) == {"tactile", "pose"}
    assert ep.intrinsics == SYNTHETIC_INTRINSICS


def test_wrong_type_and_undecodable_messages_are_named(tmp_path):
    ts = typestore()
    with Writer(tmp_path / "wrongtype", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/dexvitac/tactile", "std_msgs/msg/String", typestore=ts)
        w.write(c, 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    with pytest.raises(RecordingError, match="type std_msgs/msg/String, expected dexvitac_msgs/msg/TactileArray") as err:
        read_episode(tmp_path / "wrongtype")
    assert err.value.stream == "tactile"
    with Writer(tmp_path / "bad", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/dexvitac/tactile", "dexvitac_msgs/msg/TactileArray", typestore=ts)
        w.write(c, 1, b"\x00\x01\x00\x00" + b"\xff" * 40)
    with pytest.raises(RecordingError, match="message 0 on /dexvitac/tactile does not decode") as err:
        read_episode(tmp_path / "bad")
    assert err.value.stream == "tactile"
