"""The step's compiled kernels (contact_deform.kernels, issue 6) against the numpy code they
replace: each kernel on random inputs, and whole simulations with the kernels on and off."""
import numpy as np
import pytest
import scipy.sparse as sp

from contact_deform import kernels
from contact_deform.colliders import Box, Capsule, Sphere
from contact_deform.geometry import Pose, axis_angle_to_matrix

kn = kernels.get()
needs_kernels = pytest.mark.skipif(kn is None, reason=f"kernels unavailable: {kernels.error()}")


def _pose(seed):
    rng = np.random.default_rng(seed)
    return Pose(axis_angle_to_matrix(rng.normal(size=3)), rng.normal(scale=0.01, size=3))


def test_switch_and_warm():
    with kernels.using(False):
        assert kernels.get() is None and not kernels.enabled() and kernels.warm() is False
    assert kernels.enabled() == (kn is not None)
    if kn is not None:
        assert kernels.warm() is True
    prev = kernels.use(False)
    assert kernels.get() is None
    kernels.use(prev)
    assert kernels.enabled() == (kn is not None)


def test_a_kernel_that_fails_to_compile_leaves_the_numpy_path(monkeypatch):
    """warm() on a kernels module whose compile raises: a warning, the error recorded, and
    every caller on numpy from then on (the simulation goes on)."""
    class Broken:
        SPHERE, BOX, CAPSULE = 0, 1, 2

        def __getattr__(self, name):
            def fail(*a, **kw):
                raise RuntimeError("LLVM says no")
            return fail

    monkeypatch.setitem(kernels._state, "on", True)
    monkeypatch.setitem(kernels._state, "mod", Broken())
    monkeypatch.setitem(kernels._state, "warm", False)
    monkeypatch.setitem(kernels._state, "error", None)
    with pytest.warns(RuntimeWarning, match="LLVM says no"):
        assert kernels.warm() is False
    assert kernels.get() is None and "LLVM says no" in kernels.error()
    phi, _ = Sphere(0.1).sdf_world(Pose(np.eye(3), np.zeros(3)), np.array([[0.2, 0.0, 0.0]]))
    assert phi[0] == pytest.approx(0.1)


@needs_kernels
@pytest.mark.parametrize("col", [Sphere(0.02), Box(np.array([0.02, 0.01, 0.015])),
                                 Capsule(0.008, 0.02)], ids=["sphere", "box", "capsule"])
