"""Rigid colliders as signed distance functions, evaluated in the collider's own frame.

Every collider answers ``sdf(p) -> (phi, grad)`` for collider-frame points p (k, 3):
phi (k,) signed distance [m] (negative inside, exact Euclidean distance for every shape
here), grad (k, 3) its gradient (unit away from the medial axis). World queries go
through ``sdf_world`` with the collider pose. The contact energy of the paper (Section
4.3, penalty on the penetration -phi) and the collider-space field (Section 4.1, Eq. 3)
both only see colliders through this interface.

Also on every collider: ``to_trimesh()`` (render / marker mesh, collider frame),
``support(d)`` (the collider point furthest along a collider-frame direction, used to
place a collider at a prescribed penetration depth) and ``params()`` (plain data that
rebuilds it with ``make_collider``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from . import kernels
from .errors import ConfigError
from .geometry import Pose

_EPS = 1e-12


def _points(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"expected collider-frame points of shape (k, 3), got {p.shape}")
    return p


def _kernel_sdf(collider, k, pose: Pose, x: np.ndarray):
    """phi, grad (world) from the compiled SDF kernel (``kernels``) of a collider with a
    ``kernel_shape``."""
    x = kernels.f64(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"expected world points of shape (k, 3), got {x.shape}")
    phi, g = np.empty(len(x)), np.empty((len(x), 3))
    code, prm = collider.kernel_shape
    k.sdf_world(code, prm, x, kernels.f64(pose.R), kernels.f64(pose.t), phi, g)
    return phi, g


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64).reshape(3)
    n = np.linalg.norm(d)
    if n < _EPS:
        raise ValueError("support direction must be non-zero")
    return d / n


class Collider:
    """Base class. Subclasses implement ``sdf``, ``to_trimesh``, ``support`` and set ``radius``."""

    name: str = "collider"
    kind: str = "collider"
    radius: float = 0.0  # bounding radius about the collider origin [m] (reach culling)

    # (shape code, parameters (3,)) of the compiled SDF (``kernels``), or None: numpy only
    kernel_shape = None

    def sdf(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def contains(self, p: np.ndarray) -> np.ndarray:
        """(k,) bool, points strictly inside."""
        return self.sdf(p)[0] < 0

    def sdf_world(self, pose: Pose, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """phi (k,), grad (k, 3) in the world frame, for world points x (k, 3) (the compiled
        kernel for a collider with a ``kernel_shape`` while the kernels are on)."""
        k = kernels.get() if self.kernel_shape is not None else None
        if k is not None:
            return _kernel_sdf(self, k, pose, x)
        phi, g = self.sdf(pose.apply_inverse(x))
        return phi, g @ pose.R.T

    def to_trimesh(self) -> trimesh.Trimesh:
        """A closed triangle mesh of the collider surface, collider frame [m]."""
        raise NotImplementedError

    def support(self, direction: np.ndarray) -> np.ndarray:
        """(3,) the collider point furthest along a collider-frame direction (3,)."""
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        """Plain data rebuilding this collider with ``make_collider(name, params())``."""
        raise NotImplementedError


@dataclass
class Sphere(Collider):
    r: float
    name: str = "sphere"
    kind: str = "sphere"

    def __post_init__(self) -> None:
        self.radius = float(self.r)

    def sdf(self, p):
        p = _points(p)
        d = np.linalg.norm(p, axis=1)
        g = p / np.maximum(d, _EPS)[:, None]
        g[d < _EPS] = (0.0, 0.0, 1.0)
        return d - self.r, g

    @property
    def kernel_shape(self):
        return kernels.SPHERE, np.array([float(self.r), 0.0, 0.0])

    def to_trimesh(self):
        return trimesh.creation.icosphere(subdivisions=3, radius=self.r)

    def support(self, direction):
        return self.r * _unit(direction)

    def params(self):
        return {"shape": "sphere", "radius": float(self.r)}


def _extruded_sdf(w: np.ndarray, g0: np.ndarray):
    """Exact SDF of an intersection of 'slabs' with orthogonal gradients.

    w: (k, a) per-axis signed distances (box: |p| - h; prism: (d_2d, |z| - h)),
    g0: (k, a, 3) unit gradient of each w column. Returns phi (k,), grad (k, 3).
    Outside: |max(w, 0)| with gradient sum_i max(w_i,0) g_i / |.|; inside: max_i w_i.
    """
    wp = np.maximum(w, 0.0)
    out = np.linalg.norm(wp, axis=1)
    inside = out <= 0.0
    wmax = w.max(axis=1)
    phi = np.where(inside, wmax, out)
    grad = np.einsum("ka,kad->kd", wp, g0) / np.maximum(out, _EPS)[:, None]
    if inside.any():
        j = np.argmax(w[inside], axis=1)
        grad[inside] = g0[np.flatnonzero(inside), j]
    return phi, grad


@dataclass(eq=False)
class Box(Collider):
    """Axis-aligned box centred at the origin, half extents h (3,) [m]."""

    half_extents: np.ndarray
    name: str = "box"
    kind: str = "box"

    def __post_init__(self) -> None:
        self.half_extents = np.asarray(self.half_extents, dtype=np.float64).reshape(3)
        if np.any(self.half_extents <= 0):
            raise ConfigError(f"box half extents must be > 0, got {self.half_extents}")
        self.radius = float(np.linalg.norm(self.half_extents))

    def sdf(self, p):
        # ``_extruded_sdf`` with axis-aligned slabs, written out (no (k, 3, 3) gradients):
        # outside |max(w, 0)|, gradient sign(p) max(w, 0) / |.|; inside max_i w_i, gradient
        # sign(p_j) e_j on the axis j of the largest w (the first of equals, as argmax)
        p = _points(p)
        s = np.where(p >= 0, 1.0, -1.0)
        w = np.abs(p) - self.half_extents
        wp = np.maximum(w, 0.0)
        out = np.sqrt(np.einsum("ij,ij->i", wp, wp))
        inside = out <= 0.0
        phi = out
        grad = s * wp / np.maximum(out, _EPS)[:, None]
        if inside.any():
            ii = np.flatnonzero(inside)
            wi = w[ii]
            j = np.argmax(wi, axis=1)
            phi = out.copy()
            phi[ii] = wi[np.arange(len(ii)), j]
            gi = np.zeros((len(ii), 3))
            gi[np.arange(len(ii)), j] = s[ii, j]
            grad[ii] = gi
        return phi, grad

    @property
    def kernel_shape(self):
        return kernels.BOX, self.half_extents

    def to_trimesh(self):
        return trimesh.creation.box(extents=2 * self.half_extents)

    def support(self, direction):
        d = _unit(direction)
        return np.where(d > 0, 1.0, np.where(d < 0, -1.0, 0.0)) * self.half_extents

    def params(self):
        return {"shape": "box", "half_extents": self.half_extents.tolist()}


@dataclass
class Capsule(Collider):
    """Segment z in [-half_length, half_length] swept by a ball of radius r [m] (axis z)."""

    r: float
    half_length: float
    name: str = "capsule"
    kind: str = "capsule"

    def __post_init__(self) -> None:
        if not (self.r > 0 and self.half_length >= 0):
            raise ConfigError(f"capsule needs r > 0, half_length >= 0; got {self.r}, {self.half_length}")
        self.radius = float(self.r + self.half_length)

    def sdf(self, p):
        p = _points(p)
        c = np.zeros_like(p)
        c[:, 2] = np.clip(p[:, 2], -self.half_length, self.half_length)
        v = p - c
        d = np.linalg.norm(v, axis=1)
        g = v / np.maximum(d, _EPS)[:, None]
        g[d < _EPS] = (1.0, 0.0, 0.0)
        return d - self.r, g

    @property
    def kernel_shape(self):
        return kernels.CAPSULE, np.array([float(self.r), float(self.half_length), 0.0])

    def to_trimesh(self):
        return trimesh.creation.capsule(height=2 * self.half_length, radius=self.r, count=[24, 24])

    def support(self, direction):
        d = _unit(direction)
        return self.r * d + np.array([0.0, 0.0, self.half_length * np.sign(d[2])])

    def params(self):
        return {"shape": "capsule", "radius": float(self.r), "half_length": float(self.half_length)}


def star_polygon(r_outer: float, r_inner: float, n_points: int) -> np.ndarray:
    """(2 n, 2) vertices of a star, counter-clockwise; outer tip 0 points along +x."""
    ang = np.pi * np.arange(2 * n_points) / n_points
    rad = np.where(np.arange(2 * n_points) % 2 == 0, r_outer, r_inner)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)


def polygon_sdf_2d(P: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact signed distance (k,) and unit gradient (k, 2) of a simple closed polygon V (e, 2)
    at points P (k, 2); negative inside (crossing-number test)."""
    A, Bv = V, np.roll(V, -1, axis=0)  # (e, 2) edge ends
    E = Bv - A
    rel = P[:, None, :] - A[None]  # (k, e, 2)
    t = np.clip(np.einsum("ked,ed->ke", rel, E) / np.einsum("ed,ed->e", E, E), 0.0, 1.0)
    diff = rel - t[..., None] * E[None]  # p - closest, per edge
    d2 = np.einsum("ked,ked->ke", diff, diff)
    j = np.argmin(d2, axis=1)
    k = np.arange(len(P))
    d = np.sqrt(d2[k, j])
    v = diff[k, j]
    # crossing number along +x
    ya, yb = A[None, :, 1], Bv[None, :, 1]
    py, px = P[:, 1:2], P[:, 0:1]
    straddle = (ya > py) != (yb > py)
    xcross = A[None, :, 0] + (py - ya) / np.where(yb - ya == 0, 1.0, yb - ya) * E[None, :, 0]
    inside = (np.count_nonzero(straddle & (px < xcross), axis=1) % 2) == 1
    s = np.where(inside, -1.0, 1.0)
    g = s[:, None] * v / np.maximum(d, _EPS)[:, None]
    on = d < _EPS  # on the boundary: use the edge's outward normal (ccw polygon)
    if on.any():
        e = E[j[on]]
        g[on] = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    return s * d, g


