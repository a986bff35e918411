"""Furthest-point sampling of contacts, rotations, depths and configurations (Section 4.2)."""
import numpy as np
import pytest
import scipy.sparse as sp

from contact_deform.colliders import Box, Sphere
from contact_deform.errors import ConfigError
from contact_deform.field import sampling as S
from contact_deform.geometry import axis_angle_to_matrix, matrix_to_axis_angle
from contact_deform.mesh import box_tet_mesh
from contact_deform.subspace.base import FRAME, POINT, LinearSubspace


# ---- generic FPS ---------------------------------------------------------------------------
def test_fps_on_a_line_picks_ends_then_midpoints():
    x = np.arange(11.0)
    D = np.abs(x[:, None] - x[None])
    picks = S.furthest_point_indices(D, 6, start=0)
    assert picks.tolist() == [0, 10, 5, 2, 7, 1]
    # the callable form computes only the rows it needs and agrees
    rows = []
    picks_fn = S.furthest_point_indices(lambda i: rows.append(i) or D[i], 6, start=0)
    assert picks_fn.tolist() == picks.tolist() and rows == picks.tolist()


def test_fps_on_a_circle_halves_the_gaps():
    a = 2 * np.pi * np.arange(8) / 8
    P = np.stack([np.cos(a), np.sin(a)], 1)
    D = np.linalg.norm(P[:, None] - P[None], axis=2)
    picks = S.furthest_point_indices(D, 8, start=0).tolist()
    # exact ties (2 vs 6, ...) are broken by rounding, so compare the rounds as sets
    assert picks[:2] == [0, 4] and set(picks[2:4]) == {2, 6} and set(picks[4:]) == {1, 3, 5, 7}
    with pytest.raises(ConfigError):
        S.furthest_point_indices(D, 9)


def test_fps_never_repeats_duplicates():
    D = np.zeros((4, 4))
    assert sorted(S.furthest_point_indices(D, 4, 2).tolist()) == [0, 1, 2, 3]


# ---- geodesic contact locations ------------------------------------------------------------
def _box_surface():
    m = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (8, 8, 4))
    return m


def test_edge_dijkstra_overestimates_flat_geodesics_by_a_few_percent():
    m = _box_surface()
    G = S.surface_graph(m.nodes, m.faces)
    top = np.flatnonzero(np.isclose(m.nodes[:, 2], 0.5))
    D = S.geodesic_distances(G, top)[:, top]
    exact = np.linalg.norm(m.nodes[top][:, None] - m.nodes[top][None], axis=2)  # flat face
    off = exact > 0.3
    rel = D[off] / exact[off] - 1.0
    assert rel.min() >= -1e-12  # a path over edges is never shorter
    # measured: mean 3.1 %, worst 8.2 % (edges alone: 15.9 %, 41 %)
    assert 0.0 < rel.mean() < 0.04 and rel.max() < 0.09
    D0 = S.geodesic_distances(S.surface_graph(m.nodes, m.faces, unfold=False), top)[:, top]
    assert (D0[off] / exact[off] - 1.0).max() > 0.4  # why the unfolded links are there


def test_dijkstra_geodesics_on_a_sphere_within_five_percent():
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=4)  # 2562 vertices, unit radius
    V = np.asarray(s.vertices)
    src = np.arange(0, len(V), 37)
    D = S.geodesic_distances(S.surface_graph(V, np.asarray(s.faces)), src)
    exact = np.arccos(np.clip(V[src] @ V.T, -1, 1))  # great-circle distances
    off = exact > 0.3
    rel = D[off] / exact[off] - 1.0
    # measured: mean 1.4 %, range [-0.06 %, 4.6 %] (the polyhedron is a bit shorter)
    assert abs(rel.mean()) < 0.025 and np.abs(rel).max() < 0.05


def test_contact_nodes_spread_over_the_allowed_region():
    m = _box_surface()
    region = m.nodes[:, 2] > 0.05  # not the bottom
    picks = S.select_contact_nodes(m.nodes, m.faces, 12, region=region)
    assert len(set(picks.tolist())) == 12
    assert np.all(region[picks]) and np.all(np.isin(picks, m.surface_nodes))
    G = S.surface_graph(m.nodes, m.faces)
    D = S.geodesic_distances(G, picks)[:, picks]
    rng = np.random.default_rng(0)
    allowed = m.surface_nodes[region[m.surface_nodes]]
    rand = rng.choice(allowed, 12, replace=False)
    Dr = S.geodesic_distances(G, rand)[:, rand]
    off = ~np.eye(12, dtype=bool)
    assert D[off].min() > 0.3  # 12 points on ~2 m^2: spacing ~0.4 m
    assert D[off].min() > 2 * Dr[off].min()


