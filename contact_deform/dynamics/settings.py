"""Simulation settings (config/sim.yaml): `default`, then per-scene overrides."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from ..config import from_dict, read_yaml
from ..errors import ConfigError


@dataclass
class SimConfig:
    """Runtime dynamics settings; the meaning and units of each field are in config/sim.yaml."""

    dt: float = 1.0 / 90.0
    substeps: int = 1
    newton_iterations: int = 4
    newton_tolerance: float = 1e-10
    # a Newton step that moves no surface point further than this [m] (a cheap upper bound)
    # is taken without a line search and ends the solve (0: off; the decrement test only)
    newton_step_tolerance: float = 0.0
    line_search_steps: int = 8
    max_newton_step: float = 0.02
    elastic_hessian_every: int = 1
    contact_stiffness: float = 2.0e7
    damping_mass: float = 0.5
    damping_stiffness: float = 0.002
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    kinematic_bones: bool = False
    bone_spring_frequency: float = 60.0
    tether_frequency: float = 0.0
    field_linearised: bool = True
    # the learned fields are evaluated (false: subspace dynamics and contact only; the node
    # switches them off while far behind the clock, NodeConfig.catch_up_fieldless_lag)
    use_fields: bool = True
    # where the learned fields are evaluated (issue 6): "nodes" -- at the tet nodes within
    # reach (the points the training targets live on), carried to the render vertices by the
    # barycentric embedding (u_s = E u_nodes, dx/dx_s likewise), or "surface" -- at every
    # render vertex within reach. "nodes" needs field_linearised (else "surface" is used).
    field_points: str = "nodes"
    # a field fades in over this clearance [m] between its collider and the object's
    # subspace surface, and is not evaluated beyond it (its training targets are zero
    # without contact); 0: always on within reach. The default (tet-node) path only.
    field_fade: float = 0.0
    contact_hessian_rows: int = 256
    culling: bool = True
    reach: float = 0.02
    reach_margin: float = 0.01
    # the contact rows of a substep: points within this [m] of a collider, plus how far the
    # collider moved since the last substep, at most reach_margin; a solve that moves a
    # candidate point that far finds them again (0: reach_margin)
    contact_margin: float = 0.0
    # the contact energy runs on about one render vertex per this spacing [m] (a voxel grid
    # of the rest surface, each kept vertex carrying its bin's area; results.contact_samples);
    # the field and the output still cover every vertex. 0: every vertex. The default
    # (tet-node) path only
    contact_spacing: float = 0.0
    # the contact_spacing a catching-up node switches to (NodeConfig.catch_up_tolerance):
    # per scene, as it depends on the render density (0: its own spacing throughout)
    catch_up_spacing: float = 0.0
    taper_width: float = 0.006
    cubature_elements: int = 240
    cubature_poses: int = 8
    cubature_seed: int = 0
    max_contact_displacement: float = 0.05
    displacement_limit_factor: float = 1.25
    max_vertex_step: float = 0.05
    max_kinetic_energy: float = 50.0
    recovery_substeps: int = 4

    def __post_init__(self) -> None:
        checks = {
            "dt": self.dt > 0, "substeps": self.substeps >= 1,
            "newton_iterations": self.newton_iterations >= 1,
            "newton_step_tolerance": 0 <= self.newton_step_tolerance < self.max_newton_step,
            "line_search_steps": self.line_search_steps >= 0,
            "contact_stiffness": self.contact_stiffness >= 0,
            "damping_mass": self.damping_mass >= 0, "damping_stiffness": self.damping_stiffness >= 0,
            "reach": self.reach > 0, "taper_width": 0 < self.taper_width <= self.reach,
            "reach_margin": self.reach_margin >= 0, "max_vertex_step": self.max_vertex_step > 0,
            "field_fade": self.field_fade >= 0, "contact_margin": self.contact_margin >= 0,
            "contact_spacing": self.contact_spacing >= 0,
            "catch_up_spacing": self.catch_up_spacing >= 0,
            "recovery_substeps": self.recovery_substeps >= 1,
            "field_points": self.field_points in ("nodes", "surface"),
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ConfigError(f"SimConfig: out of range: " + ", ".join(
                f"{k}={getattr(self, k)!r}" for k in bad) + " (taper_width must lie in (0, reach]; field_points is 'nodes' or 'surface')")
        if len(tuple(self.gravity)) != 3:
            raise ConfigError(f"SimConfig.gravity: expected 3 numbers, found {self.gravity!r}")

    @classmethod
    def load(cls, path: str | Path | None = None, scene: str | None = None) -> "SimConfig":
        """Settings from ``path`` (default config/sim.yaml): `default`, overridden by
        `scenes.<scene>` when the scene has a section."""
        path = path or "sim.yaml"
        data = read_yaml(path)
        merged = dict(data.get("default", {}))
        scenes = data.get("scenes", {}) or {}
        if scene is not None and scene in scenes:
            merged.update(scenes[scene] or {})
        unknown = set(data) - {"default", "scenes"}
        if unknown:
            raise ConfigError(f"{path}: unknown top-level keys {sorted(unknown)}; "
                              "expected 'default' and 'scenes'")
        return from_dict(cls, merged, f"{Path(path).name}:{scene or 'default'}")

    def replace(self, **kw) -> "SimConfig":
        return dataclasses.replace(self, **kw)
