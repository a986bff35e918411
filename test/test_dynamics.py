"""Runtime subspace dynamics (contact_deform.dynamics): gradients against finite differences,
energy behaviour of the integrator, culling tolerance, recovery, skeleton springs, and a
pressed trajectory against quasi-static full FEM."""
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

from contact_deform.colliders import Sphere
from contact_deform.dynamics.contact import (ColliderStage, RadialField, SurfaceContact,
                                             taper, taper_scalar)
from contact_deform.dynamics.reduced import ReducedElastic
from contact_deform.dynamics.simulator import SimConfig, Simulator, StepResult
from contact_deform.fem.elastic import ElasticModel
from contact_deform.fem.material import Material
from contact_deform.geometry import Pose, axis_angle_to_matrix
from contact_deform.mesh import box_tet_mesh, boundary_surface
from contact_deform.subspace.base import POINT, LinearSubspace


def box_scene(shape=(4, 4, 3), anchored=True, young=2e4):
    """A 8 x 8 x 6 cm block with 8 corner point handles (trilinear weights: a partition of
    unity with linear precision); the bottom four anchored."""
    lo, hi = np.array([-0.04, -0.04, 0.0]), np.array([0.04, 0.04, 0.06])
    mesh = box_tet_mesh(lo, hi, shape)
    s = (mesh.nodes - lo) / (hi - lo)
    corners = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], float)
    W = np.prod(np.where(corners[None], s[:, None], 1 - s[:, None]), axis=2)  # (n, 8)
    sub = LinearSubspace(mesh.nodes, np.full(8, POINT), lo + corners * (hi - lo),
                         sp.csr_matrix(W), fixed=(corners[:, 2] == 0) & anchored)
    surf = boundary_surface(mesh)
    scene = SimpleNamespace(name="box", mesh=mesh, surface=surf,
                            material=Material(young, 0.4, 1000.0), subspace=sub,
                            skeleton=None, colliders={"ball": Sphere(0.02), "ball2": Sphere(0.015)},
                            fixed_nodes=np.zeros(0, np.int64))
    scene.render_weights = lambda: sp.csr_matrix(surf.embed @ sub.weights)
    return scene


def cfg(**kw):
    base = dict(cubature_elements=0, field_linearised=False, contact_hessian_rows=0, gravity=(0.0, 0.0, 0.0), substeps=1, newton_iterations=6,
                elastic_hessian_every=1, contact_stiffness=2e6, reach=0.03, taper_width=0.008)
    base.update(kw)
    return SimConfig(**base)


def test_taper_is_c1_and_bounded():
    d = np.linspace(0.0, 0.05, 2001)
    s, ds = taper(d, 0.03, 0.01)
    assert s[0] == 1.0 and s[-1] == 0.0 and np.all((s >= 0) & (s <= 1))
    num = np.gradient(s, d)
    assert np.max(np.abs(num - ds)) < 2e-2 * np.max(np.abs(ds))
    # the scalar form (the fade-in gain) is the same function, also at +-inf
    assert max(abs(taper_scalar(float(x), 0.03, 0.01) - y) for x, y in zip(d, s)) < 1e-15
    assert taper_scalar(np.inf, 0.03, 0.01) == 0.0 and taper_scalar(-np.inf, 0.03, 0.01) == 1.0


def test_reduced_elastic_gradient_hessian_fd_and_rigid_invariance():
    sc = box_scene(anchored=False)
    red = ReducedElastic(sc.mesh, sc.material, sc.subspace)
    rng = np.random.default_rng(1)
    q = sc.subspace.rest_state() + 0.004 * rng.standard_normal(sc.subspace.n_dof)
    E, g, H = red.energy_gradient_hessian(q, project=False)
    # the reduced energy equals the full FEM energy of x = B q + o
    full = ElasticModel(sc.mesh, sc.material).energy(sc.subspace.deform(q))
    assert abs(E - full) <= 1e-10 * abs(full)
    dq = rng.standard_normal(len(q)) * 1e-7
    fd = (red.energy(q + dq) - red.energy(q - dq)) / 2
    assert abs(fd - g @ dq) <= 1e-6 * abs(g @ dq)
    fdg = (red.energy_gradient(q + dq)[1] - red.energy_gradient(q - dq)[1]) / 2
    assert np.linalg.norm(fdg - H @ dq) <= 1e-5 * np.linalg.norm(H @ dq)
    # a rigid motion of every handle costs nothing
    R = axis_angle_to_matrix([0.3, -0.2, 0.5])
    F = sc.subspace.frames(sc.subspace.rest_state())
    F[:, :, 3] = F[:, :, 3] @ R.T + [0.01, 0.02, -0.03]
    assert abs(red.energy(sc.subspace.state_from_frames(F))) < 1e-12 * full + 1e-14


