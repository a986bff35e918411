"""rosbag2-compatible MCAP: written by bag.BagWriter, read back by mcap + mcap_ros2, rosbags
(AnyReader on the directory and on the bare file) and rclpy; recovery after a kill."""
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy")
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

from contact_deform.errors import BagError  # noqa: E402
from contact_deform.ros import bag, meshmsg, msgdefs  # noqa: E402
from contact_deform.ros.driver import joint_state_cdr, pose_stamped_cdr  # noqa: E402
from contact_deform.ros.recorder import Recorder  # noqa: E402

N = 6


def _pose(i: int) -> PoseStamped:
    p = PoseStamped()
    p.header.frame_id = "world"
    p.header.stamp.sec, p.header.stamp.nanosec = 100 + i, 1000 * i
    p.pose.position.x, p.pose.position.y, p.pose.position.z = 0.1 * i, -0.2, 0.3 + i
    p.pose.orientation.z, p.pose.orientation.w = 0.6, 0.8
    return p


def _joints(i: int) -> JointState:
    j = JointState()
    j.header.stamp.sec = 100 + i
    j.name = ["a", "bb", "ccc"]
    j.position = [0.1 * i, 0.2, -0.3]
    return j


@pytest.fixture()
def sample_bag(tmp_path):
    rng = np.random.default_rng(0)
    V = rng.normal(size=(7, 3))
    F = rng.integers(0, 7, size=(5, 3))
    marker = meshmsg.TriangleListMarker(F, "world")
    cloud = meshmsg.PointCloudXYZ(7, "world")
    path = tmp_path / "run"
    with bag.BagWriter(path) as w:
        w.add_topic("/pose", "geometry_msgs/msg/PoseStamped", bag.qos_dict("best_effort", depth=5))
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        w.add_topic("/marker", "visualization_msgs/msg/Marker")
        w.add_topic("/points", "sensor_msgs/msg/PointCloud2")
        for i in range(N):
            t = 10**18 + i * 10_000_000
            w.write("/pose", serialize_message(_pose(i)), t)
            # our own CDR: rclpy's serialize_message appends 8 stale bytes to a JointState with
            # empty velocity/effort, which rosbags rejects ("CDR message size mismatch")
            w.write("/joint_states", joint_state_cdr(t, ["a", "bb", "ccc"], _joints(i).position), t + 1)
            w.write("/marker", marker.serialize(V + i, 100 + i, 0), t + 2)
            w.write("/points", cloud.serialize(V + i, 100 + i, 0), t + 3)
        w.finish()
        w.finish()  # idempotent
        with pytest.raises(BagError, match="after finish"):
            w.write("/pose", b"", 0)
    return path, V, F


def _check_pose(msg, i):
    ref = _pose(i)
    assert msg.header.frame_id == "world"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (100 + i, 1000 * i)
    p, q = msg.pose.position, msg.pose.orientation
    assert (p.x, p.y, p.z) == (ref.pose.position.x, -0.2, 0.3 + i)
    assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.6, 0.8)


