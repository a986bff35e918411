"""NodeCore: everything the node does between messages and the Simulator, without rclpy.

The ROS node (node.py) and the offline processor (process.py) both drive this class:
``on_pose(name, cdr, now_ns)`` / ``on_joint_state(cdr, now_ns)`` validate and store the
latest input; ``step(now_ns)`` applies it, advances the Simulator one fixed dt and returns
the (topic, CDR bytes) outputs due this step. Simulation time is steady: the state after k
steps is stamped t0 + k dt, t0 the clock at the first step. Nothing non-finite is ever
returned: a step whose vertices are not finite (or not ok) republishes the last good mesh.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import ConfigError
from ..geometry import Pose, axis_angle_to_matrix, matrix_to_axis_angle, quat_to_matrix
from . import meshmsg
from .diagnostics import diagnostic_array
from .inputs import (InputRejected, check_stamp, parse_joint_state, parse_pose_stamped,
                     validate_joints, validate_pose)
from .msgdefs import qos_dict
from .params import NodeConfig

POSE_TYPE = "geometry_msgs/msg/PoseStamped"
JOINT_TYPE = "sensor_msgs/msg/JointState"
MARKER_TYPE = "visualization_msgs/msg/Marker"
ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
MESH_TYPE = "shape_msgs/msg/Mesh"
DIAG_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
MAX_ANGULAR_SPEED = 4 * np.pi  # [rad/s] a rotating collider is approached at most this fast
INPUT_COUNTERS = {"malformed", "wrong_frame", "non_finite", "bad_quaternion", "future_stamp",
                  "stamp_backwards", "teleport", "stale", "length_mismatch", "empty",
                  "unknown_joint", "unknown_collider"}  # the rest: simulation counters
TELEPORT_STEPS = 5  # a jump beyond this many steps at max_collider_speed is a teleport
# The node's QoS (node.py) as rosbag2 stores them in offered_qos_profiles.
QOS_RECORD = {"reliable": qos_dict("reliable", "volatile", 5),
              "latched": qos_dict("reliable", "transient_local", 1),
              "sensor": qos_dict("best_effort", "volatile", 1)}
LogFn = Callable[[str, str], None]  # (level 'info'|'warn'|'error', message)


@dataclass
class _ColliderInput:
    topic: str
    target: Pose | None = None     # latest valid pose received (world)
    applied: Pose | None = None    # pose given to the simulator (speed-limited)
    last_stamp: int | None = None  # [ns]
    last_rx: int | None = None     # [ns] clock at receipt
    stale: bool = False
    fresh: bool = False            # a pose arrived since the last step took one
    period: float | None = None    # [ns] running mean of the time between poses


@dataclass
class Stats:
    """Running figures for diagnostics and the demo."""

    steps: int = 0
    step_ms: deque = field(default_factory=lambda: deque(maxlen=2000))  # recent step times
    max_displacement: float = 0.0   # largest |u| seen [m]
    max_penetration: float = 0.0    # deepest collider penetration seen [m]
    deepest_vertices: np.ndarray | None = None  # (k, 3) world, at the deepest contact
    deepest_step: int = -1
    deepest_poses: dict = field(default_factory=dict)  # collider -> Pose at the deepest contact
    published: dict = field(default_factory=dict)  # topic -> count


class NodeCore:
    """Validated inputs -> Simulator -> pre-serialised outputs. ``sim``: a Simulator."""

    def __init__(self, sim, cfg: NodeConfig, log: LogFn | None = None,
                 wall_times: bool = True) -> None:
        """wall_times=False leaves wall-clock figures out of the outputs (deterministic bytes)."""
        self.sim, self.cfg = sim, cfg
        self.wall_times = wall_times
        self._log = log or (lambda level, msg: None)
        self.dt_ns = int(round(1e9 / cfg.sim_rate))
        # the simulator's own settings and the two catch-up levels derived from them, built
        # once (see _catch_up): 1. the coarser Newton stop (NodeConfig.catch_up_tolerance) and
        # the scene's catch-up contact spacing (SimConfig.catch_up_spacing, per scene: it
        # depends on the render density); 2. the same without the learned fields
        own = sim.config
        tol = cfg.catch_up_tolerance
        if tol and tol >= own.max_newton_step:
            raise ConfigError(f"catch_up_tolerance={tol!r} m: expected below "
                              f"the simulator's max_newton_step ({own.max_newton_step!r} m)")
        level1 = own.replace(newton_step_tolerance=max(tol, own.newton_step_tolerance))
        if tol and own.catch_up_spacing > 0:
            level1 = level1.replace(contact_spacing=max(own.catch_up_spacing, own.contact_spacing))
            sim.contact_set(level1.contact_spacing)  # its rows built now, not mid-run
        self._ladder = (own, level1, level1.replace(use_fields=False))
        self._fieldless = False  # on level 2 (see _catch_up)
        topics = cfg.collider_topics()
        unknown = sorted(set(topics) - set(sim.collider_names))
        if unknown:
            raise ConfigError(f"colliders {unknown} are not in scene {cfg.scene!r}; expected some "
                              f"of {sim.collider_names}")
        self.colliders = {n: _ColliderInput(t) for n, t in topics.items()}
        self.joint_names = list(sim.joint_names)
        self._known_joints = set(self.joint_names)
        self._joint_last_stamp: int | None = None
        self._joint_last_rx: int | None = None
        self._joint_stale = False
        self.counters: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._warned_unknown: set[str] = set()
        faces = np.asarray(sim.surface_faces)
        self.faces = faces
        self.n_vertices = len(sim.rest_vertices)
        self._marker = meshmsg.TriangleListMarker(faces, cfg.frame_id, ns="deformed")
        self._cloud = meshmsg.PointCloudXYZ(self.n_vertices, cfg.frame_id)
        self._collider_mesh = {}
        for n in self.colliders:
            tm = sim.scene.colliders[n].to_trimesh() if hasattr(sim, "scene") else None
            if tm is not None:
                self._collider_mesh[n] = np.asarray(tm.vertices)[np.asarray(tm.faces).ravel()]
        self.last_vertices = np.asarray(sim.rest_vertices, dtype=np.float64).copy()
        self.last_result = None
        self.t0_ns: int | None = None
        self.stats = Stats()
        self._window = (None, 0)  # (clock at the last diagnostics, steps then)
        self.achieved_rate = 0.0
        self.extra_status: dict[str, str] = {}  # e.g. recorder state, set by the node

    # ---- topics ----------------------------------------------------------------------------
    def output_topics(self) -> dict[str, tuple[str, str]]:
        """topic -> (type, qos kind: 'reliable' | 'latched') of every output."""
        c = self.cfg
        return {c.topic("mesh/points"): (CLOUD_TYPE, "reliable"),
                c.topic("mesh/marker"): (MARKER_TYPE, "reliable"),
                c.topic("mesh/topology"): (MESH_TYPE, "latched"),
                c.topic("contacts"): (ARRAY_TYPE, "reliable"),
                "/diagnostics": (DIAG_TYPE, "reliable")}

    def input_topics(self) -> dict[str, str]:
        """topic -> type of every input (joint states only for skeleton scenes)."""
        out = {ci.topic: POSE_TYPE for ci in self.colliders.values()}
        if self.joint_names:
            out[self.cfg.joint_states_topic] = JOINT_TYPE
        return out

    def topology(self) -> bytes:
        """shape_msgs/Mesh CDR: surface faces and rest vertices (published once, latched)."""
        return meshmsg.mesh_topology(self.faces, self.sim.rest_vertices)[0]

    # ---- inputs ----------------------------------------------------------------------------
    def _reject(self, key: str, e: InputRejected, now_ns: int) -> None:
        self.count(e.kind)
        self.warn(f"{e.kind}:{key}", f"rejected {key}: {e}", now_ns)

    def count(self, kind: str, n: int = 1) -> None:
        self.counters[kind] = self.counters.get(kind, 0) + n

    def warn(self, key: str, msg: str, now_ns: int, level: str = "warn") -> None:
        """Log at most once per log_throttle seconds per key (repeats are counted)."""
        t = now_ns * 1e-9
        last = self._last_log.get(key)
        if last is None or t - last >= self.cfg.log_throttle or t < last:
            self._last_log[key] = t
            self._log(level, msg)

    def on_pose(self, name: str, data: bytes, now_ns: int) -> bool:
        """A PoseStamped CDR for collider ``name``; True when accepted. Never raises."""
        ci = self.colliders.get(name)
        if ci is None:
            self.count("unknown_collider")
            return False
        try:
            p = parse_pose_stamped(data)
            check_stamp(p.stamp_ns, now_ns, ci.last_stamp, int(self.cfg.max_future * 1e9))
            pos, quat = validate_pose(p, self.cfg.frame_id, self.cfg.quat_tolerance)
        except InputRejected as e:
            self._reject(f"pose of {name} on {ci.topic}", e, now_ns)
            return False
        target = Pose(quat_to_matrix(quat), pos)
        ref = ci.target or ci.applied
        jump = float(np.linalg.norm(pos - ref.t)) if ref is not None else 0.0
        if jump > TELEPORT_STEPS * self.cfg.max_collider_speed / self.cfg.sim_rate:
            self.count("teleport")
            self.warn(f"teleport:{name}", f"collider {name} jumped {jump:.3f} m in one message: "
                      f"approaching at {self.cfg.max_collider_speed} m/s", now_ns)
        ci.target = target
        ci.last_stamp = p.stamp_ns or ci.last_stamp
        if ci.last_rx is not None and now_ns > ci.last_rx:  # the input's rate (``awaiting``)
            gap = float(now_ns - ci.last_rx)
            ci.period = gap if ci.period is None else 0.8 * ci.period + 0.2 * gap
        ci.last_rx = now_ns
        ci.fresh = True
        self.count("poses")
        return True

    def awaiting(self, now_ns: int) -> bool:
        """Whether the next step should wait for another collider's pose: some collider has
        a fresh pose and another, streaming at about the simulation rate or faster (its
        running period within 1.5 dt, its last pose within 1.5 periods), has none yet --
        poses published together arrive apart (NodeConfig.input_gather)."""
        if not any(ci.fresh for ci in self.colliders.values()):
            return False
        for ci in self.colliders.values():
            if ci.fresh or ci.period is None or ci.last_rx is None:
                continue
            if ci.period <= 1.5 * self.dt_ns and now_ns - ci.last_rx <= 1.5 * ci.period:
                return True
        return False

    def on_joint_state(self, data: bytes, now_ns: int) -> bool:
        """A JointState CDR; True when accepted (unknown names ignored, missing ones held)."""
        try:
            j = parse_joint_state(data)
            check_stamp(j.stamp_ns, now_ns, self._joint_last_stamp, int(self.cfg.max_future * 1e9))
            targets, unknown = validate_joints(j, self._known_joints)
        except InputRejected as e:
            self._reject(f"joint state on {self.cfg.joint_states_topic}", e, now_ns)
            return False
        for n in unknown:
            if n not in self._warned_unknown:
                self._warned_unknown.add(n)
                self.count("unknown_joint")
                self._log("warn", f"ignoring unknown joint {n!r} (warned once); the scene's "
                          f"joints are {self.joint_names}")
        if targets:
            self.sim.set_joint_targets(targets)
        self._joint_last_stamp = j.stamp_ns or self._joint_last_stamp
        self._joint_last_rx = now_ns
        self.count("joint_states")
        return True

    def _apply_poses(self, now_ns: int) -> None:
        """Move each collider toward its latest target at bounded speed (teleports)."""
        dt = 1.0 / self.cfg.sim_rate
        max_move = self.cfg.max_collider_speed * dt
        max_turn = MAX_ANGULAR_SPEED * dt
        stale_ns = int(self.cfg.stale_timeout * 1e9)
        for name, ci in self.colliders.items():
            ci.fresh = False  # taken by this step
            if ci.target is None:
                continue
            stale = stale_ns > 0 and now_ns - ci.last_rx > stale_ns
            if stale and not ci.stale:
                self.count("stale")
                self.warn(f"stale:{name}", f"no pose for collider {name} on {ci.topic} for "
                          f"{(now_ns - ci.last_rx) * 1e-9:.2f} s: holding the last one", now_ns)
            ci.stale = stale
            if ci.applied is None:
                ci.applied = ci.target
            else:
                d = ci.target.t - ci.applied.t
                dist = float(np.linalg.norm(d))
                t = ci.target.t if dist <= max_move else ci.applied.t + d * (max_move / dist)
                w = matrix_to_axis_angle(ci.applied.R.T @ ci.target.R)
                ang = float(np.linalg.norm(w))
                R = ci.target.R if ang <= max_turn else ci.applied.R @ axis_angle_to_matrix(
                    w * (max_turn / ang))
                ci.applied = Pose(R, t)
            self.sim.set_collider_pose(name, ci.applied)
        if self.joint_names and self._joint_last_rx is not None and stale_ns > 0:
            self._joint_stale = now_ns - self._joint_last_rx > stale_ns

    # ---- the step --------------------------------------------------------------------------
    def stamp_ns(self, k: int | None = None) -> int:
        return (self.t0_ns or 0) + (self.stats.steps if k is None else k) * self.dt_ns

    def _due(self, rate: float) -> bool:
        k, R = self.stats.steps, self.cfg.sim_rate
        if rate <= 0:
            return False
        if rate >= R:
            return True
        return int(k * rate / R) != int((k - 1) * rate / R)

    def step(self, now_ns: int, clock: bool = False) -> list[tuple[str, bytes]]:
        """One simulation step; returns the (topic, CDR) outputs due, stamped with the sim time
        of the new state, t0 + steps dt (t0 = now_ns of the first step). ``clock``: the step
        was due on the clock, not on a fresh pose (counted "clock_steps" with the step itself,
        so a signal that stops the node mid-step leaves the two counts equal)."""
        if self.t0_ns is None:
            self.t0_ns = now_ns
            self._window = (now_ns, 0)
        self._apply_poses(now_ns)
        self._catch_up(now_ns)
        try:
            res = self.sim.step()
        except Exception as e:  # noqa: BLE001 - the node must keep running; counted and logged
            self.count("step_error")
            self.warn("step_error", f"simulator step failed: {type(e).__name__}: {e}", now_ns, "error")
            res = None
        st = self.stats
        st.steps += 1
        if clock:
            self.count("clock_steps")
        if res is not None:
            st.step_ms.append(res.step_seconds * 1e3)
            V = np.asarray(res.vertices, dtype=np.float64)
            if res.ok and V.shape == self.last_vertices.shape and np.all(np.isfinite(V)):
                self.last_vertices = V
                if res.recovered:
                    self.count("recovered")
                if res.fallback:
                    self.count("fallback")
            else:
                self.count("bad_output")
                self.warn("bad_output", "simulator returned a non-finite or failed frame: "
                          "republishing the last good mesh", now_ns, "error")
            self.last_result = res
            self._track(res)
        stamp = self.stamp_ns()
        sec, nsec = meshmsg.stamp_of(stamp)
        out = []
        c = self.cfg
        if self._due(c.mesh_rate):
            out.append((c.topic("mesh/points"), self._cloud.serialize(self.last_vertices, sec, nsec)))
        if self._due(c.marker_rate):
            out.append((c.topic("mesh/marker"), self._marker.serialize(self.last_vertices, sec, nsec)))
        if self._due(c.contact_marker_rate):
            out.append((c.topic("contacts"), self.contact_markers(sec, nsec)))
        if self._due(c.diagnostics_rate):
            out.append(("/diagnostics", self.diagnostics(sec, nsec, now_ns)))
        for t, _ in out:
            st.published[t] = st.published.get(t, 0) + 1
        return out

    def between_steps(self) -> None:
        """Work for the idle time after a step's outputs are out (the node calls it after
        publishing, the offline processor after writing, so both compute the same states):
        the simulator's elastic Hessian refresh due at the next step
        (Simulator.refresh_ahead), which then no longer delays a pose's mesh. Never raises."""
        ahead = getattr(self.sim, "refresh_ahead", None)
        if ahead is None:
            return
        try:
            if ahead():
                self.count("hessian_refreshes_ahead")
        except Exception as e:  # noqa: BLE001 - the step refreshes itself instead
            self.warn("refresh_ahead", f"elastic Hessian refresh failed: {type(e).__name__}: {e}",
                      self.stamp_ns(), "error")

    def _catch_up(self, now_ns: int) -> None:
        """A ladder of cheaper steps while the simulation is behind the clock (the last
        state's stamp older than the step it is about to run), so a burst of heavy contact
        costs accuracy briefly instead of a clock skip:

        1. more than 2 dt behind: the simulator solves to NodeConfig.catch_up_tolerance (a
           coarser Newton stop) and puts its contact energy on rows about
           SimConfig.catch_up_spacing apart (its contact_spacing), until caught up.
           Hand, both colliders pressing: 25% faster, the output within 0.84 mm of the full
           solve's. Counted as catch_up_steps.
        2. more than NodeConfig.catch_up_fieldless_lag behind: also without the learned fields
           (SimConfig.use_fields; subspace dynamics and contact only) until caught up (back
           within 2 dt; no switching back and forth on the way). Hand: 2.5x faster than 1,
           the output within 2.3 mm (8 mm on the jelly and the duck, whose fields displace
           more and whose steps are fast enough that this is a last resort). Counted as
           catch_up_fieldless_steps.

        The clock here is the caller's (offline processing never falls behind, so its
        outputs stay deterministic)."""
        if not self.cfg.catch_up_tolerance:
            return
        lag = now_ns - self.stamp_ns() if self.t0_ns is not None else 0
        behind = lag > 2 * self.dt_ns
        far = self.cfg.catch_up_fieldless_lag
        if not behind:
            self._fieldless = False
        elif far > 0 and lag > far * 1e9:
            self._fieldless = True
        want = self._ladder[2 if self._fieldless else 1 if behind else 0]
        if self.sim.config is not want:
            self.sim.config = want
        if behind:
            self.count("catch_up_steps")
        if self._fieldless:
            self.count("catch_up_fieldless_steps")

    def _track(self, res) -> None:
        st = self.stats
        st.max_displacement = max(st.max_displacement, float(res.max_displacement))
        pen = max([float(ci.max_penetration) for ci in res.contacts.values()] or [0.0])
        if pen > st.max_penetration and res.ok:
            st.max_penetration = pen
            st.deepest_vertices = self.last_vertices.copy()
            st.deepest_step = st.steps
            st.deepest_poses = {n: ci.applied for n, ci in self.colliders.items()
                                if ci.applied is not None}

    # ---- secondary outputs -----------------------------------------------------------------
    def contact_markers(self, sec: int, nsec: int) -> bytes:
        """MarkerArray: each collider's mesh at its pose, its contact points, a force arrow."""
        markers = []
        contacts = self.last_result.contacts if self.last_result is not None else {}
        common = dict(sec=sec, nsec=nsec, frame_id=self.cfg.frame_id)
        for i, (name, ci) in enumerate(self.colliders.items()):
            pose = ci.applied
            if pose is not None and name in self._collider_mesh:
                q = pose.quat()
                markers.append(dict(common, ns=f"collider/{name}", id=i, type=meshmsg.TRIANGLE_LIST,
                                    pose=(*pose.t, *q), color=(0.3, 0.5, 0.9, 0.5),
                                    points=self._collider_mesh[name]))
            info = contacts.get(name)
            active = info is not None and info.active and len(info.points)
            pts = np.asarray(info.points, dtype=np.float64).reshape(-1, 3) if active else None
            markers.append(dict(common, ns=f"contact_points/{name}", id=i, type=meshmsg.SPHERE_LIST,
                                scale=(0.002, 0.002, 0.002), color=(1.0, 0.9, 0.1, 1.0),
                                points=pts))
            if active and np.all(np.isfinite(info.force)) and np.all(np.isfinite(pts)):
                start = pts.mean(axis=0)
                end = start + np.asarray(info.force, float) * 0.01  # 1 cm per newton
                markers.append(dict(common, ns=f"contact_force/{name}", id=i, type=meshmsg.ARROW,
                                    scale=(0.002, 0.004, 0.004), color=(1.0, 0.2, 0.2, 1.0),
                                    points=np.stack([start, end])))
            else:
                markers.append(dict(common, ns=f"contact_force/{name}", id=i, type=meshmsg.ARROW,
                                    action=2))  # DELETE
        return meshmsg.marker_array(markers)

    def summary(self) -> dict:
        """Plain numbers for diagnostics, logs and the demo."""
        st = self.stats
        ms = np.asarray(st.step_ms) if st.step_ms else np.zeros(1)
        return {"steps": st.steps, "sim_time_s": st.steps * self.dt_ns * 1e-9,
                "step_ms_median": float(np.median(ms)), "step_ms_p99": float(np.percentile(ms, 99)),
                "step_ms_max": float(ms.max()), "achieved_rate_hz": self.achieved_rate,
                "max_displacement_m": st.max_displacement, "max_penetration_m": st.max_penetration,
                "counters": dict(self.counters), "published": dict(st.published)}

    def diagnostics(self, sec: int, nsec: int, now_ns: int) -> bytes:
        """DiagnosticArray: simulation (step time, rate), inputs (counters), one per contact."""
        t_prev, k_prev = self._window
        if t_prev is not None and now_ns > t_prev:
            self.achieved_rate = (self.stats.steps - k_prev) / ((now_ns - t_prev) * 1e-9)
        self._window = (now_ns, self.stats.steps)
        s = self.summary()
        lag_ms = (now_ns - self.stamp_ns()) * 1e-6
        slow = self.achieved_rate < 0.9 * self.cfg.sim_rate and self.stats.steps > self.cfg.sim_rate
        errors = sum(v for k, v in self.counters.items() if k in INPUT_COUNTERS)
        sim_counts = {k: v for k, v in sorted(self.counters.items())
                      if k not in INPUT_COUNTERS and k not in ("poses", "joint_states")}
        sim_vals = {"steps": s["steps"], "sim_time_s": f"{s['sim_time_s']:.4f}",
                    "target_rate_hz": self.cfg.sim_rate,
                    "achieved_rate_hz": f"{self.achieved_rate:.2f}",
                    "step_ms_median": f"{s['step_ms_median']:.3f}",
                    "step_ms_p99": f"{s['step_ms_p99']:.3f}", "step_ms_max": f"{s['step_ms_max']:.3f}",
                    "lag_ms": f"{lag_ms:.1f}",
                    "max_displacement_m": f"{s['max_displacement_m']:.5f}",
                    "vertices": self.n_vertices, **sim_counts, **self.extra_status}
        if not self.wall_times:
            for k in ("step_ms_median", "step_ms_p99", "step_ms_max"):
                sim_vals.pop(k)
        fields = getattr(self.sim, "fields", {}) or {}
        stale = [n for n, ci in self.colliders.items() if ci.stale] + \
            (["joint_states"] if self._joint_stale else [])
        statuses = [
            (1 if slow else 0, "contact_deform: simulation",
             "below target rate" if slow else "ok", sim_vals),
            (1 if (stale or errors) else 0, "contact_deform: inputs",
             ("stale: " + ", ".join(stale)) if stale else ("rejected inputs" if errors else "ok"),
             {"stale": ",".join(stale), **{k: v for k, v in sorted(self.counters.items())
                                           if k in INPUT_COUNTERS or k in ("poses", "joint_states")}}),
        ]
        contacts = self.last_result.contacts if self.last_result is not None else {}
        for name in self.colliders:
            info = contacts.get(name)
            f = np.asarray(info.force, float) if info is not None else np.zeros(3)
            statuses.append((0, f"contact_deform: contact {name}",
                             "active" if info is not None and info.active else "none",
                             {"active": bool(info is not None and info.active),
                              "n_points": int(info.n_points) if info is not None else 0,
                              "max_penetration_m": f"{info.max_penetration if info else 0.0:.5f}",
                              "force_n": " ".join(f"{x:.4f}" for x in f),
                              "field": "learned" if fields.get(name) is not None else "none"}))
        return diagnostic_array(sec, nsec, statuses, hardware_id=f"scene {self.cfg.scene}")


