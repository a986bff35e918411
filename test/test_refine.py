"""Mesh refinement for the ground truth's convergence check (fem/refine.py): the 1:8 red
refinement is conforming and exact in volume, its interpolation reproduces affine fields
(so an affine deformation has the same elastic energy on both meshes), and the null-space
contact solve converges under refinement at the simulation nodes."""
import json

import numpy as np
import pytest
import scipy.sparse as sp

from contact_deform.colliders import Sphere
from contact_deform.errors import MeshError
from contact_deform.fem.contact import surface_areas
from contact_deform.fem.elastic import ElasticModel
from contact_deform.fem.material import Material
from contact_deform.fem.refine import (LocalRefinedSolver, RefinedProblem, RefinedSolver,
                                       refine_local, refine_tets, refined_fixed_nodes,
                                       relative_difference, tets_near)
from contact_deform.fem.solver import (NullSpaceSolver, SolverSettings, TiedContactProblem,
                                       free_dof_mask)
from contact_deform.geometry import Pose
from contact_deform.mesh import TetMesh, box_tet_mesh
from contact_deform.subspace.base import POINT, LinearSubspace

MAT = Material(young=1.0e5, poisson=0.35)


def _jittered_box(rng, cells=(3, 2, 2)):
    """A box mesh with its interior nodes moved (tets of unequal shapes, still valid)."""
    m = box_tet_mesh([0, 0, 0], [1.0, 0.8, 0.6], cells)
    X = m.nodes.copy()
    inner = np.all((X > 1e-9) & (X < np.array([1.0, 0.8, 0.6]) - 1e-9), axis=1)
    X[inner] += 0.04 * rng.uniform(-1, 1, (int(inner.sum()), 3))
    return TetMesh(X, m.tets)


def test_refinement_is_conforming_with_children_of_an_eighth_volume():
    rng = np.random.default_rng(3)
    coarse = _jittered_box(rng)
    fine, P = refine_tets(coarse)
    n, m = coarse.n_nodes, len(coarse.tets)
    assert fine.n_nodes == n + len(coarse.edges()) and len(fine.tets) == 8 * m
    np.testing.assert_array_equal(fine.nodes[:n], coarse.nodes)  # simulation nodes first
    # children in blocks of m (corner tets, then the octahedron's four): each V / 8
    vol = fine.volumes.reshape(8, m)
    np.testing.assert_allclose(vol, np.broadcast_to(coarse.volumes / 8, (8, m)), rtol=1e-12)
    # conforming: the only boundary faces are the 4 children of each coarse boundary face
    # (a face split differently by two neighbours would leave internal "boundary" faces)
    assert len(fine.faces) == 4 * len(coarse.faces)
    np.testing.assert_allclose(surface_areas(fine.nodes, fine.faces).sum(),
                               surface_areas(coarse.nodes, coarse.faces).sum(), rtol=1e-12)
    assert set(coarse.surface_nodes.tolist()) <= set(fine.surface_nodes.tolist())
    # twice: still exact, 64 children per tet
    fine2, P2 = refine_tets(fine)
    np.testing.assert_allclose(fine2.volumes.sum(), coarse.volumes.sum(), rtol=1e-12)
    assert len(fine2.tets) == 64 * m and len(fine2.faces) == 16 * len(coarse.faces)
    with pytest.raises(MeshError, match="levels"):
        RefinedProblem(coarse, sp.identity(3 * n), None, levels=0)


def test_interpolation_reproduces_affine_fields_and_their_energy():
    rng = np.random.default_rng(4)
    coarse = _jittered_box(rng)
    pr = RefinedProblem(coarse, sp.identity(3 * coarse.n_nodes, format="csr"), None, levels=2)
    np.testing.assert_allclose(np.asarray(pr.P.sum(axis=1)).ravel(), 1.0, rtol=1e-14)
    A = np.eye(3) + 0.2 * rng.standard_normal((3, 3))
    b = rng.standard_normal(3)
    x = coarse.nodes @ A.T + b
    np.testing.assert_allclose(pr.lift(x), pr.mesh.nodes @ A.T + b, atol=1e-13)
    np.testing.assert_array_equal(pr.restrict(pr.lift(x)), x)
    # linear tets: an affine map has one deformation gradient, so E = psi(A) * volume on both
    e_coarse = ElasticModel(coarse, MAT).energy(x)
    e_fine = ElasticModel(pr.mesh, MAT).energy(pr.lift(x))
    assert e_coarse > 1.0
    np.testing.assert_allclose(e_fine, e_coarse, rtol=1e-10)
    # the basis carries over: the lifted subspace motion is the refined basis' motion
    q = rng.standard_normal(pr.basis.shape[1])
    np.testing.assert_allclose((pr.basis @ q).reshape(-1, 3), pr.lift(q.reshape(-1, 3)),
                               atol=1e-13)


