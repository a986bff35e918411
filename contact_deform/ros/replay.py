"""contact-deform-replay BAG: republish a bag's recorded inputs with their original timing.

    contact-deform-replay demo_out [--rate 1.0] [--loop] [--topics /a /b] [--keep-stamps]

Inputs are the PoseStamped and JointState topics (or ``--topics``). Messages go out as the
recorded CDR bytes on publishers with the recorded QoS; the header stamp is rewritten to the
send time unless --keep-stamps (so a node's stamp checks see a live stream, also when
looping). Timing: each message is sent at t_start + (log_time - first log_time) / rate, by
sleeping to 0.2 ms before and spinning the rest; the sending thread asks for SCHED_FIFO
priority (where permitted; --no-realtime to skip), because on a loaded machine an ordinary
thread's wake-up is delayed by whole time slices (p99 4-5 ms measured here at load 5 on 2
cores, 0.3 ms with SCHED_FIFO). A damaged bag: everything before the damage is replayed,
then a clear error and exit status 2.
"""
from __future__ import annotations

import argparse
import struct
import sys
import time

import numpy as np

from ..errors import BagError
from .bag import BagMessage, read_messages, read_topics

SPIN_NS = 200_000  # sleep until this long before a send, then spin (longer spins get preempted)
INPUT_TYPES = ("geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/JointState")


def load_inputs(path: str, topics: list[str] | None = None) -> tuple[list[BagMessage], str | None]:
    """(input messages in log-time order, damage description or None)."""
    damage = None
    msgs: list[BagMessage] = []
    try:
        for m in read_messages(path, stream=True):
            if (m.topic in topics) if topics else (m.type_name in INPUT_TYPES):
                msgs.append(m)
    except BagError as e:
        damage = str(e)
    msgs.sort(key=lambda m: m.log_time)  # stable: file order among equal times
    return msgs, damage


def restamp(data: bytes, t_ns: int) -> bytes:
    """The CDR with its leading std_msgs/Header stamp replaced by t_ns."""
    return data[:4] + struct.pack("<iI", t_ns // 1_000_000_000, t_ns % 1_000_000_000) + data[12:]


def qos_from_record(profiles) -> object:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    p = (profiles or [{}])[0] if isinstance(profiles, list) else {}
    rel = ReliabilityPolicy.BEST_EFFORT if p.get("reliability") == "best_effort" \
        else ReliabilityPolicy.RELIABLE
    dur = DurabilityPolicy.TRANSIENT_LOCAL if p.get("durability") == "transient_local" \
        else DurabilityPolicy.VOLATILE
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(int(p.get("depth", 10) or 10), 10),
                      reliability=rel, durability=dur)


class Replayer:
    """Publishes ``msgs`` through ``node``; ``send_log`` holds (scheduled, actual) send times."""

    def __init__(self, node, msgs: list[BagMessage], qos: dict[str, object]) -> None:
        import importlib

        self.node, self.msgs = node, msgs
        self.pubs = {}
        for m in msgs:
            if m.topic not in self.pubs:
                pkg, _, name = m.type_name.split("/")
                cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
                self.pubs[m.topic] = node.create_publisher(cls, m.topic, qos[m.topic])
        self.send_log: list[tuple[int, int]] = []

    def wait_for_subscribers(self, timeout: float = 5.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if all(p.get_subscription_count() > 0 for p in self.pubs.values()):
                # our side has matched; give the reader's side a moment to match us too, or
                # the first best-effort samples can be dropped
                time.sleep(0.2)
                return True
            time.sleep(0.005)
        return False

    def play(self, rate: float = 1.0, keep_stamps: bool = False, should_stop=lambda: False) -> int:
        """One pass; returns the number of messages sent."""
        if not self.msgs:
            return 0
        t_first = self.msgs[0].log_time
        start = time.perf_counter_ns()
        clock = self.node.get_clock()
        n = 0
        for m in self.msgs:
            due = start + int((m.log_time - t_first) / rate)
            while True:
                left = due - time.perf_counter_ns()
                if left <= 0:
                    break
                if left > SPIN_NS + 500_000:
                    time.sleep((left - SPIN_NS) * 1e-9)
            sent = time.perf_counter_ns()
            data = m.data if keep_stamps or m.type_name not in INPUT_TYPES else \
                restamp(m.data, clock.now().nanoseconds)
            self.pubs[m.topic].publish(data)
            self.send_log.append((due - start, sent - start))
            n += 1
            if should_stop():
                break
        return n

    def timing_errors_ms(self) -> np.ndarray:
        """(sent - scheduled) of every message sent [ms]."""
        a = np.asarray(self.send_log, dtype=np.float64).reshape(-1, 2)
        return (a[:, 1] - a[:, 0]) * 1e-6


def raise_priority(priority: int = 10) -> str:
    """Put the calling thread (only) on SCHED_FIFO; returns what happened, for the log."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"sending at SCHED_FIFO priority {priority}"
    except (AttributeError, PermissionError, OSError) as e:
        return f"ordinary scheduling ({type(e).__name__}: SCHED_FIFO not permitted)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="contact-deform-replay", description=__doc__.split("\n")[0])
    ap.add_argument("bag", help="bag directory or .mcap file")
    ap.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    ap.add_argument("--loop", action="store_true", help="repeat until interrupted")
    ap.add_argument("--topics", nargs="*", default=None, help="topics to replay (default: inputs)")
    ap.add_argument("--keep-stamps", action="store_true", help="do not restamp headers")
    ap.add_argument("--no-realtime", action="store_true",
                    help="do not ask for SCHED_FIFO for the sending thread")
    ap.add_argument("--wait", type=float, default=2.0,
                    help="seconds to wait for subscribers before starting")
    a, ros_args = ap.parse_known_args(sys.argv[1:] if argv is None else argv)
    if not a.rate > 0:
        ap.error(f"--rate must be > 0, found {a.rate}")
    msgs, damage = load_inputs(a.bag, a.topics)
    if damage and not msgs:
        print(f"contact-deform-replay: error: {damage}", file=sys.stderr)
        return 2
    try:
        meta = read_topics(a.bag)
    except BagError:
        meta = {}
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=["contact-deform-replay", *ros_args])
    node = rclpy.create_node("contact_deform_replay")
    rc = 0
    try:
        rp = Replayer(node, msgs, {t: qos_from_record(meta.get(t, {}).get("qos"))
                                   for t in {m.topic for m in msgs}})
        rp.wait_for_subscribers(a.wait)
        how = "ordinary scheduling" if a.no_realtime else raise_priority()
        print(f"replaying {len(msgs)} messages on {sorted(rp.pubs)} at rate {a.rate:g}"
              + (" (looping)" if a.loop else "") + f"; {how}")
        while True:
            rp.play(a.rate, a.keep_stamps, should_stop=lambda: not rclpy.ok())
            if not a.loop or not rclpy.ok():
                break
        time.sleep(0.25)  # let the last best-effort samples leave before the writers go
        err = rp.timing_errors_ms()
        if len(err):
            print(f"sent {len(err)} messages; timing error p50 {np.percentile(err, 50):.3f} ms, "
                  f"p99 {np.percentile(err, 99):.3f} ms")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if damage:
        print(f"contact-deform-replay: error: {damage} (the {len(msgs)} messages before it were "
              f"replayed)", file=sys.stderr)
        rc = 2
    return rc


if __name__ == "__main__":
    sys.exit(main())