def test_layout_metadata_and_schema(sample_bag):
    path, _, _ = sample_bag
    assert (path / "metadata.yaml").is_file() and (path / "run_0.mcap").is_file()
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == 4 * N and info["relative_file_paths"] == ["run_0.mcap"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts == {"/pose": N, "/joint_states": N, "/marker": N, "/points": N}
    from mcap.reader import make_reader
    with open(path / "run_0.mcap", "rb") as fh:
        r = make_reader(fh)
        assert r.get_header().profile == "ros2"
        summary = r.get_summary()
        meta = list(r.iter_metadata())
    assert [m.name for m in meta] == ["rosbag2"]
    assert yaml.safe_load(meta[0].metadata["serialized_metadata"])["message_count"] == 4 * N
    for ch in summary.channels.values():
        sc = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "cdr" and sc.encoding == "ros2msg"
        assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
        assert ch.metadata["topic_type_hash"] == msgdefs.type_hash(sc.name)
        qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
        assert qos[0]["reliability"] == ("best_effort" if ch.topic == "/pose" else "reliable")
    # schema: root text, then each dependency once after 80 '=' and 'MSG: pkg/Type'
    text = msgdefs.message_definition("visualization_msgs/msg/Marker")
    blocks = text.split("\n" + "=" * 80 + "\n")
    names = [b.splitlines()[0] for b in blocks[1:]]
    assert all(n.startswith("MSG: ") for n in names) and len(names) == len(set(names))
    assert {"MSG: std_msgs/Header", "MSG: geometry_msgs/Point", "MSG: builtin_interfaces/Time",
            "MSG: visualization_msgs/UVCoordinate", "MSG: sensor_msgs/CompressedImage"} <= set(names)
    assert names.index("MSG: std_msgs/Header") < names.index("MSG: builtin_interfaces/Time")
    assert blocks[0].strip() == msgdefs.msg_text("visualization_msgs/msg/Marker").strip()


def test_read_back_mcap_ros2(sample_bag):
    path, V, F = sample_bag
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    seen = {}
    with open(path / "run_0.mcap", "rb") as fh:
        decoded = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    for _, channel, _, msg in decoded:
        i = seen.get(channel.topic, 0)
        seen[channel.topic] = i + 1
        if channel.topic == "/pose":
            _check_pose(msg, i)
        elif channel.topic == "/joint_states":
            assert list(msg.name) == ["a", "bb", "ccc"]
            assert list(msg.position) == [0.1 * i, 0.2, -0.3]
        elif channel.topic == "/marker":
            P = np.array([[p.x, p.y, p.z] for p in msg.points])
            np.testing.assert_array_equal(P, (V + i)[F.ravel()])
            assert msg.type == 11 and msg.header.stamp.sec == 100 + i
        else:
            xyz = np.frombuffer(bytes(msg.data), "<f4").reshape(-1, 3)
            np.testing.assert_array_equal(xyz, (V + i).astype(np.float32))
    assert seen == {"/pose": N, "/joint_states": N, "/marker": N, "/points": N}


@pytest.mark.parametrize("which", ["dir", "file"])
def test_read_back_rosbags(sample_bag, which):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    path, V, F = sample_bag
    target = path if which == "dir" else path / "run_0.mcap"
    with AnyReader([Path(target)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        assert {c.topic: c.msgcount for c in r.connections} == \
            {"/pose": N, "/joint_states": N, "/marker": N, "/points": N}
        i = {}
        for c, t, raw in r.messages():
            k = i.get(c.topic, 0)
            i[c.topic] = k + 1
            msg = r.deserialize(raw, c.msgtype)
            if c.topic == "/pose":
                _check_pose(msg, k)
            elif c.topic == "/marker":
                P = np.array([[p.x, p.y, p.z] for p in msg.points])
                np.testing.assert_array_equal(P, (V + k)[F.ravel()])
            elif c.topic == "/points":
                assert msg.width == 7 and msg.point_step == 12 and msg.is_dense


def test_read_back_rclpy_and_reader(sample_bag):
    path, V, F = sample_bag
    msgs = list(bag.read_messages(path))
    assert len(msgs) == 4 * N
    assert [m.log_time for m in msgs] == sorted(m.log_time for m in msgs)
    types = {"geometry_msgs/msg/PoseStamped": PoseStamped, "sensor_msgs/msg/JointState": JointState,
             "visualization_msgs/msg/Marker": Marker, "sensor_msgs/msg/PointCloud2": PointCloud2}
    poses = [deserialize_message(m.data, types[m.type_name]) for m in msgs if m.topic == "/pose"]
    for i, p in enumerate(poses):
        _check_pose(p, i)
    marker = deserialize_message(next(m.data for m in msgs if m.topic == "/marker"), Marker)
    assert len(marker.points) == 3 * len(F)
    topics = bag.read_topics(path)
    assert topics["/pose"]["qos"][0]["depth"] == 5 and topics["/marker"]["type"].endswith("Marker")
    only = list(bag.read_messages(path, topics=["/pose"]))
    assert len(only) == N and {m.topic for m in only} == {"/pose"}
    _check_pose(deserialize_message(only[0].data, PoseStamped), 0)


def test_driver_cdr_equals_rclpy_messages():
    b = joint_state_cdr(5 * 10**9 + 7, ["a", "bb"], [0.5, -1.0])
    j = deserialize_message(b, JointState)
    assert list(j.name) == ["a", "bb"] and list(j.position) == [0.5, -1.0]
    assert (j.header.stamp.sec, j.header.stamp.nanosec) == (5, 7) and len(j.velocity) == 0
    ref = serialize_message(j)  # rclpy's: stale padding bytes and 8 trailing extra bytes
    assert len(ref) >= len(b) and ref[:17] == b[:17]
    p = deserialize_message(pose_stamped_cdr(10**9, "world", (1, 2, 3), (0, 0, 0.6, 0.8)), PoseStamped)
    assert (p.pose.position.z, p.pose.orientation.w, p.header.frame_id) == (3.0, 0.8, "world")


def test_truncated_bag_stream_read_and_recover(sample_bag, tmp_path):
    path, _, _ = sample_bag
    data = (path / "run_0.mcap").read_bytes()
    broken = tmp_path / "broken.mcap"
    # cut inside the summary: all messages are intact, the index is gone
    broken.write_bytes(data[: int(len(data) * 0.93)])
    with pytest.raises(BagError, match="not a complete MCAP"):
        list(bag.read_messages(broken))
    n, damage = bag.recover(broken, tmp_path / "fixed")
    assert n == 4 * N and damage is not None and "damaged" in damage
    assert len(list(bag.read_messages(tmp_path / "fixed"))) == 4 * N
    # corrupt a byte inside the chunk: what precedes it is still delivered, then a BagError
    bad = bytearray(data)
    bad[len(bad) // 2:len(bad) // 2 + 64] = b"\xff" * 64
    (tmp_path / "corrupt.mcap").write_bytes(bytes(bad[: len(bad) // 2 + 64]))
    got = []
    with pytest.raises(BagError, match="damaged"):
        for m in bag.read_messages(tmp_path / "corrupt.mcap", stream=True):
            got.append(m)
    assert len(got) < 4 * N


def test_recorder_flushes_so_a_kill_loses_at_most_the_flush_period(tmp_path):
    rec = Recorder(str(tmp_path / "live"), flush_period=0.2)
    rec.add_topic("/pose", "geometry_msgs/msg/PoseStamped", bag.qos_dict("best_effort"))
    for i in range(50):
        assert rec.write("/pose", serialize_message(_pose(i)), 10**18 + i)
    deadline = time.monotonic() + 10
    snapshot = b""
    while time.monotonic() < deadline:  # a copy of the open file is what SIGKILL would leave
        snapshot = (tmp_path / "live" / "live_0.mcap").read_bytes()
        if rec.written == 50 and len(snapshot) > 3000:
            break
        time.sleep(0.05)
    (tmp_path / "killed.mcap").write_bytes(snapshot)
    n, damage = bag.recover(tmp_path / "killed.mcap", tmp_path / "recovered")
    assert n == 50 and damage is not None
    poses = [deserialize_message(m.data, PoseStamped) for m in bag.read_messages(tmp_path / "recovered")]
    _check_pose(poses[49], 49)
    rec.close()
    rec.close()
    assert len(list(bag.read_messages(tmp_path / "live"))) == 50  # closed properly: summary


def test_recorder_full_disk_stops_with_an_error(tmp_path):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    d = tmp_path / "full"
    d.mkdir()
    (d / "full_0.mcap").symlink_to("/dev/full")
    with pytest.raises((OSError, BagError)):
        w = bag.BagWriter(d, overwrite=True)  # the header write is buffered ...
        w.flush()                             # ... and fails here
    shutil.rmtree(d)
    d.mkdir()
    (d / "full_0.mcap").symlink_to("/dev/full")
    rec = Recorder(str(d), flush_period=0.05, overwrite=True)  # ENOSPC at its first flush
    rec.add_topic("/pose", "geometry_msgs/msg/PoseStamped", bag.qos_dict())
    deadline = time.monotonic() + 10
    while rec.error is None and time.monotonic() < deadline:
        rec.write("/pose", serialize_message(_pose(0)), 1)
        time.sleep(0.02)
    assert rec.error is not None and "No space" in rec.error
    assert rec.write("/pose", b"x", 2) is False and rec.state.startswith("stopped")
    rec.close()


def test_unwritable_path_is_a_clear_error(tmp_path):
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro" / "x").write_text("occupied")
    with pytest.raises(BagError, match="not empty"):
        bag.BagWriter(tmp_path / "ro")
    with pytest.raises(BagError, match="expected a bag directory"):
        list(bag.read_messages(tmp_path / "missing"))
