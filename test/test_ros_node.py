"""The node in process over DDS (isolated ROS_DOMAIN_ID from conftest): pose in -> mesh out,
joint states move the skeleton, QoS compatibility, the latched topology, diagnostics."""
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import (QoSProfile, ReliabilityPolicy,  # noqa: E402
                       qos_check_compatible, QoSCompatibility)
from geometry_msgs.msg import PoseStamped  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from shape_msgs.msg import Mesh  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402

from contact_deform.ros import meshmsg  # noqa: E402
from contact_deform.ros.node import LATCHED, RELIABLE, SENSOR, ContactDeformNode  # noqa: E402
from contact_deform.ros.params import NodeConfig  # noqa: E402

TIMEOUT = 20.0
DEEP = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture(scope="module")
def hand_sim():
    from contact_deform.dynamics.simulator import Simulator
    return Simulator.from_scene_name("hand", "small", models=None)


class Harness:
    """The node plus a peer node on one executor spinning in a thread."""

    def __init__(self, sim, **cfg):
        sim.reset()
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        defaults = NodeConfig(scene="hand", variant="small", models="none", diagnostics_rate=10.0,
                              **cfg)
        self.node = ContactDeformNode(defaults, sim=sim, context=self.ctx)
        self.peer = rclpy.create_node("peer", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.peer)
        self.got: dict[str, list] = {}
        self.thread = threading.Thread(target=self.ex.spin, daemon=True)
        self.thread.start()

    def subscribe(self, cls, topic, qos):
        self.got[topic] = []
        return self.peer.create_subscription(cls, topic, self.got[topic].append, qos, raw=True)

    def wait(self, cond, timeout=TIMEOUT):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if cond():
                return True
            time.sleep(0.005)
        return False

    def close(self):
        self.ex.shutdown()
        self.thread.join(10)
        self.node.close()
        self.node.destroy_node()
        self.peer.destroy_node()
        rclpy.shutdown(context=self.ctx)


def _pose_msg(node, z, frame="world"):
    m = PoseStamped()
    m.header.frame_id = frame
    m.header.stamp = node.get_clock().now().to_msg()
    m.pose.position.x, m.pose.position.y, m.pose.position.z = 0.0, 0.045, z
    m.pose.orientation.w = 1.0
    return m


def test_pose_in_mesh_out(hand_sim):
    h = Harness(hand_sim)
    try:
        # deep reader queues: this executor also runs the node, so the peer's callbacks can
        # wait several steps (a separate subscriber process would not)
        h.subscribe(PointCloud2, "/contact_deform/mesh/points", DEEP)
        h.subscribe(Marker, "/contact_deform/mesh/marker", DEEP)
        h.subscribe(DiagnosticArray, "/diagnostics", DEEP)
        pub = h.peer.create_publisher(PoseStamped, "/contact_deform/cube/pose", SENSOR)
        assert h.wait(lambda: pub.get_subscription_count() > 0)
        rest = hand_sim.rest_vertices.copy()
        # press the cube 6 mm into the palm (surface z = -0.0125, cube half size 0.02)
        z_touch = -0.0325
        for k in range(60):
            pub.publish(_pose_msg(h.peer, z_touch + 0.006 * min(1.0, k / 30)))
            time.sleep(0.01)
        assert h.wait(lambda: len(h.got["/diagnostics"]) >= 2)
        assert h.node.core.counters.get("poses", 0) > 0  # sensor QoS keeps the latest only
        assert h.wait(lambda: h.node.core.stats.max_penetration > 1e-3)
        n0 = len(h.got["/contact_deform/mesh/points"])
        assert h.wait(lambda: len(h.got["/contact_deform/mesh/points"]) > n0 + 5)
        hdr, xyz = meshmsg.read_pointcloud_xyz(h.got["/contact_deform/mesh/points"][-1])
        assert hdr[2] == "world" and xyz.shape == rest.shape
        d = xyz - rest
        under = (np.abs(rest[:, 0]) < 0.015) & (np.abs(rest[:, 1] - 0.045) < 0.015) & (rest[:, 2] < 0)
        far = rest[:, 1] > 0.15  # fingertips
        assert d[under, 2].mean() > 5e-4            # the palm under the cube is pushed up (+z)
        assert np.abs(d[under, 2]).mean() > 3 * np.abs(d[far, 2]).mean()
        # stamps are simulation time: consecutive points messages whole steps apart (one,
        # unless a slow machine made the clock skip ahead, which is counted)
        stamps = [meshmsg.read_pointcloud_xyz(b)[0] for b in h.got["/contact_deform/mesh/points"][-5:]]
        ns = np.array([s * 10**9 + n for s, n, _ in stamps])
        steps = np.diff(ns) / h.node.core.dt_ns
        assert np.all(steps == np.round(steps)) and np.all(steps >= 1)
        assert np.all(steps == 1) or h.node.core.counters.get("clock_skips", 0) > 0
        # the marker carries the same surface, as triangles
        _, P = meshmsg.read_marker_points(h.got["/contact_deform/mesh/marker"][-1])
        assert P.shape == (3 * len(hand_sim.surface_faces), 3) and np.all(np.isfinite(P))
        diag = deserialize_message(h.got["/diagnostics"][-1], DiagnosticArray)
        by = {s.name: {kv.key: kv.value for kv in s.values} for s in diag.status}
        assert by["contact_deform: contact cube"]["field"] == "none"
        assert int(by["contact_deform: simulation"]["steps"]) > 0
    finally:
        h.close()


