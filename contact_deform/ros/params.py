"""The node's settings: one dataclass, one typed ROS parameter per field.

config/node.yaml is an ordinary ROS 2 params file (``contact_deform_node: ros__parameters:``),
so the same file serves ``--ros-args --params-file`` and the offline tools (process, demo),
which read it with ``NodeConfig.from_yaml`` without ROS.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from ..config import from_dict, read_yaml
from ..errors import ConfigError

NODE_NAME = "contact_deform_node"
DEFAULT_PARAMS_FILE = "node.yaml"


@dataclass
class NodeConfig:
    """contact_deform_node parameters (units SI; rates in Hz; 0 disables an output)."""

    scene: str = "hand"                 # bundled scene (config/scenes.yaml)
    variant: str = "full"               # scene resolution: full | small
    models: str = "default"             # learned fields: default (shipped) | none (subspace only)
    model_files: list[str] = field(default_factory=list)  # "collider=path.pt" overrides
    allow_subspace_only: bool = False   # start without a field when a model fails to load
    sim_config: str = ""                # sim settings file (default config/sim.yaml)
    sim_rate: float = 90.0              # simulation steps per second (dt = 1 / sim_rate)
    input_lead: float = 1.0             # a fresh pose runs the next step up to this x dt early
    input_poll_rate: float = 1000.0     # [Hz] inputs taken by polling at this rate (at least
                                        # 2 x sim_rate), not woken per message; 0 = a callback
                                        # per message (a fresh pose steps at once)
    input_gather: float = 0.001         # [s] a step run by a fresh pose first waits up to this
                                        # for the other streaming colliders' poses (published
                                        # together, they arrive apart; 0 = off): otherwise the
                                        # later ones wait a whole step
    max_lag: float = 0.25               # [s] further behind the clock: skip ahead (counted)
    catch_up_tolerance: float = 1.0e-4  # [m] more than two steps behind the clock, steps solve
                                        # to this Newton step tolerance until caught up (0 = off)
    catch_up_fieldless_lag: float = 0.1  # [s] further behind than this, catch-up steps also
                                        # leave the learned fields out (subspace dynamics and
                                        # contact only) until caught up (0 = never)
    frame_id: str = "world"             # world frame: poses in any other frame are rejected
    colliders: list[str] = field(default_factory=lambda: ["cube"])  # "name" or "name=topic"
    joint_states_topic: str = "/joint_states"
    output_namespace: str = "/contact_deform"  # output topics live under this prefix
    mesh_rate: float = 90.0             # PointCloud2 vertices (capped at sim_rate)
    marker_rate: float = 30.0           # Marker TRIANGLE_LIST (capped at sim_rate)
    contact_marker_rate: float = 30.0   # MarkerArray colliders + contacts
    diagnostics_rate: float = 1.0       # DiagnosticArray on /diagnostics
    record_path: str = ""               # MCAP bag directory ("" = no recording)
    record_marker: bool = False         # also record the Marker stream (large: 72 B per face)
    record_compression: str = "none"    # none | lz4 | zstd
    record_queue: int = 2048            # recorder queue bound (messages; overflow is counted)
    torch_device: str = "cpu"
    torch_threads: int = 1
    stale_timeout: float = 0.5          # input older than this [s] is held and flagged stale
    max_future: float = 0.5             # stamps further ahead than this [s] are rejected
    max_collider_speed: float = 2.0     # teleports are approached at this speed [m/s]
    quat_tolerance: float = 0.05        # |‖q‖ - 1| up to this is normalised, beyond rejected
    log_throttle: float = 2.0           # seconds between repeated warnings of one kind
    max_steps: int = 0                  # stop after this many steps (0 = run until shut down)

    def __post_init__(self) -> None:
        bad = []
        if not (math.isfinite(self.sim_rate) and self.sim_rate > 0):
            bad.append(f"sim_rate={self.sim_rate!r} (expected > 0)")
        for k in ("mesh_rate", "marker_rate", "contact_marker_rate", "diagnostics_rate",
                  "stale_timeout", "max_future", "max_collider_speed", "quat_tolerance",
                  "log_throttle", "input_lead", "max_lag", "catch_up_tolerance",
                  "input_poll_rate", "catch_up_fieldless_lag", "input_gather"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                bad.append(f"{k}={v!r} (expected >= 0)")
        if self.record_compression not in ("none", "lz4", "zstd"):
            bad.append(f"record_compression={self.record_compression!r} (expected none|lz4|zstd)")
        if self.models not in ("default", "none"):
            bad.append(f"models={self.models!r} (expected default|none)")
        if self.record_queue < 1 or self.torch_threads < 1 or self.max_steps < 0:
            bad.append("record_queue, torch_threads >= 1 and max_steps >= 0 expected")
        if not self.frame_id:
            bad.append("frame_id is empty")
        if bad:
            raise ConfigError("NodeConfig: " + "; ".join(bad))
        self.collider_topics()  # validates the entries
        self.model_paths()

    # -- derived
    def collider_topics(self) -> dict[str, str]:
        """collider name -> PoseStamped topic (default <output_namespace>/<name>/pose)."""
        out = {}
        for entry in self.colliders:
            if not entry.strip():
                continue  # [""] stands for an empty list in params files
            name, _, topic = entry.partition("=")
            name = name.strip()
            if not name:
                raise ConfigError(f"NodeConfig.colliders: expected 'name' or 'name=topic', "
                                  f"found {entry!r}")
            out[name] = topic.strip() or f"{self.output_namespace.rstrip('/')}/{name}/pose"
        return out

    def model_paths(self) -> dict[str, str]:
        out = {}
        for entry in self.model_files:
            if not entry.strip():
                continue
            name, sep, path = entry.partition("=")
            if not sep or not name.strip() or not path.strip():
                raise ConfigError(f"NodeConfig.model_files: expected 'collider=path', found {entry!r}")
            out[name.strip()] = path.strip()
        return out

    def topic(self, leaf: str) -> str:
        return f"{self.output_namespace.rstrip('/')}/{leaf}"

    # -- loading
    @classmethod
    def from_yaml(cls, path: str | Path = DEFAULT_PARAMS_FILE, node_name: str = NODE_NAME,
                  **overrides) -> "NodeConfig":
        """Read a ROS 2 params file (section ``node_name`` or ``/**``), then apply overrides."""
        data = read_yaml(path)
        sec = data.get(node_name, data.get(f"/{node_name}", data.get("/**")))
        if not isinstance(sec, dict) or "ros__parameters" not in sec:
            raise ConfigError(f"{path}: expected '{node_name}: ros__parameters:' (or '/**'), "
                              f"found top-level keys {sorted(data)}")
        values = dict(sec["ros__parameters"] or {})
        values.update(overrides)
        return from_dict(cls, values, f"{Path(path).name}:{node_name}")

    def replace(self, **kw) -> "NodeConfig":
        return dataclasses.replace(self, **kw)


def declare_parameters(node, defaults: NodeConfig | None = None) -> NodeConfig:
    """Declare one typed, described ROS parameter per NodeConfig field; read them back."""
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType
    from rclpy.parameter import Parameter

    kinds = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
             float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}
    defaults = defaults or NodeConfig()
    values = {}
    for f in dataclasses.fields(NodeConfig):
        default = getattr(defaults, f.name)
        if isinstance(default, list):
            ptype = ParameterType.PARAMETER_STRING_ARRAY
        else:
            ptype = kinds[type(default)]
        desc = ParameterDescriptor(name=f.name, type=ptype, read_only=True,
                                   description=f"NodeConfig.{f.name}")
        # an empty list would be declared BYTE_ARRAY: declare the type, unset, instead
        value = Parameter.Type.STRING_ARRAY if default == [] else default
        v = node.declare_parameter(f.name, value, desc).value
        if isinstance(default, list):
            v = [x for x in (v if v is not None else default)]
        elif isinstance(default, float) and isinstance(v, int):
            v = float(v)
        values[f.name] = v
    return from_dict(NodeConfig, values, f"{node.get_name()} parameters")