def test_cubature_matches_full_energy_and_forces():
    sc = box_scene(shape=(6, 6, 4), anchored=False)
    red, res = ReducedElastic.with_cubature(sc.mesh, sc.material, sc.subspace, 60, seed=0)
    full = ReducedElastic(sc.mesh, sc.material, sc.subspace)
    assert len(res.elements) <= 60 and np.all(res.weights > 0)
    rng = np.random.default_rng(5)
    q = sc.subspace.rest_state() + 0.003 * rng.standard_normal(sc.subspace.n_dof)
    Ec, gc = red.energy_gradient(q)
    Ef, gf = full.energy_gradient(q)
    assert abs(Ec - Ef) < 0.05 * Ef
    assert np.linalg.norm(gc - gf) < 0.1 * np.linalg.norm(gf)


def _stage_setup(field, depth=0.006):
    sc = box_scene()
    sim = Simulator(sc, {"ball": field}, cfg())
    pose = Pose(axis_angle_to_matrix([0.2, 0.1, 0.4]), [0.005, -0.004, 0.06 + 0.02 - depth])
    sim.set_collider_pose("ball", pose)
    sim._prev_poses = dict(sim.poses)
    rng = np.random.default_rng(3)
    q = sim.q + 0.001 * rng.standard_normal(len(sim.q))
    contact = sim._contact_stage(q, sim.poses, True)
    assert contact is not None
    return sim, contact, q


@pytest.mark.parametrize("kind", ["radial", "network"])
def test_contact_energy_gradient_through_field_fd(kind):
    if kind == "radial":
        fld = RadialField(amp=0.08, sigma=0.03, gain=0.5)
    else:
        torch = pytest.importorskip("torch")
        from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime

        torch.manual_seed(0)
        net = ContactField(FieldConfig(n_handles=8, widths=(16, 16)))
        with torch.no_grad():
            net.out.weight.mul_(0.02)  # displacements of a few mm
            net.out.bias.zero_()
        fld = FieldRuntime(net, dtype=np.float64)
    sim, contact, q = _stage_setup(fld)
    E, g, H = contact.energy(q, grad=True)
    assert E > 0 and contact.n_field_points > 0
    rng = np.random.default_rng(7)
    for _ in range(3):  # central differences, step 1e-5 m (the network may run in float32)
        dq = rng.standard_normal(len(q)) * 1e-5
        fd = (contact.energy(q + dq) - contact.energy(q - dq)) / 2
        assert abs(fd - g @ dq) <= 1e-4 * abs(fd)
    # the Gauss-Newton Hessian is symmetric positive semi-definite
    assert np.allclose(H, H.T, atol=1e-9 * np.abs(H).max())
    assert np.linalg.eigvalsh(H).min() > -1e-8 * np.abs(H).max()


def test_energy_bounded_without_damping_and_contact():
    """Backward Euler is dissipative for these energies: E_kin + E_el never grows.
    With a small step the dissipation is small too (a near-conserving check)."""
    sc = box_scene(young=1e4)
    for dt, n, max_loss in ((1 / 90, 600, 1.0), (2e-4, 100, 0.12)):
        sim = Simulator(sc, None, cfg(dt=dt, damping_mass=0.0, damping_stiffness=0.0,
                                      newton_iterations=10, newton_tolerance=1e-14))
        v = np.zeros(len(sim.q))
        v[sim.free] = 0.05 * np.random.default_rng(0).standard_normal(int(sim.free.sum()))
        sim.v = v
        E = []
        for _ in range(n):
            r = sim.step()
            assert r.ok
            E.append(sim.kinetic_energy() + sim.elastic_energy())
        E = np.asarray(E)
        assert np.max(np.diff(E)) <= 1e-7 * E[0]  # no growth, step by step (to round-off)
        print(f"dt={dt:.2g}: energy {E[0]:.3e} -> {E[-1]:.3e} J over {n} steps")
        assert 1 - E[-1] / E[0] <= max_loss