def test_vertex_normals_of_a_box_point_outward():
    m = _box_surface()
    n = S.vertex_normals(m.nodes, m.faces, smoothing=2)
    centre = m.nodes.mean(0)
    s = m.surface_nodes
    assert np.allclose(np.linalg.norm(n[s], axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", n[s], m.nodes[s] - centre) > 0)
    mid_top = s[np.argmin(np.linalg.norm(m.nodes[s] - [0.5, 0.5, 0.5], axis=1))]
    assert np.allclose(n[mid_top], [0, 0, 1], atol=1e-12)


# ---- SO(3) ---------------------------------------------------------------------------------
def test_rotation_distance_is_the_axis_angle_norm_and_a_metric():
    rng = np.random.default_rng(1)
    R = S.random_rotations(30, rng)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    D = S.rotation_distances(R, R)
    ref = np.array([[np.linalg.norm(matrix_to_axis_angle(a.T @ b)) for b in R] for a in R])
    assert np.allclose(D, ref, atol=1e-7)
    assert np.allclose(np.diag(D), 0.0, atol=1e-7) and np.allclose(D, D.T, atol=1e-12)
    assert D.max() <= np.pi + 1e-12
    i, j, k = rng.integers(0, 30, (3, 2000))
    assert np.all(D[i, k] <= D[i, j] + D[j, k] + 1e-9)  # triangle inequality
    # bi-invariance: d(G Ra, G Rb) = d(Ra G, Rb G) = d(Ra, Rb)
    G = axis_angle_to_matrix([0.3, -1.1, 0.4])
    assert np.allclose(S.rotation_distances(G @ R, G @ R), D, atol=1e-7)
    assert np.allclose(S.rotation_distances(R @ G, R @ G), D, atol=1e-7)
    for th in (1e-9, 1e-6, 1e-3):  # no cancellation near zero
        small = axis_angle_to_matrix([0.0, th, 0.0])
        assert np.isclose(S.rotation_distances(np.eye(3)[None], small[None])[0, 0], th, rtol=1e-6)


def test_rotation_fps_spreads_better_than_random():
    rng = np.random.default_rng(2)
    R = S.select_rotations(12, rng, candidates=1500)
    assert np.allclose(R[0], np.eye(3))
    D = S.rotation_distances(R, R)[~np.eye(12, dtype=bool)]
    Rr = S.random_rotations(12, np.random.default_rng(3))
    Dr = S.rotation_distances(Rr, Rr)[~np.eye(12, dtype=bool)]
    assert D.min() > 1.5 * Dr.min()
    assert D.min() > 1.0  # 12 well-spread rotations are > 1 rad apart (about 57 degrees)


# ---- depths --------------------------------------------------------------------------------
def test_depth_schedule_is_even_with_bounded_noise():
    d = S.depth_schedule(0.01, 5, 0.3, np.random.default_rng(0))
    even = 0.002 * np.arange(1, 6)
    assert np.all(np.diff(d) > 0) and np.all(d > 0) and np.all(d <= even)
    assert np.all(even - d <= 0.3 * 0.002) and np.max(even - d) > 0
    assert np.allclose(S.depth_schedule(0.01, 5, 0.0, np.random.default_rng(0)), even)
    with pytest.raises(ConfigError):
        S.depth_schedule(0.01, 5, 1.5, np.random.default_rng(0))


# ---- collider placement --------------------------------------------------------------------
@pytest.mark.parametrize("collider", [Sphere(0.03), Box([0.05, 0.02, 0.04])])
def test_place_collider_gives_the_requested_penetration(collider):
    rng = np.random.default_rng(4)
    for _ in range(10):
        R = S.random_rotations(1, rng)[0]
        p = rng.standard_normal(3) * 0.1
        if isinstance(collider, Box):  # the normal opposite a box face: a flat leading face
            e = np.zeros(3)
            e[rng.integers(3)] = rng.choice([-1.0, 1.0])
            n = -R @ e
        else:
            n = rng.standard_normal(3)
            n /= np.linalg.norm(n)
        for depth in (0.0, 0.003, 0.011):
            pose = S.place_collider(collider, R, p, n, depth)
            phi, _ = collider.sdf_world(pose, p[None])
            assert abs(phi[0] + depth) < 1e-6
            # and just past the leading point (deeper into the object) it is outside again
            assert collider.sdf_world(pose, (p - (depth + 1e-4) * n)[None])[0][0] > 0


# ---- configurations ------------------------------------------------------------------------
def _subspace(kinds):
    m = box_tet_mesh([0, 0, 0], [0.3, 0.2, 0.1], (3, 2, 1))
    centres = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.2, 0.1], [0.3, 0.2, 0.1], [0.15, 0.1, 0.05]])
    d = np.linalg.norm(m.nodes[:, None] - centres[None], axis=2)
    w = 1.0 / (d + 1e-3) ** 2
    w /= w.sum(1, keepdims=True)
    edges = np.array([[0, 1], [0, 2], [1, 3], [2, 3], [0, 4], [1, 4], [2, 4], [3, 4]])
    return LinearSubspace(m.nodes, np.asarray(kinds), centres, sp.csr_matrix(w), edges=edges)


def _rigidly_moved(sub, q, R, s):
    F = sub.frames(q)
    F2 = np.einsum("ab,hbc->hac", R, F)
    F2[:, :, 3] += s
    return sub.state_from_frames(F2)


