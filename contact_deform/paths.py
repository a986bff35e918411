"""Where config files and shipped models live, in a source tree and in a ROS install."""
from __future__ import annotations

import os
from pathlib import Path

_PKG_DIR = Path(__file__).resolve().parent


def config_dir() -> Path:
    """The config/ folder: $CONTACT_DEFORM_CONFIG, the source tree, or share/contact_deform/config."""
    env = os.environ.get("CONTACT_DEFORM_CONFIG")
    if env:
        return Path(env)
    src = _PKG_DIR.parent / "config"
    if src.is_dir():
        return src
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("contact_deform")) / "config"
    except Exception:  # noqa: BLE001 - no ROS install: fall back to the source layout
        return src


def models_dir() -> Path:
    """Shipped trained models (package data, so they travel with every install)."""
    return _PKG_DIR / "models"


def shown(path) -> str:
    """A path as reports print it: relative to the working directory when inside it, a
    shipped model as ``contact_deform/models/<file>`` (wherever the package is installed),
    anything else as given. Reports so do not carry one machine's absolute paths."""
    p = Path(path)
    try:
        r = p.resolve()
    except OSError:
        return str(path)
    for base, prefix in ((models_dir().resolve(), Path("contact_deform/models")),
                         (Path.cwd().resolve(), Path())):
        try:
            return str(prefix / r.relative_to(base))
        except ValueError:
            continue
    return str(path)
