"""Issue 6 simulator speed-ups against their references: the field at the tet nodes carried
by the embedding (``SimConfig.field_points``), the block-eliminated Newton solve, the grouped
elastic Hessian, the field runtime's padded weights / cached dr/dz, and the closed-form box
SDF. Never times anything."""
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from contact_deform.colliders import Box, Sphere, _extruded_sdf
from contact_deform.dynamics.contact import RadialField
from contact_deform.dynamics.reduced import ReducedElastic
from contact_deform.dynamics.simulator import SimConfig, Simulator
from contact_deform.errors import ConfigError
from contact_deform.fem.material import Material
from contact_deform.geometry import Pose, axis_angle_to_matrix
from contact_deform.mesh import RenderSurface, box_tet_mesh, boundary_surface
from contact_deform.meshing import embed_surface
from contact_deform.subspace.base import POINT, LinearSubspace


def embedded_box_scene(shape=(4, 4, 3)):
    """The 8-corner-handle block of test_dynamics with a render surface that is NOT the
    tet nodes: the boundary triangles' vertices plus their centroids, embedded
    barycentrically (so u_s = E u_nodes interpolates)."""
    lo, hi = np.array([-0.04, -0.04, 0.0]), np.array([0.04, 0.04, 0.06])
    mesh = box_tet_mesh(lo, hi, shape)
    s = (mesh.nodes - lo) / (hi - lo)
    corners = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], float)
    W = np.prod(np.where(corners[None], s[:, None], 1 - s[:, None]), axis=2)
    sub = LinearSubspace(mesh.nodes, np.full(8, POINT), lo + corners * (hi - lo),
                         sp.csr_matrix(W), fixed=corners[:, 2] == 0)
    b = boundary_surface(mesh)
    V0 = np.asarray(b.vertices)
    F0 = np.asarray(b.faces)
    cen = V0[F0].mean(axis=1)
    c = len(V0) + np.arange(len(F0))
    verts = np.concatenate([V0, cen])
    faces = np.concatenate([np.stack([F0[:, 0], F0[:, 1], c], 1), np.stack([F0[:, 1], F0[:, 2], c], 1),
                            np.stack([F0[:, 2], F0[:, 0], c], 1)])
    surf = RenderSurface(verts, faces, embed_surface(mesh, verts))
    scene = SimpleNamespace(name="box", mesh=mesh, surface=surf,
                            material=Material(2e4, 0.4, 1000.0), subspace=sub, skeleton=None,
                            colliders={"ball": Sphere(0.02)}, fixed_nodes=np.zeros(0, np.int64))
    scene.render_weights = lambda: sp.csr_matrix(surf.embed @ sub.weights)
    return scene


def cfg(**kw):
    base = dict(cubature_elements=0, field_linearised=True, contact_hessian_rows=0,
                gravity=(0.0, 0.0, 0.0), newton_iterations=6, elastic_hessian_every=1,
                contact_stiffness=2e6, reach=0.03, taper_width=0.008, reach_margin=0.02)
    base.update(kw)
    return SimConfig(**base)


POSE = Pose(axis_angle_to_matrix([0.2, 0.1, 0.4]), [0.005, -0.004, 0.074])


def _stage(points, fld, pose=POSE, q_noise=0.001):
    sc = embedded_box_scene()
    sim = Simulator(sc, {"ball": fld}, cfg(field_points=points))
    sim.set_collider_pose("ball", pose)
    q = sim.q + q_noise * np.random.default_rng(3).standard_normal(len(sim.q))
    contact = sim._contact_stage(q, sim.poses, True)
    assert contact is not None
    contact.q0 = q.copy()
    return sim, contact, q


def test_field_points_setting_is_checked():
    assert SimConfig().field_points == "nodes"
    with pytest.raises(ConfigError, match="field_points"):
        SimConfig(field_points="vertices")


