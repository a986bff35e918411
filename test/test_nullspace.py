"""The field's output taken into the null space of the subspace basis (field/nullspace.py):
the projector against a dense reference, its use by the report and by the simulator."""
import numpy as np
import pytest
import scipy.sparse as sp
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


def _kkt_nearest(K, C, u):
    """The reference P_K u on the free dofs: argmin 1/2 (d - u)^T K (d - u) s.t. C^T d = 0,
    from the dense KKT system (least squares: K may be singular, C rank deficient)."""
    F, D = C.shape
    A = np.block([[K, C], [C.T, np.zeros((D, D))]])
    return np.linalg.lstsq(A, np.concatenate([K @ u, np.zeros(D)]), rcond=1e-13)[0][:F]


@pytest.mark.parametrize("case", ["jelly (Dirichlet bottom)", "box (free floating)"])
def test_stiffness_projector_is_the_energy_nearest_null_space_displacement(jelly, case):
    """P_K u = u - Y (U^T Y)^+ U^T u, Y = K^-1 U: against the dense KKT solution of
    min (d - u)^T K (d - u) / 2 subject to U^T d = 0 (K the rest stiffness on the free dofs),
    on the jelly (fixed bottom) and on a box without Dirichlet nodes (K singular: its rigid
    modes lie in the span of U); U^T P_K u = 0, P_K P_K = P_K, P_K Y = 0, 0 on fixed dofs.
    With the fixed bottom, P_K maps the unconstrained linear response K^-1 f to a load f onto
    the constrained one (the null-space solve, Sec. 4.3) exactly."""
    from contact_deform.fem.elastic import ElasticModel

    sc = jelly if case.startswith("jelly") else embedded_box_scene()
    n = sc.mesh.n_nodes
    free = free_dof_mask(n, sc.fixed_nodes)
    assert (~free).any() == case.startswith("jelly")
    ns = NullSpaceOutput.for_scene(sc, "nullspace_stiffness")
    assert ns.kind == "nullspace_stiffness" and NullSpaceOutput.for_scene(sc).kind == "nullspace"
    K = ElasticModel(sc.mesh, sc.material).hessian(sc.mesh.nodes, project=True).toarray()[free][:, free]
    C = sc.subspace.basis.toarray()[free]
    rng = np.random.default_rng(1)
    u = rng.standard_normal((n, 3)) * 1e-3
    pu = ns.apply(u)
    ref = _kkt_nearest(K, C, u.ravel()[free])
    scale = np.abs(ref).max()
    np.testing.assert_allclose(pu.ravel()[free], ref, atol=1e-6 * scale)
    assert np.abs(pu.ravel()[~free]).max(initial=0.0) == 0.0
    assert np.abs(C.T @ pu.ravel()[free]).max() < 1e-9 * np.abs(C.T @ u.ravel()[free]).max()
    np.testing.assert_allclose(ns.apply(pu), pu, atol=1e-9 * scale)
    Ya = (ns.Y @ rng.standard_normal(C.shape[1])).reshape(n, 3)
    assert np.abs(ns.apply(Ya)).max() < 1e-8 * np.abs(Ya).max()
    np.testing.assert_allclose(ns.correction(u), pu - u, atol=1e-15)
    # the Euclidean P is not the energy-nearest one: the two differ on this u
    assert np.abs(NullSpaceOutput.for_scene(sc).apply(u) - pu).max() > 0.1 * scale
    if case.startswith("jelly"):
        f = np.zeros(3 * n)
        top = np.flatnonzero(sc.mesh.nodes[:, 2] > sc.mesh.nodes[:, 2].max() - 1e-9)[:5]
        f[3 * top + 2] = -rng.uniform(0.5, 1.0, len(top))  # a press on a few top nodes [N]
        ff = f[free]
        F, D = C.shape
        A = np.block([[K, C], [C.T, np.zeros((D, D))]])
        d_con = np.linalg.lstsq(A, np.concatenate([ff, np.zeros(D)]), rcond=1e-13)[0][:F]
        g = np.zeros(3 * n)
        g[free] = np.linalg.solve(K, ff)  # the unconstrained response
        np.testing.assert_allclose(ns.apply(g.reshape(n, 3)).ravel()[free], d_con,
                                   atol=1e-6 * np.abs(d_con).max())
    with pytest.raises(ValueError, match="projection"):
        NullSpaceOutput.for_scene(sc, "orthogonal")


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


@pytest.mark.parametrize("kind", ["nullspace", "nullspace_stiffness"])
def test_report_projects_a_projected_fields_output(jelly, kind):
    """evaluate's _Field and the predictor: the checkpoint's projector (P or P_K) applied to
    the field within its reach, as at run time."""
    from contact_deform import evaluate as ev
    from contact_deform.field.baselines import FieldPredictor

    sub, col = jelly.subspace, jelly.colliders["sphere"]
    plain = _runtime(sub.n_handles, {"reach": 0.04})
    proj = _runtime(sub.n_handles, {"reach": 0.04, "projection": kind})
    top = sub.deform(sub.rest_state())[:, 2].max()
    s = {"q": sub.rest_state(), "R": np.eye(3), "t": np.array([0.0, 0.0, top + 0.015])}
    xs0, u0 = ev.field_fn(plain, jelly, "sphere")(s)
    xs1, u1 = ev.field_fn(proj, jelly, "sphere")(s)
    assert np.abs(u0).max() > 0 and (np.abs(u0).max(axis=1) == 0).any()  # cut at the reach
    ns = NullSpaceOutput.for_scene(jelly, kind)
    np.testing.assert_allclose(u1, ns.apply(u0), atol=1e-12)
    assert (np.abs(u1).max(axis=1) > 0).sum() > (np.abs(u0).max(axis=1) > 0).sum()
    pred = FieldPredictor(proj, sub, nullspace=ns)
    full = _runtime(sub.n_handles, {})  # the same weights, no reach: every node
    u_all = full.displacement(xs0, sp.csr_matrix(sub.weights), sub.frames(s["q"]), s["R"], s["t"])
    np.testing.assert_allclose(pred.predict(s), ns.apply(u_all), atol=1e-12)
    with pytest.raises(ValueError, match="NullSpaceOutput"):
        ev._Field(proj, sub, col, jelly.mesh.surface_nodes)


@pytest.mark.parametrize("kind", ["nullspace", "nullspace_stiffness"])
def test_simulator_projects_a_projected_fields_first_pass(kind):
    """The tet-node stage of a projected field: Un = P (the plain field's Un) over every node
    (P_K for a "nullspace_stiffness" field),
    in the null space of U; the render rows carry it by the embedding. Off the tet-node path
    the simulator refuses such a field, at construction and after a config change."""
    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.045)
    sim0, c0, q0 = _stage("nodes", fld)
    fp = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.045)
    fp.projection = kind
    sim1, c1, q1 = _stage("nodes", fp)
    np.testing.assert_array_equal(q0, q1)
    ns = NullSpaceOutput.for_scene(sim1.scene, kind)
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

