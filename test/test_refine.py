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
from contact_deform.fem.refine import (RefinedProblem, RefinedSolver, refine_tets,
                                       refined_fixed_nodes, relative_difference)
from contact_deform.fem.solver import NullSpaceSolver, SolverSettings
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


def test_nullspace_contact_converges_under_refinement():
    """A sphere pressing a block held at its base: at the simulation nodes, the solutions on
    the mesh refined 0, 1 and 2 times approach one another (each refinement moves the answer
    less; from a third level they lie 0.48, 0.20 and 0.08 away), and the refined solve keeps
    its own constraint U_f^T d_f = 0 and its fixed nodes."""
    rng = np.random.default_rng(5)
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (4, 4, 2))
    sub = _subspace(mesh, 6, rng)
    fixed = np.flatnonzero(mesh.nodes[:, 2] < 1e-9)
    x_s = sub.deform(sub.rest_state())
    pose = Pose(np.eye(3), [0.45, 0.55, 0.5 + 0.3 - 0.06])
    st = SolverSettings(newton_rtol=1e-9)
    col = Sphere(0.3)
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