def test_node_field_is_the_embedded_nodal_field_and_its_jacobian():
    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.045)
    sim, contact, q = _stage("nodes", fld)
    st = contact.stages[0]
    assert st.nodes is not None and contact.n_field_points == len(st.nodes) > 0
    # reference: the field at every node with the taper, carried by the embedding
    nodes = (sim._B_nodes @ q + sim._o_nodes).reshape(-1, 3)
    pose = sim.poses["ball"]

    def u_surface(shift):
        z = (nodes + shift - pose.t) @ pose.R
        from contact_deform.dynamics.contact import taper

        s, _ = taper(np.linalg.norm(z, axis=1), 0.045, sim.config.taper_width)
        fld.prepare(sim.subspace.frames(sim.q), pose.R, pose.t)
        r, _ = fld.evaluate(z, sp.csr_matrix(sim.subspace.weights))
        return sim._embed @ (s[:, None] * (r @ pose.R.T))

    act = contact.active
    np.testing.assert_allclose(contact.x0 - contact.xs0, u_surface(0.0)[act], atol=1e-12)
    # d u_s / d x_s on the near rows = E du_n/dx_n: a rigid shift of every node shifts x_s
    nr = act[contact.near]
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        fd = (u_surface(e) - u_surface(-e))[nr] / 2e-6
        np.testing.assert_allclose((contact.J0n - np.eye(3))[:, :, k], fd, atol=1e-6)


def test_node_mode_energy_gradient_fd_and_hessian_psd():
    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5)
    sim, contact, q = _stage("nodes", fld)
    E, g, H = contact.energy(q, grad=True)
    assert E > 0
    rng = np.random.default_rng(7)
    for _ in range(3):
        dq = rng.standard_normal(len(q)) * 1e-6
        fd = (contact.energy(q + dq) - contact.energy(q - dq)) / 2
        assert abs(fd - g @ dq) <= 1e-5 * abs(fd)
    assert np.allclose(H, H.T) and np.linalg.eigvalsh(H).min() > -1e-8 * np.abs(H).max()
    E2, g2, (U, HU) = contact.energy(q, grad=True, compact=True)
    assert E2 == E and np.array_equal(g2, g)
    np.testing.assert_array_equal(H[np.ix_(U, U)], HU)
    mask = np.ones(len(q), bool)
    mask[U] = False
    assert not H[mask].any() and not H[:, mask].any()


def test_node_taper_has_no_seam():
    """u_s changes continuously (Lipschitz) as the collider moves out through the edge of
    its reach: the largest change between poses shrinks with the pose step (a seam -- a
    point dropped while its taper is not zero -- would not)."""
    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.04)
    sim = Simulator(embedded_box_scene(), {"ball": fld}, cfg())
    q = sim.q.copy()
    k = len(sim.rest_vertices)

    def u_at(zc):
        sim.poses["ball"] = Pose(np.eye(3), [0.004, -0.003, zc])
        contact = sim._contact_stage(q, sim.poses, True)
        if contact is None:
            return np.zeros((k, 3))
        return contact.u0_render()  # every render point (the field reaches beyond A)

    def largest_jump(step):
        zs = np.arange(0.090, 0.1025, step)
        us = [u_at(z) for z in zs]
        return max(float(np.abs(b - a).max()) for a, b in zip(us, us[1:])), us

    coarse, us = largest_jump(5e-4)
    fine, _ = largest_jump(5e-5)
    assert np.abs(us[0]).max() > 1e-4  # in reach at the start
    assert not us[-1].any()  # out of reach at the end: exactly zero
    assert 0 < fine < 0.2 * coarse  # ~0.1 for a continuous field


def test_node_and_surface_modes_agree_on_a_smooth_field():
    """On a field that varies slowly over a tet both modes give nearly the same press."""
    fld = RadialField(amp=0.05, sigma=0.05)
    out = {}
    for points in ("nodes", "surface"):
        sim = Simulator(embedded_box_scene(), {"ball": fld}, cfg(field_points=points))
        for i in range(12):
            sim.set_collider_pose("ball", Pose(np.eye(3), [0.0, 0.0, 0.082 - 0.0006 * i]))
            r = sim.step()
            assert r.ok
        out[points] = r
    assert 0 < out["nodes"].field_points < out["surface"].field_points  # 30 nodes, 59 vertices
    assert out["nodes"].contacts["ball"].active and out["surface"].contacts["ball"].active
    # 0.38 mm of a ~1 mm displacement on this 2 cm tet lattice (interpolated vs evaluated)
    assert np.abs(out["nodes"].vertices - out["surface"].vertices).max() < 5e-4


