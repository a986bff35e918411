"""The pressed trajectory of issue 4 with the shipped learned field (full jelly + sphere)."""
import dataclasses

import numpy as np
import pytest

from contact_deform.dynamics.settings import SimConfig
from contact_deform.dynamics.simulator import Simulator
from contact_deform.geometry import Pose
from contact_deform.paths import models_dir


def test_pressed_trajectory_with_the_shipped_field_against_full_fem():
    """A slow (quasi-static, damped) press of the full jelly by the sphere, with the shipped
    field and without it, against the full-space FEM at the same depths and penalty.
    Both errors are reported; the field must stay finite, bounded and push like the FEM."""
    if not (models_dir() / "jelly_sphere.pt").exists():
        pytest.skip("no shipped jelly_sphere field")
    from contact_deform.dynamics.fields import load_fields
    from contact_deform.fem import solver
    from contact_deform.scenes import build_scene

    sc = build_scene("jelly", "full")
    k = 2e7
    fields = load_fields(sc, "default")
    assert fields["sphere"] is not None
    top = float(sc.mesh.nodes[:, 2].max())
    out = {}
    for label, flds in (("field", fields), ("subspace only", None)):
        sim = Simulator(sc, flds, dataclasses.replace(SimConfig.load(scene="jelly"),
                                                      damping_mass=40.0, contact_stiffness=k))
        errs, forces = [], []
        for depth in (0.004, 0.008):
            pose = Pose(np.eye(3), [0.0, 0.0, top + 0.02 - depth])
            for _ in range(40):
                sim.set_collider_pose("sphere", pose)
                r = sim.step()
            assert r.ok and np.all(np.isfinite(r.vertices))
            fem = out.get(depth) or solver.solve_full(
                sc.mesh, sc.material, sc.colliders["sphere"], pose, fixed_nodes=sc.fixed_nodes,
                settings=solver.SolverSettings(penalty=k, load_steps=2))
            out[depth] = fem
            u_fem = sc.surface.embed @ fem.x - sim.rest_vertices
            u_sim = r.vertices - sim.rest_vertices
            errs.append(float(np.linalg.norm(u_sim - u_fem) / np.linalg.norm(u_fem)))
            forces.append((float(r.contacts["sphere"].force[2]), float(fem.force[2])))
        out[label] = (errs, forces)
        print(f"jelly full, {label}: rel. surface error vs full FEM {np.round(errs, 3)}, "
              f"force z (sim, fem) {np.round(forces, 2)}")
        for (fs, ff), e in zip(forces, errs):
            assert fs < 0 and ff < 0  # pushed down, like the FEM
            assert e < 2.0
