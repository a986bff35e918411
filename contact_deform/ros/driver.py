"""contact_deform_driver: scripted collider trajectories and joint motion for each bundled scene.

    ros2 run contact_deform contact_deform_driver --ros-args -p scene:=hand -p colliders:="[cube]"

Each collider presses into the object along a fixed direction with a smooth cosine profile
(clearance -> max depth -> clearance every ``period`` seconds) while swaying and turning a
little, so the contact moves across the surface and the collider-space field sees changing
relative frames; the hand's fingers flex in a slow wave. The scripts are plain functions of
time (``collider_pose``, ``joint_positions``) so the demo and the tests can write the same
inputs into a bag without DDS.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from ..geometry import axis_angle_to_matrix, matrix_to_quat
from .cdr import CdrWriter


@dataclass(frozen=True)
class Press:
    """A collider pressing along ``direction`` (unit, into the object)."""

    contact: tuple[float, float, float]  # collider origin at first touch, world [m]
    direction: tuple[float, float, float]
    clearance: float     # start this far before touch [m]
    depth: float         # deepest penetration asked for [m]
    period: float        # one press cycle [s]
    sway: float = 0.004  # lateral sway amplitude [m]
    turn: float = 0.3    # yaw amplitude about the press axis [rad]
    axis_tilt: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rest orientation (axis-angle)
    phase: float = 0.0   # [s]


# Contact points from the scene geometry (config/scenes.yaml): the hand's palm faces -z
# (surface z = -0.0125), the jelly's top is z = 0.06, the duck's back / side.
SCRIPTS: dict[str, dict[str, Press]] = {
    "hand": {"cube": Press((0.0, 0.045, -0.0325), (0, 0, 1), 0.012, 0.010, 4.0),
             "sphere": Press((0.0, 0.09, -0.0425), (0, 0, 1), 0.012, 0.010, 5.0, phase=2.0)},
    "jelly": {"sphere": Press((0.0, 0.0, 0.08), (0, 0, -1), 0.01, 0.016, 4.0),
              "star": Press((0.02, 0.0, 0.075), (0, 0, -1), 0.01, 0.010, 4.0, phase=2.0)},
    "duck": {"sphere": Press((-0.01, 0.0, 0.0444), (0, 0, -1), 0.01, 0.010, 4.0),
             "fingertip": Press((0.0, -0.064, 0.0), (0, 1, 0), 0.01, 0.008, 5.0,
                                axis_tilt=(np.pi / 2, 0.0, 0.0), phase=2.5)},
}
FINGER_WAVE = 0.35  # [rad] flexion amplitude of the hand's finger joints


def _perp(d: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    p = np.cross(d, a)
    return p / np.linalg.norm(p)


def collider_pose(scene: str, name: str, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion xyzw (4,)) of collider ``name`` at time t [s], world."""
    try:
        s = SCRIPTS[scene][name]
    except KeyError:
        raise KeyError(f"no driver script for collider {name!r} of scene {scene!r}; scripts: "
                       f"{ {k: sorted(v) for k, v in SCRIPTS.items()} }") from None
    d = np.asarray(s.direction, float)
    d /= np.linalg.norm(d)
    w = 2 * np.pi * (t + s.phase) / s.period
    travel = -s.clearance + (s.clearance + s.depth) * 0.5 * (1 - np.cos(w))
    pos = np.asarray(s.contact, float) + d * travel + _perp(d) * s.sway * np.sin(0.5 * w)
    R = axis_angle_to_matrix(d * s.turn * np.sin(0.37 * w)) @ axis_angle_to_matrix(s.axis_tilt)
    return pos, matrix_to_quat(R)


def joint_positions(names: list[str], t: float) -> np.ndarray:
    """(j,) joint angles [rad]: flexion joints in a slow wave, the others at zero."""
    out = np.zeros(len(names))
    for i, n in enumerate(names):
        if n.endswith("_flex") and not n.startswith("wrist"):
            out[i] = FINGER_WAVE * 0.5 * (1 - np.cos(2 * np.pi * t / 3.0 + 0.7 * i))
    return out


def scene_joint_names(scene: str) -> list[str]:
    """The dof names of a scene's skeleton from config/scenes.yaml (no scene build)."""
    from ..scenes import load_specs

    spec = load_specs()[scene]
    return [d["name"] for b in (spec.skeleton or []) for d in b.get("dofs", [])]


