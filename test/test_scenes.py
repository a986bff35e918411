"""The procedural scenes: valid meshes, stable digests, the subspaces each scene promises."""
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from contact_deform.colliders import Box, Capsule, Sphere, StarPrism
from contact_deform.errors import SceneError
from contact_deform.scenes import build_scene, furthest_point_sampling, list_scenes
from contact_deform.subspace.base import FRAME, POINT

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
HAND_BONES = ["wrist"] + [f"{f}_{j}" for f in FINGERS for j in ("mcp", "pip", "dip")]


def _needs_skeleton():
    pytest.importorskip("contact_deform.subspace.skeleton")


def _check_common(scene):
    mesh, sub, surf = scene.mesh, scene.subspace, scene.surface
    assert np.all(mesh.volumes > 0)
    assert np.array_equal(np.unique(mesh.tets), np.arange(mesh.n_nodes))
    # rest state reproduces the nodes; embedding reproduces the render vertices
    np.testing.assert_allclose(sub.deform(sub.rest_state()), mesh.nodes, atol=1e-12)
    np.testing.assert_allclose(surf.embed @ mesh.nodes, surf.vertices, atol=1e-9)
    np.testing.assert_allclose(np.asarray(surf.embed.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    W = scene.render_weights()
    assert W.shape == (surf.n_vertices, sub.n_handles)
    assert W.data.min() >= 0
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    tm = trimesh.Trimesh(surf.vertices, surf.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    # the render surface encloses about the tet volume
    assert tm.volume == pytest.approx(mesh.volumes.sum(), rel=0.08)
    for name, c in scene.colliders.items():
        assert c.name == name and c.radius > 0
        assert 0 < scene.max_depth[name] < 2 * c.radius


def test_list_and_errors():
    assert list_scenes() == ["jelly", "duck", "hand"]
    with pytest.raises(SceneError, match="known scenes.*duck"):
        build_scene("teapot", "small")
    with pytest.raises(SceneError, match="no variant"):
        build_scene("jelly", "huge")


def test_jelly_small():
    s = build_scene("jelly", "small")
    _check_common(s)
    assert 300 <= len(s.mesh.tets) <= 1500
    sub = s.subspace
    assert set(sub.kinds) == {POINT, FRAME}
    assert sub.names[0] == "base" and sub.fixed[0] and sub.fixed.sum() == 1
    # fixed nodes: exactly the bottom face; the base handle owns them entirely
    bottom = np.flatnonzero(s.mesh.nodes[:, 2] <= 1e-12)
    assert np.array_equal(s.fixed_nodes, bottom)
    Wb = sub.weights[bottom].toarray()
    np.testing.assert_allclose(Wb[:, 0], 1.0, atol=1e-12)
    # any motion of the free handles leaves the bottom at rest
    rng = np.random.default_rng(0)
    q = sub.rest_state() + rng.normal(scale=0.01, size=sub.n_dof) * ~sub.fixed_dofs()
    x = sub.deform(q)
    np.testing.assert_allclose(x[bottom], s.mesh.nodes[bottom], atol=1e-12)
    assert np.abs(x - s.mesh.nodes).max() > 1e-3
    assert isinstance(s.colliders["sphere"], Sphere)
    assert isinstance(s.colliders["star"], StarPrism) and s.colliders["star"].n_points == 5
    assert s.material.young == 5e4 and s.material.poisson == 0.45 and s.material.density == 1000
    assert s.skeleton is None


def test_duck_small():
    s = build_scene("duck", "small")
    _check_common(s)
    assert 300 <= len(s.mesh.tets) <= 1500
    sub = s.subspace
    assert sub.n_handles == 29 and sub.n_dof == 87 and np.all(sub.kinds == POINT)
    assert len(s.fixed_nodes) == 0 and not sub.fixed.any()
    # handles sit on distinct nodes, the handle graph is connected
    assert len(np.unique(sub.centres, axis=0)) == 29
    E = sub.edges
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(29, 29))
    n_comp, _ = sp.csgraph.connected_components(A, directed=False)
    assert n_comp == 1 and E.shape[1] == 2 and np.all(E[:, 0] < E[:, 1])
    # a rigid translation of every handle translates the body
    q = sub.rest_state() + np.tile([0.01, -0.02, 0.005], 29)
    np.testing.assert_allclose(sub.deform(q), s.mesh.nodes + [0.01, -0.02, 0.005], atol=1e-12)
    assert isinstance(s.colliders["fingertip"], Capsule)
    assert np.ptp(s.surface.vertices[:, 0]) == pytest.approx(0.12, abs=0.015)


def test_hand_small():
    _needs_skeleton()
    s = build_scene("hand", "small")
    _check_common(s)
    assert 300 <= len(s.mesh.tets) <= 1600
    sub, sk = s.subspace, s.skeleton
    assert list(sub.names) == HAND_BONES and list(sk.names) == HAND_BONES
    assert sub.n_handles == 16 and np.all(sub.kinds == FRAME) and sub.n_dof == 192
    np.testing.assert_allclose(sub.centres, sk.rest_joints, atol=1e-15)
    parents = np.asarray(sk.parents)
    assert parents[0] == -1 and all(HAND_BONES[p].split("_")[0] in (n.split("_")[0], "wrist")
                                    for n, p in zip(HAND_BONES[1:], parents[1:]))
    assert {"wrist_flex", "index_mcp_flex", "index_mcp_abd", "thumb_dip_flex"} <= set(sk.dof_names)
    assert isinstance(s.colliders["cube"], Box) and isinstance(s.colliders["sphere"], Sphere)
    # every bone owns some nodes
    assert np.all(np.asarray((sub.weights > 0.5).sum(axis=0)).ravel() > 0)
    # flexion bends toward the palm (-z) and a moderate fist keeps every tet positive
    from contact_deform.mesh import tet_signed_volumes
    from contact_deform.subspace.skeleton import target_state

    ang = {n: 0.0 for n in sk.dof_names}
    ang.update({f"{f}_{j}_flex": 0.7 for f in FINGERS for j in ("mcp", "pip", "dip")})
    x = sub.deform(target_state(sub, sk, ang))
    tips = [HAND_BONES.index(f"{f}_dip") for f in FINGERS]
    assert np.all(sk.fk(ang)[tips, 2, 3] < sk.rest_joints[tips, 2] - 0.01)
    assert tet_signed_volumes(x, s.mesh.tets).min() > 0


def test_hand_full_render_surface():
    _needs_skeleton()
    s = build_scene("hand", "full")
    assert s.surface.n_vertices >= 10_000
    assert 4000 <= len(s.mesh.tets) <= 8000
    np.testing.assert_allclose(s.surface.embed @ s.mesh.nodes, s.surface.vertices, atol=1e-9)


@pytest.mark.parametrize("name", ["jelly", "duck"])
def test_digest_stable(name):
    a = build_scene(name, "small", cache=False)
    b = build_scene(name, "small", cache=False)
    assert a is not b and a.digest() == b.digest()
    assert build_scene(name, "small") is build_scene(name, "small")  # cached
    assert a.digest() != build_scene("jelly" if name == "duck" else "duck", "small").digest()


def test_hand_digest_stable():
    _needs_skeleton()
    assert build_scene("hand", "small", cache=False).digest() == \
        build_scene("hand", "small", cache=False).digest()


def test_furthest_point_sampling():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0.1, 0, 0], [0.5, 0, 0], [0.9, 0, 0]])
    idx = furthest_point_sampling(pts, 3)
    assert list(idx) == [0, 1, 3]  # first: furthest from the centroid (tie: lowest index)
    assert list(furthest_point_sampling(pts, 2, initial=[0])) == [1, 3]
    with pytest.raises(SceneError):
        furthest_point_sampling(pts, 6)