def test_refined_fixed_nodes_are_those_between_fixed_parents():
    coarse = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (3, 3, 2))
    fixed = np.flatnonzero(coarse.nodes[:, 2] < 1e-9)
    pr = RefinedProblem(coarse, sp.identity(3 * coarse.n_nodes), fixed, levels=2)
    want = np.flatnonzero(pr.mesh.nodes[:, 2] < 1e-9)  # every node of the bottom face
    np.testing.assert_array_equal(np.sort(pr.fixed_nodes), want)
    np.testing.assert_array_equal(refined_fixed_nodes(None, pr.P), np.zeros(0, np.int64))


def _subspace(mesh, n_handles, rng):
    X = mesh.nodes
    C = rng.uniform(X.min(0), X.max(0), (n_handles, 3))
    dist = np.linalg.norm(X[:, None] - C[None], axis=2)
    W = 1.0 / (dist + 0.05) ** 3
    W /= W.sum(axis=1, keepdims=True)
    return LinearSubspace(X, np.full(n_handles, POINT), C, sp.csr_matrix(W))


def _pressed_block():
    """A block held at its base, a 6-handle subspace at rest, a sphere pressing its top."""
    rng = np.random.default_rng(5)
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (4, 4, 2))
    sub = _subspace(mesh, 6, rng)
    fixed = np.flatnonzero(mesh.nodes[:, 2] < 1e-9)
    pose = Pose(np.eye(3), [0.45, 0.55, 0.5 + 0.3 - 0.06])
    return (mesh, sub, fixed, sub.deform(sub.rest_state()), pose,
            SolverSettings(newton_rtol=1e-9), Sphere(0.3))


def test_nullspace_contact_converges_under_refinement():
    """A sphere pressing a block held at its base: at the simulation nodes, the solutions on
    the mesh refined 0, 1 and 2 times approach one another (each refinement moves the answer
    less; from a third level they lie 0.48, 0.20 and 0.08 away), and the refined solve keeps
    its own constraint U_f^T d_f = 0 and its fixed nodes."""
    mesh, sub, fixed, x_s, pose, st, col = _pressed_block()
    r0 = NullSpaceSolver(mesh, MAT, sub.basis, fixed, st).solve(x_s, col, pose)
    sols = [r0]
    for levels in (1, 2):
        rs = RefinedSolver(mesh, MAT, sub.basis, fixed, st, levels)
        r = rs.solve(x_s, col, pose)
        assert r.converged
        assert np.linalg.norm(rs.problem.basis.T @ r.d.ravel()) <= 1e-8 * np.linalg.norm(r.d)
        assert np.abs(r.d[rs.problem.fixed_nodes]).max() == 0.0
        sols.append(r)
    d = [s.d[:mesh.n_nodes] for s in sols]
    step1 = relative_difference(d[2], d[0])  # coarse against the finest
    step2 = relative_difference(d[2], d[1])
    assert 0.02 < step2 < 0.6 * step1, (step1, step2)
    # the total force converges more slowly and not monotonically (node contact; 1853,
    # 1916 and 1894 N here, 1869 N at a third level): within 5% of the finest
    f = np.array([np.linalg.norm(s.force) for s in sols])
    assert np.all(np.abs(f - f[2]) < 0.05 * f[2]), f
    assert relative_difference(d[2], d[2]) == 0.0


