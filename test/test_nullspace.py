"""The field's output taken into the null space of the subspace basis (field/nullspace.py):
the projector against a dense reference, its use by the report and by the simulator."""
import numpy as np
import pytest
import torch

from contact_deform.dynamics.contact import RadialField
from contact_deform.dynamics.simulator import Simulator
from contact_deform.errors import CheckpointError, ConfigError
from contact_deform.fem.solver import free_dof_mask
from contact_deform.field.checkpoint import runtime_from
from contact_deform.field.features import Normalisation
from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime
from contact_deform.field.nullspace import NullSpaceOutput

from contact_deform.scenes import build_scene

from test_dynamics_speed import _stage, cfg, embedded_box_scene

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def jelly():
    return build_scene("jelly", "small")


def test_projector_matches_a_dense_pseudo_inverse_and_is_the_null_space(jelly):
    """P u = u - C (C^T C)^+ C^T u on the free dofs, 0 on the jelly's fixed bottom: against a
    dense pinv; U^T P u = 0; P P = P; P (U a) = 0; a null-space vector is left as it is."""
    n = jelly.mesh.n_nodes
    free = free_dof_mask(n, jelly.fixed_nodes)
    assert (~free).any()  # the jelly's bottom face is Dirichlet
    ns = NullSpaceOutput.for_scene(jelly)
    U = jelly.subspace.basis.toarray()
    C = U[free]
    rng = np.random.default_rng(0)
    u = rng.standard_normal((n, 3))
    ref = np.zeros(3 * n)
    ref[free] = u.ravel()[free] - C @ (np.linalg.pinv(C) @ u.ravel()[free])
    pu = ns.apply(u)
    np.testing.assert_allclose(pu.ravel(), ref, atol=1e-10)
    assert np.abs(pu.ravel()[~free]).max() == 0.0
    assert np.abs(C.T @ pu.ravel()[free]).max() < 1e-10 * np.abs(C.T @ u.ravel()[free]).max()
    np.testing.assert_allclose(ns.apply(pu), pu, atol=1e-10)
    a = rng.standard_normal(U.shape[1])
    assert np.abs(ns.apply((U @ a).reshape(n, 3))).max() < 1e-10 * np.abs(U @ a).max()
    np.testing.assert_allclose(ns.correction(u), pu - u, atol=1e-12)
    assert ns.rank == np.linalg.matrix_rank(C)


def _runtime(H, meta, seed=0):
    torch.manual_seed(seed)
    nrm = Normalisation(np.zeros(3), np.full(3, 0.02), np.zeros((H, 12)), np.ones((H, 12)),
                        np.full(3, 0.002))
    return FieldRuntime(ContactField(FieldConfig(H, (8, 8)), nrm), dtype=np.float64, meta=meta)


def test_projection_meta_is_checked():
    with pytest.raises(ValueError, match="projection"):
        _runtime(2, {"projection": "orthogonal"})
    torch.manual_seed(0)
    nrm = Normalisation(np.zeros(3), np.ones(3), np.zeros((2, 12)), np.ones((2, 12)), np.ones(3))
    with pytest.raises(CheckpointError, match="x.pt: projection"):
        runtime_from(ContactField(FieldConfig(2, (4,)), nrm), {"projection": 1}, "x.pt")
    assert _runtime(2, {}).projection is None


def test_report_projects_a_projected_fields_output(jelly):
    """evaluate's _Field: P applied to the field within its reach, as at run time."""
    from contact_deform import evaluate as ev

    sub, col = jelly.subspace, jelly.colliders["sphere"]
    plain = _runtime(sub.n_handles, {"reach": 0.04})
    proj = _runtime(sub.n_handles, {"reach": 0.04, "projection": "nullspace"})
    top = sub.deform(sub.rest_state())[:, 2].max()
    s = {"q": sub.rest_state(), "R": np.eye(3), "t": np.array([0.0, 0.0, top + 0.015])}
    xs0, u0 = ev.field_fn(plain, jelly, "sphere")(s)
    xs1, u1 = ev.field_fn(proj, jelly, "sphere")(s)
    assert np.abs(u0).max() > 0 and (np.abs(u0).max(axis=1) == 0).any()  # cut at the reach
    np.testing.assert_allclose(u1, NullSpaceOutput.for_scene(jelly).apply(u0), atol=1e-12)
    assert (np.abs(u1).max(axis=1) > 0).sum() > (np.abs(u0).max(axis=1) > 0).sum()
    with pytest.raises(ValueError, match="NullSpaceOutput"):
        ev._Field(proj, sub, col, jelly.mesh.surface_nodes)


def test_simulator_projects_a_projected_fields_first_pass():
    """The tet-node stage of a projected field: Un = P (the plain field's Un) over every node,
    in the null space of U; the render rows carry it by the embedding. Off the tet-node path
    the simulator refuses such a field, at construction and after a config change."""
    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.045)
    sim0, c0, q0 = _stage("nodes", fld)
    fp = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.045)
    fp.projection = "nullspace"
    sim1, c1, q1 = _stage("nodes", fp)
    np.testing.assert_array_equal(q0, q1)
    ns = NullSpaceOutput.for_scene(sim1.scene)
    Un0, Un1 = c0.stages[0].Un[:-1], c1.stages[0].Un[:-1]
    assert np.abs(Un0).max() > 1e-4
    np.testing.assert_allclose(Un1, ns.apply(Un0), atol=1e-12)
    assert np.abs(sim1.subspace.basis.T @ Un1.ravel()).max() < 1e-9 * np.abs(Un0).max()
    assert c1.stages[0].umax == pytest.approx(np.linalg.norm(Un1, axis=1).max(), rel=1e-12)
    np.testing.assert_allclose(c1.x0 - c1.xs0, (sim1._embed @ Un1)[c1.active], atol=1e-12)
    r = sim1.step()
    assert r.ok and np.isfinite(r.vertices).all()
    sc = embedded_box_scene()
    with pytest.raises(ConfigError, match="null-space"):
        Simulator(sc, {"ball": fp}, cfg(field_points="surface"))
    sim1.config = cfg(field_points="surface")
    with pytest.raises(ConfigError, match="null-space"):
        sim1._contact_stage(sim1.q, sim1.poses, True)

