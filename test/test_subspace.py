"""Subspaces (paper Section 3.1): biharmonic handle weights, skinning weights, skeleton FK."""
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from contact_deform.errors import ConfigError, SceneError
from contact_deform.geometry import Pose, axis_angle_to_matrix
from contact_deform.mesh import TetMesh, box_tet_mesh
from contact_deform.subspace import weights as wm
from contact_deform.subspace.base import FRAME, POINT, LinearSubspace
from contact_deform.subspace.skeleton import (JointStateError, Skeleton, skeleton_subspace,
                                              target_jacobian, target_state)

LO, HI = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.8, 0.6])


def _fps(X, k, first):
    """k furthest-point node indices starting from ``first``."""
    idx = [int(first)]
    d = np.linalg.norm(X - X[idx[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, np.linalg.norm(X - X[i], axis=1))
    return np.array(idx)


def _corners(X):
    c = LO + (HI - LO) * np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)])
    return np.array([int(np.argmin(np.linalg.norm(X - p, axis=1))) for p in c])


@pytest.fixture(scope="module")
def box():
    return box_tet_mesh(LO, HI, (7, 6, 5))


@pytest.fixture(scope="module")
def box_handles(box):
    """8 corners + 10 furthest points: the handles' hull is the whole box."""
    X = box.nodes
    c = _corners(X)
    d = np.min(np.linalg.norm(X[:, None] - X[c][None], axis=2), axis=1)
    rest = _fps(X, 11, int(np.argmax(d)))
    return np.unique(np.concatenate([c, rest]))


@pytest.fixture(scope="module")
def box_weights(box, box_handles):
    return wm.biharmonic_weights(box, box_handles)


def _jittered(mesh, rng, amount=0.15):
    """Same connectivity, interior nodes moved by up to ``amount`` of the spacing."""
    X = mesh.nodes.copy()
    h = np.min(np.ptp(X, axis=0)) / 5
    inner = np.setdiff1d(np.arange(len(X)), mesh.surface_nodes)
    X[inner] += rng.uniform(-amount * h, amount * h, (len(inner), 3))
    return TetMesh(X, mesh.tets)


def _random_affine(rng):
    return np.eye(3) + 0.4 * rng.standard_normal((3, 3)), rng.standard_normal(3)


# ---- operators ---------------------------------------------------------------------------
def test_laplacian_kills_affine_functions_in_the_interior():
    rng = np.random.default_rng(1)
    mesh = _jittered(box_tet_mesh(LO, HI, (5, 5, 5)), rng)
    L, K = wm.cotangent_laplacian(mesh), wm.bilaplacian(mesh)
    n = mesh.n_nodes
    assert abs(L - L.T).max() < 1e-12
    assert np.abs(L @ np.ones(n)).max() < 1e-12
    assert np.linalg.eigvalsh(L.toarray()).min() > -1e-10  # PSD
    boundary = np.zeros(n, bool)
    boundary[mesh.surface_nodes] = True
    # nodes with no boundary node in their 1-ring: K = L M^-1 L also vanishes there
    ring = (abs(L) @ boundary.astype(float)) > 0
    deep = ~boundary & ~ring
    assert deep.sum() > 0
    for f in (mesh.nodes[:, 0], mesh.nodes @ rng.standard_normal(3) + 0.3):
        assert np.abs((L @ f)[~boundary]).max() < 1e-12
        assert np.abs((K @ f)[deep]).max() < 1e-10
        assert np.abs((L @ f)[boundary]).max() > 1e-3  # natural BC: boundary flux remains


# ---- biharmonic handle weights ---------------------------------------------------------------
def test_weights_partition_bounds_interpolation(box, box_handles, box_weights):
    W, H = box_weights, len(box_handles)
    assert isinstance(W, sp.csr_matrix) and W.shape == (box.n_nodes, H)
    assert np.abs(np.asarray(W.sum(axis=1)).ravel() - 1).max() < 1e-12
    assert W.data.min() >= 0.0 and W.data.max() <= 1.0
    assert np.array_equal(W[box_handles].toarray(), np.eye(H))  # exact 1 / 0
    assert W.nnz / box.n_nodes < 0.6 * H  # sparse per point


