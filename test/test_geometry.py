"""The point's geometry inputs (field/geometry.py, FieldConfig.geometry_input): the inputs
against analytic values, the runtime against the network, its derivatives against finite
differences, the trainer's points, and the simulator's rows."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from contact_deform.errors import ConfigError, DataError
from contact_deform.field.checkpoint import load_field, save_checkpoint
from contact_deform.field.features import Normalisation, relative_frames
from contact_deform.field.geometry import (GEOMETRY_INPUTS, PointGeometry, node_geometry,
                                           umbrella_curvature, vertex_normals)
from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime
from contact_deform.geometry import Pose, axis_angle_to_matrix
from contact_deform.mesh import box_tet_mesh

from test_field import _meta, pose, toy_subspace


def test_box_normals_depth_and_curvature_are_the_analytic_ones():
    """On a box: a face's inner nodes have the face's outward normal and zero curvature; a
    node in the volume has the depth of its nearest face; corner nodes are convex."""
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([0.06, 0.04, 0.03])
    mesh = box_tet_mesh(lo, hi, (6, 4, 3))
    g = node_geometry(mesh)
    assert g.shape == (mesh.n_nodes, GEOMETRY_INPUTS)
    x = mesh.nodes
    tol = 1e-9
    on_face = {k: np.abs(x[:, k // 2] - (lo, hi)[k % 2][k // 2]) < tol for k in range(6)}
    n_faces = sum(on_face.values())
    for k, m in on_face.items():
        inner = m & (n_faces == 1)
        assert inner.sum() > 0
        nrm = np.zeros(3)
        nrm[k // 2] = (-1.0, 1.0)[k % 2]
        np.testing.assert_allclose(g[inner, :3], np.tile(nrm, (inner.sum(), 1)), atol=1e-12)
        np.testing.assert_allclose(g[inner, 3], 0.0, atol=1e-15)
        np.testing.assert_allclose(g[inner, 4], 0.0, atol=1e-9)
    # every inner node lies under the middle of a face, at its distance from the nearest one
    inner = n_faces == 0
    d = np.minimum(x - lo, hi - x)
    np.testing.assert_allclose(g[inner, 3], d[inner].min(axis=1), atol=1e-12)
    corners = n_faces == 3
    assert corners.sum() == 8 and (g[corners, 4] > 0).all()
    # a surface node is its own nearest surface node; a point takes the nearest one's inputs
    pg = PointGeometry.build(mesh)
    np.testing.assert_array_equal(pg.inputs(x[mesh.surface_nodes]), g[mesh.surface_nodes])
    p = np.array([[0.031, 0.021, 0.0295]])  # 0.5 mm under the top face's middle
    np.testing.assert_allclose(pg.inputs(p)[0, :4], [0.0, 0.0, 1.0, 0.0005], atol=1e-12)


def test_sphere_curvature_is_one_over_twice_the_radius():
    """The umbrella curvature on an evenly meshed sphere: 1 / (2 R) to within 1 % on average;
    the vertex normals are the radial directions (to the mesh's faceting)."""
    trimesh = pytest.importorskip("trimesh")
    for R in (0.02, 0.05):
        m = trimesh.creation.icosphere(subdivisions=3, radius=R)
        vn = vertex_normals(m.vertices, m.faces)
        cos = np.einsum("ij,ij->i", vn, m.vertices / R)
        assert cos.min() > 1.0 - 1e-3  # within 2.5 degrees of the radius
        k = umbrella_curvature(m.vertices, m.faces, vn)
        assert abs(k.mean() * 2 * R - 1.0) < 0.01 and (k > 0).all()


def _geometry_field(H, seed=0, sparse=True):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    nz = 7 + GEOMETRY_INPUTS
    nrm = Normalisation(np.concatenate([rng.normal(size=3) * 0.1, [0.01], [0.1, -0.2, 0.3],
                                        [0.1, 0.0, -0.1, 0.004, 10.0]]),
                        np.concatenate([rng.uniform(0.05, 0.2, 3), [0.005], [0.4, 0.5, 0.6],
                                        [0.5, 0.6, 0.7, 0.05, 30.0]]),
                        rng.normal(size=(H, 12)), rng.uniform(0.5, 2, (H, 12)),
                        np.array([0.01, 0.02, 0.03]))
    m = ContactField(FieldConfig(H, (16, 12), sparse=sparse, depth_input=True,
                                 direction_input=True, geometry_input=True), nrm)
    assert m.config.n_point_inputs == nz and m.config.geometry_columns == slice(7, 12)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(3.0)
    return m


def _case(sparse=True, seed=4):
    mesh, sub = toy_subspace()
    m = _geometry_field(sub.n_handles, sparse=sparse)
    rng = np.random.default_rng(seed)
    q = sub.rest_state() + rng.normal(size=sub.n_dof) * 0.02
    R, t = pose()
    z = (sub.deform(q) - t) @ R
    G = node_geometry(mesh)
    return mesh, sub, m, q, R, t, z, G, FieldRuntime(m, dtype=np.float64)


@pytest.mark.parametrize("sparse", [True, False])
def test_geometry_field_runtime_is_the_network_on_every_weights_path(sparse):
    """The runtime with W's rows = [W | G] (point_rows) equals the network on [z ; depth ;
    direction ; n R ; phi ; kappa], the normal turned into the (rotated) collider frame, as
    csr, dense and padded rows; the geometry changes the output."""
    from contact_deform.dynamics.simulator import _padded_rows

    mesh, sub, m, q, R, t, z, G, rt = _case(sparse)
    depth, e = 0.008, np.array([0.6, 0.0, -0.8])
    Gf = np.hstack([G[:, :3] @ R, G[:, 3:]])
    zd = np.hstack([z, np.tile([depth, *e], (len(z), 1)), Gf])
    with torch.no_grad():
        ref = m.double()(torch.tensor(zd), torch.tensor(relative_frames(sub.frames(q), R, t)),
                         torch.tensor(sub.weights.toarray())).numpy()
        m.float()
    rt.prepare(sub.frames(q), R, t, depth, e)
    rows = rt.point_rows(sub.weights, G)
    assert sp.issparse(rows) and rows.shape == (mesh.n_nodes, sub.n_handles + GEOMETRY_INPUTS)
    dense = rt.point_rows(sub.weights.toarray(), G)
    assert isinstance(dense, np.ndarray) and dense.dtype == np.float64
    for W in (rows, dense, _padded_rows(rows)):
        r, _ = rt.evaluate(z, W)
        np.testing.assert_allclose(r, ref, atol=1e-9 * np.abs(ref).max(), rtol=0)
    flat = rt.point_rows(sub.weights, np.zeros_like(G))
    assert np.abs(rt.evaluate(z, flat)[0] - ref).max() > 1e-3 * np.abs(ref).max()


def test_geometry_field_derivatives_match_differences_with_the_geometry_held():
    """dr/dz, dr/dq (jacobian_q) and the vjp's dF part against central differences, the
    points' geometry held (a material attribute, like W(X))."""
    mesh, sub, m, q, R, t, z, G, rt = _case()
    depth, e = 0.008, np.array([0.0, 0.0, -1.0])
    rows = rt.point_rows(sub.weights, G)
    rt.prepare(sub.frames(q), R, t, depth, e)
    r, drdz = rt.evaluate(z, rows, grad=True)
    eps = 1e-6
    fd = np.stack([(rt.evaluate(z + eps * d, rows)[0] - rt.evaluate(z - eps * d, rows)[0])
                   / (2 * eps) for d in np.eye(3)], axis=-1)
    np.testing.assert_allclose(drdz, fd, atol=1e-7 * np.abs(fd).max() + 1e-9)

    def f(qq):
        rt.prepare(sub.frames(qq), R, t, depth, e)
        return rt.evaluate((sub.deform(qq) - t) @ R, rows)[0]

    Jfd = np.stack([(f(q + eps * d) - f(q - eps * d)) / (2 * eps) for d in np.eye(sub.n_dof)], -1)
    f(q)
    np.testing.assert_allclose(rt.jacobian_q(sub.basis, sub), Jfd, atol=1e-7 * np.abs(Jfd).max())
    v = np.random.default_rng(2).normal(size=r.shape)
    g = rt.grad_q(v, sub.basis, sub)
    np.testing.assert_allclose(g, np.einsum("kc,kcd->d", v, Jfd), atol=1e-6 * np.abs(g).max())


def test_geometry_field_checks_and_round_trip(tmp_path):
    """point_rows refuses missing or misshapen geometry; the checkpoint keeps the input; a
    normalisation without the geometry's columns is refused; the predictor takes the nodes'
    geometry."""
    mesh, sub, m, q, R, t, z, G, rt = _case()
    with pytest.raises(ValueError, match="geometry"):
        rt.point_rows(sub.weights)
    with pytest.raises(ValueError, match="point_rows"):
        rt.point_rows(sub.weights, G[:, :4])
    path = save_checkpoint(tmp_path / "g.pt", m, m.config, m.normalisation(), _meta())
    rt2 = load_field(path, dtype=np.float64)
    assert rt2.geometry_input and rt2.config == m.config
    rt.prepare(sub.frames(q), R, t, 0.008, np.array([0.0, 0.0, -1.0]))
    rt2.prepare(sub.frames(q), R, t, 0.008, np.array([0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(rt.evaluate(z, rt.point_rows(sub.weights, G))[0],
                                  rt2.evaluate(z, rt2.point_rows(sub.weights, G))[0])
    with pytest.raises(ConfigError, match="geometry_input=True"):
        ContactField(m.config, Normalisation(np.zeros(7), np.ones(7), np.zeros((sub.n_handles, 12)),
                                             np.ones((sub.n_handles, 12)), np.ones(3)))
    # a field without the input takes W as it is
    plain = FieldRuntime(ContactField(FieldConfig(sub.n_handles, (4,))))
    assert plain.point_rows(sub.weights) is sub.weights
    # the predictor (the report's, baselines.py) needs the nodes' geometry, and gives the
    # runtime's displacement at every node with it
    from contact_deform.colliders import Sphere
    from contact_deform.field.baselines import FieldPredictor

    ball, surf = Sphere(0.03), mesh.surface_nodes
    with pytest.raises(ValueError, match="geometry"):
        FieldPredictor(rt, sub, collider=ball, surface_nodes=surf)
    pred = FieldPredictor(rt, sub, collider=ball, surface_nodes=surf, geometry=G)
    s = dict(q=q, R=R, t=t)
    e = np.array([0.0, 0.0, -1.0])
    rt.surface_inputs = lambda R_, t_, surf=None, col=None: (R_, 0.008, e)  # held inputs
    u = pred.predict(s)
    rt.prepare(sub.frames(q), R, t, 0.008, e)
    ref = rt.evaluate(z, rt.point_rows(sub.weights, G))[0] @ R.T
    np.testing.assert_allclose(u, ref, atol=1e-12 * np.abs(ref).max())


def test_training_points_carry_their_nodes_geometry_and_its_statistics():
    """with_geometry_input: the node's geometry inputs after [z ; depth ; direction] on every
    point (nodes and edge ends), the normal in the sample's (collider) frame; fit_normalisation appends their mean and std (>= 0.05); twice
    is refused."""
    from contact_deform.colliders import Sphere
    from contact_deform.field.train import (TrainConfig, build_data, fit_normalisation,
                                            with_depth_input, with_direction_input,
                                            with_geometry_input)
    from test_field import _pressed_samples

    mesh, sub = toy_subspace(shape=(6, 3, 3))
    samples = _pressed_samples(mesh, sub, np.random.default_rng(8), rotate=True)
    data = build_data(samples, mesh, sub, TrainConfig(progress=False), "collider", Sphere(0.03))
    data = with_geometry_input(with_direction_input(with_depth_input(data)), mesh)
    G = node_geometry(mesh)
    for p in (data.nodes, data.edges_a, data.edges_b):
        assert p.z.shape[1] == 12
        np.testing.assert_array_equal(p.z[:, 10:], G[p.node, 3:])
        for k, s in enumerate(samples):  # the normal in the collider frame: n R
            m = p.sid == k
            np.testing.assert_allclose(p.z[m, 7:10], G[p.node[m], :3] @ s["R"], atol=1e-15)
    norm = fit_normalisation(data, np.ones(len(samples), bool))
    assert norm.z_mean.shape == (12,)
    np.testing.assert_allclose(norm.z_mean[7:], data.nodes.z[:, 7:].mean(0), atol=1e-12)
    np.testing.assert_allclose(norm.z_std[7:], np.maximum(data.nodes.z[:, 7:].std(0), 0.05), atol=1e-12)
    np.testing.assert_allclose(norm.z_mean[4:7], data.nodes.z[:, 4:7].mean(0), atol=1e-12)
    with pytest.raises(DataError, match="already"):
        with_geometry_input(data, mesh)


def test_a_field_learns_a_displacement_set_by_the_surface_normal_only_with_the_geometry():
    """A synthetic problem whose target at each node is a smooth bump about the collider
    (2 mm at its centre, 50 mm wide) along the node's outward surface normal, pressed at
    24 surface nodes of a box with one handle (W(X) = 1: no input tells the nodes apart but
    z, depth and direction). Near the box's edges and corners the same z holds nodes of
    different normals; the geometry input tells them apart. Trained the same way, the geometry field fits the targets to a
    fraction of the plain field's error."""
    from contact_deform.colliders import Sphere
    from contact_deform.field.train import TrainConfig, train_field

    mesh, sub = toy_subspace(kinds=(0,), shape=(10, 5, 5), keep=1)
    G = node_geometry(mesh)
    rng = np.random.default_rng(11)
    samples = []
    xs = sub.deform(sub.rest_state())
    for k, node in enumerate(rng.choice(mesh.surface_nodes, 24, replace=False)):
        t = xs[node] + 0.018 * G[node, :3]
        bump = np.exp(-np.sum((xs - t) ** 2, axis=1) / 0.05 ** 2)  # smooth, 50 mm wide
        r = (0.002 * bump[:, None] * G[:, :3]).astype(np.float32)
        samples.append(dict(q=sub.rest_state(), R=np.eye(3), t=t, r=r, depth=0.002,
                            contact_node=int(node), config_index=0, index=k))
    errs = {}
    for geo in (False, True):
        fc = FieldConfig(sub.n_handles, (32, 32), depth_input=True, direction_input=True,
                         geometry_input=geo)
        tc = TrainConfig(epochs=60, lr=0.01, val_fraction=0.0, patience=100, seed=0,
                         progress=False, reach_max=0.12, max_steps_per_epoch=20)
        res = train_field(samples, mesh, sub, fc, tc, frame="translation", collider=Sphere(0.01))
        errs[geo] = res.metrics["train"]["rel_mean"]
    assert errs[True] < 0.15 and errs[True] < 0.5 * errs[False], errs  # 0.100 against 0.337


@pytest.mark.parametrize("points", ["nodes", "surface"])
def test_simulator_hands_a_geometry_field_its_points_geometry(points):
    """The simulator's stage evaluates a geometry field with rows [W | G]: the tet nodes'
    geometry (field at the nodes) or the render vertices' at rest (field at the surface); the
    dense, padded and csr node rows all carry it; a step runs."""
    from contact_deform.dynamics import simulator as S
    from test_dynamics_speed import _stage, embedded_box_scene

    sc = embedded_box_scene()
    H = sc.subspace.n_handles
    m = _geometry_field(H)
    m.r_std.mul_(0.05)  # displacements of a few mm
    rt = FieldRuntime(m, dtype=np.float64, meta={"reach": 0.04, "max_displacement": 0.004})
    seen = []
    ev = rt.evaluate
    rt.evaluate = lambda z, W, grad=False: (seen.append(W), ev(z, W, grad))[1]
    sim, contact, q = _stage(points, rt, Pose(axis_angle_to_matrix([0.2, 0.1, 0.4]),
                                              [0.005, -0.004, 0.074]))
    st = contact.stages[0]
    W = seen[-1]
    Wd = W.toarray() if sp.issparse(W) else np.asarray(W)
    assert Wd.shape[1] == H + GEOMETRY_INPUTS
    if points == "nodes":  # rows of the live nodes among st.nodes
        full = np.hstack([sc.subspace.weights.toarray(), node_geometry(sc.mesh)])[st.nodes]
    else:  # rows of the render vertices
        full = np.hstack([sim.W_surf.toarray(),
                          PointGeometry.build(sc.mesh).inputs(sim.rest_vertices)])
    known = {tuple(r) for r in np.round(full, 12)}
    assert len(Wd) > 0 and all(tuple(r) in known for r in np.round(Wd, 12))
    G = node_geometry(sc.mesh)
    idx = np.array([5, 0, 3])
    full = np.hstack([sc.subspace.weights.toarray(), G])[idx]
    np.testing.assert_array_equal(sim._node_weights(rt, idx), full)
    old = S.DENSE_WEIGHT_HANDLES
    try:
        S.DENSE_WEIGHT_HANDLES = 0
        sim._W_cast.clear()
        Wi, Wv = sim._node_weights(rt, idx)
        back = np.zeros((3, H + GEOMETRY_INPUTS + 1))
        np.add.at(back, (np.arange(3)[:, None], Wi), Wv)
        np.testing.assert_array_equal(back[:, :-1], full)
    finally:
        S.DENSE_WEIGHT_HANDLES = old
        sim._W_cast.clear()
    out = sim.step()
    assert out.ok and np.isfinite(out.vertices).all()
