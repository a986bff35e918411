"""colcon builds the ament_python layout, and the installed executables run."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name("colcon")
SCRIPTS = ["contact_deform_node", "contact_deform_driver", "contact-deform-replay",
           "contact-deform-process"]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    if not COLCON.exists():
        pytest.skip(f"colcon not installed next to {sys.executable}")
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / "contact_deform"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc")
    src.mkdir(parents=True)
    for name in ("contact_deform", "config", "resource"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("setup.py", "setup.cfg", "package.xml"):
        shutil.copy(ROOT / name, src / name)
    env = dict(os.environ)
    r = subprocess.run([str(COLCON), "build", "--base-paths", "src", "--build-base", "build",
                        "--install-base", "install", "--event-handlers", "console_direct-"],
                       cwd=ws, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return ws / "install"


def _env(install: Path) -> dict:
    site = next((install / "contact_deform" / "lib").glob("python3*/site-packages"))
    env = dict(os.environ)
    env["PYTHONPATH"] = f"{site}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env["AMENT_PREFIX_PATH"] = f"{install / 'contact_deform'}{os.pathsep}{env.get('AMENT_PREFIX_PATH', '')}"
    env.pop("CONTACT_DEFORM_CONFIG", None)
    return env


def test_layout(installed):
    pkg = installed / "contact_deform"
    for s in SCRIPTS:
        assert (pkg / "lib" / "contact_deform" / s).is_file(), s
        assert os.access(pkg / "lib" / "contact_deform" / s, os.X_OK)
    assert (pkg / "share" / "ament_index" / "resource_index" / "packages" / "contact_deform").is_file()
    assert (pkg / "share" / "contact_deform" / "package.xml").is_file()
    configs = {p.name for p in (pkg / "share" / "contact_deform" / "config").glob("*.yaml")}
    assert {"node.yaml", "scenes.yaml", "sim.yaml"} <= configs


def test_installed_node_runs(installed, tmp_path):
    env = _env(installed)
    exe = installed / "contact_deform" / "lib" / "contact_deform" / "contact_deform_node"
    r = subprocess.run([str(exe), "--help"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "sim_rate" in r.stdout, r.stderr
    # the installed package, with its installed config, not the source tree
    where = subprocess.run([sys.executable, "-c", "import contact_deform.paths as p; "
                            "print(p.__file__); print(p.config_dir())"],
                           env=env, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    mod, cfg = where.stdout.split()
    assert mod.startswith(str(installed)) and cfg.startswith(str(installed)), where.stdout
    r = subprocess.run([str(exe), "--ros-args", "--params-file",
                        str(installed / "contact_deform" / "share" / "contact_deform" / "config" / "node.yaml"),
                        "-p", "scene:=jelly", "-p", "variant:=small", "-p", "models:=none",
                        "-p", "colliders:=[sphere]", "-p", "max_steps:=3"],
                       env=env, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "stopped after 3 steps" in r.stdout + r.stderr
