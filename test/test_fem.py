"""FEM verification: finite differences, rigid invariance, patch test, PSD projection,
penalty contact, null-space solve vs. Lagrange multipliers (paper Section 4.3)."""
import numpy as np
import pytest
import scipy.sparse as sp

from contact_deform.colliders import Sphere
from contact_deform.errors import MeshError, SolverError
from contact_deform.fem.contact import PenaltyContact, surface_areas
from contact_deform.fem.elastic import ElasticModel
from contact_deform.fem.material import Material
from contact_deform.fem.pcg import NullSpaceProjector
from contact_deform.fem.solver import (NullSpaceSolver, SolverSettings, load_path, solve_full,
                                       solve_lagrange)
from contact_deform.geometry import Pose, axis_angle_to_matrix
from contact_deform.mesh import box_tet_mesh
from contact_deform.subspace.base import POINT, LinearSubspace

MAT = Material(young=1.0e5, poisson=0.35)


def _fd_gradient(f, x, h=1e-6):
    x = x.ravel().astype(float)
    g = np.zeros_like(x)
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def _fd_jacobian(f, x, h=1e-6):
    x = x.ravel().astype(float)
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.fixture
def small():
    mesh = box_tet_mesh([0, 0, 0], [1.0, 0.8, 0.6], (2, 2, 2))
    return mesh, ElasticModel(mesh, MAT)


def test_gradient_and_hessian_match_finite_differences(small):
    mesh, em = small
    rng = np.random.default_rng(1)
    x = mesh.nodes + 0.08 * rng.standard_normal(mesh.nodes.shape)
    g = em.gradient(x)
    g_fd = _fd_gradient(lambda v: em.energy(v.reshape(-1, 3)), x)
    assert np.abs(g - g_fd).max() <= 1e-7 * np.abs(g).max()
    H = em.hessian(x, project=False).toarray()
    H_fd = _fd_jacobian(lambda v: em.gradient(v.reshape(-1, 3)), x)
    assert np.abs(H - H_fd).max() <= 1e-7 * np.abs(H).max()
    assert np.abs(H - H.T).max() <= 1e-10 * np.abs(H).max()


def test_element_terms_consistent():
    rng = np.random.default_rng(2)
    em = ElasticModel(box_tet_mesh([0, 0, 0], [1, 1, 1], (1, 1, 1)), MAT)
    F = np.eye(3) + 0.3 * rng.standard_normal((5, 3, 3))
    psi, P, dPdF = em.element_terms(F)
    h = 1e-6
    for a in range(9):
        E = np.zeros(9)
        E[a] = h
        Fp, Fm = F + E.reshape(3, 3), F - E.reshape(3, 3)
        psp, Pp, _ = em.element_terms(Fp)
        psm, Pm, _ = em.element_terms(Fm)
        np.testing.assert_allclose((psp - psm) / (2 * h), P.reshape(5, 9)[:, a], rtol=1e-6, atol=1e-3)
        np.testing.assert_allclose(((Pp - Pm) / (2 * h)).reshape(5, 9), dPdF[:, :, a],
                                   rtol=1e-6, atol=1e-2)


def test_projection_equals_eigen_clamp_including_inverted():
    rng = np.random.default_rng(3)
    em = ElasticModel(box_tet_mesh([0, 0, 0], [1, 1, 1], (1, 1, 1)), MAT)
    F = np.eye(3) + 0.5 * rng.standard_normal((300, 3, 3))
    F[:80, :, 0] *= -1.0  # inverted elements
    _, _, H = em.element_terms(F, project=False)
    _, _, Hp = em.element_terms(F, project=True)
    w, V = np.linalg.eigh(H)
    H_ref = np.einsum("mik,mk,mjk->mij", V, np.maximum(w, 0), V)
    assert np.abs(Hp - H_ref).max() <= 1e-9 * np.abs(H_ref).max()
    assert np.linalg.eigvalsh(Hp).min() >= -1e-9 * np.abs(H_ref).max()


def test_rigid_motion_zero_energy_and_force(small):
    mesh, em = small
    R = axis_angle_to_matrix([0.3, -1.1, 0.7])
    x = mesh.nodes @ R.T + np.array([0.4, -2.0, 1.5])
    assert abs(em.energy(x)) <= 1e-12 * MAT.young
    assert np.abs(em.gradient(x)).max() <= 1e-9 * MAT.young * mesh.volumes.mean() ** (2 / 3)