def test_joint_states_move_the_skeleton(hand_sim):
    h = Harness(hand_sim, colliders=["cube"])
    try:
        h.subscribe(PointCloud2, "/contact_deform/mesh/points", RELIABLE)
        pub = h.peer.create_publisher(JointState, "/joint_states", SENSOR)
        assert h.wait(lambda: pub.get_subscription_count() > 0)
        rest = hand_sim.rest_vertices.copy()
        names = [n for n in hand_sim.joint_names if n.startswith("index") and n.endswith("flex")]
        for _ in range(40):
            js = JointState(name=names, position=[0.8] * len(names))
            js.header.stamp = h.peer.get_clock().now().to_msg()
            pub.publish(js)
            time.sleep(0.02)
        assert h.wait(lambda: h.node.core.counters.get("joint_states", 0) >= 5)
        n0 = len(h.got["/contact_deform/mesh/points"])
        assert h.wait(lambda: len(h.got["/contact_deform/mesh/points"]) > n0 + 20)
        _, xyz = meshmsg.read_pointcloud_xyz(h.got["/contact_deform/mesh/points"][-1])
        move = np.linalg.norm(xyz - rest, axis=1)
        tip = np.argmin(np.linalg.norm(rest - [0.0439, 0.1739, 0.0], axis=1))  # index fingertip
        pinky_tip = np.argmin(np.linalg.norm(rest - [-0.0487, 0.1515, 0.0], axis=1))
        assert move[tip] > 0.01                     # flexed by centimetres
        assert move[pinky_tip] < 0.2 * move[tip]    # the other fingers stay
        assert h.node.core.counters.get("unknown_joint", 0) == 0
    finally:
        h.close()