@pytest.mark.parametrize("fixed", [False, True])
def test_block_eliminated_newton_step_matches_dense_cholesky(fixed):
    rng = np.random.default_rng(11)
    d = 30
    sc = embedded_box_scene()
    sim = Simulator(sc, None, cfg())
    sim.free = np.ones(d, bool)
    if fixed:
        sim.free[[1, 5, 6, 20]] = False
    sim._all_free = bool(sim.free.all())
    sim._free_pos = np.cumsum(sim.free) - 1
    sim._schur = None
    Q = rng.standard_normal((d, d))
    A = Q @ Q.T + d * np.eye(d)
    U = np.array([0, 1, 3, 7, 8, 9, 20, 25])
    G = rng.standard_normal((5, len(U)))
    HU = 1e3 * G.T @ G
    H = A.copy()
    H[np.ix_(U, U)] += HU
    f = sim.free
    g = rng.standard_normal(d)[f]
    ref = -scipy.linalg.solve(H[np.ix_(f, f)], g)
    for Hc in (None, (U, HU)):
        dx = sim._newton_step(A, Hc, g)
        want = ref if Hc is not None else -scipy.linalg.solve(A[np.ix_(f, f)], g)
        np.testing.assert_allclose(dx, want, rtol=1e-9, atol=1e-12)
    # the factors are reused while (A, U) hold, and refreshed for another A
    k = sim._schur
    sim._newton_step(A, (U, 2 * HU), g)
    assert sim._schur is k
    sim._newton_step(A + np.eye(d), (U, HU), g)
    assert sim._schur is not k


def test_grouped_elastic_hessian_matches_one_gemm():
    sc = embedded_box_scene()
    red = ReducedElastic(sc.mesh, sc.material, sc.subspace)
    from contact_deform.dynamics.basis import PointBasis

    pb = PointBasis.from_csr(red.G, red.f0, block=9)
    groups = {}
    for e in range(len(pb.cols)):
        groups.setdefault(pb.cols[e].tobytes(), []).append(e)
    q = sc.subspace.rest_state() + 0.002 * np.random.default_rng(2).standard_normal(sc.subspace.n_dof)
    red._groups = None
    _, _, H0 = red.energy_gradient_hessian(q)
    d = red.G.shape[1]
    red._groups = [(np.asarray(es), pb.cols[es[0]][pb.cols[es[0]] < d],
                    np.ascontiguousarray(pb.vals[np.asarray(es)][:, :, pb.cols[es[0]] < d]))
                   for es in groups.values()]
    _, _, H1 = red.energy_gradient_hessian(q)
    np.testing.assert_allclose(H1, H0, rtol=0, atol=1e-12 * np.abs(H0).max())


def test_field_runtime_padded_weights_and_cached_drdz():
    """Weights as csr, padded or dense rows give the same field and dr/dz; dr/dz from the
    first pass's cache equals a gradient pass."""
    torch = pytest.importorskip("torch")
    from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime
    from contact_deform.dynamics.simulator import _padded_rows

    torch.manual_seed(0)
    H = 6
    net = ContactField(FieldConfig(n_handles=H, widths=(16, 16)))
    rng = np.random.default_rng(1)
    W = sp.random(40, H, density=0.4, format="csr", random_state=3)
    F = np.tile(np.eye(3, 4), (H, 1, 1)) + 0.01 * rng.standard_normal((H, 3, 4))
    z = rng.normal(scale=0.02, size=(40, 3))
    for dt in (np.float64, np.float32):
        rt = FieldRuntime(net, dtype=dt)
        rt.prepare(F, np.eye(3), np.zeros(3))
        r0, J0 = rt.evaluate(z, W.astype(dt), grad=True)
        Wi, Wv = _padded_rows(W)
        Wi[Wi == W.shape[1]] = H  # the runtime's padding row
        r1, J1 = rt.evaluate(z, (Wi, Wv.astype(dt)), grad=True)
        tol = 1e-12 if dt == np.float64 else 1e-6
        np.testing.assert_allclose(r1, r0, atol=tol)
        np.testing.assert_allclose(J1, J0, atol=tol)
        # dense rows (Simulator._node_weights below DENSE_WEIGHT_HANDLES handles): the same
        r2, J2 = rt.evaluate(z, np.ascontiguousarray(W.toarray(), dt), grad=True)
        np.testing.assert_allclose(r2, r0, atol=tol)
        np.testing.assert_allclose(J2, J0, atol=tol)
        rt.evaluate(z, (Wi, Wv.astype(dt)), grad=False)
        rows = np.array([3, 0, 17, 39])
        np.testing.assert_allclose(rt.drdz_at(rows), J0[rows], atol=tol)
        gz, gF = rt.vjp(np.ones((40, 3)))  # the padded weights in the backward pass too
        rt.evaluate(z, W.astype(dt), grad=False)
        gz0, gF0 = rt.vjp(np.ones((40, 3)))
        np.testing.assert_allclose(gF, gF0, atol=1e-5)