def test_linearised_moduli_match_material():
    """psi ~ mu |eps|^2 + lam/2 tr(eps)^2 at small strain (lam' = lam + mu reparameterisation)."""
    em = ElasticModel(box_tet_mesh([0, 0, 0], [1, 1, 1], (1, 1, 1)), MAT)
    mu, lam = MAT.lame()
    rng = np.random.default_rng(4)
    eps = 1e-5 * rng.standard_normal((3, 3))
    eps = 0.5 * (eps + eps.T)
    psi = em.element_terms((np.eye(3) + eps)[None])[0][0]
    ref = mu * np.sum(eps * eps) + 0.5 * lam * np.trace(eps) ** 2
    assert psi == pytest.approx(ref, rel=1e-4)


def test_patch_test_affine_boundary_reproduced_in_interior():
    """Dirichlet affine displacement on the boundary, small strain: the interior nodes of a
    distorted mesh follow the same affine field (linear tets represent it exactly)."""
    mesh = box_tet_mesh([0, 0, 0], [1, 1, 1], (4, 4, 4))
    rng = np.random.default_rng(5)
    nodes = mesh.nodes.copy()
    interior = np.setdiff1d(np.arange(mesh.n_nodes), mesh.surface_nodes)
    nodes[interior] += 0.04 * rng.uniform(-1, 1, (len(interior), 3))  # irregular interior
    from contact_deform.mesh import TetMesh
    mesh = TetMesh(nodes, mesh.tets)
    G = 1e-6 * np.array([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.2, 0.0, 0.8]])
    x_aff = mesh.nodes + mesh.nodes @ G.T + np.array([0.01, 0.0, -0.02])
    far = Pose(np.eye(3), [0.0, 0.0, 100.0])  # collider far away: no contact
    s = SolverSettings(newton_rtol=1e-12, force_floor=1e-14)
    r = solve_full(mesh, MAT, Sphere(0.1), far, fixed_nodes=mesh.surface_nodes, settings=s,
                   x0=x_aff + np.where(np.isin(np.arange(mesh.n_nodes), interior)[:, None],
                                       1e-4 * rng.standard_normal(mesh.nodes.shape), 0.0))
    u = r.x - mesh.nodes
    u_ref = x_aff - mesh.nodes
    err = np.abs(u[interior] - u_ref[interior]).max() / np.abs(u_ref - u_ref.mean(0)).max()
    assert err <= 1e-4  # residual nonlinearity of Neo-Hookean at strain 1e-6 is ~1e-6


def test_subset_weights_scale_energy(small):
    mesh, em = small
    rng = np.random.default_rng(6)
    x = mesh.nodes + 0.05 * rng.standard_normal(mesh.nodes.shape)
    elems = np.array([0, 3, 7, 20])
    w = np.array([2.0, 0.5, 1.0, 3.0])
    sub = em.subset(elems, w)
    F = em.deformation_gradients(x)[elems]
    psi = em.element_terms(F)[0]
    assert sub.energy(x) == pytest.approx(float(np.sum(w * em.rest_volumes[elems] * psi)))
    g_fd = _fd_gradient(lambda v: sub.energy(v.reshape(-1, 3)), x)
    np.testing.assert_allclose(sub.gradient(x), g_fd, atol=1e-7 * np.abs(g_fd).max())
    full = em.subset(np.arange(len(mesh.tets)))
    assert full.energy(x) == pytest.approx(em.energy(x))
    with pytest.raises(MeshError):
        em.subset(elems, w[:2])


def test_penalty_contact_derivatives_and_force():
    sph = Sphere(0.5)
    pose = Pose(axis_angle_to_matrix([0.2, 0.1, 0.0]), [0.1, 0.0, 0.2])
    rng = np.random.default_rng(7)
    x = pose.t + rng.uniform(-0.6, 0.6, (40, 3))
    a = rng.uniform(0.5, 2.0, 40)
    c = PenaltyContact(sph, pose, stiffness=1e4, areas=a)
    g = c.gradient(x).ravel()
    g_fd = _fd_gradient(lambda v: c.energy(v.reshape(-1, 3)), x, h=1e-7)
    np.testing.assert_allclose(g, g_fd, atol=1e-5 * np.abs(g).max())
    # Gauss-Newton + curvature = exact Hessian (per point blocks) away from the kink
    cc = PenaltyContact(sph, pose, 1e4, a, curvature=True)
    Hb = cc.hessian_blocks(x)
    phi = sph.sdf_world(pose, x)[0]
    ok = np.abs(phi) > 1e-3
    H_fd = _fd_jacobian(lambda v: c.gradient(v.reshape(-1, 3)).ravel(), x, h=1e-7)
    for i in np.flatnonzero(ok):
        np.testing.assert_allclose(Hb[i], H_fd[3 * i:3 * i + 3, 3 * i:3 * i + 3],
                                   atol=1e-3 * 1e4 * a[i])
    # force: pressure k * depth along the outward normal of the collider
    f = c.forces(x)
    inside = phi < 0
    assert np.all(np.abs(f[~inside]) == 0)
    np.testing.assert_allclose(np.linalg.norm(f[inside], axis=1), 1e4 * a[inside] * -phi[inside])
    assert np.all(np.einsum("ij,ij->i", f[inside], x[inside] - pose.t) > 0)


