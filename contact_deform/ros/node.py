"""contact_deform_node: a thin rclpy adapter over NodeCore (inputs -> Simulator -> outputs).

    ros2 run contact_deform contact_deform_node --ros-args --params-file config/node.yaml

Topics (QoS):
- in  <collider pose topic> geometry_msgs/PoseStamped: best effort, keep last 1, volatile;
  best-effort and reliable publishers both connect. Raw CDR, parsed in inputs.py.
- in  joint_states_topic sensor_msgs/JointState (skeleton scenes): the same QoS.
- out <ns>/mesh/points  sensor_msgs/PointCloud2 (x y z float32): reliable, keep last 5.
- out <ns>/mesh/marker  visualization_msgs/Marker TRIANGLE_LIST: reliable, keep last 5.
- out <ns>/mesh/topology shape_msgs/Mesh, once: reliable, transient local, depth 1.
- out <ns>/contacts     visualization_msgs/MarkerArray (colliders, contact points, force).
- out /diagnostics      diagnostic_msgs/DiagnosticArray.
Mesh outputs are published as pre-serialised CDR bytes (meshmsg.py). The simulation clock:
step k is due at t0 + k dt (fixed dt); a timer at input_poll_rate (at least twice sim_rate)
takes the newest input samples and runs due steps, and a fresh pose may run the next one
input_lead dt early; stamps are simulation time (core.py). Too far
behind the clock (max_lag), the clock skips ahead by whole steps (counted). docs/ros.md has
the parameter table and how to open the recordings.
"""
from __future__ import annotations

import sys
import time

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..errors import ContactDeformError
from .core import QOS_RECORD, NodeCore, build_simulator
from .params import NODE_NAME, NodeConfig, declare_parameters
from .recorder import Recorder

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Inputs: best effort (so best-effort and reliable publishers both connect), volatile, and
# keep last 1: the executor takes queued samples oldest first, so a deeper queue would make
# a busy node simulate with poses several periods old. Only the newest pose matters.
SENSOR = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


class _Polled(CallbackGroup):
    """A callback group the executor never runs: its subscriptions are not in the wait set,
    and the node takes their newest sample itself (``_take_pending``, NodeConfig
    input_poll_rate). At 1 kHz input the executor's wake-up per message cost the node 12%
    of its CPU (py-spy, rclpy's ``_wait_for_ready_callbacks``); polling costs one take per
    input per tick."""

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


def _msg_class(type_name: str):
    import importlib

    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


