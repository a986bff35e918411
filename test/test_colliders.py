"""Collider signed distances against analytic values, finite differences and each other."""
import numpy as np
import pytest
import trimesh

from contact_deform.colliders import (Box, Capsule, MeshCollider, Sphere, StarPrism,
                                      make_collider, polygon_sdf_2d, star_polygon)
from contact_deform.errors import ConfigError
from contact_deform.geometry import Pose, axis_angle_to_matrix

STAR = StarPrism(0.025, 0.011, 5, 0.015)
SHAPES = {
    "sphere": Sphere(0.02),
    "box": Box([0.02, 0.015, 0.01]),
    "capsule": Capsule(0.008, 0.02),
    "star": STAR,
}


def _random_points(rng, k=400, scale=0.05):
    return rng.uniform(-scale, scale, size=(k, 3))


def test_sphere_box_capsule_analytic():
    s = SHAPES["sphere"]
    phi, g = s.sdf(np.array([[0.05, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, -0.01, 0.0]]))
    np.testing.assert_allclose(phi, [0.03, -0.02, -0.01], atol=1e-15)
    np.testing.assert_allclose(g[2], [0, -1, 0])
    b = SHAPES["box"]
    p = np.array([[0.03, 0.0, 0.0],  # face region
                  [0.03, 0.025, 0.0],  # edge region: distance sqrt(0.01^2 + 0.01^2)
                  [0.03, 0.025, 0.02],  # corner region
                  [0.0, 0.0, 0.005],  # inside: nearest face z (0.005 away)
                  [0.019, 0.0, 0.0]])  # inside, 0.001 from the +x face
    phi, g = b.sdf(p)
    np.testing.assert_allclose(phi, [0.01, np.hypot(0.01, 0.01), np.sqrt(3) * 0.01, -0.005, -0.001],
                               atol=1e-15)
    np.testing.assert_allclose(g[0], [1, 0, 0])
    np.testing.assert_allclose(g[3], [0, 0, 1])
    c = SHAPES["capsule"]
    phi, g = c.sdf(np.array([[0.02, 0.0, 0.01], [0.0, 0.0, 0.04], [0.0, 0.003, -0.015]]))
    np.testing.assert_allclose(phi, [0.012, 0.012, -0.005], atol=1e-15)
    np.testing.assert_allclose(g[1], [0, 0, 1])


def test_star_analytic():
    V = star_polygon(0.025, 0.011, 5)
    assert V.shape == (10, 2)
    np.testing.assert_allclose(V[0], [0.025, 0.0])
    # beyond the tip along its axis the tip vertex is closest
    phi, g = STAR.sdf(np.array([[0.035, 0.0, 0.0], [0.025, 0.0, 0.0]]))
    np.testing.assert_allclose(phi, [0.01, 0.0], atol=1e-15)
    np.testing.assert_allclose(g[0], [1, 0, 0], atol=1e-12)
    # the centre: the foot of its perpendicular on edge (tip 0 -> inner vertex 1) lies
    # beyond the inner vertex (the star is sharp), so the inner vertices are nearest
    a, b = V[0], V[1]
    t = (-a) @ (b - a) / ((b - a) @ (b - a))
    assert t > 1.0
    phi, _ = STAR.sdf(np.zeros((1, 3)))
    np.testing.assert_allclose(phi, [-0.011], atol=1e-15)
    # off-centre inside: distance to the nearest cap when that is closer
    phi, g = STAR.sdf(np.array([[0.0, 0.0, 0.012]]))
    np.testing.assert_allclose(phi, [-0.003], atol=1e-15)
    np.testing.assert_allclose(g[0], [0, 0, 1])
    # above a concave (inner) vertex, outside radially
    phi, _ = STAR.sdf(np.array([[0.011 * np.cos(np.pi / 5) * 1.5, 0.011 * np.sin(np.pi / 5) * 1.5, 0.0]]))
    assert phi[0] > 0
    # sharpness: the star is not convex (a midpoint between two tips is outside)
    mid = 0.5 * (V[0] + V[2])
    assert STAR.sdf(np.array([[mid[0], mid[1], 0.0]]))[0][0] > 0


