"""The contact field: features, folded fast path, gradients, checkpoints, sample files."""
import json
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from contact_deform.errors import CheckpointError, DataError
from contact_deform.field.checkpoint import load_field, load_model, save_checkpoint
from contact_deform.field.data import SampleSet, append_failed, write_meta, write_sample
from contact_deform.field.features import Normalisation, relative_frames, relative_frames_grad
from contact_deform.field.model import ContactField, FieldConfig, FieldRuntime
from contact_deform.geometry import axis_angle_to_matrix
from contact_deform.mesh import box_tet_mesh
from contact_deform.subspace.base import LinearSubspace

torch.set_num_threads(1)


def toy_subspace(kinds=(0, 1, 0, 1, 0), shape=(4, 2, 2), keep=3, seed=0):
    """A box mesh with a few point / frame handles and normalised Gaussian weights, top-k sparse."""
    rng = np.random.default_rng(seed)
    mesh = box_tet_mesh([0, 0, 0], [0.2, 0.1, 0.1], shape)
    X = mesh.nodes
    c = X[rng.choice(len(X), len(kinds), replace=False)]
    w = np.exp(-((X[:, None] - c[None]) ** 2).sum(-1) / 0.005)
    w[w < np.sort(w, 1)[:, -keep][:, None]] = 0
    w /= w.sum(1, keepdims=True)
    return mesh, LinearSubspace(X, np.array(kinds), c, sp.csr_matrix(w))


def random_field(H, sparse, widths=(16, 12), seed=0):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    nrm = Normalisation(rng.normal(size=3) * 0.1, rng.uniform(0.05, 0.2, 3),
                        rng.normal(size=(H, 12)), rng.uniform(0.5, 2, (H, 12)),
                        np.array([0.01, 0.02, 0.03]))
    m = ContactField(FieldConfig(H, widths, sparse=sparse), nrm)
    with torch.no_grad():  # larger weights: a strongly nonlinear field for the gradient checks
        for p in m.parameters():
            p.mul_(3.0)
    return m


def pose(seed=1):
    rng = np.random.default_rng(seed)
    return axis_angle_to_matrix(rng.normal(size=3)), rng.normal(size=3) * 0.1


def test_relative_frames_is_inverse_collider_transform_times_handle_frame():
    rng = np.random.default_rng(2)
    F = rng.normal(size=(4, 3, 4))
    R, t = pose()
    Tc = np.eye(4)
    Tc[:3, :3], Tc[:3, 3] = R, t
    Fh = np.concatenate([F, np.tile([0, 0, 0, 1.0], (4, 1, 1))], axis=1)
    ref = (np.linalg.inv(Tc) @ Fh)[:, :3]  # (H, 3, 4) Eq. 3
    rel = relative_frames(F, R, t)
    np.testing.assert_allclose(rel[:, :9].reshape(-1, 3, 3), ref[:, :, :3], atol=1e-12)
    np.testing.assert_allclose(rel[:, 9:], ref[:, :, 3], atol=1e-12)
    # the adjoint map
    g = rng.normal(size=(4, 12))
    dF = rng.normal(size=F.shape)
    lhs = np.sum(g * (relative_frames(F + dF, R, t) - relative_frames(F, R, t)))
    assert np.sum(relative_frames_grad(g, R) * dF) == pytest.approx(lhs, rel=1e-10)


@pytest.mark.parametrize("sparse", [True, False])
def test_folded_fast_path_equals_plain_dense_forward(sparse):
    mesh, sub = toy_subspace()
    m = random_field(sub.n_handles, sparse)
    rng = np.random.default_rng(3)
    q = sub.rest_state() + rng.normal(size=sub.n_dof) * 0.02
    R, t = pose()
    z = (sub.deform(q) - t) @ R
    rel = relative_frames(sub.frames(q), R, t)
    with torch.no_grad():
        ref64 = m.double()(torch.tensor(z), torch.tensor(rel), torch.tensor(sub.weights.toarray())).numpy()
        m.float()
    assert np.abs(ref64).max() > 1e-3  # a real, non-trivial output
    rt = FieldRuntime(m, dtype=np.float64)
    rt.prepare(sub.frames(q), R, t)
    r, _ = rt.evaluate(z, sub.weights)
    np.testing.assert_allclose(r, ref64, atol=1e-6 * np.abs(ref64).max(), rtol=0)
    # float32 runtime: same to single precision
    rt32 = FieldRuntime(m, dtype=np.float32)
    rt32.prepare(sub.frames(q), R, t)
    r32, _ = rt32.evaluate(z, sub.weights)
    assert r32.dtype == np.float32
    np.testing.assert_allclose(r32, ref64, atol=1e-5 * np.abs(ref64).max(), rtol=0)


@pytest.mark.parametrize("sparse", [True, False])
def test_gradients_match_finite_differences(sparse):
    mesh, sub = toy_subspace()
    rt = FieldRuntime(random_field(sub.n_handles, sparse), dtype=np.float64)
    rng = np.random.default_rng(4)
    q = sub.rest_state() + rng.normal(size=sub.n_dof) * 0.02
    R, t = pose()

    def f(q, grad=False):
        z = (sub.deform(q) - t) @ R
        rt.prepare(sub.frames(q), R, t)
        return rt.evaluate(z, sub.weights, grad=grad)

    eps = 1e-6
    r, drdz = f(q, grad=True)
    z = (sub.deform(q) - t) @ R
    fd = np.stack([(rt.evaluate(z + eps * e, sub.weights)[0] - rt.evaluate(z - eps * e, sub.weights)[0])
                   / (2 * eps) for e in np.eye(3)], axis=-1)
    assert np.abs(drdz).max() > 0.05
    np.testing.assert_allclose(drdz, fd, atol=1e-7 * np.abs(fd).max() + 1e-9)
    # dr/dq, through z and through the relative handle frames
    Jfd = np.stack([(f(q + eps * e)[0] - f(q - eps * e)[0]) / (2 * eps) for e in np.eye(sub.n_dof)], -1)
    f(q)
    J = rt.jacobian_q(sub.basis, sub)
    np.testing.assert_allclose(J, Jfd, atol=1e-7 * np.abs(Jfd).max())
    v = rng.normal(size=r.shape)
    g = rt.grad_q(v, sub.basis, sub)
    np.testing.assert_allclose(g, np.einsum("kc,kcd->d", v, Jfd), atol=1e-7 * np.abs(g).max())
    # the feature part is not negligible (it is what W(X) sparsifies)
    Jz_only = np.einsum("kab,kbd->kad", drdz @ R.T, sub.basis.toarray().reshape(len(r), 3, -1))
    assert np.abs(J - Jz_only).max() > 1e-3 * np.abs(J).max()