def test_box_sdf_matches_the_extruded_reference():
    rng = np.random.default_rng(4)
    h = np.array([0.03, 0.02, 0.04])
    p = rng.normal(scale=0.04, size=(5000, 3))
    p[:20] = 0.0  # ties: the first axis of equals, as argmax
    p[20:30] = [0.03, 0.0, 0.0]  # on the surface
    box = Box(h)
    s = np.where(p >= 0, 1.0, -1.0)
    g0 = np.zeros((len(p), 3, 3))
    g0[:, [0, 1, 2], [0, 1, 2]] = s
    phi0, grad0 = _extruded_sdf(np.abs(p) - h, g0)
    phi, grad = box.sdf(p)
    np.testing.assert_allclose(phi, phi0, atol=1e-15)
    np.testing.assert_allclose(grad, grad0, atol=1e-15)


class _AxisField(RadialField):
    """An anisotropic field r = e(z) (z * k): depends on the frame's orientation."""

    frame_identity = False

    def evaluate(self, z, W, grad=False):
        k = np.array([1.0, 0.5, 0.2])
        r, J = super().evaluate(z, W, grad)
        return r * k, (J * k[None, :, None] if grad else None)

    def field_rotation(self, R):
        return np.eye(3) if self.frame_identity else np.asarray(R)


@pytest.mark.parametrize("points", ["nodes", "surface"])
def test_field_frame_rotation_is_used(points):
    """A field in the "translation" frame (features.frame_rotation: world axes) gives the
    same displacement whatever the collider's rotation; in the collider frame it does not."""
    out = {}
    for ident in (True, False):
        fld = _AxisField(amp=0.08, sigma=0.03, reach=0.05)
        fld.frame_identity = ident
        u = []
        for R in (np.eye(3), axis_angle_to_matrix([0.3, -0.2, 0.9])):
            sim, contact, _ = _stage(points, fld, Pose(R, [0.005, -0.004, 0.074]), q_noise=0.0)
            if contact.embed_all is not None:  # nodes: every render point
                u.append(contact.u0_render())
            else:
                v = np.zeros_like(sim.rest_vertices)
                v[contact.active] = contact.x0 - contact.xs0
                u.append(v)
        out[ident] = float(np.abs(u[1] - u[0]).max())
    assert out[True] < 1e-15 and out[False] > 1e-5