def test_point_handles_have_linear_precision(box, box_handles, box_weights):
    """Handles moved by an affine map reproduce it at every node (all inside the hull).

    Tolerance: the max-ent Newton stops at |sum w c - X| <= 1e-12 x diameter and the map
    error is |(A - I)(X - sum w c)| (LinearSubspace's offset), so 1e-10 m is generous."""
    rng = np.random.default_rng(2)
    X, C = box.nodes, box.nodes[box_handles]
    err = wm.linear_precision_error(box_weights, X, C)
    assert err.max() < 1e-11
    sub = LinearSubspace(X, np.full(len(C), POINT), C, box_weights)
    assert np.abs(sub.deform(sub.rest_state()) - X).max() < 1e-12
    A, b = _random_affine(rng)
    q = sub.state_from_frames(np.concatenate(
        [np.repeat(A[None], len(C), 0), (C @ A.T + b)[:, :, None]], axis=2))
    assert np.abs(sub.deform(q) - (X @ A.T + b)).max() < 1e-10


def test_linear_precision_inside_hull_only():
    """Random handles: exact inside their hull, bounded (w >= 0) outside it."""
    rng = np.random.default_rng(3)
    mesh = _jittered(box_tet_mesh(LO, HI, (6, 5, 5)), rng)
    X = mesh.nodes
    idx = _fps(X, 12, int(rng.integers(len(X))))
    W = wm.biharmonic_weights(mesh, idx)
    err = wm.linear_precision_error(W, X, X[idx])
    inside = wm.in_hull(X[idx], X, 1e-12)
    assert inside.sum() > 0.5 * len(X) and (~inside).sum() > 0
    assert err[inside].max() < 1e-11
    assert W.data.min() >= 0 and np.abs(np.asarray(W.sum(1)).ravel() - 1).max() < 1e-12


def test_frame_handles_reproduce_affine_maps(box, box_handles):
    """All-frame: exact for any partition of unity. Mixed (jelly-like): exact wherever the
    node lies inside the hull of the point handles (frame handles need no precision)."""
    rng = np.random.default_rng(4)
    X, H = box.nodes, len(box_handles)
    frame = np.zeros(H, bool)
    frame[::3] = True
    W = wm.biharmonic_weights(box, box_handles, frame=frame)
    C = X[box_handles]
    A, b = _random_affine(rng)
    F = np.concatenate([np.repeat(A[None], H, 0), (C @ A.T + b)[:, :, None]], axis=2)
    ref = X @ A.T + b
    sub = LinearSubspace(X, np.full(H, FRAME), C, W)
    assert np.abs(sub.deform(sub.state_from_frames(F)) - ref).max() < 1e-12
    sub = LinearSubspace(X, np.where(frame, FRAME, POINT), C, W)
    inside = wm.in_hull(C[~frame], X, -1e-9)  # strictly inside
    assert inside.sum() > 20
    dx = sub.deform(sub.state_from_frames(F)) - ref
    assert np.linalg.norm(dx, axis=1)[inside].max() < 1e-10
    # elsewhere the error is exactly (I - A) r, r = sum_{point h} w_h (X - c_h)
    Wp = W @ sp.diags((~frame).astype(float))
    r = np.asarray(Wp.sum(1)) * X - Wp @ C
    np.testing.assert_allclose(dx, r @ (np.eye(3) - A).T, atol=1e-12)


def test_weights_reject_bad_handles(box):
    with pytest.raises(SceneError, match="distinct"):
        wm.biharmonic_weights(box, [0, 0, 5])
    with pytest.raises(SceneError, match="lie in"):
        wm.biharmonic_weights(box, [0, box.n_nodes])


def test_handle_graph_symmetric_connected(box_weights):
    H = box_weights.shape[1]
    E = wm.handle_graph(box_weights, k=3)
    assert E.ndim == 2 and E.shape[1] == 2 and np.all(E[:, 0] < E[:, 1])
    assert len(np.unique(E, axis=0)) == len(E)
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(H, H))
    assert csgraph.connected_components(A, directed=False)[0] == 1
    deg = np.bincount(E.ravel(), minlength=H)
    assert deg.min() >= 1
    # each handle keeps its most-overlapping neighbour
    O = (box_weights.T @ box_weights).toarray()
    np.fill_diagonal(O, 0)
    best = np.sort(np.stack([np.arange(H), O.argmax(1)], 1), axis=1)
    keys = {tuple(e) for e in E}
    assert all(tuple(e) in keys for e in best)
    # disjoint supports (two separate groups) are still joined into one graph
    Wd = sp.csr_matrix(np.kron(np.eye(2), np.array([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]])))
    E2 = wm.handle_graph(Wd, k=2)
    A2 = sp.coo_matrix((np.ones(len(E2)), (E2[:, 0], E2[:, 1])), shape=(6, 6))
    assert csgraph.connected_components(A2, directed=False)[0] == 1