def test_sparse_field_ignores_handles_outside_the_point_support():
    mesh, sub = toy_subspace()
    rt = FieldRuntime(random_field(sub.n_handles, True))
    q = sub.rest_state()
    R, t = pose()
    W = sub.weights.toarray()
    i = int(np.argmax((W == 0).sum(1)))  # a point with some zero weights
    h = int(np.flatnonzero(W[i] == 0)[0])
    F = sub.frames(q)
    z = (sub.deform(q)[i:i + 1] - t) @ R
    rt.prepare(F, R, t)
    r0, _ = rt.evaluate(z, sub.weights[i])
    F[h, :, 3] += 0.3
    rt.prepare(F, R, t)
    r1, _ = rt.evaluate(z, sub.weights[i])
    np.testing.assert_array_equal(r0, r1)  # Eq. 4: w_h(X) = 0 -> handle h has no influence


def _meta(digest="abc123"):
    return {"scene": "toy", "variant": "small", "scene_digest": digest, "collider": "sphere",
            "command": "contact-deform-train --data d --out m.pt", "reach": 0.05,
            "metrics": {"val": {"rel_l2": 0.1}}}


def test_checkpoint_round_trip_is_exact_and_small(tmp_path):
    mesh, sub = toy_subspace()
    m = random_field(sub.n_handles, True, widths=(64, 64))
    path = save_checkpoint(tmp_path / "m.pt", m, m.config, m.normalisation(), _meta())
    assert path.stat().st_size < 400_000
    scene = SimpleNamespace(name="toy", variant="small", digest=lambda: "abc123")
    rt2 = load_field(path, scene)
    rt1 = FieldRuntime(m)
    assert (rt2.scene_name, rt2.scene_digest, rt2.collider_name, rt2.reach) == ("toy", "abc123", "sphere", 0.05)
    assert rt2.meta["command"].startswith("contact-deform-train")
    assert rt2.config == m.config
    q = sub.rest_state() + 0.01
    R, t = pose()
    z = (sub.deform(q) - t) @ R
    out = []
    for rt in (rt1, rt2):
        rt.prepare(sub.frames(q), R, t)
        out.append(rt.evaluate(z, sub.weights, grad=True))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    m2, meta = load_model(path)
    for k, v in m.state_dict().items():
        assert torch.equal(v, m2.state_dict()[k])


def test_checkpoint_for_another_scene_is_refused(tmp_path):
    m = random_field(5, True)
    path = save_checkpoint(tmp_path / "m.pt", m, m.config, m.normalisation(), _meta("abc123"))
    other = SimpleNamespace(name="jelly", variant="full", digest=lambda: "fff999")
    with pytest.raises(CheckpointError) as e:
        load_field(path, other)
    msg = str(e.value)
    assert "abc123" in msg and "fff999" in msg and "toy" in msg and "jelly" in msg


def test_truncated_missing_or_malformed_checkpoint_raises(tmp_path):
    m = random_field(5, True)
    path = save_checkpoint(tmp_path / "m.pt", m, m.config, m.normalisation(), _meta())
    data = path.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.pt"):
        load_field(cut)
    with pytest.raises(CheckpointError, match="not found"):
        load_field(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"format": 1, "kind": "contact_field"}, bad)
    with pytest.raises(CheckpointError, match="missing"):
        load_field(bad)
    junk = tmp_path / "junk.pt"
    junk.write_text("hello")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_field(junk)


def test_sample_files_round_trip_and_resume(tmp_path):
    n, D = 7, 6
    write_meta(tmp_path, {"scene": "toy", "variant": "small", "scene_digest": "abc",
                          "collider": "sphere", "subspace": {"n_handles": 2, "n_dof": D},
                          "material": {"young": 1e5}, "sampling": {}, "solver": {}})
    rng = np.random.default_rng(5)
    written = {}
    for idx in (3, 0, 11):
        s = dict(q=rng.normal(size=D), R=np.eye(3), t=rng.normal(size=3), depth=0.01,
                 contact_node=2, config_index=idx % 2, rotation_index=1,
                 r=rng.normal(size=(n, 3)), converged=True, iterations=4, residual=1e-9,
                 seconds=0.5)
        write_sample(tmp_path, idx, **s)
        written[idx] = s
    append_failed(tmp_path, 5, "line search failed")
    ss = SampleSet(tmp_path)
    assert ss.meta["format"] == 1 and ss.meta["subspace"]["n_dof"] == D
    np.testing.assert_array_equal(ss.indices(), [0, 3, 11])
    assert len(ss) == 3
    for i, idx in enumerate(ss.indices()):
        got = ss[i]
        assert int(got["index"]) == idx
        np.testing.assert_array_equal(got["q"], written[idx]["q"])
        np.testing.assert_array_equal(got["r"], written[idx]["r"].astype(np.float32))
        assert got["r"].dtype == np.float32 and bool(got["converged"])
    assert ss.failed() == [{"index": 5, "reason": "line search failed"}]
    assert not list((tmp_path / "samples").glob("*.tmp*"))
    # a truncated sample file is a DataError naming it
    p = tmp_path / "samples" / "000003.npz"
    p.write_bytes(p.read_bytes()[:40])
    with pytest.raises(DataError, match="000003"):
        ss.load(3)
    with pytest.raises(DataError, match="missing arrays"):
        write_sample(tmp_path, 1, q=np.zeros(D))
    (tmp_path / "meta.json").write_text(json.dumps({"format": 2}))
    with pytest.raises(DataError, match="format"):
        SampleSet(tmp_path)


def test_normalisation_is_isotropic_contact_scaled_and_pooled_per_block():
    """z: centre 0 (collider origin), scale = |r|^2-weighted rms |z| / sqrt(3); rel: per-entry
    means, one scale for the 9 A entries and one for the 3 t entries (features.py)."""
    rng = np.random.default_rng(3)
    z = rng.normal(size=(200, 3)) * [0.1, 0.2, 0.05] + 0.3
    r = np.zeros((200, 3))
    r[:5] = rng.normal(size=(5, 3)) * 1e-3
    rel = rng.normal(size=(7, 4, 12)) * np.r_[np.full(9, 1e-6), np.full(3, 0.1)]
    nrm = Normalisation.fit(z, rel, r)
    w = (r ** 2).sum(1)
    ref = np.sqrt((w * (z ** 2).sum(1)).sum() / w.sum() / 3)
    np.testing.assert_allclose(nrm.z_mean, 0.0)
    np.testing.assert_allclose(nrm.z_std, ref, rtol=1e-12)
    c = rel - rel.mean(0)
    np.testing.assert_allclose(nrm.rel_mean, rel.mean(0))
    np.testing.assert_allclose(nrm.rel_std[:, :9], np.sqrt(np.mean(c[..., :9] ** 2)), rtol=1e-12)
    np.testing.assert_allclose(nrm.rel_std[:, 9:], np.sqrt(np.mean(c[..., 9:] ** 2)), rtol=1e-12)