def test_field_fades_in_with_the_clearance_and_is_off_beyond_it():
    """SimConfig.field_fade: u = smoothstep((fade - c) / fade) x the field's u, c the clearance
    between the collider and the subspace surface; beyond fade the field is not evaluated."""
    from contact_deform.dynamics.contact import taper

    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.045)
    fade = 0.004
    sc = embedded_box_scene()
    faded = Simulator(sc, {"ball": fld}, cfg(field_fade=fade))
    plain = Simulator(sc, {"ball": fld}, cfg())
    q = faded.q.copy()
    gains = []
    for c in (0.006, 0.0035, 0.002, 0.0005, -0.002):
        pose = Pose(np.eye(3), [0.004, -0.003, 0.06 + 0.02 + c])
        for sim in (faded, plain):
            sim.set_collider_pose("ball", pose)
        a = faded._contact_stage(q, faded.poses, True)
        b = plain._contact_stage(q, plain.poses, True)
        clearance = sc.colliders["ball"].sdf_world(pose, faded.rest_vertices)[0].min()
        g = float(taper(np.array([clearance]), fade, fade)[0][0])
        gains.append(g)
        ub = b.u0_render()
        assert np.abs(ub).max() > 1e-3  # the plain field displaces the surface at every c
        if g == 0.0:
            assert a is None or (a.n_field_points == 0 and not np.any(a.u0_render()))
            assert all(st.field is None for st in (a.stages if a is not None else []))
        else:
            np.testing.assert_allclose(a.u0_render(), g * ub, rtol=0, atol=1e-15)
    assert gains[0] == 0.0 and gains[-1] == 1.0 and 0.0 < gains[1] < gains[2] < gains[3] < 1.0


def test_faded_field_is_not_evaluated_while_the_collider_is_clear():
    """A collider approaching from far: no field points are evaluated until it comes within
    field_fade of the surface; then the field acts (and the step stays ok)."""
    fld = RadialField(amp=0.05, sigma=0.03, reach=0.045)
    sim = Simulator(embedded_box_scene(), {"ball": fld}, cfg(field_fade=0.003))
    seen = []
    for i in range(14):
        c = 0.012 - 0.001 * i  # clearance of the undeformed top face [m]
        sim.set_collider_pose("ball", Pose(np.eye(3), [0.004, -0.003, 0.08 + c]))
        r = sim.step()
        assert r.ok
        seen.append((c, r.field_points, r.max_displacement))
    for c, nf, umax in seen:
        if c > 0.0035:  # clear by more than the fade (plus the surface's sag): off
            assert nf == 0 and umax == 0.0
    assert seen[-1][1] > 0 and seen[-1][2] > 1e-4  # pressing: the field acts


def test_contact_rows_are_found_again_when_the_solve_moves_past_their_margin():
    """SimConfig.contact_margin: with a margin far below the motion of a press, the solve
    moves candidate points past it, the rows are found again at the solution (counted), and
    the press agrees with the one on the full reach_margin rows to within the field's
    linearisation (a few um; the re-solve linearises at the first solution). The ball is
    placed at depth and held: the object keeps moving while the collider's sweep is zero.
    candidate_motion is the exact largest motion of an active point."""
    fld = RadialField(amp=0.02, sigma=0.03, reach=0.045)
    sims = {m: Simulator(embedded_box_scene(), {"ball": fld}, cfg(contact_margin=m))
            for m in (1e-6, 0.0)}
    pose = Pose(np.eye(3), [0.004, -0.003, 0.077])
    for i in range(10):
        out = {}
        for m, sim in sims.items():
            sim.set_collider_pose("ball", pose)
            out[m] = sim.step()
            assert out[m].ok
        assert np.abs(out[1e-6].vertices - out[0.0].vertices).max() < 1e-5
    assert sims[1e-6].stats["contact_resolves"] >= 5 and sims[0.0].stats["contact_resolves"] == 0
    assert out[0.0].contacts["ball"].active
    sim = sims[0.0]
    q = sim.q + 0.002 * np.random.default_rng(5).standard_normal(len(sim.q))
    contact = sim._contact_stage(sim.q.copy(), sim.poses, True)
    nodes = np.zeros((sim.scene.mesh.n_nodes + 1, 3))
    nodes[:-1] = (sim._B_nodes @ q + sim._o_nodes).reshape(-1, 3)
    ref = np.linalg.norm(sim.surface(q)[contact.active] - contact.xs0, axis=1).max()
    assert contact.candidate_motion(nodes) == pytest.approx(ref, rel=1e-12)


