"""contact-deform-process IN OUT: run the simulator over a bag's inputs, offline, no DDS.

    contact-deform-process demo_out processed [--params config/node.yaml] [-p key=value ...]

The recorded PoseStamped / JointState inputs (the topics the params name) drive NodeCore on
a simulated clock: step k happens at t0 + k dt (t0 the first input's log time) after every
input logged up to then; its outputs are stamped and logged at t0 + (k + 1) dt, the time of
the state they show. Wall-clock figures
are left out of the outputs, so the same input bag gives a byte-identical output bag.
"""
from __future__ import annotations

import argparse
import sys

import yaml

from ..errors import ContactDeformError
from .bag import BagWriter, read_messages
from .core import QOS_RECORD, NodeCore, build_simulator
from .params import DEFAULT_PARAMS_FILE, NodeConfig


def process(src: str, dst: str, cfg: NodeConfig, sim=None, log=None) -> dict:
    """Process bag ``src`` into a new bag ``dst``; returns NodeCore.summary() plus counts."""
    cfg = cfg.replace(record_path="")
    sim = sim if sim is not None else build_simulator(cfg, log)
    core = NodeCore(sim, cfg, log, wall_times=False)
    inputs = core.input_topics()
    name_of = {ci.topic: n for n, ci in core.colliders.items()}
    msgs = [m for m in read_messages(src, topics=list(inputs))]
    if not msgs:
        raise ContactDeformError(f"{src}: no input messages on {sorted(inputs)}")
    msgs.sort(key=lambda m: m.log_time)
    t0, t_end = msgs[0].log_time, msgs[-1].log_time
    with BagWriter(dst) as out:
        for topic, type_name in inputs.items():
            out.add_topic(topic, type_name, QOS_RECORD["sensor"])
        for topic, (type_name, kind) in core.output_topics().items():
            if topic == cfg.topic("mesh/marker") and not cfg.record_marker:
                continue
            out.add_topic(topic, type_name, QOS_RECORD[kind])
        out.write(cfg.topic("mesh/topology"), core.topology(), t0)
        i, k = 0, 0
        while True:
            t = t0 + k * core.dt_ns
            if t > t_end or (cfg.max_steps and k >= cfg.max_steps):
                break
            while i < len(msgs) and msgs[i].log_time <= t:
                m = msgs[i]
                out.write(m.topic, m.data, m.log_time, m.publish_time)
                if m.topic in name_of:
                    core.on_pose(name_of[m.topic], m.data, m.log_time)
                else:
                    core.on_joint_state(m.data, m.log_time)
                i += 1
            core.t0_ns = t0 if core.t0_ns is None else core.t0_ns
            outs = core.step(t)
            t_out = core.stamp_ns()  # the state's time: after the step
            for topic, data in outs:
                if topic == cfg.topic("mesh/marker") and not cfg.record_marker:
                    continue
                out.write(topic, data, t_out)
            core.between_steps()  # as the node does after publishing (the same states)
            k += 1
        for m in msgs[i:]:  # inputs after the last step: kept, so the output holds every input
            out.write(m.topic, m.data, m.log_time, m.publish_time)
        counts = out.topic_counts()
    s = core.summary()
    s["recorded"] = counts
    return s


def _override(kv: str) -> tuple[str, object]:
    key, sep, value = kv.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected key=value, found {kv!r}")
    return key.strip(), yaml.safe_load(value)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="contact-deform-process", description=__doc__.split("\n")[0])
    ap.add_argument("src", help="input bag (directory or .mcap)")
    ap.add_argument("dst", help="output bag directory (must not exist or be empty)")
    ap.add_argument("--params", default=DEFAULT_PARAMS_FILE, help="node params file")
    ap.add_argument("-p", "--param", action="append", type=_override, default=[],
                    help="override one parameter: key=value (YAML value)")
    a = ap.parse_args(argv)
    try:
        cfg = NodeConfig.from_yaml(a.params, **dict(a.param))
        s = process(a.src, a.dst, cfg, log=lambda level, msg: print(f"[{level}] {msg}",
                                                                     file=sys.stderr))
    except ContactDeformError as e:
        print(f"contact-deform-process: error: {e}", file=sys.stderr)
        return 2
    print(f"{s['steps']} steps ({s['sim_time_s']:.2f} s simulated) -> {a.dst}: "
          + ", ".join(f"{t} {n}" for t, n in s["recorded"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