def test_sphere_field_frame_ignores_the_collider_rotation_and_training_targets_follow():
    from contact_deform.colliders import Box, Sphere
    from contact_deform.field.features import field_frame, frame_rotation
    from contact_deform.field.train import TrainConfig, build_data

    assert field_frame(Sphere(0.02)) == "contact"
    assert field_frame({"shape": "sphere", "radius": 0.02}) == "contact"
    assert field_frame(Box(np.full(3, 0.02))) == "collider" and field_frame(None) == "collider"
    with pytest.raises(ValueError):
        frame_rotation(np.eye(3), "object")
    mesh, sub = toy_subspace()
    H = sub.n_handles
    m = random_field(H, True)
    q = sub.rest_state()
    x = sub.deform(q)[:7]
    W = sub.weights[:7]
    (R1, t), (R2, _) = pose(1), pose(2)
    F = sub.frames(q)
    rt = FieldRuntime(m, dtype=np.float64, meta={"frame": "translation"})
    np.testing.assert_allclose(rt.displacement(x, W, F, R1, t), rt.displacement(x, W, F, R2, t),
                               atol=1e-15)
    rc = FieldRuntime(m, dtype=np.float64, meta={})
    assert np.abs(rc.displacement(x, W, F, R1, t) - rc.displacement(x, W, F, R2, t)).max() > 1e-6
    # build_data in the translation frame: z and r in world axes, whatever R the sample has
    rng = np.random.default_rng(3)
    d = rng.normal(size=(mesh.n_nodes, 3)) * 1e-3  # a world displacement
    smp = {"r": d @ R1, "q": q, "R": R1, "t": t, "config_index": 0, "contact_node": 0}
    data = build_data([smp], mesh, sub, TrainConfig(far_fraction=1.0), frame="translation")
    np.testing.assert_allclose(data.nodes.r, d[data.nodes.node], atol=1e-15)
    np.testing.assert_allclose(data.nodes.z, (x := sub.deform(q))[data.nodes.node] - t, atol=1e-15)
    np.testing.assert_allclose(data.rel[0], relative_frames(F, np.eye(3), t), atol=1e-15)


def _plane_patch(step=0.002, half=0.03):
    """(k, 3) a square grid of surface points on z = 0, one of them at the origin."""
    g = np.arange(-half, half + step / 2, step)
    X, Y = np.meshgrid(g, g)
    return np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)


def test_contact_weights_are_the_penetration_inside_and_vanish_at_the_cutoff():
    from contact_deform.field.features import CONTACT_CUTOFF, CONTACT_MARGIN, contact_weights

    m = CONTACT_MARGIN
    assert contact_weights(np.array([-0.012]))[0] == pytest.approx(0.012, rel=1e-4)
    assert contact_weights(np.array([0.0]))[0] == pytest.approx(m * (np.log(2) - np.log1p(
        np.exp(-CONTACT_CUTOFF))), rel=1e-12)
    w = contact_weights(np.array([CONTACT_CUTOFF * m * (1 - 1e-6), CONTACT_CUTOFF * m, 0.05]))
    assert 0 < w[0] < 1e-3 * 1e-6 * CONTACT_CUTOFF * m and w[1] == 0 and w[2] == 0  # continuous at the cutoff
    phi = np.linspace(-0.01, 0.012, 2201)
    w = contact_weights(phi)
    dw = np.diff(w) / np.diff(phi)
    assert np.all(dw <= 0) and dw.min() >= -1.0 - 1e-9  # non-increasing, slope within [-1, 0]


