"""contact-deform-process: offline, no DDS, deterministic (same input bag -> same bytes)."""
import pytest

from contact_deform.ros import bag, meshmsg
from contact_deform.ros.driver import write_input_bag
from contact_deform.ros.params import NodeConfig
from contact_deform.ros.process import main, process

DURATION = 1.5  # [s] the jelly's sphere touches at ~0.85 s


@pytest.fixture(scope="module")
def input_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("in") / "inputs"
    n = write_input_bag(str(path), "jelly", ["sphere"], DURATION, rate=200.0)
    assert n == int(DURATION * 200) + 1
    return path


def test_same_input_same_output_bytes(input_bag, tmp_path):
    cfg = NodeConfig(scene="jelly", variant="small", models="none", colliders=["sphere"],
                     diagnostics_rate=5.0)
    runs = []
    for run in ("a", "b"):
        out = tmp_path / run / "processed"  # same bag name: the name is inside the file
        s = process(str(input_bag), str(out), cfg)
        runs.append((out, s))
    (a, sa), (b, sb) = runs
    assert (a / "processed_0.mcap").read_bytes() == (b / "processed_0.mcap").read_bytes()
    assert (a / "metadata.yaml").read_bytes() == (b / "metadata.yaml").read_bytes()
    steps = int(DURATION * 90) + 1
    assert sa["steps"] == steps and sa["max_penetration_m"] > 1e-3
    assert sa["recorded"]["/contact_deform/mesh/points"] == steps
    assert sa["recorded"]["/contact_deform/sphere/pose"] == int(DURATION * 200) + 1
    # the outputs are stamped and logged at simulation time: step k shows t0 + (k + 1) dt
    pts = [m for m in bag.read_messages(a, topics=["/contact_deform/mesh/points"])]
    t0 = next(bag.read_messages(input_bag)).log_time
    dt = round(1e9 / 90)
    assert [m.log_time for m in pts] == [t0 + (k + 1) * dt for k in range(steps)]
    hdr, xyz = meshmsg.read_pointcloud_xyz(pts[-1].data)
    assert hdr[0] * 10**9 + hdr[1] == t0 + steps * dt
    # the sphere pressed the top (z = 0.06) down: the lowest top vertex sank
    _, xyz0 = meshmsg.read_pointcloud_xyz(pts[0].data)
    top = xyz0[:, 2] > 0.059
    assert xyz[top, 2].min() < 0.06 - 1e-3
    # the inputs are copied verbatim
    src = [m.data for m in bag.read_messages(input_bag)]
    dst = [m.data for m in bag.read_messages(a, topics=["/contact_deform/sphere/pose"])]
    assert src == dst


def test_cli(input_bag, tmp_path, capsys):
    rc = main([str(input_bag), str(tmp_path / "cli"), "-p", "scene=jelly", "-p", "variant=small",
               "-p", "models=none", "-p", "colliders=[sphere]", "-p", "max_steps=5"])
    assert rc == 0 and "5 steps" in capsys.readouterr().out
    assert main([str(tmp_path / "nothing"), str(tmp_path / "x"), "-p", "scene=jelly"]) == 2
    assert "error" in capsys.readouterr().err