def test_contact_margin_grows_with_the_collider_sweep():
    """A stage's margin is contact_margin plus how far the collider moved since the last
    substep (|dt| + |dR|_F radius), at most reach_margin."""
    sim = Simulator(embedded_box_scene(), {"ball": None}, cfg(contact_margin=0.002))
    sim.set_collider_pose("ball", Pose(np.eye(3), [0.004, -0.003, 0.078]))
    for sweep, want in ((0.0, 0.002), (0.005, 0.007), (0.5, 0.02)):
        sim._sweep = {"ball": sweep}
        contact = sim._contact_stage(sim.q.copy(), sim.poses, True)
        assert contact.stages[0].margin == pytest.approx(want) and contact.margin_min == contact.stages[0].margin
    # the sweep of a step: translation plus rotation times the collider's radius
    sim.set_collider_pose("ball", Pose(np.eye(3), [0.004, -0.003, 0.078]))
    sim.step()
    R = axis_angle_to_matrix([0.0, 0.0, 0.1])
    sim.set_collider_pose("ball", Pose(R, [0.004, -0.001, 0.078]))
    sim.step()
    want = 0.002 + np.linalg.norm(R - np.eye(3)) * 0.02
    assert sim._sweep["ball"] == pytest.approx(want)


def test_contact_samples_keep_the_area_and_one_vertex_per_bin():
    """results.contact_samples: about one render vertex per voxel (split by normal octant),
    each carrying its bin's area, so the total area is kept; spacing 0 is every vertex."""
    from contact_deform.dynamics.results import _vertex_areas, contact_samples

    sc = embedded_box_scene((6, 6, 4))
    V, F = np.asarray(sc.surface.vertices), np.asarray(sc.surface.faces)
    a = _vertex_areas(V, F)
    m0, a0 = contact_samples(V, F, a, 0.0)
    assert m0.all() and np.array_equal(a0, a)
    m, am = contact_samples(V, F, a, 0.02)
    assert 0 < m.sum() < len(V) and np.all(am[~m] == 0) and np.all(am[m] > 0)
    assert am.sum() == pytest.approx(a.sum(), rel=1e-12)
    # per voxel: between 1 and 8 kept vertices (one per normal octant present), and the
    # voxel's area is kept exactly
    cell = np.floor((V - V.min(axis=0)) / 0.02).astype(int)
    _, vox = np.unique(cell, axis=0, return_inverse=True)
    vox = vox.ravel()
    kept = np.bincount(vox, weights=m.astype(float))
    assert kept.min() >= 1 and kept.max() <= 8
    np.testing.assert_allclose(np.bincount(vox, weights=am), np.bincount(vox, weights=a), rtol=1e-12)
    # a plate thinner than a voxel: its two sides share voxels but keep a vertex each
    plate = boundary_surface(box_tet_mesh(np.array([0.0, 0.0, 0.0]), np.array([0.08, 0.08, 0.006]),
                                          (8, 8, 1)))
    Vp, Fp = np.asarray(plate.vertices), np.asarray(plate.faces)
    ap = _vertex_areas(Vp, Fp)
    mp, amp = contact_samples(Vp, Fp, ap, 0.02)
    for side in (Vp[:, 2] > 0.003, Vp[:, 2] < 0.003):
        assert mp[side].sum() >= 16 and amp[side].sum() == pytest.approx(ap[side].sum(), rel=0.2)
    top = V[:, 2] > V[:, 2].max() - 1e-9
    assert (m & top).any() and (m & (V[:, 2] < 1e-9)).any()
    # the simulator uses them for the default path's contact rows only
    sim = Simulator(sc, {"ball": None}, cfg(contact_spacing=0.02))
    sim.set_collider_pose("ball", Pose(np.eye(3), [0.004, -0.003, 0.075]))
    contact = sim._contact_stage(sim.q.copy(), sim.poses, True)
    assert sim.contact_mask[contact.active].all() and len(contact.active) > 0
    np.testing.assert_allclose(contact.k_a, sim.config.contact_stiffness * sim.contact_areas[contact.active])


