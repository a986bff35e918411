"""Pose -> mesh latency of the node, measured from another process (issue 6).

    python -m contact_deform.ros.latency --rate 90 --duration 10 [--colliders cube sphere]

Starts contact_deform_node as a child process with the contact markers published every step,
publishes the driver's trajectories for each collider at ``rate`` and records, for every
published pose, when the first step that used exactly that pose arrived here: each step's
MarkerArray carries the collider poses it simulated with (bit-exact copies of the received
positions: the speed limit leaves slow motion untouched), and the PointCloud2 of the same
step is published just before it. Latency = arrival of that step's outputs - publish time.
Poses that no step used (superseded by a newer one first) are counted, not timed.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time

import numpy as np


def measure(rate: float, duration: float, scene: str = "hand", variant: str = "full",
            colliders: tuple[str, ...] = ("cube", "sphere"), node_args: list[str] | None = None,
            startup_timeout: float = 180.0) -> dict:
    """Run the node and the probe; returns latency percentiles [ms] and counts."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from visualization_msgs.msg import MarkerArray

    from .driver import collider_pose, pose_stamped_cdr
    from .meshmsg import read_marker_array_poses

    cols = "[" + ",".join(colliders) + "]"
    cmd = [sys.executable, "-m", "contact_deform.ros.node", "--ros-args", "-p", f"scene:={scene}",
           "-p", f"variant:={variant}", "-p", f"colliders:={cols}", "-p", "allow_subspace_only:=true",
           "-p", "contact_marker_rate:=1000.0", "-p", "marker_rate:=0.0",
           *(node_args or [])]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("contact_deform_latency", context=ctx)
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    sent: dict[tuple, int] = {}     # (collider ns, x, y, z) -> publish time [ns]
    got: dict[tuple, int] = {}      # the same key -> arrival of the first step using it
    steps = [0]

    def on_contacts(data: bytes) -> None:
        t = time.perf_counter_ns()
        steps[0] += 1
        for ns, pose in read_marker_array_poses(data).items():
            key = (ns, *pose[:3])
            if key in sent and key not in got:
                got[key] = t

    node.create_subscription(MarkerArray, "/contact_deform/contacts", on_contacts,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    pubs = {c: node.create_publisher(PoseStamped, f"/contact_deform/{c}/pose",
                                     qos_profile_sensor_data) for c in colliders}
    try:
        t_end = time.monotonic() + startup_timeout
        while (steps[0] == 0 or any(p.get_subscription_count() == 0 for p in pubs.values())) \
                and time.monotonic() < t_end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        if steps[0] == 0:
            raise RuntimeError("the node did not come up: " + (proc.stdout.read()
                                                               if proc.poll() is not None else ""))
        clock = node.get_clock()
        t0 = time.monotonic()
        next_t = t0
        while time.monotonic() - t0 < duration:
            t = time.monotonic() - t0
            for c, pub in pubs.items():
                p, q = collider_pose(scene, c, t)
                now = clock.now().nanoseconds
                pub.publish(pose_stamped_cdr(now, "world", p, q))
                sent[(f"collider/{c}", *map(float, p))] = time.perf_counter_ns()
            next_t += 1.0 / rate
            while True:  # take arrivals until the next publish is due
                left = next_t - time.monotonic()
                if left <= 0:
                    break
                ex.spin_once(timeout_sec=min(left, 0.002))
        t_drain = time.monotonic() + 1.0
        while time.monotonic() < t_drain:
            ex.spin_once(timeout_sec=0.01)
    finally:
        proc.send_signal(2)
        log = ""
        try:
            log = proc.communicate(timeout=60)[0] or ""
        except subprocess.TimeoutExpired:
            proc.kill()
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    lat = np.array([(got[k] - sent[k]) * 1e-6 for k in got])
    med, p99 = node_step_times(log)
    return {"rate_hz": rate, "colliders": list(colliders), "poses_sent": len(sent),
            "poses_used": len(got), "steps_received": steps[0],
            "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else None,
            "latency_ms_max": float(lat.max()) if len(lat) else None,
            "node_step_ms_median": med, "node_step_ms_p99": p99,
            "node_counters": node_counters(log)}


def node_step_times(log: str) -> tuple[float | None, float | None]:
    """(median, p99) [ms] of the node's own steps over its run, from its last log line
    ("stopped after N steps: step X ms median, Y ms p99, ..."), or Nones: they tell the
    step's share of the latency from the transport's and the scheduler's."""
    m = re.search(r"step ([0-9.]+) ms median, ([0-9.]+) ms p99", log or "")
    return (float(m.group(1)), float(m.group(2))) if m else (None, None)


def node_counters(log: str) -> dict:
    """The node's counters from its last log line ("... counters {...}"): how its steps were
    triggered (``clock_steps``: due on the clock without a fresh pose; ``poses_held``: a fresh
    pose found the simulation a whole input_lead ahead), gathers, skips. {} if absent."""
    import ast

    m = re.search(r"counters (\{[^}]*\})", log or "")
    try:
        return dict(ast.literal_eval(m.group(1))) if m else {}
    except (ValueError, SyntaxError):
        return {}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m contact_deform.ros.latency",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, nargs="+", default=[90.0, 500.0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--scene", default="hand")
    ap.add_argument("--variant", default="full")
    ap.add_argument("--colliders", nargs="+", default=["cube", "sphere"])
    ap.add_argument("--out", default="")
    a, rest = ap.parse_known_args(argv)
    res = [measure(r, a.duration, a.scene, a.variant, tuple(a.colliders),
                   [x for x in rest if x != "--"]) for r in a.rate]
    text = json.dumps(res, indent=1)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
