"""Lattice tet meshing, surface nets and barycentric embedding against analytic references."""
import numpy as np
import pytest
import trimesh

from contact_deform.errors import MeshError
from contact_deform.mesh import tet_signed_volumes
from contact_deform.meshing import (barycentric, embed_surface, lattice_tet_mesh,
                                    project_to_level_set, sdf_capsule, sdf_ellipsoid,
                                    sdf_gradient, sdf_rounded_box, sdf_smooth_union,
                                    surface_nets)

R = 0.05


def _sphere():
    return sdf_ellipsoid([0, 0, 0], [R, R, R])


def _radius_ratio(nodes, tets):
    """(m,) 3 r_in / r_circ (1 for a regular tet)."""
    P = nodes[tets]
    vol = tet_signed_volumes(nodes, tets)
    faces = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]
    area = sum(0.5 * np.linalg.norm(np.cross(P[:, b] - P[:, a], P[:, c] - P[:, a]), axis=1)
               for a, b, c in faces)
    r_in = 3 * vol / area
    A = 2 * (P[:, 1:] - P[:, :1])
    rhs = np.einsum("mij,mij->mi", P[:, 1:], P[:, 1:]) - np.einsum("mj,mj->m", P[:, 0], P[:, 0])[:, None]
    cc = np.linalg.solve(A, rhs[..., None])[..., 0]
    r_c = np.linalg.norm(cc - P[:, 0], axis=1)
    return 3 * r_in / r_c


def test_sphere_volume_and_quality():
    mesh = lattice_tet_mesh(_sphere(), ([-R] * 3, [R] * 3), 0.008)
    vol = mesh.volumes
    assert np.all(vol > 0)
    assert vol.sum() == pytest.approx(4 / 3 * np.pi * R ** 3, rel=0.03)
    # Kuhn tets are all congruent: radius ratio (3 - sqrt 3)/... ~ 0.717, never a sliver
    rr = _radius_ratio(mesh.nodes, mesh.tets)
    np.testing.assert_allclose(rr, rr[0], rtol=1e-9)
    assert rr.min() > 0.7
    # only used nodes, all on one piece, boundary closed
    assert np.array_equal(np.unique(mesh.tets), np.arange(mesh.n_nodes))
    tm = trimesh.Trimesh(mesh.nodes, mesh.faces, process=False)
    assert tm.volume == pytest.approx(vol.sum(), rel=1e-12)


def test_box_volume_exact():
    half = np.array([0.04, 0.03, 0.02])
    box = sdf_rounded_box([0, 0, 0], half, 1e-6)
    mesh = lattice_tet_mesh(box, (-half, half), 0.01)
    assert mesh.volumes.sum() == pytest.approx(np.prod(2 * half), rel=1e-12)
    assert mesh.n_nodes == 9 * 7 * 5 and len(mesh.tets) == 6 * 8 * 6 * 4


def test_trimesh_body_matches_sdf_body():
    ico = trimesh.creation.icosphere(subdivisions=4, radius=R)
    m_mesh = lattice_tet_mesh(ico, ([-R] * 3, [R] * 3), 0.01)
    assert m_mesh.volumes.sum() == pytest.approx(ico.volume, rel=0.03)
    assert np.all(m_mesh.volumes > 0)
    assert lattice_tet_mesh(ico, None, 0.01).digest() == m_mesh.digest()  # bounds from the mesh


def test_largest_piece_only():
    two = sdf_smooth_union([sdf_ellipsoid([0, 0, 0], [0.03] * 3),
                            sdf_ellipsoid([0.1, 0, 0], [0.015] * 3)], 0.0)
    mesh = lattice_tet_mesh(two, ([-0.03, -0.03, -0.03], [0.115, 0.03, 0.03]), 0.005)
    assert mesh.nodes[:, 0].max() < 0.04
    both = lattice_tet_mesh(two, ([-0.03, -0.03, -0.03], [0.115, 0.03, 0.03]), 0.005,
                            largest_piece=False)
    assert both.nodes[:, 0].max() > 0.08
    with pytest.raises(MeshError):
        lattice_tet_mesh(two, ([0.2] * 3, [0.3] * 3), 0.01)


