"""contact-deform-replay: recorded inputs go out at their recorded offsets (the schedule
checked exactly; the achieved timing is the command's printed figure, not a test: tests time
nothing), restamped, every message in order to a subscriber in another process; a damaged bag
replays what precedes the damage, then fails clearly."""
import os
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from contact_deform.ros import bag  # noqa: E402
from contact_deform.ros.core import JOINT_TYPE, POSE_TYPE, QOS_RECORD  # noqa: E402
from contact_deform.ros.driver import joint_state_cdr, pose_stamped_cdr  # noqa: E402
from contact_deform.ros.replay import load_inputs, restamp  # noqa: E402
from contact_deform.ros.inputs import parse_pose_stamped  # noqa: E402

T0 = 10**18


def _write(path, n=240, chunk_size=1 << 20):
    """Poses at irregular 4..12 ms intervals (~1.9 s) and joint states every 5th."""
    rng = np.random.default_rng(3)
    gaps = rng.integers(4_000_000, 12_000_000, size=n)
    times = T0 + np.concatenate([[0], np.cumsum(gaps[:-1])])
    with bag.BagWriter(path, chunk_size=chunk_size) as w:
        w.add_topic("/p", POSE_TYPE, QOS_RECORD["sensor"])
        w.add_topic("/j", JOINT_TYPE, QOS_RECORD["sensor"])
        w.add_topic("/out", "sensor_msgs/msg/PointCloud2", QOS_RECORD["reliable"])  # not an input
        for k, t in enumerate(times):
            w.write("/p", pose_stamped_cdr(int(t), "world", (k * 1e-3, 0, 0), (0, 0, 0, 1)), int(t))
            if k % 5 == 0:
                w.write("/j", joint_state_cdr(int(t), ["a"], [k * 0.01]), int(t))
    return times


def test_restamp_and_input_selection(tmp_path):
    _write(tmp_path / "b", n=20)
    msgs, damage = load_inputs(str(tmp_path / "b"))
    assert damage is None and {m.topic for m in msgs} == {"/p", "/j"} and len(msgs) == 24
    p = parse_pose_stamped(restamp(msgs[0].data, 5 * 10**9 + 7))
    assert p.stamp_ns == 5 * 10**9 + 7 and p.frame_id == "world"


def test_replay_schedules_every_input_at_its_recorded_offset(tmp_path):
    """Replayer.play: message k is due at (t_k - t_0) / rate exactly, is never sent before it
    is due, goes out in recorded order, and inputs are restamped at send time."""
    from types import SimpleNamespace

    from contact_deform.ros.replay import Replayer

    _write(tmp_path / "b", n=30)
    msgs, _ = load_inputs(str(tmp_path / "b"))
    sent = []
    clock = SimpleNamespace(now=lambda: SimpleNamespace(nanoseconds=7 * 10**9 + len(sent)))
    node = SimpleNamespace(
        get_clock=lambda: clock,
        create_publisher=lambda cls, topic, qos: SimpleNamespace(
            publish=lambda data, t=topic: sent.append((t, data))))
    rp = Replayer(node, msgs, {"/p": None, "/j": None})
    rate = 4.0
    assert rp.play(rate=rate) == len(msgs)
    due = np.array([d for d, _ in rp.send_log])
    offsets = np.array([m.log_time - msgs[0].log_time for m in msgs])
    np.testing.assert_array_equal(due, (offsets / rate).astype(np.int64))
    assert np.all(rp.timing_errors_ms() >= 0)  # never early
    assert [t for t, _ in sent] == [m.topic for m in msgs]
    poses = [parse_pose_stamped(d) for t, d in sent if t == "/p"]
    assert [p.position[0] for p in poses] == pytest.approx(np.arange(30) * 1e-3)
    # the send clock (7 s + the messages sent before), not the recording's (T0 = 1e18)
    assert all(7 * 10**9 <= p.stamp_ns < 7 * 10**9 + len(msgs) for p in poses)


def test_replay_sends_every_input_in_order_restamped(tmp_path):
    times = _write(tmp_path / "b")
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("replay_listener", context=ctx)
    rx = {"/p": [], "/j": []}

    def on(topic):
        return rx[topic].append

    deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)  # keep every sample
    node.create_subscription(PoseStamped, "/p", on("/p"), deep, raw=True)
    node.create_subscription(JointState, "/j", on("/j"), deep, raw=True)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        out = subprocess.run([sys.executable, "-m", "contact_deform.ros.replay",
                              str(tmp_path / "b"), "--wait", "20"], capture_output=True,
                             text=True, timeout=90, env=dict(os.environ))
        t_end = time.monotonic() + 10  # the last samples may still be in the executor's queue
        while len(rx["/p"]) < len(times) and time.monotonic() < t_end:
            time.sleep(0.01)
    finally:
        ex.shutdown()
        th.join(10)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert out.returncode == 0, out.stderr
    m = re.search(r"sent (\d+) messages; timing error p50 ([\d.]+) ms, p99 ([\d.]+) ms", out.stdout)
    assert m and int(m.group(1)) == len(times) + len(times[::5])
    xs = [parse_pose_stamped(d).position[0] for d in rx["/p"]]
    missing = sorted(set(range(len(times))) - {int(round(x * 1e3)) for x in xs})
    assert missing == [], f"lost {missing}"  # nothing lost
    assert np.allclose(xs, np.arange(len(times)) * 1e-3)  # in order
    # restamped at send time: stamps follow the arrival clock, not the recording's
    stamps = np.array([parse_pose_stamped(d).stamp_ns for d in rx["/p"]])
    assert np.all(np.diff(stamps) > 0) and stamps[0] > times[-1]


def test_damaged_bag_replays_what_precedes_then_errors(tmp_path):
    _write(tmp_path / "b", chunk_size=2000)  # many chunks, as a long recording has
    data = (tmp_path / "b" / "b_0.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    msgs, damage = load_inputs(str(tmp_path / "cut.mcap"))
    assert damage is not None and "damaged after" in damage
    assert 50 < len(msgs) < 288
    assert [m.log_time for m in msgs] == sorted(m.log_time for m in msgs)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap at all")
    out = subprocess.run([sys.executable, "-m", "contact_deform.ros.replay",
                          str(tmp_path / "junk.mcap"), "--wait", "0"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "error" in out.stderr and "junk.mcap" in out.stderr