def test_local_refinement_is_exact_in_volume_and_area_and_ties_the_hanging_nodes():
    """Only the tets near a point are split; the kept tets' edges carry hanging midpoints
    (the mean of the edge's ends), the boundary is the true one (the simulation mesh's,
    the refined tets' faces split in four), and an affine map of the independent nodes is
    affine at every node, with the simulation mesh's elastic energy."""
    rng = np.random.default_rng(6)
    coarse = _jittered_box(rng, (4, 3, 2))
    mask = tets_near(coarse, [[0.5, 0.4, 0.6]], 0.3)
    assert 0 < mask.sum() < len(mask)
    lr = refine_local(coarse, mask)
    n = coarse.n_nodes
    np.testing.assert_array_equal(lr.mesh.nodes[:n], coarse.nodes)
    assert len(lr.mesh.tets) == (~mask).sum() + 8 * mask.sum()
    np.testing.assert_allclose(lr.mesh.volumes.sum(), coarse.volumes.sum(), rtol=1e-12)
    np.testing.assert_allclose(surface_areas(lr.mesh.nodes, lr.mesh.faces).sum(),
                               surface_areas(coarse.nodes, coarse.faces).sum(), rtol=1e-12)
    # outward: the divergence theorem gives the volume from the boundary triangles
    a, b, c = (lr.mesh.nodes[lr.mesh.faces[:, i]] for i in range(3))
    np.testing.assert_allclose(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0,
                               coarse.volumes.sum(), rtol=1e-12)
    assert len(lr.hanging) > 0
    assert len(lr.independent) + len(lr.hanging) == lr.mesh.n_nodes
    # every hanging node lies on an edge of a kept tet
    kept_edges = {tuple(e) for e in np.sort(coarse.tets[~mask][:, [[0, 1], [0, 2], [0, 3],
                                                                     [1, 2], [1, 3], [2, 3]]]
                                            .reshape(-1, 2), axis=1).tolist()}
    par = [tuple(sorted(np.flatnonzero(lr.P[h].toarray().ravel()).tolist())) for h in lr.hanging]
    assert all(p in kept_edges for p in par)
    A = np.eye(3) + 0.2 * rng.standard_normal((3, 3))
    t = rng.standard_normal(3)
    x_all = lr.T @ (lr.mesh.nodes[lr.independent] @ A.T + t)
    np.testing.assert_allclose(x_all, lr.mesh.nodes @ A.T + t, atol=1e-13)
    np.testing.assert_allclose(ElasticModel(lr.mesh, MAT).energy(x_all),
                               ElasticModel(coarse, MAT).energy(coarse.nodes @ A.T + t), rtol=1e-10)
    with pytest.raises(MeshError, match="no tet"):
        refine_local(coarse, np.zeros(len(mask), bool))
    with pytest.raises(MeshError, match="one entry per tet"):
        refine_local(coarse, mask[:-1])


def test_tied_problem_gradient_and_hessian_match_finite_differences():
    rng = np.random.default_rng(7)
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (4, 4, 2))
    lr = refine_local(mesh, tets_near(mesh, [[0.45, 0.55, 0.5]], 0.3))
    st = SolverSettings()
    prob = TiedContactProblem(ElasticModel(lr.mesh, MAT), lr.T,
                              free_dof_mask(len(lr.independent), None), st)
    prob.set_contact(lr.mesh.nodes, Sphere(0.3), Pose(np.eye(3), [0.45, 0.55, 0.74]))
    d = 0.01 * rng.standard_normal(prob.n_free)
    _, g, A, *_ = prob.evaluate(d)
    v = rng.standard_normal(prob.n_free)
    eps = 1e-6
    fd = (prob.energy(d + eps * v) - prob.energy(d - eps * v)) / (2 * eps)
    assert abs(fd - g @ v) <= 1e-6 * abs(g @ v)
    gp = prob.evaluate(d + eps * v)[1]
    gm = prob.evaluate(d - eps * v)[1]
    assert np.linalg.norm((gp - gm) / (2 * eps) - A @ v) <= 1e-6 * np.linalg.norm(A @ v)


def test_local_refinement_solves_with_the_simulation_null_space():
    """The sphere press of the test above, refined only near the contact: everywhere refined
    and tied to the lifted basis it is the global refinement exactly; near the contact with
    the simulation nodes' constraint, its solution at those nodes is in the simulation
    mesh's null space (U^T d = 0), keeps the fixed nodes, and lies nearer the everywhere-
    refined answer (same constraint) than the simulation mesh's own solution does."""
    mesh, sub, fixed, x_s, pose, st, col = _pressed_block()
    n = mesh.n_nodes
    glob = RefinedSolver(mesh, MAT, sub.basis, fixed, st, 1).solve(x_s, col, pose)
    lr = refine_local(mesh, np.ones(len(mesh.tets), bool))
    assert len(lr.hanging) == 0
    pos = np.full(lr.mesh.n_nodes, -1)
    pos[lr.independent] = np.arange(len(lr.independent))
    ind3 = (3 * lr.independent[:, None] + np.arange(3)).ravel()
    C = sp.csr_matrix(sp.kron(lr.P, sp.identity(3)) @ sub.basis)[ind3]
    tied = NullSpaceSolver(lr.mesh, MAT, C, pos[refined_fixed_nodes(fixed, lr.P)], st, tie=lr.T)
    r_all = tied.solve(lr.P @ x_s, col, pose)
    assert relative_difference(glob.d[:n], r_all.d[:n]) < 1e-6
    coarse = NullSpaceSolver(mesh, MAT, sub.basis, fixed, st).solve(x_s, col, pose)
    every = LocalRefinedSolver(mesh, MAT, sub.basis, fixed, np.ones(len(mesh.tets), bool), st)
    ref = every.restrict(every.solve(x_s, col, pose).d)
    local = LocalRefinedSolver(mesh, MAT, sub.basis, fixed,
                               tets_near(mesh, [[0.45, 0.55, 0.5]], 0.3), st)
    r = local.solve(x_s, col, pose)
    assert r.converged and len(local.local.hanging) > 0
    d = local.restrict(r.d)
    assert np.linalg.norm(sub.basis.T @ d.ravel()) <= 1e-8 * np.linalg.norm(d)
    assert np.abs(d[fixed]).max() == 0.0
    near, far = relative_difference(ref, d), relative_difference(ref, coarse.d)
    assert near < 0.5 * far, (near, far)
    # a warm start from the simulation nodes is lifted, from every node taken as it is
    r2 = local.solve(x_s, col, pose, d0=d)
    r3 = local.solve(x_s, col, pose, d0=r.d)
    assert r2.converged and r3.iterations <= 1
    assert relative_difference(d, local.restrict(r2.d)) < 1e-5
    np.testing.assert_allclose(local.restrict(r3.d), d, atol=1e-9 * np.abs(d).max())