def test_embedding_reproduces_points():
    mesh = lattice_tet_mesh(_sphere(), ([-R] * 3, [R] * 3), 0.01)
    rng = np.random.default_rng(0)
    inner = rng.normal(size=(300, 3))
    inner *= (rng.uniform(0, 0.8 * R, 300) / np.linalg.norm(inner, axis=1))[:, None]
    E = embed_surface(mesh, inner)
    assert E.shape == (300, mesh.n_nodes)
    np.testing.assert_allclose(E @ mesh.nodes, inner, atol=1e-9)
    np.testing.assert_allclose(np.asarray(E.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    assert E.data.min() >= -1e-12 and np.all(E.getnnz(axis=1) <= 4)
    # points on the smooth sphere, partly outside the staircase: extrapolated, still exact
    surf = np.asarray(trimesh.creation.icosphere(3, radius=R).vertices)
    Es = embed_surface(mesh, surf)
    np.testing.assert_allclose(Es @ mesh.nodes, surf, atol=1e-9)
    np.testing.assert_allclose(np.asarray(Es.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    # an affine deformation of the nodes moves embedded points affinely
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.2]])
    np.testing.assert_allclose(Es @ (mesh.nodes @ A.T), surf @ A.T, atol=1e-9)


def test_barycentric_vertices():
    mesh = lattice_tet_mesh(_sphere(), ([-R] * 3, [R] * 3), 0.02)
    ids = np.arange(len(mesh.tets))
    lam = barycentric(mesh, ids, mesh.nodes[mesh.tets[:, 2]])
    np.testing.assert_allclose(lam, np.tile([0, 0, 1, 0], (len(ids), 1)), atol=1e-12)


def test_surface_nets_sphere():
    V, F = surface_nets(_sphere(), ([-R] * 3, [R] * 3), 0.005)
    tm = trimesh.Trimesh(V, F, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0  # outward
    np.testing.assert_allclose(np.linalg.norm(V, axis=1), R, atol=1e-12)
    assert tm.volume == pytest.approx(4 / 3 * np.pi * R ** 3, rel=0.01)
    e = np.linalg.norm(tm.triangles - np.roll(tm.triangles, 1, axis=1), axis=2)
    quality = 4 * np.sqrt(3) * tm.area_faces / (e ** 2).sum(axis=1)  # 1: equilateral
    assert quality.min() > 0.3 and quality.mean() > 0.85
    V2, F2 = surface_nets(_sphere(), ([-R] * 3, [R] * 3), 0.005)  # deterministic
    assert np.array_equal(V, V2) and np.array_equal(F, F2)
    with pytest.raises(MeshError, match="border"):
        surface_nets(sdf_ellipsoid([0, 0, 0], [1.0] * 3), ([-R] * 3, [R] * 3), 0.01)


def test_primitives_and_projection():
    cap = sdf_capsule([0, 0, -0.02], [0, 0, 0.02], 0.01)
    np.testing.assert_allclose(cap(np.array([[0.03, 0, 0], [0, 0, 0.05], [0, 0, 0]])),
                               [0.02, 0.02, -0.01], atol=1e-15)
    box = sdf_rounded_box([0, 0, 0], [0.02, 0.02, 0.02], 0.005)
    np.testing.assert_allclose(box(np.array([[0.03, 0, 0], [0.03, 0.03, 0.0]])),
                               [0.01, np.hypot(0.015, 0.015) - 0.005], atol=1e-15)
    g = sdf_gradient(cap, np.array([[0.03, 0.0, 0.0]]))
    np.testing.assert_allclose(g, [[1, 0, 0]], atol=1e-7)
    rng = np.random.default_rng(1)
    x = project_to_level_set(cap, rng.normal(scale=0.02, size=(50, 3)) + [0.0, 0.0, 0.001])
    np.testing.assert_allclose(cap(x), 0.0, atol=1e-12)