def test_smoothed_penalty_is_c2_and_consistent():
    from contact_deform.fem.contact import penalty_profile
    eps = 1e-3
    p = np.array([0.0, 0.5e-3, eps - 1e-12, eps + 1e-12, 3e-3])
    f, f1, f2 = penalty_profile(p, eps)
    assert f[0] == f1[0] == f2[0] == 0.0
    np.testing.assert_allclose(f[2:4], [eps ** 2 / 6] * 2, rtol=1e-8)
    np.testing.assert_allclose(f1[2:4], [eps / 2] * 2, rtol=1e-8)
    np.testing.assert_allclose(f2[2:4], [1.0, 1.0], rtol=1e-8)
    h = 1e-8
    pp = np.array([0.3e-3, 2e-3])
    for k, (a, b) in enumerate(((0, 1), (1, 2))):
        num = (penalty_profile(pp + h, eps)[a] - penalty_profile(pp - h, eps)[a]) / (2 * h)
        np.testing.assert_allclose(num, penalty_profile(pp, eps)[b], rtol=1e-6)
    sph, pose = Sphere(0.5), Pose(np.eye(3), [0.0, 0.0, 0.0])
    rng = np.random.default_rng(11)
    x = rng.uniform(-0.6, 0.6, (30, 3))
    c = PenaltyContact(sph, pose, 1e4, smoothing=0.05, curvature=True)
    g_fd = _fd_gradient(lambda v: c.energy(v.reshape(-1, 3)), x, h=1e-7)
    np.testing.assert_allclose(c.gradient(x).ravel(), g_fd, atol=1e-5 * np.abs(g_fd).max())
    H_fd = _fd_jacobian(lambda v: c.gradient(v.reshape(-1, 3)).ravel(), x, h=1e-7)
    Hb = c.hessian_blocks(x)
    for i in range(30):
        np.testing.assert_allclose(Hb[i], H_fd[3 * i:3 * i + 3, 3 * i:3 * i + 3], atol=1e-2 * 1e4)


def test_surface_areas_sum_to_box_area():
    mesh = box_tet_mesh([0, 0, 0], [1.0, 2.0, 3.0], (2, 3, 4))
    a = surface_areas(mesh.nodes, mesh.faces)
    assert a.sum() == pytest.approx(2 * (2 + 3 + 6))


def _random_subspace(mesh, n_handles, rng):
    """Point handles with inverse-distance weights on the 4 nearest handles (partition of unity)."""
    X = mesh.nodes
    lo, hi = X.min(0), X.max(0)
    C = rng.uniform(lo, hi, (n_handles, 3))
    dist = np.linalg.norm(X[:, None] - C[None], axis=2)
    keep = np.argsort(dist, axis=1)[:, :4]
    W = np.zeros_like(dist)
    np.put_along_axis(W, keep, 1.0 / (np.take_along_axis(dist, keep, 1) + 1e-2) ** 3, axis=1)
    W /= W.sum(axis=1, keepdims=True)
    return LinearSubspace(X, np.full(n_handles, POINT), C, sp.csr_matrix(W))


@pytest.fixture(scope="module")
def nullspace_case():
    rng = np.random.default_rng(8)
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (6, 6, 3))
    sub = _random_subspace(mesh, 8, rng)
    q = sub.rest_state() + 0.02 * rng.standard_normal(sub.n_dof)
    x_s = sub.deform(q)
    fixed = np.flatnonzero(mesh.nodes[:, 2] < 1e-9)
    top = x_s[:, 2].max()
    poses = [Pose(np.eye(3), [0.5, 0.45, top + 0.3 - dd]) for dd in (0.03, 0.06)]
    return mesh, sub, x_s, fixed, poses