@pytest.mark.parametrize("bad, msg", [
    (["--index", "0"], "--index needs --data"),
    (["--refine", "-1"], "--refine must be >= 0"),
])
def test_cli_fem_refuses_bad_flags(tmp_path, capsys, bad, msg):
    from contact_deform.cli.fem import main

    args = ["--scene", "jelly", "--variant", "small", "--collider", "sphere",
            "--contact-node", "0", "--out", str(tmp_path / "x.npz")]
    assert main(args + bad) == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("full", [False, True])
def test_cli_fem_refine_reports_the_convergence(tmp_path, capsys, full):
    from contact_deform.cli.fem import main

    out = tmp_path / "c.npz"
    rc = main(["--scene", "jelly", "--variant", "small", "--collider", "sphere",
               "--contact-point", "0", "0", "1", "--depth", "0.004", "--refine", "1",
               "--out", str(out)] + (["--full", "--steps", "4"] if full else []))
    # (the plain full-space Newton needs the load steps on the refined mesh: in one step it
    # stops unconverged and the command exits 1)
    assert rc == 0
    z = np.load(out)
    assert int(z["refine_levels"]) == 1 and z["displacement_refined"].shape == z["rest"].shape
    assert str(z["method"]) == ("full" if full else "nullspace")
    diff = np.linalg.norm(z["displacement"] - z["displacement_refined"]) / \
        np.linalg.norm(z["displacement_refined"])
    np.testing.assert_allclose(float(z["refine_relative_difference"]), diff, rtol=1e-12)
    assert 0.01 < diff < 1.0
    assert z["contact_force_refined"][2] < 0
    assert "||d - d_refined|| / ||d_refined||" in capsys.readouterr().out


def test_cli_fem_solves_stored_samples_again(tmp_path, capsys):
    """--data: two generated samples (one of them a deformed configuration, with a free
    relaxation) solved again cold on the simulation mesh land on their stored targets;
    refined, they are reported against the refined solution."""
    from contact_deform.cli.fem import main
    from contact_deform.datagen import generate, load_settings

    data = tmp_path / "d"
    st = load_settings("jelly", "small", {"configurations": 2, "locations": 1, "rotations": 1,
                                          "depths": 1, "press_step": 0.003,
                                          "max_depth": 0.008})
    generate("jelly", "sphere", data, "small", st, progress=False, log=lambda *a: None)
    free = [bool(np.any(np.load(data / "samples" / f"{k:06d}.npz")["r_free"])) for k in (0, 1)]
    assert sorted(free) == [False, True]
    out = tmp_path / "s.json"
    assert main(["--data", str(data), "--index", "0", "1", "--refine", "1",
                 "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["scene"] == "jelly" and rep["press_step"] == 0.003 and rep["refine"] == 1
    for rec, has_free in zip(rep["samples"], free):
        assert rec["converged"] and rec["converged_refined"] and rec["load_steps"] >= 1
        assert rec["difference_from_stored"] <= 1e-5
        assert 0.01 < rec["target_difference_from_refined"] < 1.0
        np.testing.assert_allclose(rec["resolve_difference_from_refined"],
                                   rec["target_difference_from_refined"], rtol=1e-3)
        assert ("seconds_refined_free_relaxation" in rec) == has_free
    np.testing.assert_allclose(rep["target_difference_from_refined_mean"], np.mean(
        [r["target_difference_from_refined"] for r in rep["samples"]]))
    assert main(["--data", str(data), "--index", "0", "--out", str(tmp_path / "s.npz")]) == 2
    assert "must end in .json" in capsys.readouterr().err
    assert main(["--data", str(data), "--out", str(out)]) == 2
    assert main(["--data", str(data), "--index", "0", "--scene", "duck",
                 "--out", str(out)]) == 2
    assert "differs from" in capsys.readouterr().err
