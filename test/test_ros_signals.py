"""The node as a process: SIGINT / SIGTERM close the MCAP properly (summary, metadata.yaml);
SIGKILL leaves a file whose flushed messages `python -m contact_deform.ros.bag recover`
gets back."""
import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")
from contact_deform.ros import bag  # noqa: E402

ARGS = ["--ros-args", "-p", "scene:=jelly", "-p", "variant:=small", "-p", "models:=none",
        "-p", "colliders:=[sphere]", "-p", "marker_rate:=10.0"]


def _start(tmp_path, name):
    out = tmp_path / name
    proc = subprocess.Popen([sys.executable, "-m", "contact_deform.ros.node", *ARGS,
                             "-p", f"record_path:={out}"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ))
    f = out / f"{name}_0.mcap"
    t_end = time.monotonic() + 90
    # recording: the file exists and has passed its first flush (1 s) with some steps in it
    while time.monotonic() < t_end and proc.poll() is None:
        if f.exists() and f.stat().st_size > 20_000:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stdout.read()
    assert f.exists() and f.stat().st_size > 20_000
    return proc, out, f


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_closes_the_recording(tmp_path, sig):
    proc, out, f = _start(tmp_path, f"rec_{sig.name.lower()}")
    proc.send_signal(sig)
    log, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, log
    assert "stopped after" in log
    # the last line carries the node's step times, as the latency probe reads them
    from contact_deform.ros.latency import node_step_times
    med, p99 = node_step_times(log)
    assert med is not None and 0 < med <= p99
    # ... and its counters: no pose was ever published, so every step ran on the clock
    import re

    from contact_deform.ros.latency import node_counters
    steps = int(re.search(r"stopped after (\d+) steps", log).group(1))
    counters = node_counters(log)
    assert steps > 0 and counters.get("clock_steps") == steps, log
    assert "poses_held" not in counters
    assert (out / "metadata.yaml").is_file()
    msgs = list(bag.read_messages(out))  # indexed read: needs the summary
    topics = {m.topic for m in msgs}
    assert {"/contact_deform/mesh/topology", "/contact_deform/mesh/points"} <= topics
    info = bag.read_topics(out)
    assert info["/contact_deform/sphere/pose"]["qos"][0]["reliability"] == "best_effort"


def _flushed_points(f, tmp_path, k) -> int:
    """Points messages recoverable from a snapshot of the file as it is now."""
    snap = tmp_path / f"snap{k}.mcap"
    snap.write_bytes(f.read_bytes())
    bag.recover(snap, tmp_path / f"snap{k}")
    return sum(m.topic == "/contact_deform/mesh/points" for m in bag.read_messages(tmp_path / f"snap{k}"))


def test_sigkill_leaves_a_recoverable_file(tmp_path):
    proc, out, f = _start(tmp_path, "killed")
    t_end, k, before = time.monotonic() + 60, 0, 0
    while before == 0 and time.monotonic() < t_end:  # wait for a flush that holds outputs
        k += 1
        before = _flushed_points(f, tmp_path, k)
    assert before > 0
    proc.kill()
    proc.communicate(timeout=30)
    assert not (out / "metadata.yaml").exists()
    with pytest.raises(bag.BagError):
        list(bag.read_messages(out))
    r = subprocess.run([sys.executable, "-m", "contact_deform.ros.bag", "recover", str(f),
                        str(tmp_path / "recovered")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "recovered" in r.stdout
    msgs = list(bag.read_messages(tmp_path / "recovered"))
    assert sum(m.topic == "/contact_deform/mesh/points" for m in msgs) >= before


def test_loadtest_command_reports_its_figures(tmp_path):
    """The load command (issue 7's 60 s run, here 3 s on the small hand): the node in a
    child process under two colliders' poses and joint states, then a burst; the report
    holds the rate timeline, memory, CPU and skips, and the node exits cleanly."""
    import json
    import subprocess
    import sys

    out = tmp_path / "load.json"
    r = subprocess.run([sys.executable, "-m", "contact_deform.ros.loadtest", "--duration", "3",
                        "--variant", "small", "--burst", "500", "--out", str(out)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert rep["node_exit"] == 0
    assert rep["poses_sent"] > 0 and rep["joint_states_sent"] > 0
    assert len(rep["rate_timeline"]) >= 3  # diagnostics at 2 Hz during the load and burst
    assert all(len(e) == 3 and e[1] >= 0 for e in rep["rate_timeline"])
    assert 0.0 < rep["node_cpu_cores_during_load"] < 2.5  # two cores at most (and threads)
    assert abs(rep["rss_growth_mb"]) < 50.0 and isinstance(rep["skipped_steps_during_load"], int)
    assert int(rep["node_counters"]["poses"]) > 0