def test_culling_changes_result_less_than_tolerance():
    """Skipped colliders and points change the surface by < 0.05 mm where the field has
    decayed to < 1e-6 m at the reach (here: RadialField, sigma 8 mm, reach 40 mm)."""
    sc = box_scene()
    fld = RadialField(amp=0.15, sigma=0.008)
    out = {}
    for culling in (True, False):
        sim = Simulator(sc, {"ball": fld, "ball2": RadialField(0.15, 0.008)},
                        cfg(culling=culling, reach=0.04, taper_width=0.01))
        sim.set_collider_pose("ball2", Pose(np.eye(3), [0.5, 0.0, 0.03]))  # far away
        traj = []
        for i in range(30):
            sim.set_collider_pose("ball", Pose(np.eye(3), [0.0, 0.0, 0.08 - 0.008 * min(i, 10) / 10]))
            r = sim.step()
            traj.append(r.vertices)
        out[culling] = (np.asarray(traj), r)
    diff = np.abs(out[True][0] - out[False][0]).max()
    assert diff < 5e-5
    assert out[True][1].field_points < out[False][1].field_points
    assert out[True][1].contacts["ball"].active


def test_two_collider_pinch_forces_oppose():
    sc = box_scene(shape=(6, 6, 4), anchored=False)
    sim = Simulator(sc, {"ball": RadialField(0.05, 0.02), "ball2": RadialField(0.05, 0.015)},
                    cfg(tether_frequency=5.0))
    for i in range(40):
        d = 0.006 * min(i, 20) / 20
        sim.set_collider_pose("ball", Pose(np.eye(3), [-0.04 - 0.02 + d, 0.0, 0.03]))
        sim.set_collider_pose("ball2", Pose(np.eye(3), [0.04 + 0.015 - d, 0.0, 0.03]))
        r = sim.step()
        assert r.ok
    fa, fb = r.contacts["ball"].force, r.contacts["ball2"].force
    assert r.contacts["ball"].active and r.contacts["ball2"].active
    assert fa[0] > 0 and fb[0] < 0  # each pushes the block away from itself
    assert abs(fa[0] + fb[0]) < 0.35 * abs(fa[0])  # nearly balanced pinch
    assert np.all(np.isfinite(r.vertices))


class _NanField(RadialField):
    def evaluate(self, z, W, grad=False):
        r, d = super().evaluate(z, W, grad)
        return r * np.nan, (None if d is None else d * np.nan)


def test_failed_step_falls_back_and_is_counted():
    sc = box_scene()
    sim = Simulator(sc, {"ball": _NanField(0.05, 0.02)}, cfg())
    sim.set_collider_pose("ball", Pose(np.eye(3), [0.0, 0.0, 0.075]))
    r = sim.step()
    assert isinstance(r, StepResult)
    assert r.ok and r.fallback and np.all(np.isfinite(r.vertices))
    assert sim.stats["fallback"] == 1 and r.contacts["ball"].active


def test_rigid_fall_under_gravity_matches_free_fall():
    """An unanchored block with no contact falls like a point mass: the mean z after n
    backward-Euler steps equals -g sum_k k h^2 (the discrete solution)."""
    sc = box_scene(anchored=False)
    h, n = 0.01, 20
    sim = Simulator(sc, None, cfg(dt=h, gravity=(0.0, 0.0, -9.81), damping_mass=0.0,
                                  damping_stiffness=0.0))
    for _ in range(n):
        sim.step()
    dz = (sim.vertices - sim.rest_vertices)[:, 2].mean()
    expect = -9.81 * h * h * n * (n + 1) / 2
    assert abs(dz - expect) < 1e-6 + 1e-3 * abs(expect)