@pytest.mark.parametrize("kinds", [[POINT] * 5, [POINT, FRAME, POINT, FRAME, FRAME]])
def test_configuration_distance_is_rigid_free(kinds):
    sub = _subspace(kinds)
    rng = np.random.default_rng(5)
    q0 = sub.rest_state()
    Q = [q0 + 0.02 * rng.standard_normal(sub.n_dof) for _ in range(6)]
    R = axis_angle_to_matrix([0.4, -0.9, 1.3])
    Q.append(_rigidly_moved(sub, Q[2], R, np.array([0.5, -0.1, 0.2])))
    Q.append(_rigidly_moved(sub, q0, R.T, np.array([-0.3, 0.0, 0.1])))
    Q = np.array(Q)
    F = S.configuration_features(sub, Q)
    assert F.shape == (8, 8, 12)
    assert np.allclose(F[6], F[2], atol=1e-10)
    assert np.allclose(F[7], S.configuration_features(sub, q0[None])[0], atol=1e-10)
    D = S.configuration_distances(sub, np.vstack([Q, q0]))
    assert D[6, 2] < 1e-6 and D[7, 8] < 1e-6
    off = D[:6, :6][~np.eye(6, dtype=bool)]
    assert off.min() > 1.0  # genuinely different deformations are far apart
    # FPS never picks a rigid copy of something it already has (0~8, 3~7 below)
    picks = S.select_configurations(sub, np.vstack([q0, Q]), 7, start=0).tolist()
    assert 8 not in picks and not {3, 7} <= set(picks)


def test_point_handle_rest_frames_are_identity():
    sub = _subspace([POINT] * 5)
    T = S.handle_frames_rigid_free(sub, sub.rest_state()[None])
    assert np.allclose(T[0, :, :3, :3], np.eye(3), atol=1e-12)
    assert np.allclose(T[0, :, :3, 3], sub.centres)


# ---- candidate configurations (configurations.py) -------------------------------------------
def test_subspace_pushes_hold_the_free_duck_and_balance_the_contact():
    from contact_deform.fem.contact import PenaltyContact
    from contact_deform.fem.elastic import ElasticModel
    from contact_deform.field import configurations as C
    from contact_deform.scenes import build_scene

    sc = build_scene("duck", "small")
    sub, X = sc.subspace, sc.mesh.nodes
    qs = C.SubspaceQuasiStatic(sc, 2e7)
    q0 = sub.rest_state()
    col = sc.colliders["sphere"]
    # no contact: the rest state is the equilibrium
    far = S.place_collider(col, np.eye(3), X[0] + 1.0, np.array([0, 0, 1.0]), 0.0)
    assert np.allclose(qs.solve(q0, col, far), q0, atol=1e-12)
    node = S.select_contact_nodes(X, sc.mesh.faces, 2)[1]
    nrm = S.vertex_normals(X, sc.mesh.faces, smoothing=2)
    pose = S.place_collider(col, np.eye(3), X[node], nrm[node], 0.006)
    q = qs.solve(q0, col, pose, iterations=40, tolerance=0.0)  # linear rate ~0.75
    dx = (sub.deform(q) - X).ravel()
    G = C.rigid_modes(X, sc.mesh.lumped_masses(sc.material.density))
    # the six rigid modes are held (linearised: translation and rotation about the COM)
    assert np.abs(G @ dx).max() <= 1e-9 * np.abs(G).sum(axis=1).max() * np.abs(dx).max()
    assert np.abs(dx).max() > 1e-3  # and the push did deform it
    # equilibrium: the reduced gradient vanishes (elastic forces balance the contact)
    el = ElasticModel(sc.mesh, sc.material)
    ct = PenaltyContact(col, pose, 2e7, areas=qs.areas)
    x = sub.deform(q)
    g = sub.basis.T @ el.gradient(x) + qs.Bs.T @ ct.gradient(x[qs.surf]).ravel()
    gc = qs.Bs.T @ ct.gradient(x[qs.surf]).ravel()
    assert np.linalg.norm(qs.N.T @ g) < 1e-4 * np.linalg.norm(qs.N.T @ gc)
    pen0 = ct.evaluate(X[qs.surf])[2].max()
    assert ct.evaluate(x[qs.surf])[2].max() < pen0  # the object gave way


def test_skeleton_candidates_are_joint_poses_within_limits():
    from contact_deform.field import configurations as C
    from contact_deform.scenes import build_scene

    sc = build_scene("hand", "small")
    Q = C.skeleton_candidates(sc, C.CandidateSettings(pose_candidates=5), np.random.default_rng(0))
    assert Q.shape == (6, sc.subspace.n_dof)
    F = np.stack([sc.subspace.frames(q) for q in Q])  # bones stay rigid: A is a rotation
    A = F[:, :, :, :3]
    assert np.allclose(A @ A.transpose(0, 1, 3, 2), np.eye(3), atol=1e-10)
    rest = sc.skeleton.fk(np.clip(0.0, sc.skeleton.limits[:, 0], sc.skeleton.limits[:, 1]))
    assert np.allclose(F[0], rest)
