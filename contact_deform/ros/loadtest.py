"""Load test of the node (issue 7): two colliders at 1 kHz and joint states at 200 Hz.

    python -m contact_deform.ros.loadtest --duration 60 [--out load.json] [-- NODE ROS ARGS]

Starts contact_deform_node as a child process (default: the hand, cube + sphere, no
recording), publishes from this process for ``duration`` seconds, then a burst of 10,000
poses, and reports: the node's achieved simulation rate over time (from /diagnostics), its
resident memory at start and end (/proc), the input counters, and whether the diagnostics
kept coming during the burst (no stall). Writes JSON to --out and prints a summary.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process and its threads so far [s] (/proc/<pid>/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m contact_deform.ros.loadtest",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--pose-rate", type=float, default=1000.0)
    ap.add_argument("--joint-rate", type=float, default=200.0)
    ap.add_argument("--burst", type=int, default=10_000)
    ap.add_argument("--scene", default="hand")
    ap.add_argument("--variant", default="full")
    ap.add_argument("--colliders", nargs="+", default=["cube", "sphere"])
    ap.add_argument("--out", default="")
    a, node_args = ap.parse_known_args(sys.argv[1:] if argv is None else argv)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from .driver import collider_pose, joint_positions, joint_state_cdr, pose_stamped_cdr, \
        scene_joint_names
    from .node import RELIABLE

    cols = "[" + ",".join(a.colliders) + "]"
    cmd = [sys.executable, "-m", "contact_deform.ros.node", "--ros-args", "-p", f"scene:={a.scene}",
           "-p", f"variant:={a.variant}", "-p", f"colliders:={cols}", "-p", "diagnostics_rate:=2.0",
           "-p", "allow_subspace_only:=true", *[x for x in node_args if x != "--"]]
    node_proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    me = rclpy.create_node("contact_deform_loadtest")
    diags: list[tuple[float, dict]] = []

    def on_diag(data: bytes) -> None:
        msg = deserialize_message(data, DiagnosticArray)
        vals = {f"{s.name}/{kv.key}": kv.value for s in msg.status for kv in s.values}
        diags.append((time.monotonic(), vals))

    me.create_subscription(DiagnosticArray, "/diagnostics", on_diag, RELIABLE, raw=True)
    pubs = {c: me.create_publisher(PoseStamped, f"/contact_deform/{c}/pose", qos_profile_sensor_data)
            for c in a.colliders}
    joints = scene_joint_names(a.scene)
    jpub = me.create_publisher(JointState, "/joint_states", qos_profile_sensor_data)
    t_end = time.monotonic() + 180
    while not diags and time.monotonic() < t_end and node_proc.poll() is None:
        rclpy.spin_once(me, timeout_sec=0.05)
    if not diags:
        print("loadtest: the node did not come up:\n" + (node_proc.stdout.read() if
              node_proc.poll() is not None else "(no diagnostics)"), file=sys.stderr)
        node_proc.kill()
        return 2
    rss0 = _rss_mb(node_proc.pid)
    cpu0 = _cpu_s(node_proc.pid)
    clock = me.get_clock()
    t0 = time.monotonic()
    n_pose = n_joint = 0
    every_joint = 1.0 / a.joint_rate
    next_joint = t0
    rss = [(0.0, rss0)]
    period = 1.0 / a.pose_rate
    next_t = t0
    k = 0
    while (t := time.monotonic()) - t0 < a.duration:
        now = clock.now().nanoseconds
        for c, p in pubs.items():
            p.publish(pose_stamped_cdr(now, "world", *collider_pose(a.scene, c, t - t0)))
            n_pose += 1
        if joints and t >= next_joint:
            jpub.publish(joint_state_cdr(now, joints, joint_positions(joints, t - t0)))
            n_joint += 1
            next_joint += every_joint
        k += 1
        if k % 50 == 0:  # taking the diagnostics costs ~0.5 ms: not every period
            rclpy.spin_once(me, timeout_sec=0)
        if int(t - t0) > rss[-1][0]:
            rss.append((int(t - t0), _rss_mb(node_proc.pid)))
        next_t += period  # an absolute schedule: late iterations do not sleep
        time.sleep(max(0.0, next_t - time.monotonic()))
    node_cpu = (_cpu_s(node_proc.pid) - cpu0) / max(time.monotonic() - t0, 1e-9)
    t_burst = time.monotonic()
    c0 = a.colliders[0]
    for k in range(a.burst):
        pubs[c0].publish(pose_stamped_cdr(clock.now().nanoseconds, "world",
                                          *collider_pose(a.scene, c0, k * 1e-4)))
    n_before = len(diags)
    while time.monotonic() - t_burst < 5.0:
        rclpy.spin_once(me, timeout_sec=0.05)
    rss_end = _rss_mb(node_proc.pid)
    node_proc.send_signal(2)
    try:
        log, _ = node_proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        node_proc.kill()
        log = ""
    me.destroy_node()
    rclpy.shutdown()
    rates = [float(v["contact_deform: simulation/achieved_rate_hz"]) for t, v in diags
             if t0 + 2 < t < t0 + a.duration]
    # per diagnostics message: seconds since the load began, the rate, the steps skipped so
    # far (the clock skips ahead when the node falls max_lag behind)
    timeline = [(round(t - t0, 2), float(v["contact_deform: simulation/achieved_rate_hz"]),
                 int(v.get("contact_deform: simulation/skipped_steps", 0))) for t, v in diags]
    during = [k for t, _, k in timeline if t <= a.duration]
    last = diags[-1][1]
    report = {
        "duration_s": a.duration, "poses_sent": n_pose, "joint_states_sent": n_joint,
        "pose_rate_hz": n_pose / len(pubs) / a.duration, "joint_rate_hz": n_joint / a.duration,
        "achieved_rate_hz_median": float(np.median(rates)) if rates else None,
        "achieved_rate_hz_min": float(np.min(rates)) if rates else None,
        "rss_mb_start": rss0, "rss_mb_end_of_load": rss[-1][1], "rss_mb_after_burst": rss_end,
        "rss_growth_mb": rss[-1][1] - rss0, "rss_timeline": rss,
        "diagnostics_during_burst_window": len(diags) - n_before,
        "skipped_steps_during_load": (during[-1] if during else 0),
        "node_cpu_cores_during_load": node_cpu,  # CPU seconds per second, every thread
        "rate_timeline": timeline,
        "node_counters": {k.split("/", 1)[1]: v for k, v in last.items()
                          if k.startswith("contact_deform: inputs/")},
        "node_sim": {k.split("/", 1)[1]: v for k, v in last.items()
                     if k.startswith("contact_deform: simulation/")},
        "node_exit": node_proc.returncode,
    }
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=1)
    print(json.dumps({k: v for k, v in report.items() if k != "rss_timeline"}, indent=1))
    return 0 if node_proc.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