# ---- skeleton --------------------------------------------------------------------------------
def _chain_spec():
    z, y, x = [0, 0, 1], [0, 1, 0], [1, 0, 0]
    return [
        dict(name="root", parent=None, position=[0.0, 0, 0],
             dofs=[dict(name="root_z", axis=z, limits=[-1, 1]),
                   dict(name="root_y", axis=y, limits=[-1, 1])]),
        dict(name="mid", parent="root", position=[1.0, 0, 0],
             dofs=[dict(name="mid_z", axis=z, limits=[-2, 2])]),
        dict(name="tip", parent="mid", position=[2.0, 0, 0],
             dofs=[dict(name="tip_z", axis=z, limits=[-0.5, 0.5]),
                   dict(name="tip_x", axis=x, limits=[-2, 2])]),
    ]


def _rz(a):
    return axis_angle_to_matrix([0, 0, a])


def test_skeleton_from_spec_and_errors():
    s = Skeleton.from_spec(_chain_spec())
    assert s.names == ["root", "mid", "tip"] and s.parents.tolist() == [-1, 0, 1]
    assert s.dof_names == ["root_z", "root_y", "mid_z", "tip_z", "tip_x"]
    assert s.limits.shape == (5, 2) and s.edges().tolist() == [[0, 1], [1, 2]]
    bad = _chain_spec()
    bad[1], bad[2] = bad[2], bad[1]
    with pytest.raises(ConfigError, match="listed before"):
        Skeleton.from_spec(bad)
    dup = _chain_spec()
    dup[2]["dofs"][0]["name"] = "mid_z"
    with pytest.raises(ConfigError, match="unique"):
        Skeleton.from_spec(dup)


def test_fk_matches_hand_computed_chain():
    s = Skeleton.from_spec(_chain_spec())
    a, b, c = 0.3, -0.7, 0.4
    F = s.fk({"root_z": a, "mid_z": b, "tip_z": c})
    t1 = _rz(a) @ [1, 0, 0]
    t2 = t1 + _rz(a + b) @ [1, 0, 0]
    np.testing.assert_allclose(F[0], np.c_[_rz(a), [0, 0, 0]], atol=1e-14)
    np.testing.assert_allclose(F[1], np.c_[_rz(a + b), t1], atol=1e-14)
    np.testing.assert_allclose(F[2], np.c_[_rz(a + b + c), t2], atol=1e-14)
    # two dofs on one joint: R_loc = exp(th1 a1) exp(th2 a2), the first nearest the parent
    F = s.fk(np.array([0.0, 0.0, 0.0, 0.5, 0.9]))
    np.testing.assert_allclose(F[2, :, :3], _rz(0.5) @ axis_angle_to_matrix([0.9, 0, 0]),
                               atol=1e-14)
    # root pose moves the whole rest skeleton rigidly
    P = Pose(axis_angle_to_matrix([0.2, -0.4, 0.1]), [0.5, -1.0, 2.0])
    th = np.array([0.1, 0.2, 0.3, -0.2, 0.5])
    F0, F1 = s.fk(th), s.fk(th, root=P)
    np.testing.assert_allclose(F1[:, :, :3], P.R @ F0[:, :, :3], atol=1e-14)
    np.testing.assert_allclose(F1[:, :, 3], F0[:, :, 3] @ P.R.T + P.t, atol=1e-14)


def test_fk_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    s = Skeleton.from_spec(_chain_spec())
    P = Pose(axis_angle_to_matrix(rng.standard_normal(3)), rng.standard_normal(3))
    th = rng.uniform(-1, 1, s.n_dofs)
    J = s.fk_jacobian(th, root=P)
    h = 1e-6
    Jn = np.stack([(s.fk(th + h * e, P) - s.fk(th - h * e, P)).ravel() / (2 * h)
                   for e in np.eye(s.n_dofs)], axis=1)
    assert J.shape == (3 * 12, 5)
    assert np.abs(J - Jn).max() < 1e-8
    mesh = box_tet_mesh([0, -0.1, -0.1], [3, 0.1, 0.1], (6, 1, 1))
    sub = skeleton_subspace(mesh, s, wm.skinning_weights(mesh, s.rest_joints, s.parents))
    Jq = target_jacobian(sub, s, th, P)
    Jqn = np.stack([(target_state(sub, s, th + h * e, P) - target_state(sub, s, th - h * e, P))
                    / (2 * h) for e in np.eye(s.n_dofs)], axis=1)
    assert np.abs(Jq - Jqn).max() < 1e-8