def test_pressed_trajectory_against_quasistatic_full_fem():
    """A slowly pressed sphere (heavily damped, quasi-static) against the full FEM at the
    same depth and penalty: the subspace-only result, the reference error of the method."""
    solver = pytest.importorskip("contact_deform.fem.solver")
    sc = box_scene(shape=(4, 4, 3), young=2e4)
    k = 3e6
    sim = Simulator(sc, None, cfg(contact_stiffness=k, damping_mass=40.0, dt=0.02))
    errs, forces = [], []
    for depth in (0.003, 0.006):
        pose = Pose(np.eye(3), [0.0, 0.0, 0.06 + 0.02 - depth])
        for _ in range(60):
            sim.set_collider_pose("ball", pose)
            r = sim.step()
        fem = solver.solve_full(sc.mesh, sc.material, sc.colliders["ball"], pose,
                                fixed_nodes=np.flatnonzero(sc.mesh.nodes[:, 2] < 1e-9),
                                settings=solver.SolverSettings(penalty=k, load_steps=2))
        xs = sc.surface.embed @ fem.x
        u_fem = xs - sim.rest_vertices
        u_sim = r.vertices - sim.rest_vertices
        errs.append(np.linalg.norm(u_sim - u_fem) / np.linalg.norm(u_fem))
        forces.append((r.contacts["ball"].force[2], fem.force[2]))
    print("pressed trajectory vs full FEM: rel. surface error", errs, "force z (sim, fem)", forces)
    for (fs, ff), e in zip(forces, errs):
        assert fs < 0 and ff < 0 and 0.3 < fs / ff < 3.0  # pushed down, like the FEM
        assert e < 2.0  # subspace only: the coarse 8-handle block cannot dent (reported)


def test_linearised_field_matches_exact_gradient_at_the_first_iterate():
    """With ``field_linearised`` the field runs once per substep; at that state the energy and
    gradient equal the exact ones, and the linearised energy's gradient matches its FD."""
    fld = RadialField(amp=0.08, sigma=0.03, gain=0.5)
    sc = box_scene()
    out = {}
    for lin in (False, True):
        sim = Simulator(sc, {"ball": fld}, cfg(field_linearised=lin, reach_margin=0.05))
        pose = Pose(axis_angle_to_matrix([0.2, 0.1, 0.4]), [0.005, -0.004, 0.074])
        sim.set_collider_pose("ball", pose)
        q = sim.q + 0.001 * np.random.default_rng(3).standard_normal(len(sim.q))
        contact = sim._contact_stage(q, sim.poses, True)
        out[lin] = (contact, contact.energy(q, grad=True))
    (E0, g0, H0), (E1, g1, H1) = out[False][1], out[True][1]
    assert abs(E1 - E0) <= 1e-12 * E0 and np.allclose(g1, g0, rtol=1e-9, atol=1e-12 * np.abs(g0).max())
    contact = out[True][0]
    dq = np.random.default_rng(4).standard_normal(len(q)) * 1e-6
    fd = (contact.energy(q + dq) - contact.energy(q - dq)) / 2
    assert abs(fd - g1 @ dq) <= 1e-5 * abs(fd)


@pytest.mark.parametrize("kinematic", [False, True])
def test_skeleton_bones_follow_joint_targets(kinematic):
    scenes = pytest.importorskip("contact_deform.scenes")
    sc = scenes.build_scene("hand", "small")
    sim = Simulator(sc, None, SimConfig.load(scene="hand").replace(
        kinematic_bones=kinematic, cubature_elements=60))
    names = sim.joint_names
    assert len(names) == sc.skeleton.n_dofs and "index_mcp_flex" in names
    targets = {"index_mcp_flex": 0.6, "index_pip_flex": 0.5, "wrist_flex": 0.2}
    assert sim.set_joint_targets({**targets, "not_a_joint": 1.0}) == ["not_a_joint"]
    for _ in range(60):
        r = sim.step()
        assert r.ok
    ang = np.zeros(len(names))
    for n, v in targets.items():
        ang[names.index(n)] = v
    F = sc.skeleton.fk(ang)
    got = sim.subspace.frames(sim.q)[: len(F)]
    err = np.abs(got[:, :, 3] - F[:, :, 3]).max()
    if kinematic:
        assert err < 1e-12
    else:  # stiff springs: within 2 mm after 60 frames, and visibly moved
        assert err < 2e-3
    moved = np.abs(r.vertices - sim.rest_vertices).max()
    assert moved > 0.02


def test_reduced_fast_terms_match_fem_law():
    """The reduced model's own psi / P (explicit cofactors) equal fem.elastic's law."""
    sc = box_scene(anchored=False)
    red = ReducedElastic(sc.mesh, sc.material, sc.subspace)
    F = np.eye(3) + 0.3 * np.random.default_rng(2).standard_normal((50, 3, 3))
    psi, P = red._psi_P(F, True)
    psi0, P0, _ = red.model.law.terms(F, hessian=False)
    assert np.allclose(psi, psi0, rtol=1e-12, atol=1e-9) and np.allclose(P, P0.reshape(-1, 9), rtol=1e-12, atol=1e-9)


