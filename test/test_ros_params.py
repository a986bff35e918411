"""NodeConfig: one typed ROS parameter per field, the params file, validation; the demo's
smallest run (driver + node in one process, bag, picture, summary)."""
import dataclasses
import subprocess
import sys

import pytest

from contact_deform.errors import ConfigError
from contact_deform.ros.params import NodeConfig

rclpy = pytest.importorskip("rclpy")


def test_params_file_matches_the_dataclass():
    cfg = NodeConfig.from_yaml("node.yaml")
    assert cfg == NodeConfig(model_files=[""])  # the file spells out every default
    assert cfg.collider_topics() == {"cube": "/contact_deform/cube/pose"}
    assert cfg.model_paths() == {}
    c2 = NodeConfig(colliders=["cube=/mocap/cube", "sphere"], model_files=["cube=/m/c.pt"])
    assert c2.collider_topics() == {"cube": "/mocap/cube", "sphere": "/contact_deform/sphere/pose"}
    assert c2.model_paths() == {"cube": "/m/c.pt"}


@pytest.mark.parametrize("bad,match", [
    (dict(sim_rate=0.0), "sim_rate"), (dict(mesh_rate=-1.0), "mesh_rate"),
    (dict(models="best"), "models"), (dict(record_compression="gz"), "record_compression"),
    (dict(colliders=["=/t"]), "colliders"), (dict(model_files=["cube"]), "model_files"),
    (dict(frame_id=""), "frame_id")])
def test_validation(bad, match):
    with pytest.raises(ConfigError, match=match):
        NodeConfig(**bad)


def test_params_file_type_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("contact_deform_node:\n  ros__parameters:\n    sim_rate: fast\n")
    with pytest.raises(ConfigError, match="bad.yaml.*sim_rate.*expected a number"):
        NodeConfig.from_yaml(p)
    p.write_text("other_node:\n  ros__parameters: {}\n")
    with pytest.raises(ConfigError, match="expected 'contact_deform_node: ros__parameters:'"):
        NodeConfig.from_yaml(p)
    p.write_text("contact_deform_node:\n  ros__parameters:\n    bogus: 1\n")
    with pytest.raises(ConfigError, match="unknown keys \\['bogus'\\]"):
        NodeConfig.from_yaml(p)


def test_one_typed_read_only_parameter_per_field():
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    from contact_deform.ros.params import declare_parameters
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("contact_deform_node", context=ctx, parameter_overrides=[
            Parameter("sim_rate", value=120.0), Parameter("colliders", value=["a", "b=/t"]),
            Parameter("model_files", value=["a=/x.pt"])])
        cfg = declare_parameters(node, NodeConfig(colliders=["a"]))
        assert cfg.sim_rate == 120.0 and cfg.colliders == ["a", "b=/t"]
        assert cfg.model_paths() == {"a": "/x.pt"}
        names = {f.name for f in dataclasses.fields(NodeConfig)}
        assert names <= set(node._parameters)
        want = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
                float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING,
                list: ParameterType.PARAMETER_STRING_ARRAY}
        d = NodeConfig()
        for n in names:
            desc = node.describe_parameter(n)
            assert desc.type == want[type(getattr(d, n))], n
            assert desc.read_only
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_demo_smallest_run(tmp_path):
    out = tmp_path / "demo_out"
    r = subprocess.run([sys.executable, "-m", "contact_deform.demo", "--out", str(out),
                        "--scene", "jelly", "--variant", "small", "--collider", "sphere",
                        "--models", "none", "--duration", "1.3"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    for key in ("rate achieved", "step time", "largest learned displacement", "recorded"):
        assert key in r.stdout
    assert (out / "demo.png").stat().st_size > 10_000
    assert (out / "metadata.yaml").is_file()
    from contact_deform.ros import bag
    topics = {m.topic for m in bag.read_messages(out)}
    assert {"/contact_deform/sphere/pose", "/contact_deform/mesh/points",
            "/contact_deform/mesh/topology", "/diagnostics"} <= topics
    # a second run replaces its own output, but never a foreign directory
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "keep.txt").write_text("x")
    r = subprocess.run([sys.executable, "-m", "contact_deform.demo", "--out",
                        str(tmp_path / "foreign")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and (tmp_path / "foreign" / "keep.txt").exists()


def test_bad_model_files_are_clear_errors_at_start(tmp_path):
    from contact_deform.errors import CheckpointError
    from contact_deform.ros.core import build_simulator
    missing = tmp_path / "missing.pt"
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(b"PK\x03\x04 not a whole checkpoint")
    for path in (missing, truncated):
        cfg = NodeConfig(scene="jelly", variant="small", colliders=["sphere"],
                         model_files=[f"sphere={path}"])
        with pytest.raises(CheckpointError, match=str(path.name)):
            build_simulator(cfg)
    # no learned field for a configured collider: an error unless explicitly allowed
    from contact_deform.paths import models_dir
    if not (models_dir() / "jelly_sphere.pt").exists():
        with pytest.raises(CheckpointError, match="allow_subspace_only"):
            build_simulator(NodeConfig(scene="jelly", variant="small", colliders=["sphere"]))
    logs = []
    sim = build_simulator(NodeConfig(scene="jelly", variant="small", colliders=["sphere"],
                                     model_files=[f"sphere={truncated}"], allow_subspace_only=True),
                          log=lambda level, msg: logs.append((level, msg)))
    assert sim.fields["sphere"] is None and any("truncated.pt" in m for _, m in logs)