def test_contact_direction_points_at_the_dent_and_turns_with_the_scene():
    from contact_deform.colliders import Sphere
    from contact_deform.field.features import (CONTACT_CUTOFF, CONTACT_MARGIN, contact_direction,
                                               surface_contact_frame)

    pts = _plane_patch()
    col = Sphere(0.02)
    t = np.array([0.0, 0.0, 0.02 - 0.006])  # 6 mm into the plane, above a grid point
    phi, _ = col.sdf(pts - t)
    e3 = contact_direction(pts, phi, t)
    np.testing.assert_allclose(e3, [0.0, 0.0, -1.0], atol=1e-12)  # the plane's inward normal
    # before touch (2 mm clear): still the nearest points' side; beyond the cutoff: none
    t2 = np.array([0.003, -0.001, 0.022])
    np.testing.assert_allclose(contact_direction(pts, col.sdf(pts - t2)[0], t2),
                               [0.0, 0.0, -1.0], atol=0.02)
    t3 = np.array([0.0, 0.0, 0.02 + CONTACT_CUTOFF * CONTACT_MARGIN + 1e-4])
    assert contact_direction(pts, col.sdf(pts - t3)[0], t3) is None
    assert contact_direction(pts[:0], np.zeros(0), t) is None
    # the whole scene turned and moved: the direction turns with it
    Q, c = pose(4)
    e3q = contact_direction(pts @ Q.T + c, phi, Q @ t + c)
    np.testing.assert_allclose(e3q, Q @ e3, atol=1e-12)
    # the same through the collider's SDF (surface_contact_frame's e3)
    Rf = surface_contact_frame(col, Q, Q @ t + c, pts @ Q.T + c, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(Rf[:, 2], Q @ e3, atol=1e-12)


def test_contact_frame_is_a_rotation_onto_e3_with_up_as_one_axis_on_every_side():
    from contact_deform.field.features import contact_frame

    rng = np.random.default_rng(5)
    up = np.array([0.0, 0.0, 1.0])
    for e3 in rng.normal(size=(200, 3)):
        e3 /= np.linalg.norm(e3)
        R = contact_frame(e3, up)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(R[:, 2], e3, atol=1e-12)
        c = abs(e3 @ up)
        if c <= 0.8:  # the sides: e1 is up projected onto the contact plane
            p = up - e3 * (e3 @ up)
            np.testing.assert_allclose(R[:, 0], p / np.linalg.norm(p), atol=1e-12)
        elif c >= 0.95:  # the top and bottom: the world x projected
            p = np.array([1.0, 0, 0]) - e3 * e3[0]
            np.testing.assert_allclose(R[:, 0], p / np.linalg.norm(p), atol=1e-12)
    # a press on any side of an upright object: "up" is the frame's e1 itself
    for a in np.linspace(0, 2 * np.pi, 13):
        e3 = np.array([np.cos(a), np.sin(a), 0.0])
        np.testing.assert_allclose(contact_frame(e3, up).T @ up, [1.0, 0, 0], atol=1e-12)
    # continuous across the blend band along a path where the projections never cancel: e1
    # turns by 90 degrees about e3 while e3 tilts by 19 degrees (a rate of about 10; a jump
    # would show as ~1 / step)
    th = np.linspace(0, np.pi / 2, 2001)
    Rs = [contact_frame(np.array([0.0, np.sin(x), -np.cos(x)]), up) for x in th]
    steps = np.array([np.abs(B - A).max() for A, B in zip(Rs, Rs[1:])]) / (th[1] - th[0])
    assert steps.max() < 12
    # another up axis; None: a press from above (e3 = -up)
    up2 = np.array([1.0, 2.0, 2.0]) / 3
    np.testing.assert_allclose(contact_frame(None, up2)[:, 2], -up2, atol=1e-12)
    e3 = np.cross(up2, [0.0, 0, 1])
    e3 /= np.linalg.norm(e3)
    np.testing.assert_allclose(contact_frame(e3, up2)[:, 0], up2, atol=1e-12)


def test_contact_frame_field_runtime_checks_its_meta_and_builds_the_frame(tmp_path):
    from contact_deform.colliders import Sphere
    from contact_deform.field.features import surface_contact_frame

    mesh, sub = toy_subspace()
    m = random_field(sub.n_handles, True)
    with pytest.raises(ValueError, match="frame_up"):
        FieldRuntime(m, meta={"frame": "contact", "frame_up": [0.0, 0.0, -2.0]})
    with pytest.raises(ValueError, match="frame_margin"):
        FieldRuntime(m, meta={"frame": "contact", "frame_margin": -1e-3})
    with pytest.raises(ValueError, match="frame must be one of"):
        FieldRuntime(m, meta={"frame": "object"})
    save_checkpoint(tmp_path / "c.pt", m, m.config, m.normalisation(),
                    {**_meta(), "frame": "contact", "frame_up": [0.0, 1.0]})
    with pytest.raises(CheckpointError, match="c.pt.*frame_up"):
        load_field(tmp_path / "c.pt")
    up = [0.0, 0.0, 1.0]
    rt = FieldRuntime(m, dtype=np.float64, meta={"frame": "contact", "frame_up": up})
    assert rt.frame_from_surface and not FieldRuntime(m, meta={}).frame_from_surface
    col = Sphere(0.03)
    q = sub.rest_state()
    xs = sub.deform(q)
    surf = xs[mesh.surface_nodes]
    t = np.array([0.1, 0.05, 0.1 + 0.03 - 0.01])  # into the top face
    (R1, _), (R2, _) = pose(1), pose(2)
    Rf = rt.field_rotation(R1, t, surf, col)
    np.testing.assert_allclose(Rf, surface_contact_frame(col, R1, t, surf, up), atol=0)
    np.testing.assert_allclose(Rf[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # the grid is symmetric
    F, W = sub.frames(q), sub.weights
    u1 = rt.displacement(xs, W, F, R1, t, surf, col)
    np.testing.assert_allclose(u1, rt.displacement(xs, W, F, R2, t, surf, col), atol=1e-15)
    rt.prepare(F, Rf, t)  # u = R_f r((x - t) R_f)
    np.testing.assert_allclose(u1, rt.evaluate((xs - t) @ Rf, W)[0] @ Rf.T, atol=1e-15)


def _turn_z(b):
    return axis_angle_to_matrix(np.array([0.0, 0.0, b]))


def test_axis_frame_is_a_symmetry_of_the_capsule_that_brings_the_contact_into_the_xz_half_plane():
    from contact_deform.colliders import Box, Capsule
    from contact_deform.field.features import axis_frame, field_frame
    from contact_deform.geometry import Pose

    assert field_frame(Capsule(0.008, 0.02)) == "axis"
    assert field_frame({"shape": "capsule", "radius": 0.008, "half_length": 0.02}) == "axis"
    assert field_frame(Box(np.full(3, 0.02))) == "collider"
    col = Capsule(0.008, 0.02)
    rng = np.random.default_rng(11)
    flip = np.diag([1.0, -1.0, -1.0])  # the half turn about local x
    for k in range(20):
        R, t = pose(100 + k)
        e = rng.normal(size=3)
        e /= np.linalg.norm(e)
        Rf = axis_frame(R, e)
        np.testing.assert_allclose(Rf.T @ Rf, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(Rf) - 1.0) < 1e-12
        p = t + rng.normal(size=(50, 3)) * 0.03  # the same collider: the same SDF everywhere
        np.testing.assert_allclose(col.sdf_world(Pose(Rf, t), p)[0], col.sdf_world(Pose(R, t), p)[0],
                                   atol=1e-12)
        el = Rf.T @ e  # (sin b, 0, cos b), b in [0, pi/2]
        assert abs(el[1]) < 1e-12 and el[0] >= 0.0 and el[2] >= 0.0
        # every pose of the same collider (turned about its axis, or half turned) has one frame
        for G in (_turn_z(rng.uniform(0, 2 * np.pi)), flip @ _turn_z(rng.uniform(0, 2 * np.pi))):
            np.testing.assert_allclose(axis_frame(R @ G, e), Rf, atol=1e-10)
    R = pose(3)[0]
    np.testing.assert_allclose(axis_frame(R, R[:, 2]), R, atol=1e-12)  # along the axis: R
    np.testing.assert_allclose(axis_frame(R, -R[:, 2]), R @ flip, atol=1e-12)
    np.testing.assert_allclose(axis_frame(R, np.zeros(3)), R, atol=0)  # nothing in reach


def test_axis_frame_field_is_one_field_for_every_pose_of_the_same_capsule():
    from contact_deform.colliders import Capsule
    from contact_deform.field.features import axis_frame, field_direction

    mesh, sub = toy_subspace()
    m = _direction_field(sub.n_handles, seed=12)  # with the depth and direction inputs
    col = Capsule(0.008, 0.02)
    q = sub.rest_state()
    xs = sub.deform(q)
    surf = xs[mesh.surface_nodes]
    F, W = sub.frames(q), sub.weights
    tilt = axis_angle_to_matrix(np.array([0.6, 0.3, 0.0]))  # the axis 40 degrees off the normal
    R = tilt @ np.diag([1.0, -1.0, -1.0])  # its lower end presses the top face (z = 0.1)
    t = np.array([0.1, 0.05, 0.1 + 0.008 - 0.004]) - R @ np.array([0.0, 0.0, 0.02])  # 4 mm
    ax = FieldRuntime(m, dtype=np.float64, meta={"frame": "axis"})
    co = FieldRuntime(m, dtype=np.float64, meta={"frame": "collider"})
    assert ax.frame_from_surface and ax.needs_surface
    depth, e = field_direction(col, R, t, surf)
    assert depth > 0.003
    Rf, d, direction = ax.surface_inputs(R, t, surf, col)
    np.testing.assert_allclose(Rf, axis_frame(R, e), atol=0)
    np.testing.assert_allclose(ax.field_rotation(R, t, surf, col), Rf, atol=0)
    np.testing.assert_allclose(direction, e @ Rf, atol=0)
    u = ax.displacement(xs, W, F, R, t, surf, col)
    assert np.abs(u).max() > 1e-4
    for G in (_turn_z(1.1), np.diag([1.0, -1.0, -1.0]) @ _turn_z(-2.3)):
        np.testing.assert_allclose(ax.displacement(xs, W, F, R @ G, t, surf, col), u, atol=1e-12)
        assert np.abs(co.displacement(xs, W, F, R @ G, t, surf, col)
                      - co.displacement(xs, W, F, R, t, surf, col)).max() > 1e-5
    # and u = R_f r((x - t) R_f) with the frame's direction: the collider-frame field at R_f
    np.testing.assert_allclose(u, co.displacement(xs, W, F, Rf, t, surf, col), atol=1e-12)


def test_axis_frame_training_targets_are_turned_into_each_samples_frame():
    from contact_deform.colliders import Capsule, Sphere
    from contact_deform.field.features import axis_frame, contact_direction_or_nearest
    from contact_deform.field.train import TrainConfig, build_data
    from contact_deform.geometry import Pose

    mesh, sub = toy_subspace()
    col = Capsule(0.008, 0.02)
    q = sub.rest_state()
    xs = sub.deform(q)
    surf = xs[mesh.surface_nodes]
    rng = np.random.default_rng(13)
    smps = []
    for i, t in enumerate([np.array([0.1, 0.05, 0.125]), np.array([0.225, 0.05, 0.05])]):
        R = pose(i + 1)[0]
        d = rng.normal(size=(mesh.n_nodes, 3)) * 1e-3  # a world displacement
        smps.append({"r": d @ R, "d": d, "q": q, "R": R, "t": t, "config_index": 0,
                     "contact_node": i})
    data = build_data(smps, mesh, sub, TrainConfig(far_fraction=1.0), frame="axis", collider=col)
    assert data.frame_meta == {"frame": "axis"}
    for s, smp in enumerate(smps):
        phi = col.sdf_world(Pose(smp["R"], smp["t"]), surf)[0]
        e = contact_direction_or_nearest(surf, phi, smp["t"])
        Rf = axis_frame(smp["R"], e)
        np.testing.assert_allclose(data.frames[s], Rf, atol=1e-12)
        np.testing.assert_allclose(data.direction[s], e @ Rf, atol=1e-12)
        sel = data.nodes.sid == s
        np.testing.assert_allclose(data.nodes.r[sel], smp["d"][data.nodes.node[sel]] @ Rf, atol=1e-15)
        np.testing.assert_allclose(data.nodes.z[sel], (xs[data.nodes.node[sel]] - smp["t"]) @ Rf,
                                   atol=1e-15)
    with pytest.raises(DataError, match="symmetric about its axis"):
        build_data(smps, mesh, sub, TrainConfig(), frame="axis", collider=Sphere(0.02))
    with pytest.raises(DataError, match="needs the collider"):
        build_data(smps, mesh, sub, TrainConfig(), frame="axis")


def test_contact_frame_training_targets_are_turned_into_each_samples_frame():
    from contact_deform.colliders import Sphere
    from contact_deform.field.features import CONTACT_MARGIN, UP, surface_contact_frame
    from contact_deform.field.train import TrainConfig, build_data

    mesh, sub = toy_subspace()
    col = Sphere(0.03)
    q = sub.rest_state()
    xs = sub.deform(q)
    rng = np.random.default_rng(6)
    smps, ts = [], [np.array([0.1, 0.05, 0.12]), np.array([0.22, 0.05, 0.05])]  # top, +x side
    for i, t in enumerate(ts):
        R = pose(i + 1)[0]
        d = rng.normal(size=(mesh.n_nodes, 3)) * 1e-3
        smps.append({"r": d @ R, "d": d, "q": q, "R": R, "t": t, "config_index": 0,
                     "contact_node": i})
    data = build_data(smps, mesh, sub, TrainConfig(far_fraction=1.0), frame="contact", collider=col)
    surf = xs[mesh.surface_nodes]
    Rfs = [surface_contact_frame(col, np.eye(3), t, surf) for t in ts]
    np.testing.assert_allclose(Rfs[0], np.diag([1.0, -1.0, -1.0]), atol=1e-9)  # from the top
    np.testing.assert_allclose(Rfs[1], [[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]], atol=1e-9)  # +x
    assert data.frame_meta == {"frame": "contact", "frame_up": list(UP), "frame_margin": CONTACT_MARGIN}
    for i, (smp, t) in enumerate(zip(smps, ts)):
        Rf = surface_contact_frame(col, smp["R"], t, surf)
        np.testing.assert_allclose(Rf, Rfs[i], atol=1e-12)  # the collider's rotation: no part
        k = data.nodes.sid == i
        nd = data.nodes.node[k]
        np.testing.assert_allclose(data.nodes.z[k], (xs[nd] - t) @ Rf, atol=1e-14)
        np.testing.assert_allclose(data.nodes.r[k], smp["d"][nd] @ Rf, atol=1e-14)
        np.testing.assert_allclose(data.rel[i], relative_frames(sub.frames(q), Rf, t), atol=1e-14)
    with pytest.raises(DataError, match="needs the collider"):
        build_data(smps, mesh, sub, TrainConfig(), frame="contact")
    with pytest.raises(DataError, match="frame must be one of"):
        build_data(smps, mesh, sub, TrainConfig(), frame="object")
    far = {**smps[0], "t": np.array([0.1, 0.05, 0.5]), "index": 7}
    with pytest.raises(DataError, match="sample 7: no surface node"):
        build_data([far], mesh, sub, TrainConfig(), frame="contact", collider=col)


def test_reach_holds_the_stated_share_of_each_samples_energy():
    from contact_deform.field.train import energy_radius

    dist = np.array([0.01, 0.02, 0.03, 0.04])
    e = np.array([50.0, 40.0, 9.0, 1.0])
    assert energy_radius(dist, e, 0.9) == 0.02  # 50 + 40 = 90% within 2 cm
    assert energy_radius(dist, e, 0.99) == 0.03
    assert energy_radius(dist[::-1], e[::-1], 0.5) == 0.01  # order does not matter
    assert energy_radius(dist, np.zeros(4), 0.99) == 0.0


def test_relative_sample_weights_are_capped_for_grazing_contacts():
    from contact_deform.field.train import TrainConfig, build_data

    mesh, sub = toy_subspace()
    q = sub.rest_state()
    R, t = pose(1)
    rng = np.random.default_rng(4)
    base = rng.normal(size=(mesh.n_nodes, 3))
    scales = [1e-3, 1e-3, 1e-3, 1e-5]  # the last: a grazing contact, 100x smaller
    smp = [{"r": base * s, "q": q, "R": R, "t": t, "config_index": 0, "contact_node": i}
           for i, s in enumerate(scales)]
    w = build_data(smp, mesh, sub, TrainConfig(weight_floor=0.25)).sample_weight
    assert w[3] / w[0] == pytest.approx(16.0, rel=1e-9)  # 1 / 0.25^2, not 1e4
    w = build_data(smp, mesh, sub, TrainConfig(weight_floor=0.0)).sample_weight
    assert w[3] / w[0] == pytest.approx(1e4, rel=1e-6)


def test_shared_handle_block_folds_into_the_plain_eq4_field():
    """Training-time A_h = S + B_h (ContactField.add_shared_block): folding S into every A_h
    leaves the output unchanged, and the saved state is the plain field's."""
    mesh, sub = toy_subspace()
    m = random_field(sub.n_handles, True)
    plain_keys = set(m.state_dict())
    m.add_shared_block()
    with torch.no_grad():
        m.handle_weight.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(4))
        m.handle_shared.normal_(0.0, 0.5, generator=torch.Generator().manual_seed(5))
    assert "handle_shared" in m.state_dict()
    rng = np.random.default_rng(3)
    q = sub.rest_state() + rng.normal(size=sub.n_dof) * 0.02
    R, t = pose()
    z = torch.tensor((sub.deform(q) - t) @ R, dtype=torch.float32)
    rel = torch.tensor(relative_frames(sub.frames(q), R, t), dtype=torch.float32)
    W = torch.tensor(sub.weights.toarray(), dtype=torch.float32)
    with torch.no_grad():
        before = m(z, rel, W).numpy()
        # the shared block is a real part of the output (not a no-op)
        A = m.handle_weight.clone()
        assert np.abs(before).max() > 1e-3
        m.fold_shared_block()
        after = m(z, rel, W).numpy()
    assert set(m.state_dict()) == plain_keys
    np.testing.assert_allclose(after, before, atol=1e-6 * np.abs(before).max(), rtol=0)
    assert not torch.allclose(m.handle_weight, A)
    rt = FieldRuntime(m, dtype=np.float64)
    rt.prepare(sub.frames(q), R, t)
    r, _ = rt.evaluate(z.double().numpy(), sub.weights)
    np.testing.assert_allclose(r, before, atol=1e-5 * np.abs(before).max(), rtol=0)


def test_shared_means_pool_every_handle_of_one_kind():
    from contact_deform.field.features import shared_means

    rng = np.random.default_rng(8)
    kinds = np.array([0, 1, 0, 0, 1])
    rel = rng.normal(size=(6, 5, 12)) + np.arange(5)[None, :, None]
    m = shared_means(rel, kinds)
    np.testing.assert_allclose(m[[0, 2, 3]], np.broadcast_to(rel[:, [0, 2, 3]].mean((0, 1)), (3, 12)))
    np.testing.assert_allclose(m[[1, 4]], np.broadcast_to(rel[:, [1, 4]].mean((0, 1)), (2, 12)))
    nrm = Normalisation.fit(rng.normal(size=(20, 3)), rel, rng.normal(size=(20, 3)), kinds)
    np.testing.assert_allclose(nrm.rel_mean, m)
    np.testing.assert_allclose(Normalisation.fit(rng.normal(size=(20, 3)), rel,
                                                 rng.normal(size=(20, 3))).rel_mean, rel.mean(0))


def _runtime_case(make_field, seed):
    """A field from ``make_field(n_handles)`` on the toy subspace at a perturbed state (seeded):
    (model, subspace, q, R, t, z collider frame, relative frames, float64 FieldRuntime)."""
    _, sub = toy_subspace()
    m = make_field(sub.n_handles)
    q = sub.rest_state() + np.random.default_rng(seed).normal(size=sub.n_dof) * 0.02
    R, t = pose()
    z = (sub.deform(q) - t) @ R
    return m, sub, q, R, t, z, relative_frames(sub.frames(q), R, t), FieldRuntime(m, dtype=np.float64)


def _folded_matches_network(m, rt, sub, q, R, t, z, rel, extra, prepare_args):
    """The runtime prepared with ``prepare_args`` (after F, R, t) equals the network on
    [z ; extra] (``extra`` (k,) the per-frame inputs, tiled over the points), and its dr/dz
    matches central differences; returns r."""
    zd = np.hstack([z, np.tile(np.asarray(extra, float), (len(z), 1))])
    with torch.no_grad():
        ref = m.double()(torch.tensor(zd), torch.tensor(rel),
                         torch.tensor(sub.weights.toarray())).numpy()
        m.float()
    rt.prepare(sub.frames(q), R, t, *prepare_args)
    r, drdz = rt.evaluate(z, sub.weights, grad=True)
    np.testing.assert_allclose(r, ref, atol=1e-6 * np.abs(ref).max(), rtol=0)
    eps = 1e-6
    fd = np.stack([(rt.evaluate(z + eps * e, sub.weights)[0] - rt.evaluate(z - eps * e, sub.weights)[0])
                   / (2 * eps) for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(drdz, fd, atol=1e-7 * np.abs(fd).max() + 1e-9)
    return r


def _dq_matches_differences(rt, sub, q, R, t, prepare_args):
    """jacobian_q of the runtime prepared with ``prepare_args`` (held) matches central
    differences of r over q."""
    def f(qq):
        rt.prepare(sub.frames(qq), R, t, *prepare_args)
        return rt.evaluate((sub.deform(qq) - t) @ R, sub.weights)[0]
    eps = 1e-6
    Jfd = np.stack([(f(q + eps * e) - f(q - eps * e)) / (2 * eps) for e in np.eye(sub.n_dof)], -1)
    f(q)
    np.testing.assert_allclose(rt.jacobian_q(sub.basis, sub), Jfd, atol=1e-7 * np.abs(Jfd).max())


def _depth_field(H, seed=0):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    nrm = Normalisation(np.append(rng.normal(size=3) * 0.1, 0.01),
                        np.append(rng.uniform(0.05, 0.2, 3), 0.005),
                        rng.normal(size=(H, 12)), rng.uniform(0.5, 2, (H, 12)),
                        np.array([0.01, 0.02, 0.03]))
    m = ContactField(FieldConfig(H, (16, 12), depth_input=True), nrm)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(3.0)
    return m


def _pressed_samples(mesh, sub, rng, rotate):
    """Four synthetic samples (zero targets): perturbed states, a collider 20 to 29 mm above a
    surface node, its rotation random (``rotate``) or the identity."""
    samples = []
    for k in range(4):
        q = sub.rest_state() + rng.normal(size=sub.n_dof) * 0.002
        xs = sub.deform(q)
        node = int(mesh.surface_nodes[k * 7])
        Rk = axis_angle_to_matrix(rng.normal(size=3) * 0.5) if rotate else np.eye(3)
        t = xs[node] + np.array([0.0, 0.0, 0.02 + 0.003 * k])
        samples.append(dict(q=q, R=Rk, t=t, r=np.zeros((mesh.n_nodes, 3), np.float32),
                            depth=0.01, contact_node=node, config_index=k, index=k))
    return samples


def test_depth_input_field_folds_the_depth_into_the_bias_and_keeps_its_gradients(tmp_path):
    """FieldConfig.depth_input: the runtime with prepare(..., depth) equals the network on
    [z ; depth]; dr/dz and dr/dq match finite differences with the depth held; prepare
    refuses a missing depth; the checkpoint round trip keeps it; a 3-input normalisation is
    refused for a 4-input network."""
    from contact_deform.errors import ConfigError

    m, sub, q, R, t, z, rel, rt = _runtime_case(_depth_field, 5)
    assert rt.depth_input and rt.needs_surface
    outs = [_folded_matches_network(m, rt, sub, q, R, t, z, rel, [depth], (depth,))
            for depth in (0.004, 0.012)]
    assert np.abs(outs[0] - outs[1]).max() > 1e-3 * np.abs(outs[0]).max()  # the depth matters
    _dq_matches_differences(rt, sub, q, R, t, (0.012,))  # dr/dq with the depth held
    with pytest.raises(ValueError, match="depth"):
        rt.prepare(sub.frames(q), R, t)
    # checkpoint round trip
    path = save_checkpoint(tmp_path / "d.pt", m, m.config, m.normalisation(), _meta())
    rt2 = load_field(path, dtype=np.float64)
    assert rt2.depth_input
    rt2.prepare(sub.frames(q), R, t, 0.012)
    np.testing.assert_allclose(rt2.evaluate(z, sub.weights)[0], outs[1], atol=1e-6 * np.abs(outs[1]).max())
    nrm3 = Normalisation(np.zeros(3), np.ones(3), np.zeros((sub.n_handles, 12)),
                         np.ones((sub.n_handles, 12)), np.ones(3))
    with pytest.raises(ConfigError, match="point inputs"):
        ContactField(FieldConfig(sub.n_handles, (4,), depth_input=True), nrm3)


def test_press_depth_is_minus_the_least_sdf_of_the_surface_nodes():
    from contact_deform.colliders import Sphere
    from contact_deform.field.features import press_depth

    g = np.linspace(-0.03, 0.03, 13)
    X, Y = np.meshgrid(g, g)
    plane = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)  # a grid on z = 0
    ball = Sphere(0.02)
    for h in (0.015, 0.02, 0.026):  # centre height: 5 mm in, touching, 6 mm clear
        assert press_depth(ball, np.eye(3), np.array([0.0, 0.0, h]), plane) == pytest.approx(0.02 - h, abs=1e-12)
    R = axis_angle_to_matrix([0.3, -0.2, 0.5])  # a sphere's rotation changes nothing
    assert press_depth(ball, R, np.array([0.0, 0.0, 0.015]), plane) == pytest.approx(0.005, abs=1e-12)
    assert press_depth(ball, np.eye(3), np.zeros(3), np.zeros((0, 3))) == 0.0
    # surface_inputs: the contact frame and the depth from one SDF evaluation, as the two apart
    from contact_deform.field.features import surface_contact_frame, surface_inputs

    for t in ([0.004, -0.003, 0.015], [0.0, 0.0, 0.026], [0.02, 0.01, 0.012]):
        Rf, depth = surface_inputs(ball, R, np.array(t), plane)
        np.testing.assert_allclose(Rf, surface_contact_frame(ball, R, np.array(t), plane), atol=1e-12)
        assert depth == pytest.approx(press_depth(ball, R, np.array(t), plane), abs=1e-15)


def test_training_points_carry_their_samples_depth():
    """with_depth_input: [z ; depth] per point, the depth of the point's sample (press_depth of
    x_s's surface nodes); fit_normalisation appends the depth's mean and std."""
    from contact_deform.colliders import Sphere
    from contact_deform.field.features import press_depth
    from contact_deform.field.train import TrainConfig, build_data, fit_normalisation, with_depth_input

    mesh, sub = toy_subspace(shape=(6, 3, 3))
    ball = Sphere(0.03)
    samples = _pressed_samples(mesh, sub, np.random.default_rng(6), rotate=False)
    cfg = TrainConfig(progress=False)
    with pytest.raises(DataError, match="collider"):
        with_depth_input(build_data(samples, mesh, sub, cfg))
    data = with_depth_input(build_data(samples, mesh, sub, cfg, "collider", ball))
    assert data.nodes.z.shape[1] == 4 and data.edges_a.z.shape[1] == 4
    for k, s in enumerate(samples):
        ref = press_depth(ball, np.eye(3), s["t"], sub.deform(s["q"])[mesh.surface_nodes])
        assert data.depth[k] == pytest.approx(ref, abs=1e-12)
        np.testing.assert_allclose(data.nodes.z[data.nodes.sid == k, 3], ref, atol=0)
    assert len(np.unique(np.round(data.depth, 9))) == 4
    mask = np.ones(len(samples), bool)
    norm = fit_normalisation(data, mask)
    assert norm.z_mean.shape == (4,) and norm.z_mean[3] == pytest.approx(data.nodes.z[:, 3].mean())
    assert norm.z_std[3] == pytest.approx(data.nodes.z[:, 3].std())


def _direction_field(H, seed=0):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    nrm = Normalisation(np.concatenate([rng.normal(size=3) * 0.1, [0.01], [0.1, -0.2, 0.3]]),
                        np.concatenate([rng.uniform(0.05, 0.2, 3), [0.005], [0.4, 0.5, 0.6]]),
                        rng.normal(size=(H, 12)), rng.uniform(0.5, 2, (H, 12)),
                        np.array([0.01, 0.02, 0.03]))
    m = ContactField(FieldConfig(H, (16, 12), depth_input=True, direction_input=True), nrm)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(3.0)
    return m


def test_direction_input_field_folds_the_direction_into_the_bias_and_keeps_its_gradients(tmp_path):
    """FieldConfig.direction_input: the runtime with prepare(..., depth, direction) equals the
    network on [z ; depth ; direction]; dr/dz and dr/dq match finite differences with both
    held; prepare refuses a missing direction; the checkpoint round trip keeps it; the
    direction without the depth, and a 4-input normalisation for a 7-input network, are
    refused."""
    from contact_deform.errors import ConfigError

    m, sub, q, R, t, z, rel, rt = _runtime_case(_direction_field, 7)
    assert rt.direction_input and rt.depth_input and rt.needs_surface
    outs = [_folded_matches_network(m, rt, sub, q, R, t, z, rel, [0.008, *e], (0.008, e))
            for e in (np.array([0.0, 0.0, -1.0]), np.array([0.6, 0.0, -0.8]))]
    assert np.abs(outs[0] - outs[1]).max() > 1e-3 * np.abs(outs[0]).max()  # the direction matters
    e = np.array([0.6, 0.0, -0.8])
    _dq_matches_differences(rt, sub, q, R, t, (0.008, e))  # both held
    with pytest.raises(ValueError, match="direction"):
        rt.prepare(sub.frames(q), R, t, 0.008)
    path = save_checkpoint(tmp_path / "e.pt", m, m.config, m.normalisation(), _meta())
    rt2 = load_field(path, dtype=np.float64)
    assert rt2.direction_input
    rt2.prepare(sub.frames(q), R, t, 0.008, e)
    np.testing.assert_allclose(rt2.evaluate(z, sub.weights)[0], outs[1], atol=1e-6 * np.abs(outs[1]).max())
    with pytest.raises(ConfigError, match="needs depth_input"):
        FieldConfig(sub.n_handles, (4,), direction_input=True)
    with pytest.raises(ConfigError, match="point inputs"):
        ContactField(FieldConfig(sub.n_handles, (4,), depth_input=True, direction_input=True),
                     _depth_field(sub.n_handles).normalisation())


def test_field_direction_points_to_the_pressed_surface_and_training_carries_it():
    """features.field_direction: the depth of press_depth and, pressing a plane from above, the
    direction straight down (the contact-weighted centroid below the centre), for any pose of
    a sphere; with no surface point in the weights' cutoff, the direction to the nearest point.
    build_data + with_direction_input: every point carries its sample's direction in the
    field's frame (the collider frame: R^T e), and fit_normalisation appends its statistics."""
    from contact_deform.colliders import Sphere
    from contact_deform.field.features import field_direction, press_depth
    from contact_deform.field.train import (TrainConfig, build_data, fit_normalisation,
                                            with_depth_input, with_direction_input)

    g = np.linspace(-0.03, 0.03, 13)
    X, Y = np.meshgrid(g, g)
    plane = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    ball = Sphere(0.02)
    R = axis_angle_to_matrix([0.3, -0.2, 0.5])
    for h in (0.015, 0.019):
        depth, e = field_direction(ball, R, np.array([0.0, 0.0, h]), plane)
        assert depth == pytest.approx(press_depth(ball, R, np.array([0.0, 0.0, h]), plane), abs=1e-15)
        np.testing.assert_allclose(e, [0.0, 0.0, -1.0], atol=1e-9)
    far = np.array([0.5, 0.0, 0.3])  # no point within the cutoff: the nearest grid point
    _, e = field_direction(ball, np.eye(3), far, plane)
    v = plane[np.argmin(np.linalg.norm(plane - far, axis=1))] - far
    np.testing.assert_allclose(e, v / np.linalg.norm(v), atol=1e-12)
    assert field_direction(ball, np.eye(3), far, np.zeros((0, 3)))[1].tolist() == [0.0, 0.0, 0.0]

    mesh, sub = toy_subspace(shape=(6, 3, 3))
    ball = Sphere(0.03)
    samples = _pressed_samples(mesh, sub, np.random.default_rng(8), rotate=True)
    cfg = TrainConfig(progress=False)
    data = build_data(samples, mesh, sub, cfg, "collider", ball)
    with pytest.raises(DataError, match="with_depth_input first"):
        with_direction_input(data)
    data = with_direction_input(with_depth_input(data))
    assert data.nodes.z.shape[1] == 7 and data.edges_b.z.shape[1] == 7
    for k, s in enumerate(samples):
        _, e = field_direction(ball, s["R"], s["t"], sub.deform(s["q"])[mesh.surface_nodes])
        np.testing.assert_allclose(data.direction[k], e @ s["R"], atol=1e-12)
        np.testing.assert_allclose(data.nodes.z[data.nodes.sid == k, 4:7],
                                   np.tile(e @ s["R"], ((data.nodes.sid == k).sum(), 1)), atol=0)
    norm = fit_normalisation(data, np.ones(len(samples), bool))
    assert norm.z_mean.shape == (7,)
    np.testing.assert_allclose(norm.z_mean[4:], data.nodes.z[:, 4:].mean(0), atol=1e-12)
    np.testing.assert_allclose(norm.z_std[4:], np.maximum(data.nodes.z[:, 4:].std(0), 0.05), atol=1e-12)