def test_qos_compatibility_and_latched_topology(hand_sim):
    # poses: best-effort subscription accepts reliable and best-effort publishers (WARNING
    # only says liveliness is system_default on both sides; ERROR means they never connect)
    be_pub = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    rel_pub = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    for p in (be_pub, rel_pub):
        assert qos_check_compatible(p, SENSOR)[0] != QoSCompatibility.ERROR
    # outputs: reliable publishers serve reliable and best-effort subscribers;
    # the topology needs transient local on the subscriber too to get the old sample
    assert qos_check_compatible(RELIABLE, QoSProfile(
        depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))[0] != QoSCompatibility.ERROR
    assert qos_check_compatible(LATCHED, LATCHED)[0] != QoSCompatibility.ERROR
    assert qos_check_compatible(SENSOR, RELIABLE)[0] == QoSCompatibility.ERROR  # documented trap
    h = Harness(hand_sim)
    try:
        pubs = [h.peer.create_publisher(PoseStamped, "/contact_deform/cube/pose", q)
                for q in (be_pub, rel_pub)]
        assert h.wait(lambda: all(p.get_subscription_count() > 0 for p in pubs))
        ci = h.node.core.colliders["cube"]
        for z, p in zip((0.3, 0.4), pubs):  # each publisher's pose reaches the node
            def arrived(z=z, p=p):
                p.publish(_pose_msg(h.peer, z))
                return ci.target is not None and abs(ci.target.t[2] - z) < 1e-12
            assert h.wait(arrived)
        # a late subscriber gets the topology published before it existed
        h.subscribe(Mesh, "/contact_deform/mesh/topology", LATCHED)
        h.subscribe(PointCloud2, "/contact_deform/mesh/points",
                    QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        assert h.wait(lambda: len(h.got["/contact_deform/mesh/topology"]) == 1)
        assert h.wait(lambda: len(h.got["/contact_deform/mesh/points"]) > 0)
        mesh = deserialize_message(h.got["/contact_deform/mesh/topology"][0], Mesh)
        F = np.array([t.vertex_indices for t in mesh.triangles])
        np.testing.assert_array_equal(F, hand_sim.surface_faces)
        assert len(mesh.vertices) == len(hand_sim.rest_vertices)
        # a pose in another frame: rejected over DDS too, counted
        pubs[1].publish(_pose_msg(h.peer, 0.3, frame="camera"))
        assert h.wait(lambda: h.node.core.counters.get("wrong_frame", 0) == 1)
    finally:
        h.close()


def test_unwritable_record_path_disables_recording_not_the_node(hand_sim, tmp_path):
    (tmp_path / "file").write_text("x")
    h = Harness(hand_sim, record_path=str(tmp_path / "file" / "bag"))
    try:
        assert h.node.recorder is None
        assert h.node.core.extra_status["recording"].startswith("failed")
        assert h.wait(lambda: h.node.core.stats.steps > 3)  # the simulation goes on
    finally:
        h.close()


def test_core_messages_of_every_severity_in_any_order(hand_sim):
    """The core logs through one method at several severities (an error after a warning
    after an info, repeatedly): rclpy ties a severity to each call site, so a single call
    site for all of them raised ValueError and stopped the node."""
    h = Harness(hand_sim)
    try:
        now = h.node._now()
        for k, level in enumerate(["warn", "error", "info", "error", "warn", "info"]):
            h.node.core.warn(f"key{k}", f"message {k} at {level}", now, level)
            h.node._log(level, f"direct {k}")
    finally:
        h.close()


@pytest.mark.parametrize("poll_rate", [360.0, 0.0])
def test_inputs_are_polled_or_taken_by_a_callback_per_message(hand_sim, poll_rate):
    """NodeConfig.input_poll_rate > 0: the executor never runs the input subscriptions (no
    wake-up per message); the timer takes the newest sample of each, and poses still reach
    the simulation. 0: a callback per message, as before."""
    h = Harness(hand_sim, colliders=["cube"], input_poll_rate=poll_rate)
    calls = []
    real = h.node._on_pose
    h.node._on_pose = lambda accept, data: (calls.append(1), real(accept, data))
    try:
        from contact_deform.ros.node import _Polled

        sub = h.node.subs[0][0]
        # polled: a group the executor never runs (it never enters the wait set)
        assert isinstance(sub.callback_group, _Polled) is (poll_rate > 0)
        if poll_rate > 0:
            assert not h.ex.can_execute(sub)
        assert h.node.timer.timer_period_ns == pytest.approx(1e9 / max(poll_rate, 180.0), rel=1e-6)
        pub = h.peer.create_publisher(PoseStamped, "/contact_deform/cube/pose", SENSOR)
        assert h.wait(lambda: pub.get_subscription_count() > 0)
        for k in range(40):
            pub.publish(_pose_msg(h.peer, -0.0325 + 0.004 * min(1.0, k / 20)))
            time.sleep(0.01)
        assert h.wait(lambda: h.node.core.counters.get("poses", 0) >= 10)
        assert h.wait(lambda: h.node.core.stats.max_penetration > 1e-3)
        assert (len(calls) > 0) is (poll_rate == 0)
    finally:
        h.close()


def test_the_process_loop_polls_without_the_executor_and_still_serves_it(hand_sim):
    """ContactDeformNode.spin (main's loop) with polled inputs: the step timer is cancelled
    and the loop ticks itself -- poses reach the simulation, steps run at the sim rate --
    while the executor still serves the node (a parameter service call from a peer is
    answered) once per EXECUTOR_PERIOD; it returns once ``done``."""
    from rcl_interfaces.srv import GetParameters

    sim = hand_sim
    sim.reset()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = ContactDeformNode(NodeConfig(scene="hand", variant="small", models="none",
                                        colliders=["cube"], input_poll_rate=1000.0),
                             sim=sim, context=ctx)
    peer = rclpy.create_node("peer", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(peer)
    th = threading.Thread(target=node.spin, args=(ex,), daemon=True)
    try:
        th.start()
        pub = peer.create_publisher(PoseStamped, "/contact_deform/cube/pose", SENSOR)
        cli = peer.create_client(GetParameters, "/contact_deform_node/get_parameters")
        t_end = time.monotonic() + TIMEOUT
        while (pub.get_subscription_count() == 0 or not cli.service_is_ready()) and \
                time.monotonic() < t_end:
            time.sleep(0.01)
        fut = cli.call_async(GetParameters.Request(names=["sim_rate", "input_poll_rate"]))
        s0, t0 = node.core.stats.steps, time.monotonic()
        for k in range(60):
            pub.publish(_pose_msg(peer, -0.0325 + 0.004 * min(1.0, k / 20)))
            time.sleep(0.01)
        while not fut.done() and time.monotonic() < t_end:
            time.sleep(0.01)
        rate = (node.core.stats.steps - s0) / (time.monotonic() - t0)
        assert fut.done()
        assert [v.double_value for v in fut.result().values] == [90.0, 1000.0]
        assert node.timer.is_canceled()
        assert node.core.counters.get("poses", 0) >= 20
        assert node.core.stats.max_penetration > 1e-3
        assert 60.0 < rate < 100.0, rate
    finally:
        node.done = True
        th.join(10)
        assert not th.is_alive()
        node.close()
        node.destroy_node()
        peer.destroy_node()
        rclpy.shutdown(context=ctx)