def test_non_finite_inputs_are_rejected_and_state_kept():
    from contact_deform.errors import ConfigError

    sc = box_scene()
    sim = Simulator(sc, None, cfg())
    good = Pose(np.eye(3), [0.0, 0.0, 0.075])
    sim.set_collider_pose("ball", good)
    with pytest.raises(ConfigError, match="finite"):
        sim.set_collider_pose("ball", Pose(np.eye(3), [np.nan, 0.0, 0.0]))
    with pytest.raises(ConfigError, match="unknown collider"):
        sim.set_collider_pose("nope", good)
    r = sim.step()
    assert r.ok and r.contacts["ball"].active and np.all(np.isfinite(r.vertices))


def test_tet_node_fields_run_only_on_the_nodes_the_render_surface_uses(tmp_path):
    """The small duck's render surface is embedded in 376 of its 423 tet nodes: the field
    runs on those within reach only, and the surface is the same (to float32 rounding of
    the network) as with the field on every node in reach, in lock-step along the driver's
    press."""
    from contact_deform import bench
    from contact_deform.dynamics.fields import load_fields
    from contact_deform.ros.driver import collider_pose
    from contact_deform.scenes import build_scene

    sc = build_scene("duck", "small")
    paths = {"sphere": bench.untrained_checkpoint(sc, "sphere", tmp_path / "s.pt", seed=1)}
    conf = SimConfig.load(scene="duck").replace(cubature_elements=60)
    sims = [Simulator(sc, load_fields(sc, paths), conf) for _ in range(2)]
    used = sims[0]._emb_nodes
    assert used.shape == (sc.mesh.n_nodes,) and 0 < used.sum() < sc.mesh.n_nodes
    rows = sims[0]._emb_idx[sims[0]._emb_w != 0]
    np.testing.assert_array_equal(np.flatnonzero(used), np.unique(rows))
    sims[1]._emb_nodes = np.ones_like(used)  # the field on every node in reach
    worst, fewer = 0.0, 0
    for i in range(60):
        res = []
        for sim in sims:
            p, q = collider_pose("duck", "sphere", 0.4 + 0.02 * i)
            sim.set_collider_pose("sphere", Pose.from_quat(p, q))
            res.append(sim.step())
        a, b = res
        assert a.ok and b.ok
        assert a.field_points <= b.field_points
        fewer += a.field_points < b.field_points
        worst = max(worst, float(np.abs(a.vertices - b.vertices).max()))
    assert fewer >= 10
    assert worst < 1e-8, worst


def test_elastic_hessian_refreshed_ahead_between_frames():
    """Simulator.refresh_ahead (the node's idle-time work): run after every frame, it does
    the refresh every elastic_hessian_every-th substep is due for, so the steps do none of
    their own (after the first); the pressed small hand moves as with inline refreshes,
    within 1 um (both are lagged Hessians of the modified Newton)."""
    from contact_deform.dynamics import reduced
    from contact_deform.ros.driver import collider_pose

    sims = [Simulator.from_scene_name("hand", "small", models=None) for _ in range(2)]
    every = sims[0].config.elastic_hessian_every
    assert every > 1
    calls = [0]
    orig = reduced.ReducedElastic.energy_gradient_hessian

    def counted(self, *a, **kw):
        calls[0] += 1
        return orig(self, *a, **kw)

    inline, ahead, worst, pressed = [0, 0], 0, 0.0, 0
    reduced.ReducedElastic.energy_gradient_hessian = counted
    try:
        for i in range(120):
            res = []
            for k, sim in enumerate(sims):
                for c in ("cube", "sphere"):
                    p, q = collider_pose("hand", c, i * sim.config.dt)
                    sim.set_collider_pose(c, Pose.from_quat(p, q))
                n0 = calls[0]
                res.append(sim.step())
                inline[k] += calls[0] - n0
                if k == 1:
                    ahead += sim.refresh_ahead()
            assert res[0].ok and res[1].ok
            pressed += any(ci.active for ci in res[0].contacts.values())
            worst = max(worst, float(np.abs(res[0].vertices - res[1].vertices).max()))
    finally:
        reduced.ReducedElastic.energy_gradient_hessian = orig
    assert pressed >= 30
    assert inline[1] == 1  # the first step's (no Hessian yet); every later one ran ahead
    assert abs(ahead - (inline[0] - 1)) <= 1 and ahead >= 120 // every - 2
    assert worst < 1e-6, worst