def test_use_fields_off_steps_as_a_simulator_without_fields():
    """SimConfig.use_fields false: the learned fields are not evaluated; the step is the one
    of a simulator without them (bit for bit), and it is not counted as a fallback."""
    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5, reach=0.045)
    sc = embedded_box_scene()
    off = Simulator(sc, {"ball": fld}, cfg(use_fields=False))
    none = Simulator(sc, {"ball": None}, cfg())
    on = Simulator(sc, {"ball": fld}, cfg())
    for k in range(12):
        pose = Pose(np.eye(3), [0.004, -0.003, 0.085 - 0.0015 * k])
        for sim in (off, none, on):
            sim.set_collider_pose("ball", pose)
        a, b, c = off.step(), none.step(), on.step()
        np.testing.assert_array_equal(a.vertices, b.vertices)
        assert a.field_points == 0 and not a.fallback and a.ok
    assert np.abs(c.vertices - a.vertices).max() > 1e-3  # the field displaces when it is on
    assert c.field_points > 0 and off.stats["fallback"] == 0


def test_node_weights_are_dense_rows_for_few_handles_and_padded_for_many(monkeypatch):
    """Simulator._node_weights: dense (m, H) rows in the runtime's dtype up to
    DENSE_WEIGHT_HANDLES handles, padded (idx, val) rows above; both the subspace's weights."""
    from contact_deform.dynamics import simulator as S

    sc = embedded_box_scene()
    sim = Simulator(sc, {"ball": None}, cfg())
    fld = SimpleNamespace(accepts_padded_weights=True, dtype=np.float32)
    idx = np.array([5, 0, 3])
    Wd = sim._node_weights(fld, idx)
    ref = sc.subspace.weights.toarray()[idx]
    assert isinstance(Wd, np.ndarray) and Wd.dtype == np.float32 and Wd.shape == ref.shape
    np.testing.assert_allclose(Wd, ref, atol=1e-7)
    monkeypatch.setattr(S, "DENSE_WEIGHT_HANDLES", 0)
    Wi, Wv = sim._node_weights(fld, idx)
    back = np.zeros((3, sc.subspace.n_handles + 1))
    np.add.at(back, (np.arange(3)[:, None], Wi), Wv)
    np.testing.assert_allclose(back[:, :-1], ref, atol=1e-7)


@pytest.mark.parametrize("points", ["nodes", "surface"])
def test_contact_frame_field_is_prepared_in_the_frame_of_the_predicted_surface(points):
    """A "contact" frame field (features.contact_frame) gets, each substep, the frame built
    from the subspace surface nodes at the predicted state, whichever face it presses."""
    import torch

    from contact_deform.field.features import Normalisation, surface_contact_frame
    from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime

    torch.manual_seed(0)
    nrm = Normalisation(np.zeros(3), np.full(3, 0.02), np.zeros((8, 12)), np.ones((8, 12)),
                        np.full(3, 0.002))
    up = np.array([0.0, 0.0, 1.0])
    rt = FieldRuntime(ContactField(FieldConfig(8, (8, 8)), nrm), dtype=np.float64,
                      meta={"frame": "contact", "frame_up": up.tolist(), "reach": 0.04,
                            "max_displacement": 0.004})
    seen = []
    prepare = rt.prepare
    rt.prepare = lambda F, R, t: (seen.append(np.array(R)), prepare(F, R, t))[1]
    # into the top face and into the +x face, the sphere turned arbitrarily
    # (above points where the node grid is symmetric, so e3 is the normal itself), and off them
    for t, e3, tol in (([0.0, 0.0, 0.076], [0.0, 0.0, -1.0], 1e-9), ([0.056, 0.0, 0.03], [-1.0, 0, 0], 1e-9),
                       ([0.005, -0.004, 0.076], [0.0, 0.0, -1.0], 0.1)):
        pose = Pose(axis_angle_to_matrix([0.2, 0.1, 0.4]), t)
        sim, contact, q = _stage(points, rt, pose, q_noise=0.0 if tol < 1e-3 else 0.001)
        st = contact.stages[0]
        nodes = (sim._B_nodes @ q + sim._o_nodes).reshape(-1, 3)
        ref = surface_contact_frame(sim.scene.colliders["ball"], pose.R, pose.t,
                                    nodes[sim.scene.mesh.surface_nodes], up)
        np.testing.assert_allclose(st.Rf, ref, atol=1e-12)
        np.testing.assert_allclose(seen[-1], ref, atol=1e-12)
        np.testing.assert_allclose(st.field_R, ref, atol=1e-12)
        assert st.Rf[:, 2] @ np.array(e3) > 1.0 - tol  # minus the face's outward normal