@pytest.mark.parametrize("name", list(SHAPES))
def test_gradient_matches_finite_differences(name):
    col = SHAPES[name]
    rng = np.random.default_rng(1)
    p = _random_points(rng)
    phi, g = col.sdf(p)
    h = 1e-7
    fd = np.stack([(col.sdf(p + h * e)[0] - col.sdf(p - h * e)[0]) / (2 * h) for e in np.eye(3)], 1)
    # points near the medial axis have a kink: there central differences are not unit
    regular = np.abs(np.linalg.norm(fd, axis=1) - 1.0) < 1e-5
    assert regular.mean() > 0.9
    np.testing.assert_allclose(g[regular], fd[regular], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("name", list(SHAPES))
def test_contains_and_support(name):
    col = SHAPES[name]
    rng = np.random.default_rng(2)
    p = _random_points(rng, 2000)
    phi, _ = col.sdf(p)
    np.testing.assert_array_equal(col.contains(p), phi < 0)
    assert np.all(np.linalg.norm(p[phi < 0], axis=1) <= col.radius + 1e-12)
    # support point: on the surface and no render-mesh vertex further along d
    tm = col.to_trimesh()
    assert tm.is_watertight
    for d in rng.normal(size=(8, 3)):
        s = col.support(d)
        assert abs(col.sdf(s[None])[0][0]) < 1e-12
        assert (tm.vertices @ d).max() <= s @ d + 1e-12
        assert np.linalg.norm(s) <= col.radius + 1e-12
    # the render mesh is close to the zero level set (icosphere / capsule facets are inside)
    phi_v, _ = col.sdf(np.asarray(tm.vertices))
    assert np.abs(phi_v).max() < 1e-9


@pytest.mark.parametrize("name", ["box", "star"])
def test_mesh_collider_agrees_with_exact_shape(name):
    """A MeshCollider on the shape's own (exact, polyhedral) render mesh gives the same SDF."""
    col = SHAPES[name]
    mc = MeshCollider(col.to_trimesh(), name=f"{name}_mesh")
    rng = np.random.default_rng(3)
    p = _random_points(rng, 600)
    phi_a, g_a = col.sdf(p)
    phi_b, g_b = mc.sdf(p)
    np.testing.assert_allclose(phi_b, phi_a, atol=1e-12)
    ok = np.abs(phi_a) > 1e-6
    agree = np.linalg.norm(g_a - g_b, axis=1) < 1e-9
    assert agree[ok].mean() > 0.97  # differs only at ties on the medial axis
    assert mc.radius == pytest.approx(col.radius if name == "box" else np.hypot(0.025, 0.015))


def test_mesh_collider_box_mesh_matches_box():
    box = Box([0.03, 0.02, 0.01])
    mc = MeshCollider(trimesh.creation.box(extents=[0.06, 0.04, 0.02]))
    rng = np.random.default_rng(4)
    p = _random_points(rng, 500)
    np.testing.assert_allclose(mc.sdf(p)[0], box.sdf(p)[0], atol=1e-12)
    np.testing.assert_allclose(mc.support([1, 1, 1]), [0.03, 0.02, 0.01])


def test_polygon_sdf_square():
    sq = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    d, g = polygon_sdf_2d(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.5, 0.0]]), sq)
    np.testing.assert_allclose(d, [-1.0, 1.0, np.sqrt(2), -0.5])
    np.testing.assert_allclose(g[1], [1, 0])


def test_sdf_world_pose():
    col = STAR
    R = axis_angle_to_matrix([0.3, -0.2, 0.9])
    pose = Pose(R, [0.1, -0.05, 0.2])
    rng = np.random.default_rng(5)
    p = _random_points(rng, 50)
    phi_w, g_w = col.sdf_world(pose, pose.apply(p))
    phi, g = col.sdf(p)
    np.testing.assert_allclose(phi_w, phi, atol=1e-14)
    np.testing.assert_allclose(g_w, g @ R.T, atol=1e-12)


def test_make_collider_from_config():
    s = make_collider("tip", {"shape": "sphere", "radius": 0.02})
    assert isinstance(s, Sphere) and s.name == "tip" and s.radius == 0.02
    star = make_collider("star", {"shape": "star", "r_outer": 0.025, "r_inner": 0.011,
                                  "half_height": 0.015})
    assert isinstance(star, StarPrism) and star.n_points == 5
    cube = make_collider("cube", {"shape": "cube", "half_extents": [0.02, 0.02, 0.02]})
    cap = make_collider({"shape": "capsule", "radius": 0.008, "half_length": 0.02})
    assert isinstance(cube, Box) and isinstance(cap, Capsule) and cap.name == "capsule"
    for c in (s, star, cube, cap):  # params() round trip
        again = make_collider(c.name, c.params())
        p = np.random.default_rng(6).normal(scale=0.03, size=(20, 3))
        np.testing.assert_array_equal(again.sdf(p)[0], c.sdf(p)[0])
    with pytest.raises(ConfigError, match="unknown shape"):
        make_collider("x", {"shape": "torus", "radius": 1.0})
    with pytest.raises(ConfigError, match="expected keys"):
        make_collider("x", {"shape": "sphere", "r": 1.0})
    with pytest.raises(ConfigError):
        make_collider("x", {"shape": "star", "r_outer": 0.01, "r_inner": 0.02, "half_height": 0.01})