def test_digest_ignores_round_off_of_weights_and_embedding():
    """Format 2: the weight and embedding values are left out (they move with the BLAS build:
    2.4e-6 on the duck's weights between 1 and 2 threads); what they are made from is not."""
    import copy
    import dataclasses

    s = build_scene("duck", "small", cache=False)
    d0 = s.digest()
    rng = np.random.default_rng(0)
    sub = copy.copy(s.subspace)
    W = sp.csr_matrix(s.subspace.weights, copy=True)
    W.data += 1e-6 * rng.standard_normal(W.nnz)
    sub.weights = W
    surf = copy.copy(s.surface)
    E = sp.csr_matrix(s.surface.embed, copy=True)
    E.data += 1e-9 * rng.standard_normal(E.nnz)
    surf.embed = E
    assert dataclasses.replace(s, subspace=sub, surface=surf).digest() == d0
    moved = copy.copy(s.subspace)
    moved.centres = s.subspace.centres + np.array([1e-6, 0.0, 0.0])
    assert dataclasses.replace(s, subspace=moved).digest() != d0
    mesh = copy.copy(s.mesh)
    mesh.nodes = s.mesh.nodes.copy()
    mesh.nodes[0, 0] += 1e-6
    assert dataclasses.replace(s, mesh=mesh).digest() != d0
    softer = dataclasses.replace(s.material, young=0.5 * s.material.young)
    assert dataclasses.replace(s, material=softer).digest() != d0


_DIGEST_SCRIPT = ("from contact_deform.scenes import build_scene\n"
                  "print(' '.join(build_scene(n, 'small').digest() for n in ('duck', 'hand')))")


def test_digest_same_under_another_blas():
    """The same digests from another BLAS kernel and thread count and without numpy's AVX2
    loops (format 1 gave another hand digest under OPENBLAS_CORETYPE=Nehalem)."""
    import os
    import subprocess
    import sys

    _needs_skeleton()
    runs = []
    for extra in ({"OPENBLAS_NUM_THREADS": "1"},
                  {"OPENBLAS_NUM_THREADS": "2", "OPENBLAS_CORETYPE": "Nehalem",
                   "NPY_DISABLE_CPU_FEATURES": "AVX2 FMA3 AVX512F"}):
        env = {**os.environ, **extra}
        out = subprocess.run([sys.executable, "-c", _DIGEST_SCRIPT], env=env, check=True,
                             capture_output=True, text=True).stdout.split()
        runs.append(out)
    assert len(runs[0]) == 2 and runs[0] == runs[1]
    assert runs[0] == [build_scene(n, "small").digest() for n in ("duck", "hand")]


def test_shipped_fields_load_for_their_scenes():
    """Every shipped checkpoint is accepted by the scene built here (the guard that format 1
    lacked: its duck and hand fields were refused on another machine)."""
    from contact_deform.field.checkpoint import check_scene, read_checkpoint
    from contact_deform.paths import models_dir

    pts = sorted(models_dir().glob("*.pt"))
    assert len(pts) == 6
    for p in pts:
        blob = read_checkpoint(p)
        meta = blob["meta"]
        scene = build_scene(meta["scene"], meta.get("variant", "full"))
        check_scene(blob, scene, p)  # raises CheckpointError naming both digests
        assert meta["collider"] in scene.colliders