def pose_stamped_cdr(t_ns: int, frame_id: str, pos, quat) -> bytes:
    """geometry_msgs/PoseStamped CDR (no rclpy)."""
    w = CdrWriter()
    w.header(t_ns // 1_000_000_000, t_ns % 1_000_000_000, frame_id)
    w.f64s(*map(float, pos), *map(float, quat))
    return w.getvalue()


def joint_state_cdr(t_ns: int, names: list[str], positions) -> bytes:
    """sensor_msgs/JointState CDR with positions only (no rclpy)."""
    w = CdrWriter()
    w.header(t_ns // 1_000_000_000, t_ns % 1_000_000_000, "")
    w.u32(len(names))
    for n in names:
        w.string(n)
    w.seq(np.asarray(positions, float), "<f8", 8)
    w.u32(0)
    w.u32(0)
    return w.getvalue()


def write_input_bag(path: str, scene: str, colliders: list[str], duration: float,
                    rate: float = 200.0, joint_rate: float = 50.0, t0_ns: int = 10**18,
                    frame_id: str = "world", joints: list[str] | None = None) -> int:
    """The driver's inputs for ``duration`` seconds written straight into a bag (no DDS).

    Returns the number of messages. Topics as NodeConfig(colliders=...) names them.
    """
    from .bag import BagWriter
    from .core import JOINT_TYPE, POSE_TYPE, QOS_RECORD
    from .params import NodeConfig

    cfg = NodeConfig(scene=scene, colliders=list(colliders), frame_id=frame_id)
    topics = cfg.collider_topics()
    joints = scene_joint_names(scene) if joints is None else joints
    every = max(1, int(round(rate / joint_rate)))
    with BagWriter(path) as bag:
        for t in topics.values():
            bag.add_topic(t, POSE_TYPE, QOS_RECORD["sensor"])
        if joints:
            bag.add_topic(cfg.joint_states_topic, JOINT_TYPE, QOS_RECORD["sensor"])
        for k in range(int(duration * rate) + 1):
            t_ns = t0_ns + int(round(k * 1e9 / rate))
            for n, topic in topics.items():
                p, q = collider_pose(scene, n, k / rate)
                bag.write(topic, pose_stamped_cdr(t_ns, frame_id, p, q), t_ns)
            if joints and k % every == 0:
                bag.write(cfg.joint_states_topic,
                          joint_state_cdr(t_ns, joints, joint_positions(joints, k / rate)), t_ns)
        return bag.message_count


def make_driver(context=None, time_source=None, **overrides):
    """A 'contact_deform_driver' rclpy node publishing the scripts (parameters below).

    time_source: () -> script time [s]; default the wall clock since start (the demo passes
    the node's simulation time, so the scripts play in sim time even when the sim is slow).

    Poses and joint states go out as pre-serialised CDR (exact sizes; rclpy's own
    JointState serialisation carries trailing bytes that rosbags rejects).
    """
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState

    from .params import NodeConfig

    node = Node("contact_deform_driver", context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])
    p = {k: node.declare_parameter(k, v).value for k, v in {
        "scene": "hand", "colliders": ["cube"], "rate": 200.0, "joint_rate": 50.0,
        "frame_id": "world", "duration": 0.0, "joint_states_topic": "/joint_states",
        "output_namespace": "/contact_deform"}.items()}
    scene, frame_id = p["scene"], p["frame_id"]
    topics = NodeConfig(scene=scene, colliders=list(p["colliders"]), frame_id=frame_id,
                        output_namespace=p["output_namespace"]).collider_topics()
    pubs = {n: node.create_publisher(PoseStamped, t, qos_profile_sensor_data)
            for n, t in topics.items()}
    joints = scene_joint_names(scene)
    jpub = node.create_publisher(JointState, p["joint_states_topic"], qos_profile_sensor_data) \
        if joints else None
    every = max(1, int(round(p["rate"] / p["joint_rate"])))
    clock = node.get_clock()
    t0 = clock.now().nanoseconds
    state = {"k": 0}
    node.finished = False

    def tick() -> None:
        now = clock.now().nanoseconds
        t = (now - t0) * 1e-9 if time_source is None else float(time_source())
        for n, pub in pubs.items():
            pub.publish(pose_stamped_cdr(now, frame_id, *collider_pose(scene, n, t)))
        if jpub is not None and state["k"] % every == 0:
            jpub.publish(joint_state_cdr(now, joints, joint_positions(joints, t)))
        state["k"] += 1
        if p["duration"] and t >= p["duration"]:
            node.finished = True

    node.timer = node.create_timer(1.0 / p["rate"], tick)
    return node


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=list(sys.argv if argv is None else argv))
    node = None
    try:
        node = make_driver()
        while rclpy.ok() and not node.finished:
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