@pytest.mark.parametrize("points", ["nodes", "surface"])
def test_depth_input_field_is_prepared_with_the_press_depth_of_the_predicted_surface(points):
    """A field with the depth input (FieldConfig.depth_input) gets, each substep, the press
    depth of the collider into the subspace surface nodes at the predicted state."""
    import torch

    from contact_deform.field.features import Normalisation, press_depth
    from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime

    torch.manual_seed(0)
    nrm = Normalisation(np.array([0, 0, 0, 0.01]), np.array([0.02, 0.02, 0.02, 0.005]),
                        np.zeros((8, 12)), np.ones((8, 12)), np.full(3, 0.002))
    rt = FieldRuntime(ContactField(FieldConfig(8, (8, 8), depth_input=True), nrm),
                      dtype=np.float64, meta={"reach": 0.04, "max_displacement": 0.004})
    seen = []
    prepare = rt.prepare
    rt.prepare = lambda F, R, t, depth=None: (seen.append(depth), prepare(F, R, t, depth))[1]
    for t in ([0.0, 0.0, 0.076], [0.056, 0.0, 0.03], [0.005, -0.004, 0.074]):
        pose = Pose(axis_angle_to_matrix([0.2, 0.1, 0.4]), t)
        sim, contact, q = _stage(points, rt, pose)
        nodes = (sim._B_nodes @ q + sim._o_nodes).reshape(-1, 3)
        ref = press_depth(sim.scene.colliders["ball"], pose.R, pose.t,
                          nodes[sim.scene.mesh.surface_nodes])
        assert ref > 0.0  # the ball is pressed in
        assert seen[-1] == pytest.approx(ref, abs=1e-12)
        assert rt.depth == pytest.approx(ref, abs=1e-12)


@pytest.mark.parametrize("points", ["nodes", "surface"])
def test_direction_input_field_is_prepared_with_the_contact_direction_of_the_predicted_surface(points):
    """A field with the direction input (FieldConfig.direction_input) gets, each substep, the
    press depth and the contact direction (features.field_direction) of the collider against
    the subspace surface nodes at the predicted state, in its frame (the collider's: R^T e)."""
    import torch

    from contact_deform.field.features import Normalisation, field_direction
    from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime

    torch.manual_seed(0)
    nrm = Normalisation(np.array([0, 0, 0, 0.01, 0, 0, 0]),
                        np.array([0.02, 0.02, 0.02, 0.005, 0.5, 0.5, 0.5]),
                        np.zeros((8, 12)), np.ones((8, 12)), np.full(3, 0.002))
    rt = FieldRuntime(ContactField(FieldConfig(8, (8, 8), depth_input=True, direction_input=True),
                                   nrm), dtype=np.float64,
                      meta={"reach": 0.04, "max_displacement": 0.004})
    seen = []
    prepare = rt.prepare
    rt.prepare = lambda F, R, t, depth=None, direction=None: (
        seen.append((depth, direction)), prepare(F, R, t, depth, direction))[1]
    for t in ([0.0, 0.0, 0.076], [0.056, 0.0, 0.03], [0.005, -0.004, 0.074]):
        pose = Pose(axis_angle_to_matrix([0.2, 0.1, 0.4]), t)
        sim, contact, q = _stage(points, rt, pose)
        nodes = (sim._B_nodes @ q + sim._o_nodes).reshape(-1, 3)
        depth, e = field_direction(sim.scene.colliders["ball"], pose.R, pose.t,
                                   nodes[sim.scene.mesh.surface_nodes])
        assert depth > 0.0 and abs(np.linalg.norm(e) - 1.0) < 1e-12
        assert seen[-1][0] == pytest.approx(depth, abs=1e-12)
        np.testing.assert_allclose(seen[-1][1], e @ pose.R, atol=1e-12)
        np.testing.assert_allclose(rt.direction, e @ pose.R, atol=1e-12)