class ContactDeformNode(Node):
    """Declares the NodeConfig parameters, builds the Simulator (unless ``sim`` is given)."""

    def __init__(self, defaults: NodeConfig | None = None, sim=None, **node_kwargs) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.cfg = cfg = declare_parameters(self, defaults)
        self._set_torch(cfg)
        log = self._log
        self.core = NodeCore(sim if sim is not None else build_simulator(cfg, log), cfg, log)
        self.done = False
        self._record_error_logged = False
        self.recorder: Recorder | None = None
        if cfg.record_path:
            try:
                self.recorder = Recorder(cfg.record_path, compression=cfg.record_compression,
                                         max_messages=cfg.record_queue)
            except (ContactDeformError, OSError) as e:
                self.get_logger().error(f"recording to {cfg.record_path} disabled: {e}")
                self.core.extra_status["recording"] = f"failed: {e}"
        self.pubs = {}
        for topic, (type_name, kind) in self.core.output_topics().items():
            self.pubs[topic] = self.create_publisher(
                _msg_class(type_name), topic, LATCHED if kind == "latched" else RELIABLE)
            self._record_topic(topic, type_name, kind)
        # inputs: taken by polling at input_poll_rate (never run by the executor), or a
        # callback per message (input_poll_rate 0: a fresh pose can step at once)
        self._poll = cfg.input_poll_rate > 0
        group = _Polled() if self._poll else None
        self.subs = []  # (subscription, accept(data) without stepping, is a pose)
        for name, ci in self.core.colliders.items():
            accept = (lambda data, n=name, t=ci.topic: self._accept_pose(n, t, data))
            self.subs.append((self.create_subscription(
                _msg_class("geometry_msgs/msg/PoseStamped"), ci.topic,
                lambda data, a=accept: self._on_pose(a, data), SENSOR, raw=True,
                callback_group=group), accept, True))
            self._record_topic(ci.topic, "geometry_msgs/msg/PoseStamped", "sensor")
        if self.core.joint_names:
            t = cfg.joint_states_topic
            self.subs.append((self.create_subscription(
                _msg_class("sensor_msgs/msg/JointState"), t, self._accept_joints, SENSOR,
                raw=True, callback_group=group), self._accept_joints, False))
            self._record_topic(t, "sensor_msgs/msg/JointState", "sensor")
        self._publish(cfg.topic("mesh/topology"), self.core.topology(), self._now())
        # The clock: step k is due at t0 + (k + 1) dt. A timer at input_poll_rate (at least
        # twice the sim rate) takes the polled inputs and runs due steps; a fresh pose runs
        # the next step up to input_lead dt early, so the mesh follows the input with one
        # step's latency instead of waiting for the next due time.
        self._lead_ns = int(cfg.input_lead * self.core.dt_ns)
        self._gather_ns = int(cfg.input_gather * 1e9)
        self._max_lag_ns = int(cfg.max_lag * 1e9)
        rate = max(2.0 * cfg.sim_rate, cfg.input_poll_rate)
        self._tick_period = 1.0 / rate
        self.timer = self.create_timer(self._tick_period, self._tick)  # (``spin`` replaces it)
        self.get_logger().info(
            f"scene {cfg.scene}/{cfg.variant}: {self.core.n_vertices} vertices at "
            f"{cfg.sim_rate:g} Hz; colliders {cfg.collider_topics()}"
            + (f"; joints on {cfg.joint_states_topic}" if self.core.joint_names else "")
            + (f"; recording to {cfg.record_path}" if self.recorder else ""))

    # ---- plumbing ----------------------------------------------------------------------------
    @staticmethod
    def _set_torch(cfg: NodeConfig) -> None:
        try:
            import torch
        except ImportError:  # pragma: no cover
            return
        torch.set_num_threads(cfg.torch_threads)
        if cfg.torch_device != "cpu":
            raise ContactDeformError(f"torch_device: the runtime field runs on 'cpu', found "
                                     f"{cfg.torch_device!r}")

    def _log(self, level: str, msg: str) -> None:
        # one call site per severity: rclpy refuses a call site whose severity changes
        # ("Logger severity cannot be changed between calls")
        lg = self.get_logger()
        if level == "error":
            lg.error(msg)
        elif level == "warn":
            lg.warning(msg)
        else:
            lg.info(msg)

    def _now(self) -> int:
        return self.get_clock().now().nanoseconds

    def _record_topic(self, topic: str, type_name: str, kind: str) -> None:
        if self.recorder is not None:
            if topic == self.cfg.topic("mesh/marker") and not self.cfg.record_marker:
                return
            self.recorder.add_topic(topic, type_name, QOS_RECORD[kind])

    def _record(self, topic: str, data: bytes, now: int) -> None:
        if self.recorder is not None:
            if topic == self.cfg.topic("mesh/marker") and not self.cfg.record_marker:
                return
            self.recorder.write(topic, data, now)

    def _publish(self, topic: str, data: bytes, now: int) -> None:
        self._record(topic, data, now)
        if self.context.ok():  # a signal may shut the context down mid-callback
            self.pubs[topic].publish(data)

    # ---- callbacks ---------------------------------------------------------------------------
    def _accept_pose(self, name: str, topic: str, data: bytes) -> bool:
        now = self._now()
        self._record(topic, data, now)
        return self.core.on_pose(name, data, now)

    def _on_pose(self, accept, data: bytes) -> None:
        if accept(data) and self._lead_ns:
            self._step_if_due(self._now(), self._lead_ns)

    def _accept_joints(self, data: bytes) -> bool:
        now = self._now()
        self._record(self.cfg.joint_states_topic, data, now)
        return self.core.on_joint_state(data, now)

    def _take_pending(self) -> bool:
        """Take the newest waiting sample of every input now, so that a step triggered by
        one collider's pose also uses the others' (published together, arriving apart).
        Returns whether a pose was accepted."""
        fresh = False
        for sub, accept, is_pose in self.subs:
            try:
                with sub.handle:
                    got = sub.handle.take_message(sub.msg_type, sub.raw)
            except Exception:  # noqa: BLE001 - destroyed or shut down: nothing to take
                continue
            if got is not None and accept(got[0]) and is_pose:
                fresh = True
        return fresh

    def _tick(self) -> None:
        # polled inputs: a fresh pose runs the next step up to input_lead dt early, as a
        # pose callback does
        fresh = self._poll and not self.done and self._take_pending()
        self._step_if_due(self._now(), self._lead_ns if fresh else 0)

    def _step_if_due(self, now: int, lead_ns: int) -> None:
        """Step when the next state's time t0 + (k + 1) dt <= now + lead_ns."""
        core = self.core
        if self.done:
            return
        if core.t0_ns is not None:
            lag = now - core.stamp_ns()
            if lag > self._max_lag_ns:  # too slow for real time: skip the clock ahead
                skip = lag // core.dt_ns
                core.t0_ns += skip * core.dt_ns
                core.count("clock_skips")
                core.count("skipped_steps", int(skip))
                core.warn("clock_skip", f"simulation {lag * 1e-6:.0f} ms behind the clock: "
                          f"skipping {skip} steps (step time above dt?)", now)
            elif core.stamp_ns(core.stats.steps + 1) > now + lead_ns:
                if lead_ns:  # a fresh pose, but the simulation is a whole lead ahead
                    core.count("poses_held")
                return
        if self.recorder is not None:
            core.extra_status.update(self.recorder.status())
        self._take_pending()
        if lead_ns and self._gather_ns:
            self._gather()
        for topic, data in core.step(now, clock=not lead_ns):  # clock: no fresh pose
            self._publish(topic, data, now)
        core.between_steps()  # idle-time work, after the outputs are out
        if self.recorder is not None and self.recorder.error and not self._record_error_logged:
            self._record_error_logged = True
            self.get_logger().error(f"recording stopped: {self.recorder.error}; "
                                    "the simulation goes on")
        if self.cfg.max_steps and self.core.stats.steps >= self.cfg.max_steps:
            self.done = True

    def _gather(self) -> None:
        """Before a step run by a fresh pose: wait up to input_gather for the poses the other
        streaming colliders publish with it (NodeCore.awaiting), taking them as they come."""
        t_end = time.monotonic_ns() + self._gather_ns
        waited = False
        while self.core.awaiting(self._now()) and time.monotonic_ns() < t_end:
            waited = True
            time.sleep(5e-5)
            self._take_pending()
        if waited:
            self.core.count("input_gathers")

    # the process's loop polls the inputs itself and runs the executor (services, parameter
    # events, the other callbacks) only this often: one executor wake-up costs ~0.3 ms here
    # (rclpy rebuilds its wait set), so a 1 kHz timer alone took 60% of a core, idle
    EXECUTOR_PERIOD = 0.01  # [s]

    def spin(self, executor) -> None:
        """The process's loop (``main``): with polled inputs (input_poll_rate > 0) it ticks
        at the poll rate without the executor -- sleep to the next tick, take the inputs, run
        a due step -- and spins the executor once per EXECUTOR_PERIOD; with callbacks per
        message, the executor drives everything. Returns when the context shuts down (a
        signal) or ``done``."""
        ok = self.context.ok
        if not self._poll:
            while ok() and not self.done:
                executor.spin_once(timeout_sec=0.1)
            return
        self.timer.cancel()  # the loop ticks itself
        period = self._tick_period
        next_tick = next_exec = time.monotonic()
        while ok() and not self.done:
            now = time.monotonic()
            if now >= next_exec:
                executor.spin_once(timeout_sec=0.0)
                next_exec = now + self.EXECUTOR_PERIOD
            self._tick()
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:  # a step ran past the tick: the next one now, no burst of late ticks
                next_tick = time.monotonic()

    def close(self) -> None:
        """Stop the timer, finish the recording (summary, metadata.yaml). Idempotent."""
        self.done = True
        try:
            self.timer.cancel()
        except Exception:  # noqa: BLE001 - already destroyed
            pass
        if self.recorder is not None:
            self.recorder.close()


HELP = """usage: contact_deform_node [--ros-args --params-file FILE | -p name:=value ...]

The contact_deform simulation node. Parameters (NodeConfig, see config/node.yaml):
"""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    user = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in user or "--help" in user:
        import dataclasses

        print(HELP + "\n".join(f"  {f.name} ({f.type}) default {getattr(NodeConfig(), f.name)!r}"
                               for f in dataclasses.fields(NodeConfig)))
        return 0
    rclpy.init(args=argv)
    node = None
    rc = 0
    try:
        node = ContactDeformNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node.spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if rclpy.ok():
            raise  # a real failure; otherwise a signal shut the context down mid-callback
    except ContactDeformError as e:
        print(f"contact_deform_node: {type(e).__name__}: {e}", file=sys.stderr)
        rc = 1
    finally:
        if node is not None:
            node.close()
            s = node.core.summary()
            node.get_logger().info(
                f"stopped after {s['steps']} steps: step {s['step_ms_median']:.2f} ms median, "
                f"{s['step_ms_p99']:.2f} ms p99, {s['achieved_rate_hz']:.1f} Hz, "
                f"counters {s['counters']}")
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