@dataclass(eq=False)
class StarPrism(Collider):
    """A sharp n-point star extruded along z, z in [-half_height, half_height] [m].

    Exact distance: the 2D polygon distance combined with the slab |z| - h like a box.
    """

    r_outer: float
    r_inner: float
    n_points: int = 5
    half_height: float = 0.01
    name: str = "star"
    kind: str = "star_prism"
    vertices2d: np.ndarray = field(init=False, repr=False)  # (2 n, 2) star outline

    def __post_init__(self) -> None:
        if not (0 < self.r_inner < self.r_outer and self.n_points >= 3 and self.half_height > 0):
            raise ConfigError("star prism needs 0 < r_inner < r_outer, n_points >= 3, half_height > 0; "
                              f"got {self.r_inner}, {self.r_outer}, {self.n_points}, {self.half_height}")
        self.vertices2d = star_polygon(self.r_outer, self.r_inner, int(self.n_points))
        self.radius = float(np.hypot(self.r_outer, self.half_height))

    def sdf(self, p):
        p = _points(p)
        d2, g2 = polygon_sdf_2d(p[:, :2], self.vertices2d)
        w = np.stack([d2, np.abs(p[:, 2]) - self.half_height], axis=1)
        g0 = np.zeros((len(p), 2, 3))
        g0[:, 0, :2] = g2
        g0[:, 1, 2] = np.where(p[:, 2] >= 0, 1.0, -1.0)
        return _extruded_sdf(w, g0)

    def to_trimesh(self):
        V2, m = self.vertices2d, len(self.vertices2d)
        h = self.half_height
        verts = np.concatenate([
            np.c_[V2, np.full(m, -h)], np.c_[V2, np.full(m, h)], [[0, 0, -h], [0, 0, h]]])
        i = np.arange(m)
        j = (i + 1) % m
        bot, top = 2 * m, 2 * m + 1
        faces = np.concatenate([
            np.stack([np.full(m, bot), j, i], 1),  # bottom, normal -z
            np.stack([np.full(m, top), m + i, m + j], 1),  # top, normal +z
            np.stack([i, j, m + j], 1), np.stack([i, m + j, m + i], 1),  # sides
        ])
        return trimesh.Trimesh(verts, faces, process=False)

    def support(self, direction):
        d = _unit(direction)
        m = len(self.vertices2d)
        corners = np.concatenate([np.c_[self.vertices2d, np.full(m, -self.half_height)],
                                  np.c_[self.vertices2d, np.full(m, self.half_height)]])
        return corners[np.argmax(corners @ d)]

    def params(self):
        return {"shape": "star_prism", "r_outer": float(self.r_outer), "r_inner": float(self.r_inner),
                "n_points": int(self.n_points), "half_height": float(self.half_height)}