@pytest.mark.parametrize("pre,refactor", [("schur", 0), ("schur", 20), ("lu", 0), ("jacobi", 0)])
def test_nullspace_pcg_matches_lagrange(nullspace_case, pre, refactor):
    mesh, sub, x_s, fixed, poses = nullspace_case
    s = SolverSettings(newton_rtol=1e-10, preconditioner=pre, refactor_cg_iterations=refactor)
    ns = NullSpaceSolver(mesh, MAT, sub.basis, fixed, s)
    res = ns.solve_sequence(x_s, Sphere(0.3), poses)
    ref = solve_lagrange(mesh, MAT, sub.basis, fixed, x_s, Sphere(0.3), poses[-1],
                         SolverSettings(newton_rtol=1e-10))
    r = res[-1]
    assert r.converged and ref.converged
    d = r.d.ravel()
    assert np.linalg.norm(sub.basis.T @ d) / np.linalg.norm(d) <= 1e-8
    assert r.constraint_violation <= 1e-8
    assert np.abs(r.d[fixed]).max() == 0.0
    assert np.linalg.norm(r.d - ref.d) / np.linalg.norm(ref.d) <= 1e-6
    np.testing.assert_allclose(r.force, ref.force, rtol=1e-6, atol=1e-6 * np.abs(ref.force).max())
    assert r.force[2] < 0 and r.max_penetration > 0  # pushed down, some penetration
    assert np.linalg.norm(r.d) > 0.01  # a real contact deformation


def test_nullspace_equilibrium_balances_in_subspace(nullspace_case):
    """At the constrained optimum the total force (recomputed independently) lies in
    range(U) on the free dofs: S g = 0 while g itself is not small."""
    from contact_deform.fem.solver import mean_edge_length
    mesh, sub, x_s, fixed, poses = nullspace_case
    s = SolverSettings(newton_rtol=1e-10)
    r = NullSpaceSolver(mesh, MAT, sub.basis, fixed, s).solve(x_s, Sphere(0.3), poses[-1])
    h = mean_edge_length(mesh)
    k = s.penalty_scale * MAT.young / h
    a = surface_areas(mesh.nodes, mesh.faces)[mesh.surface_nodes]
    contact = PenaltyContact(Sphere(0.3), poses[-1], k, a, smoothing=s.smoothing * h)
    g = ElasticModel(mesh, MAT).gradient(r.x)
    g[(3 * mesh.surface_nodes[:, None] + np.arange(3)).ravel()] += \
        contact.gradient(r.x[mesh.surface_nodes]).ravel()
    free = np.ones(3 * mesh.n_nodes, bool)
    free[(3 * fixed[:, None] + np.arange(3)).ravel()] = False
    P = NullSpaceProjector(sub.basis[free])
    g_el = ElasticModel(mesh, MAT).gradient(r.x).reshape(-1, 3)
    g_el[fixed] = 0.0
    f_scale = (np.linalg.norm(contact.forces(r.x[mesh.surface_nodes]), axis=1).sum()
               + np.linalg.norm(g_el, axis=1).sum())  # the solver's force scale
    np.testing.assert_allclose(contact.forces(r.x[mesh.surface_nodes]).sum(0), r.force)
    assert np.linalg.norm(P(g[free])) <= 1e-9 * f_scale
    assert np.linalg.norm(g[free]) >= 1e-2 * f_scale


def test_projector_rank_deficient_basis():
    rng = np.random.default_rng(9)
    C = sp.random(60, 6, density=0.3, random_state=1, format="csr")
    C = sp.hstack([C, C[:, :2] * 2.0]).tocsr()  # dependent columns
    P = NullSpaceProjector(C)
    v = rng.standard_normal(60)
    Pv = P(v)
    assert np.linalg.norm(C.T @ Pv) <= 1e-10 * np.linalg.norm(v)
    np.testing.assert_allclose(P(Pv), Pv, atol=1e-12)


def test_load_path_and_bad_inputs():
    mesh = box_tet_mesh([0, 0, 0], [1, 1, 1], (2, 2, 2))
    pose = Pose(np.eye(3), [0.5, 0.5, 1.2])
    path = load_path(Sphere(0.3), pose, mesh.nodes[mesh.surface_nodes], 4)
    assert len(path) == 4 and np.allclose(path[-1].t, pose.t)
    assert path[0].t[2] > pose.t[2]
    with pytest.raises(SolverError):
        NullSpaceSolver(mesh, MAT, sp.csr_matrix((5, 3)), None)
    with pytest.raises(SolverError):
        NullSpaceSolver(mesh, MAT, sp.csr_matrix((3 * mesh.n_nodes, 3)), None, method="magic")


