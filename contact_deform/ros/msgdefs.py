"""ROS 2 message definitions and type hashes as rosbag2 stores them in MCAP.

The schema of a channel (encoding ``ros2msg``) is the root .msg text installed under
share/<pkg>/msg/, then every dependency once, depth first in field order, each after a line
of 80 '=' and a line ``MSG: pkg/Type``. The type hash (RIHS01) is read from the
share/<pkg>/msg/<Type>.json that rosidl installs next to it. No rclpy import here.
"""
from __future__ import annotations

import json
import os
import re
from functools import lru_cache
from pathlib import Path

from .. import errors

PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
              "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"}
SEPARATOR = "=" * 80


def _split_type(type_name: str) -> tuple[str, str]:
    """'pkg/msg/Type' or 'pkg/Type' -> ('pkg', 'Type')."""
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise errors.BagError(f"expected a message type 'pkg/msg/Type', found {type_name!r}")


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [Path(p) / "share" for p in prefixes]


def _find(pkg: str, name: str, ext: str) -> Path:
    for share in _share_dirs():
        p = share / pkg / "msg" / f"{name}.{ext}"
        if p.is_file():
            return p
    raise errors.BagError(f"message file {pkg}/msg/{name}.{ext} not found under AMENT_PREFIX_PATH "
                          f"({os.environ.get('AMENT_PREFIX_PATH', '')!r})")


@lru_cache(maxsize=None)
def msg_text(type_name: str) -> str:
    pkg, name = _split_type(type_name)
    return _find(pkg, name, "msg").read_text()


def _dependencies(pkg: str, text: str) -> list[str]:
    """'pkg/Type' of each non-primitive field type, in field order."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        if len(tok) < 2 or "=" in tok[1] or (len(tok) > 2 and tok[2].startswith("=")):
            continue  # a constant
        base = re.sub(r"\[.*\]$", "", tok[0])
        base = re.sub(r"<=\d+$", "", base)
        if base in PRIMITIVES:
            continue
        if "/" not in base:
            base = f"{pkg}/{base}"
        out.append(base)
    return out


@lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The concatenated ros2msg definition of ``type_name`` ('pkg/msg/Type')."""
    pkg, name = _split_type(type_name)
    root = msg_text(type_name)
    seen: set[str] = set()
    order: list[str] = []

    def visit(p: str, text: str) -> None:
        for dep in _dependencies(p, text):
            if dep in seen:
                continue
            seen.add(dep)
            order.append(dep)
            dp, _ = _split_type(dep)
            visit(dp, msg_text(dep))

    visit(pkg, root)
    parts = [root.rstrip("\n")]
    for dep in order:
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{msg_text(dep).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


@lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash string of ``type_name``."""
    pkg, name = _split_type(type_name)
    path = _find(pkg, name, "json")
    try:
        hashes = json.loads(path.read_text())["type_hashes"]
    except (KeyError, ValueError) as e:
        raise errors.BagError(f"{path}: expected a rosidl type-description JSON with "
                              f"'type_hashes', found {e!r}") from e
    want = f"{pkg}/msg/{name}"
    for h in hashes:
        if h.get("type_name") == want:
            return h["hash_string"]
    raise errors.BagError(f"{path}: no type hash for {want}")


# QoS profiles as rosbag2 (Jazzy, metadata version 9) writes offered_qos_profiles.
_INF = {"sec": 9223372036, "nsec": 854775807}


def qos_dict(reliability: str = "reliable", durability: str = "volatile", depth: int = 10,
             history: str = "keep_last") -> dict:
    return {"history": history, "depth": int(depth), "reliability": reliability,
            "durability": durability, "deadline": dict(_INF), "lifespan": dict(_INF),
            "liveliness": "automatic", "liveliness_lease_duration": dict(_INF),
            "avoid_ros_namespace_conventions": False}