def closest_on_triangles(q: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest points (N, 3) and distances (N,) of points q (N, 3) on triangles (a, b, c)
    (each (N, 3)), pairwise: the plane projection where it falls inside the triangle,
    else the closest point on one of the three edges."""
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1), _EPS)[:, None]
    h = np.einsum("nd,nd->n", q - a, n)
    proj = q - h[:, None] * n
    inside = np.ones(len(q), bool)
    for e0, e1 in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("nd,nd->n", np.cross(e1 - e0, proj - e0), n) >= 0
    best_d = np.where(inside, np.abs(h), np.inf)
    best_c = proj
    for e0, e1 in ((a, b), (b, c), (c, a)):
        E = e1 - e0
        t = np.clip(np.einsum("nd,nd->n", q - e0, E) / np.maximum(np.einsum("nd,nd->n", E, E), _EPS),
                    0.0, 1.0)
        cp = e0 + t[:, None] * E
        de = np.linalg.norm(q - cp, axis=1)
        better = de < best_d
        best_d = np.where(better, de, best_d)
        best_c = np.where(better[:, None], cp, best_c)
    return best_c, best_d


class _TriangleIndex:
    """Exact closest-point queries on a triangle soup, pruned with k-d trees.

    The nearest vertex gives an upper bound u on a point's distance; a triangle with
    centroid c and circumscribing radius rho can only be closer if |p - c| <= u + rho,
    so only those candidate pairs are evaluated (vectorised over pairs)."""

    def __init__(self, tri: np.ndarray):
        from scipy.spatial import cKDTree

        self.tri = tri  # (f, 3, 3)
        cen = tri.mean(axis=1)
        self.rho = float(np.linalg.norm(tri - cen[:, None], axis=2).max())
        self.vtree = cKDTree(tri.reshape(-1, 3))
        self.ctree = cKDTree(cen)

    def query(self, p: np.ndarray, chunk: int = 1 << 18):
        """closest (k, 3), distance (k,), triangle index (k,) for points p (k, 3)."""
        import itertools

        out_c, out_d, out_t = np.empty_like(p), np.empty(len(p)), np.empty(len(p), np.int64)
        if len(p) == 0:
            return out_c, out_d, out_t
        upper, _ = self.vtree.query(p)
        lists = self.ctree.query_ball_point(p, upper + self.rho + 1e-12)
        cnt = np.fromiter((len(x) for x in lists), np.int64, len(p))
        tri_id = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(cnt.sum()))
        pt_id = np.repeat(np.arange(len(p)), cnt)
        d = np.empty(len(tri_id))
        c = np.empty((len(tri_id), 3))
        for s in range(0, len(tri_id), chunk):  # chunks of pairs bound the memory
            sl = slice(s, s + chunk)
            T = self.tri[tri_id[sl]]
            c[sl], d[sl] = closest_on_triangles(p[pt_id[sl]], T[:, 0], T[:, 1], T[:, 2])
        order = np.lexsort((d, pt_id))  # per point, nearest pair first
        first = order[np.r_[0, np.cumsum(cnt)[:-1]]]
        out_c[:], out_d[:], out_t[:] = c[first], d[first], tri_id[first]
        return out_c, out_d, out_t


class MeshCollider(Collider):
    """Any closed triangle mesh (collider frame). Exact unsigned distance by a pruned,
    vectorised closest-point search (trimesh.proximity needs rtree, not installed here);
    the sign from ``trimesh.contains`` (ray tests, embreex)."""

    kind = "mesh"

    def __init__(self, mesh: trimesh.Trimesh, name: str = "mesh", source: str | None = None):
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ConfigError(f"MeshCollider needs a non-empty trimesh.Trimesh, got {type(mesh).__name__}")
        if not mesh.is_watertight:
            raise ConfigError(f"MeshCollider '{name}': the mesh must be closed (watertight)")
        self.mesh = mesh.copy()
        self.name = name
        self.source = source
        self._index = _TriangleIndex(np.asarray(self.mesh.triangles, dtype=np.float64))
        self._normals = np.asarray(self.mesh.face_normals, dtype=np.float64)  # (f, 3)
        self.radius = float(np.linalg.norm(self.mesh.vertices, axis=1).max())

    def sdf(self, p):
        p = _points(p)
        c, d, t = self._index.query(p)
        s = np.where(self.mesh.contains(p), -1.0, 1.0) if len(p) else np.zeros(0)
        g = s[:, None] * (p - c) / np.maximum(d, _EPS)[:, None]
        on = d < 1e-10
        g[on] = self._normals[t[on]]
        return s * d, g

    def to_trimesh(self):
        return self.mesh.copy()

    def support(self, direction):
        v = np.asarray(self.mesh.vertices)
        return v[np.argmax(v @ _unit(direction))].copy()

    def params(self):
        if self.source is None:
            raise ConfigError(f"MeshCollider '{self.name}' was built in code: no file to describe it")
        return {"shape": "mesh", "file": self.source}


_SHAPES = {
    "sphere": ({"radius"}, set(), lambda n, s: Sphere(float(s["radius"]), name=n)),
    "box": ({"half_extents"}, set(), lambda n, s: Box(s["half_extents"], name=n)),
    "capsule": ({"radius", "half_length"}, set(),
                lambda n, s: Capsule(float(s["radius"]), float(s["half_length"]), name=n)),
    "star_prism": ({"r_outer", "r_inner", "half_height"}, {"n_points"},
                   lambda n, s: StarPrism(float(s["r_outer"]), float(s["r_inner"]),
                                          int(s.get("n_points", 5)), float(s["half_height"]), name=n)),
    "mesh": ({"file"}, {"scale"}, lambda n, s: _mesh_from_file(n, s)),
}
_ALIASES = {"cube": "box", "star": "star_prism", "fingertip": "capsule"}


def _mesh_from_file(name: str, spec: dict) -> MeshCollider:
    from .paths import config_dir

    path = spec["file"]
    try:
        full = path if __import__("os").path.isabs(path) else str(config_dir() / path)
        m = trimesh.load(full, force="mesh")
    except Exception as e:  # noqa: BLE001 - any reader failure is a config problem
        raise ConfigError(f"collider '{name}': cannot read mesh file {path}: {e}") from e
    if "scale" in spec:
        m.apply_scale(float(spec["scale"]))
    return MeshCollider(m, name=name, source=path)


def make_collider(name: str | dict, spec: dict | None = None) -> Collider:
    """Build a collider from config, e.g. ``make_collider("tip", {"shape": "sphere", "radius": 0.02})``.

    Shapes (aliases): sphere{radius}, box|cube{half_extents}, capsule|fingertip{radius,
    half_length}, star_prism|star{r_outer, r_inner, half_height, n_points=5},
    mesh{file, scale?}. ``make_collider(spec)`` (a single dict) is accepted too (name = shape).
    """
    if isinstance(name, dict) and spec is None:
        spec, name = name, str(name.get("shape", "collider"))
    if not isinstance(spec, dict) or "shape" not in spec:
        raise ConfigError(f"collider '{name}': expected a mapping with a 'shape' key, found {spec!r}")
    shape = _ALIASES.get(spec["shape"], spec["shape"])
    if shape not in _SHAPES:
        raise ConfigError(f"collider '{name}': unknown shape {spec['shape']!r}; expected one of "
                          f"{sorted(set(_SHAPES) | set(_ALIASES))}")
    required, optional, build = _SHAPES[shape]
    keys = set(spec) - {"shape"}
    if not required <= keys or keys - required - optional:
        raise ConfigError(f"collider '{name}' ({shape}): expected keys {sorted(required)}"
                          f"{' + optional ' + str(sorted(optional)) if optional else ''}, found {sorted(keys)}")
    return build(str(name), spec)