def test_angles_from_joint_state():
    s = Skeleton.from_spec(_chain_spec())
    prev = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    th, unknown = s.angles_from(["tip_x", "bogus", "root_z"], [1.5, 9.0, -0.25], prev)
    np.testing.assert_array_equal(th, [-0.25, 0.2, 0.3, 0.4, 1.5])
    assert unknown == ["bogus"]
    np.testing.assert_array_equal(prev, [0.1, 0.2, 0.3, 0.4, 0.5])  # not modified
    with pytest.raises(JointStateError, match="2 names but 1 positions"):
        s.angles_from(["tip_x", "root_z"], [0.0], prev)
    with pytest.raises(ValueError):  # JointStateError is a ValueError too
        s.angles_from(["tip_x"], [np.nan], prev)
    with pytest.raises(JointStateError, match=r"\(5,\)"):
        s.angles_from([], [], np.zeros(3))
    np.testing.assert_array_equal(s.clamp([5, -5, 0, 1, 0]), [1, -1, 0, 0.5, 0])
    with pytest.raises(JointStateError, match="unknown"):
        s.fk({"nope": 1.0})


# ---- skinning ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bar():
    """A 3 m bar along x (the chain's bones: [0,1], [1,2], leaf [2, 2.8])."""
    return box_tet_mesh([0, -0.1, -0.1], [3, 0.1, 0.1], (30, 2, 2))


def test_skinning_weights_and_rigid_bones(bar):
    rng = np.random.default_rng(6)
    s = Skeleton.from_spec(_chain_spec())
    W = wm.skinning_weights(bar, s.rest_joints, s.parents)
    Wd = W.toarray()
    assert W.shape == (bar.n_nodes, 3)
    assert np.abs(Wd.sum(1) - 1).max() < 1e-12 and Wd.min() >= 0 and Wd.max() <= 1
    x = bar.nodes[:, 0]
    for b, (lo, hi) in enumerate([(0.0, 0.7), (1.3, 1.7), (2.3, 3.0)]):  # well inside
        core = (x >= lo) & (x <= hi)
        assert np.all(Wd[core, b] == 1.0)
    assert 0 < Wd[np.isclose(x, 1.0), 0].min() < 1  # blended at the joint
    sub = skeleton_subspace(bar, s, W)
    assert sub.names == s.names and np.all(sub.kinds == FRAME) and sub.n_dof == 36
    assert sub.edges.tolist() == [[0, 1], [1, 2]]
    np.testing.assert_array_equal(sub.centres, s.rest_joints)
    assert np.abs(sub.deform(target_state(sub, s, np.zeros(5))) - bar.nodes).max() < 1e-14
    # one bone's rigid motion moves its rigidly skinned points rigidly (and exactly)
    th = np.array([0.0, 0.0, 0.8, 0.0, 0.0])
    P = Pose(axis_angle_to_matrix(rng.standard_normal(3)), rng.standard_normal(3))
    F = s.fk(th, root=P)
    x_def = sub.deform(target_state(sub, s, th, root=P))
    for b in range(3):
        rigid = Wd[:, b] == 1.0
        ref = (bar.nodes[rigid] - s.rest_joints[b]) @ F[b, :, :3].T + F[b, :, 3]
        assert np.abs(x_def[rigid] - ref).max() < 1e-12
    # the root pose alone is a rigid motion of everything (partition of unity)
    x_root = sub.deform(target_state(sub, s, np.zeros(5), root=P))
    assert np.abs(x_root - P.apply(bar.nodes)).max() < 1e-12


def test_bone_segments_leaf_and_root():
    J = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, -1, 0], [2, 1, 0.0]])
    par = np.array([-1, 0, 1, 1, 2])
    seg = wm.bone_segments(J, par)
    np.testing.assert_allclose(seg[0], [[0, 0, 0], [1, 0, 0]])
    np.testing.assert_allclose(seg[1, 1], [1, 0, 0])  # mean of its two children
    np.testing.assert_allclose(seg[3, 1], [1, -1 - 0.8 * 0.0, 0])  # parent's length is 0
    np.testing.assert_allclose(seg[4, 1], [2.8, 1, 0])  # leaf: 0.8 x parent's length 1