def build_simulator(cfg: NodeConfig, log: LogFn | None = None):
    """The Simulator for ``cfg``: scene, sim settings (dt = 1 / sim_rate) and learned fields.

    A configured collider without a learned field is an error (CheckpointError naming the
    file expected) unless ``models: none`` or ``allow_subspace_only``; a model file that fails
    to load is an error unless ``allow_subspace_only`` (then that run is subspace only).
    """
    from ..dynamics.simulator import SimConfig, Simulator
    from ..errors import CheckpointError
    from ..paths import models_dir

    log = log or (lambda level, msg: None)
    sim_cfg = SimConfig.load(cfg.sim_config or None, scene=cfg.scene).replace(dt=1.0 / cfg.sim_rate)
    if cfg.models == "none":
        models = None
    else:
        models = {k: v for k, v in cfg.model_paths().items()} or "default"
    try:
        sim = Simulator.from_scene_name(cfg.scene, cfg.variant, models=models, config=sim_cfg)
    except (CheckpointError, OSError) as e:  # a model file: missing, truncated, wrong scene
        if not cfg.allow_subspace_only:
            raise
        log("error", f"learned fields failed to load ({type(e).__name__}: {e}); "
                     f"allow_subspace_only is set: running without them")
        sim = Simulator.from_scene_name(cfg.scene, cfg.variant, models=None, config=sim_cfg)
    if cfg.models != "none":
        missing = [n for n in cfg.collider_topics() if n in sim.collider_names
                   and (getattr(sim, "fields", {}) or {}).get(n) is None]
        if missing and not cfg.allow_subspace_only:
            expect = {n: cfg.model_paths().get(n, str(models_dir() / f"{cfg.scene}_{n}.pt"))
                      for n in missing}
            raise CheckpointError(f"no learned contact field for colliders {missing} of scene "
                                  f"{cfg.scene!r} (expected {expect}); set models: none or "
                                  f"allow_subspace_only: true to run the subspace alone")
        for n in missing:
            log("warn", f"collider {n}: no learned field, subspace-only contact")
    return sim