def test_both_hessians_from_one_eigensystem():
    rng = np.random.default_rng(10)
    em = ElasticModel(box_tet_mesh([0, 0, 0], [1, 1, 1], (1, 1, 1)), MAT)
    F = np.eye(3) + 0.3 * rng.standard_normal((100, 3, 3))
    _, _, H = em.element_terms(F, project=False)
    _, _, Hp = em.element_terms(F, project=True)
    _, _, (H2, Hp2) = em.element_terms(F, project="both")
    np.testing.assert_allclose(H2, H, atol=1e-9 * np.abs(H).max())
    np.testing.assert_allclose(Hp2, Hp, atol=1e-12 * np.abs(H).max())


@pytest.mark.parametrize("hessian", ["exact", "projected"])
def test_full_solve_hessian_modes_agree(hessian):
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (5, 5, 3))
    fixed = np.flatnonzero(mesh.nodes[:, 2] < 1e-9)
    pose = Pose(np.eye(3), [0.5, 0.5, 0.5 + 0.3 - 0.05])
    s = SolverSettings(newton_rtol=1e-10, hessian=hessian)
    r = solve_full(mesh, MAT, Sphere(0.3), pose, fixed, s)
    ref = solve_full(mesh, MAT, Sphere(0.3), pose, fixed,
                     SolverSettings(newton_rtol=1e-10, load_steps=3))
    assert r.converged and ref.converged
    assert np.linalg.norm(r.x - ref.x) <= 1e-7 * np.linalg.norm(ref.d)
    assert r.force[2] < 0


def test_cli_fem_writes_npz_and_picture(tmp_path):
    from contact_deform.cli.fem import main

    out, png = tmp_path / "c.npz", tmp_path / "c.png"
    rc = main(["--scene", "jelly", "--variant", "small", "--collider", "sphere",
               "--contact-point", "0", "0", "1", "--depth", "0.004", "--out", str(out),
               "--picture", str(png)])
    assert rc == 0 and png.stat().st_size > 1000
    z = np.load(out)
    assert bool(z["converged"]) and z["nodes"].shape == z["displacement"].shape
    np.testing.assert_allclose(z["nodes"], z["x_s"] + z["displacement"])
    assert z["contact_force"][2] < 0  # pressed down from above
    assert 0 < np.abs(z["displacement"]).max() < 0.05
    assert main(["--scene", "jelly", "--variant", "small", "--collider", "nope",
                 "--contact-node", "0", "--out", str(out)]) == 2


def test_nullspace_free_floating_object_matches_lagrange():
    """No Dirichlet nodes (like the duck): the elastic Hessian is singular, the subspace
    holds the rigid motion; the shifted-factor preconditioner must still give the KKT answer."""
    rng = np.random.default_rng(12)
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (5, 5, 3))
    sub = _random_subspace(mesh, 10, rng)
    x_s = sub.deform(sub.rest_state())
    pose = Pose(np.eye(3), [0.5, 0.5, 0.5 + 0.3 - 0.05])
    s = SolverSettings(newton_rtol=1e-10)
    r = NullSpaceSolver(mesh, MAT, sub.basis, None, s).solve(x_s, Sphere(0.3), pose)
    ref = solve_lagrange(mesh, MAT, sub.basis, None, x_s, Sphere(0.3), pose, s)
    assert r.converged and ref.converged
    assert r.constraint_violation <= 1e-8
    assert np.linalg.norm(r.d - ref.d) / np.linalg.norm(ref.d) <= 1e-6
    # the subspace carries the load: the net contact force is not balanced by d alone
    assert r.force[2] < 0


def test_element_stiffness_assembles_to_hessian(small):
    mesh, em = small
    rng = np.random.default_rng(13)
    x = mesh.nodes + 0.05 * rng.standard_normal(mesh.nodes.shape)
    Ke = em.element_stiffness(x, project=False)
    N = 3 * mesh.n_nodes
    rows = np.repeat(em.dofs, 12, axis=1).ravel()
    cols = np.tile(em.dofs, (1, 12)).ravel()
    H = sp.coo_matrix((Ke.ravel(), (rows, cols)), shape=(N, N)).toarray()
    np.testing.assert_allclose(H, em.hessian(x, project=False).toarray(), atol=1e-9 * np.abs(H).max())