def test_sdf_kernels_match_the_numpy_sdf(col):
    """phi and the world gradient, inside and out, at the centre and on the axes (the
    degenerate gradients; no exact ties between a box's faces, where either face is right),
    for a rotated pose and a non-contiguous input."""
    P = _pose(1)
    rng = np.random.default_rng(2)
    loc = np.vstack([rng.normal(scale=0.02, size=(3000, 3)), np.zeros((1, 3)),
                     np.eye(3) * 0.004, -np.eye(3) * 0.03, [[0.0, 0.0, 0.01]]])
    x = P.apply(loc)
    xs = np.asfortranarray(x)  # a layout the kernel's wrapper must accept
    phi, g = col.sdf_world(P, xs)
    with kernels.using(False):
        phi0, g0 = col.sdf_world(P, x)
    assert (phi0 < 0).sum() > 100 and (phi0 > 0).sum() > 100
    np.testing.assert_allclose(phi, phi0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g, g0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(k, 3\)"):
        col.sdf_world(P, np.zeros((4, 2)))


@needs_kernels
def test_embedding_kernels_match_the_sparse_product():
    rng = np.random.default_rng(3)
    n, k, L = 50, 200, 4
    Ei = rng.integers(0, n + 1, size=(k, L)).astype(np.int64)  # n: the padding row
    Ew = rng.random((k, L))
    U = np.vstack([rng.normal(size=(n, 6)), np.zeros((1, 6))])
    E = sp.csr_matrix((Ew.ravel(), Ei.ravel(), np.arange(0, k * L + 1, L)), shape=(k, n + 1))
    ref = E @ U
    out = np.empty((k, 6))
    kn.embed(Ei, Ew, U, out)
    np.testing.assert_allclose(out, ref, rtol=1e-14, atol=1e-14)
    from contact_deform.dynamics.contact import _embed_apply
    np.testing.assert_allclose(_embed_apply(Ei, Ew, U), ref, rtol=1e-14, atol=1e-14)
    # the output product: x = E nodes + E u, |E u|^2 and its largest value
    x, un2 = np.empty((k, 3)), np.empty(k)
    top = kn.embed_output(Ei, Ew, np.ascontiguousarray(U[:, :3]), np.ascontiguousarray(U[:, 3:]),
                          x, un2)
    np.testing.assert_allclose(x, ref[:, :3] + ref[:, 3:], rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(un2, (ref[:, 3:] ** 2).sum(1), rtol=1e-13)
    assert top == pytest.approx(un2.max(), rel=1e-15)
    # the candidates' largest motion from a reference
    rows = np.sort(rng.choice(k, 40, replace=False)).astype(np.int64)
    ref_x = rng.normal(size=(40, 3))
    d = np.linalg.norm(ref[rows, :3] - ref_x, axis=1).max()
    assert kn.max_embed_distance(Ei, Ew, rows, np.ascontiguousarray(U[:, :3]), ref_x) == \
        pytest.approx(d, rel=1e-13)
    # the product on a row subset, rows read in place (a row may repeat)
    sub = np.append(rows[::-1], rows[0]).astype(np.int64)
    xr = np.full((len(sub), 3), np.nan)
    kn.embed_rows(Ei, Ew, sub, np.ascontiguousarray(U[:, :3]), xr)
    np.testing.assert_allclose(xr, ref[sub, :3], rtol=1e-14, atol=1e-14)
    v2 = np.empty(k)
    kn.sq_dist(ref[:, :3].copy(), ref_x[0], v2)
    np.testing.assert_allclose(v2, ((ref[:, :3] - ref_x[0]) ** 2).sum(1), rtol=1e-13)


@needs_kernels
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_field_kernels_match_the_numpy_taper_clamp_and_world_frame(dtype):
    """field_frame against (x - t) R, |z| and contact.taper (points inside, in and beyond the
    taper); field_world against _clamp_field then _world_field with a fade-in gain != 1,
    about a third of the outputs beyond the clamp (their Jacobian too), in the runtime's
    float32 and in float64; r and drdz are left unchanged."""
    from contact_deform.dynamics.contact import _clamp_field, _world_field, taper

    rng = np.random.default_rng(7)
    m, n_all, reach, width, limit, gain = 300, 400, 0.05, 0.01, 0.004, 0.7
    pose = _pose(3)
    xn = pose.t + rng.uniform(-0.06, 0.06, (m, 3))
    zc, dist, s, ds = np.empty((m, 3)), np.empty(m), np.empty(m), np.empty(m)
    live = kn.field_frame(xn, pose.t, pose.R, reach, width, zc, dist, s, ds)
    zc0 = (xn - pose.t) @ pose.R
    s0, ds0 = taper(np.linalg.norm(zc0, axis=1), reach, width)
    np.testing.assert_allclose(zc, zc0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(dist, np.linalg.norm(zc0, axis=1), rtol=0, atol=1e-15)
    np.testing.assert_allclose(s, s0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ds, ds0, rtol=0, atol=1e-9)
    assert live == int((s0 > 0).sum()) and 0 < live < m and ((s0 > 0) & (s0 < 1)).sum() > 10
    r = rng.normal(scale=0.0025, size=(m, 3)).astype(dtype)
    drdz = rng.normal(size=(m, 3, 3)).astype(dtype)
    over = np.linalg.norm(r.astype(np.float64), axis=1) > limit
    assert 0.2 < over.mean() < 0.6
    nodes = np.sort(rng.choice(n_all, m, replace=False)).astype(np.int64)
    r_keep, d_keep = r.copy(), drdz.copy()
    for grad in (False, True):
        r0 = r.astype(np.float64)
        d0 = drdz.astype(np.float64) if grad else None
        _clamp_field(r0, d0, limit)
        u, J = _world_field(r0, d0, pose.R, gain * s, gain * ds, zc, dist)
        ref = np.zeros((n_all + 1, 12 if grad else 3))
        ref[nodes, :3] = u
        if grad:
            ref[nodes, 3:] = J.reshape(m, 9)
        Un = np.zeros_like(ref)
        best = kn.field_world(r, drdz if grad else np.zeros((0, 3, 3), dtype), zc, dist, s, ds,
                              gain, pose.R, limit, nodes, Un)
        np.testing.assert_allclose(Un, ref, rtol=0, atol=1e-12 * max(1.0, np.abs(ref).max()))
        assert best == pytest.approx(float((u * u).sum(axis=1).max()), rel=1e-12)
        np.testing.assert_array_equal(r, r_keep)
        np.testing.assert_array_equal(drdz, d_keep)


@needs_kernels
@pytest.mark.parametrize("scene_name", ["hand", "duck"])
def test_lbs_node_kernel_matches_the_sparse_basis(scene_name):
    """lbs_nodes (the LBS form) against B q + o at a random state: frame handles (the
    hand's bones) and point handles (the duck's); the Simulator's nodes through it."""
    from contact_deform.dynamics.simulator import SimConfig, Simulator
    from contact_deform.scenes import build_scene
    from contact_deform.dynamics.simulator import _padded_rows

    sc = build_scene(scene_name, "small")
    sub = sc.subspace
    rng = np.random.default_rng(11)
    q = sub.rest_state() + rng.normal(scale=0.01, size=sub.n_dof)
    ref = (sub.basis @ q + sub.offset).reshape(-1, 3)
    Wi, Wv = _padded_rows(sub.weights)
    out = np.full_like(ref, np.nan)
    kn.lbs_nodes(Wi, Wv, sub.rest, q, sub.offsets, sub.kinds.astype(np.int8), sub.centres, out)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-14)
    sim = Simulator(sc, None, SimConfig.load(scene=scene_name).replace(cubature_elements=30))
    with kernels.using(False):
        a = sim._nodes_at(q).copy()
    sim._nodes_q = None
    np.testing.assert_allclose(sim._nodes_at(q), a, rtol=0, atol=1e-14)
    assert not np.array_equal(a, sim._nodes_at(sub.rest_state()))


@needs_kernels
def test_affine_map_kernels_match_the_dense_map():
    """The near rows' affine map x = x0 + A dq, A = J0 B on the rows' dofs U, applied by the
    kernels from its factors (J0, the basis rows in place, their positions in U) against the
    dense (p, 3, |U| + 1) array the numpy path builds: the points, the hit test against a
    box, and the energy's sums over hit rows."""
    rng = np.random.default_rng(4)
    p, L, w = 30, 5, 12
    loc = np.stack([rng.choice(w - 1, L, replace=False) for _ in range(p)]).astype(np.int64)
    loc[:, -1] = w - 1  # one padding entry per row (value 0)
    vals = rng.normal(size=(p, 3, L))
    vals[:, :, -1] = 0.0
    J = rng.normal(size=(p, 3, 3))
    A = np.zeros((p, 3, w))  # the numpy path's dense map
    V = np.matmul(J, vals)
    for i in range(p):
        for l in range(L):
            A[i, :, loc[i, l]] = V[i, :, l]
    # the kernels read the rows in place from a full basis (more rows, one more padding slot)
    full = np.zeros((3 * p, 3, L + 1))
    brow = rng.permutation(3 * p)[:p].astype(np.int64)
    full[brow, :, :L] = vals
    full[np.setdiff1d(np.arange(3 * p), brow)] = rng.normal(size=(2 * p, 3, L + 1))
    amap = (J, full, brow, loc)
    x0 = rng.normal(scale=0.01, size=(p, 3))
    dq = np.append(rng.normal(scale=0.01, size=w - 1), 0.0)
    ref = x0 + (A.reshape(-1, w) @ dq).reshape(-1, 3)
    x = np.empty((p, 3))
    kn.affine_points(*amap, x0, dq, x)
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-15)
    # the hits against a box, as Box.sdf_world on the dense map's points
    box, P = Box(np.array([0.03, 0.025, 0.035])), _pose(6)
    code, prm = box.kernel_shape
    sub = np.arange(0, p, 2, dtype=np.int64)
    rows, nrm, pen = np.empty(len(sub), np.int64), np.empty((len(sub), 3)), np.empty(len(sub))
    P = Pose(P.R, ref.mean(axis=0))
    nh = kn.affine_hits(code, prm, P.R.copy(), P.t.copy(), *amap, x0, dq, sub, rows, nrm, pen)
    with kernels.using(False):
        phi0, n0 = box.sdf_world(P, ref[sub])
    hit = phi0 < 0
    assert 0 < nh < len(sub) and nh == hit.sum()
    np.testing.assert_array_equal(rows[:nh], sub[hit])
    np.testing.assert_allclose(pen[:nh], phi0[hit], rtol=0, atol=1e-15)
    np.testing.assert_allclose(nrm[:nh], n0[hit], rtol=0, atol=1e-14)
    # the gradient and the Gauss-Newton rows over hit rows (a row may repeat)
    rows = np.array([3, 7, 7, 20], np.int64)
    gx, m = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    g = np.empty(w)
    kn.rows_gradient(*amap, rows, gx, g)
    np.testing.assert_allclose(g[:-1], (gx.ravel() @ A[rows].reshape(-1, w))[:-1], rtol=1e-13,
                               atol=1e-14)
    G = np.full((4, w - 1), np.nan)
    kn.rows_project(*amap, rows, m, G)
    np.testing.assert_allclose(G, np.matmul(m[:, None, :], A[rows])[:, 0, :-1], rtol=1e-13,
                               atol=1e-14)


@needs_kernels
@pytest.mark.parametrize("scene_name,colliders", [("hand", ("cube", "sphere")),
                                                  ("duck", ("sphere",))])
def test_simulation_is_the_same_with_and_without_kernels(tmp_path, scene_name, colliders):
    """Two simulators of one scene (fields on the tet nodes, the default path), stepped in
    lock-step along the driver's scripts with the kernels on and off: the same contacts and
    the same surface to rounding."""
    from contact_deform import bench
    from contact_deform.dynamics.fields import load_fields
    from contact_deform.dynamics.simulator import SimConfig, Simulator
    from contact_deform.ros.driver import collider_pose
    from contact_deform.scenes import build_scene

    sc = build_scene(scene_name, "small")
    paths = {c: bench.untrained_checkpoint(sc, c, tmp_path / f"{c}.pt", seed=i)
             for i, c in enumerate(colliders)}
    cfg = SimConfig.load(scene=scene_name).replace(cubature_elements=60)
    sims = {on: Simulator(sc, load_fields(sc, paths), cfg) for on in (True, False)}
    compiled = {n: len(f.signatures) for n, f in vars(kn).items() if hasattr(f, "signatures")}
    worst, touched = 0.0, 0
    for i in range(90):
        res = {}
        for on, sim in sims.items():
            with kernels.using(on):
                for c in colliders:
                    p, q = collider_pose(scene_name, c, 0.4 + 0.02 * i)
                    sim.set_collider_pose(c, Pose.from_quat(p, q))
                res[on] = sim.step()
        a, b = res[True], res[False]
        assert a.ok and b.ok
        assert [ci.n_points for ci in a.contacts.values()] == \
            [ci.n_points for ci in b.contacts.values()]
        touched += any(ci.active for ci in a.contacts.values())
        worst = max(worst, float(np.abs(a.vertices - b.vertices).max()))
    assert touched >= 20
    assert worst < 1e-9, worst
    # warm() (at Simulator construction) compiled every kernel the steps use: no step paid
    # for a compile (a stall of seconds at the first contact otherwise)
    assert {n: len(f.signatures) for n, f in vars(kn).items() if hasattr(f, "signatures")} \
        == compiled


def test_fem_ground_truth_runs_on_the_numpy_sdf():
    """The offline FEM keeps the numpy SDF (kernels.numpy_only): inside a solve the kernels
    are off, and a solve gives bit-identical results with the kernels on or off."""
    from contact_deform.fem.material import Material
    from contact_deform.fem.solver import SolverSettings, solve_full
    from contact_deform.mesh import box_tet_mesh

    seen = []

    class Probe(Sphere):  # records whether the kernels were on when the solver asked
        def sdf_world(self, pose, x):
            seen.append(kernels.enabled())
            return super().sdf_world(pose, x)

    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (4, 4, 3))
    fixed = np.flatnonzero(mesh.nodes[:, 2] < 1e-9)
    pose = Pose(np.eye(3), [0.5, 0.5, 0.5 + 0.3 - 0.05])
    mat = Material(young=1e5, poisson=0.3, density=1000.0)
    r1 = solve_full(mesh, mat, Probe(0.3), pose, fixed, SolverSettings(newton_rtol=1e-10))
    with kernels.using(False):
        r0 = solve_full(mesh, mat, Sphere(0.3), pose, fixed, SolverSettings(newton_rtol=1e-10))
    assert seen and not any(seen)
    assert r1.converged and r1.iterations == r0.iterations
    np.testing.assert_array_equal(r1.x, r0.x)
    assert kernels.enabled() == (kn is not None)  # switched back on after the solve


@needs_kernels
@pytest.mark.parametrize("scene_name", ["hand", "duck"])
def test_reduced_elastic_kernel_matches_numpy(scene_name):
    """ReducedElastic.energy / energy_gradient by the compiled kernel and by numpy (whose
    gradient test_dynamics checks against finite differences) at a random state."""
    from contact_deform.dynamics.reduced import ReducedElastic
    from contact_deform.scenes import build_scene

    sc = build_scene(scene_name, "small")
    el, _ = ReducedElastic.with_cubature(sc.mesh, sc.material, sc.subspace, 40)
    q = sc.subspace.rest_state() + np.random.default_rng(5).normal(scale=0.02,
                                                                   size=sc.subspace.n_dof)
    E1, g1 = el.energy_gradient(q)
    with kernels.using(False):
        E0, g0 = el.energy_gradient(q)
        e0 = el.energy(q)
    assert E0 > 0 and E1 == pytest.approx(E0, rel=1e-12)
    assert el.energy(q) == pytest.approx(e0, rel=1e-12)
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-12 * np.abs(g0).max())
