"""The three procedural scenes (jelly, duck, hand) of config/scenes.yaml, built by code.

A scene is the static model everything else works on (paper Section 5's examples):
a tet volume mesh, an embedded render surface, a material, the linear handle subspace
(Section 3.1: handles with biharmonic weights, or a skeleton with skinning weights),
the rigid colliders, and the Dirichlet nodes. Nothing is downloaded; every build is
deterministic (same ``digest()`` every time) and cached per process.

- jelly: a soft block fixed on its bottom face. Its base is one fixed frame handle whose
  weight is exactly 1 on every bottom node (the bottom nodes are all Dirichlet nodes of
  the weight solve, their columns merged), so the subspace never moves the fixed face;
  plus a frame handle at the top centre and point handles. Colliders: sphere, star prism.
- duck: unioned ellipsoids (body, head, beak, tail), 29 point handles (87 dofs) by
  furthest-point sampling over the nodes. Colliders: sphere, capsule fingertip.
- hand: palm + five 3-segment fingers (thumb included), 16 bones, LBS with smooth
  skinning weights; every handle is a bone frame. Colliders: cube, sphere.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import trimesh

from .colliders import Collider, make_collider
from .config import from_dict, read_yaml
from .errors import ConfigError, SceneError
from .fem.material import Material
from .mesh import RenderSurface, TetMesh, box_tet_mesh, boundary_surface
from .meshing import (embed_surface, lattice_tet_mesh, sdf_capsule, sdf_ellipsoid,
                      sdf_rounded_box, sdf_smooth_union, surface_nets)
from .subspace.base import FRAME, POINT, LinearSubspace
from .subspace.weights import biharmonic_weights, handle_graph, skinning_weights

VARIANTS = ("small", "full")
CONFIG_FILE = "scenes.yaml"
# Scene.digest format: 2 since session 22 (the weight values left out; format 1 hashed them)
DIGEST_FORMAT = 2


# ---- typed configuration ----------------------------------------------------------------
@dataclass
class VariantSpec:
    """Resolution of one variant."""

    spacing: float | None = None  # tet lattice cell size [m] (duck, hand)
    cells: list[int] | None = None  # box cells per axis (jelly)
    render_spacing: float | None = None  # surface-nets grid spacing [m] (duck, hand)
    render_subdivide: int = 0  # jelly: subdivisions of the tet boundary for rendering


@dataclass
class SceneSpec:
    """One scene section of scenes.yaml."""

    kind: str
    material: Material
    variants: dict[str, VariantSpec]
    colliders: dict[str, dict[str, Any]]
    geometry: dict[str, Any] = field(default_factory=dict)
    handles: dict[str, Any] = field(default_factory=dict)
    skeleton: list[dict[str, Any]] | None = None


# ---- the scene ---------------------------------------------------------------------------
@dataclass
class Scene:
    """The static model of one scene (read-only after build; cached instances are shared).

    mesh:        tet volume mesh, object frame
    surface:     render surface (vertices (k, 3), faces, embed (k, n) csr)
    subspace:    LinearSubspace over mesh.nodes
    skeleton:    the hand's Skeleton (None for handle scenes)
    colliders:   name -> Collider (collider frame geometry)
    fixed_nodes: (k,) int64 Dirichlet nodes (the jelly's bottom face; empty otherwise)
    max_depth:   name -> deepest penetration to request with that collider [m]
    """

    name: str
    variant: str
    mesh: TetMesh
    surface: RenderSurface
    material: Material
    subspace: LinearSubspace
    skeleton: Any
    colliders: dict[str, Collider]
    fixed_nodes: np.ndarray
    max_depth: dict[str, float] = field(default_factory=dict)
    build_seconds: float = 0.0

    def render_weights(self) -> sp.csr_matrix:
        """(k_render, H) csr W(X) of the render vertices: surface.embed @ subspace.weights.

        Vertices outside the staircase tets extrapolate (small negative barycentrics);
        negative products are clipped and rows renormalised so W stays a partition of
        unity with non-negative entries (Eq. 4 uses it as a sparsity mask)."""
        W = sp.csr_matrix(self.surface.embed @ self.subspace.weights)
        W.data[W.data < 0] = 0.0
        W.eliminate_zeros()
        rs = np.asarray(W.sum(axis=1)).ravel()
        return sp.csr_matrix(sp.diags(1.0 / np.where(rs > 0, rs, 1.0)) @ W)

    def digest(self) -> str:
        """16-hex content hash of mesh, material, subspace, fixed nodes, render surface and
        skeleton (colliders are not part of it: a field checkpoint records its collider).

        Format 2 (``DIGEST_FORMAT``): the subspace enters by its handles (kinds, centres, fixed
        frames) and the shape of its weights, the render surface by its vertices and faces and
        the shape of its embedding, not by the weight or embedding values. The weights come
        out of iterative solves (``subspace/weights.py``) and move by up to 2.4e-6 on the duck
        with the BLAS thread count; the embedding picks one of two tets for a vertex on their
        shared face by round-off (the same interpolation). Format 1 hashed both: it differed
        between two runs of the same code on one machine, and refused every shipped duck and
        hand field on another. Both are functions of what is hashed and of the code."""
        h = hashlib.sha256()
        h.update(f"scene-digest-{DIGEST_FORMAT}".encode())
        h.update(self.mesh.digest().encode())
        m = self.material
        h.update(np.array([m.young, m.poisson, m.density]).tobytes())
        s = self.subspace
        h.update(np.array(s.weights.shape, np.int64).tobytes())
        for arr in (s.kinds, np.round(s.centres, 9), s.fixed, self.fixed_nodes,
                    np.round(self.surface.vertices, 9), self.surface.faces):
            h.update(np.ascontiguousarray(arr).tobytes())
        h.update(np.array(self.surface.embed.shape, np.int64).tobytes())
        if self.skeleton is not None:  # FK defines the targets the data is generated for
            sk = self.skeleton
            h.update(",".join(list(sk.names) + list(sk.dof_names)).encode())
            for arr in (np.asarray(sk.parents, np.int64), np.round(sk.rest_joints, 9),
                        np.round(sk.dof_axes, 9), np.round(sk.limits, 9)):
                h.update(np.ascontiguousarray(arr).tobytes())
        return h.hexdigest()[:16]


# ---- helpers -------------------------------------------------------------------------------
def furthest_point_sampling(points: np.ndarray, n: int, initial=None) -> np.ndarray:
    """(n,) indices of points (k, 3) picked greedily furthest (Euclidean) from those chosen.

    initial: indices already chosen (not returned); without them the first pick is the
    point furthest from the centroid (lowest index on ties), so the result is deterministic.
    """
    P = np.asarray(points, float)
    if n > len(P):
        raise SceneError(f"cannot sample {n} handles from {len(P)} nodes")
    if initial is None or len(initial) == 0:
        first = int(np.argmax(np.linalg.norm(P - P.mean(axis=0), axis=1)))
        chosen, dist = [first], np.linalg.norm(P - P[first], axis=1)
    else:
        init = np.asarray(initial, np.int64)
        dist = np.min(np.linalg.norm(P[None] - P[init][:, None], axis=2), axis=0)
        chosen = []
    while len(chosen) < n:  # n iterations (handles), each vectorised over the points
        j = int(np.argmax(dist))
        chosen.append(j)
        dist = np.minimum(dist, np.linalg.norm(P - P[j], axis=1))
    return np.asarray(chosen, np.int64)


def _sdf_surface(mesh: TetMesh, phi, bounds, spacing: float) -> RenderSurface:
    verts, faces = surface_nets(phi, bounds, spacing)
    return RenderSurface(verts, faces, embed_surface(mesh, verts))


def _colliders(spec: SceneSpec) -> tuple[dict[str, Collider], dict[str, float]]:
    cols, depth = {}, {}
    for name, c in spec.colliders.items():
        c = dict(c)
        d = c.pop("max_depth", None)
        cols[name] = make_collider(name, c)
        if d is not None:
            depth[name] = float(d)
    return cols, depth


# ---- jelly ------------------------------------------------------------------------------------
def _build_jelly(spec: SceneSpec, var: VariantSpec):
    size = np.asarray(spec.geometry.get("size", [0.1, 0.1, 0.06]), float)
    if var.cells is None:
        raise ConfigError("jelly variants need `cells: [nx, ny, nz]`")
    lo, hi = np.array([-size[0] / 2, -size[1] / 2, 0.0]), np.array([size[0] / 2, size[1] / 2, size[2]])
    mesh = box_tet_mesh(lo, hi, var.cells)
    X = mesh.nodes
    bottom = np.flatnonzero(X[:, 2] <= 1e-12)
    top_c = int(np.argmin(np.linalg.norm(X - [0.0, 0.0, size[2]], axis=1)))
    hs = spec.handles
    n_point = int(hs.get("n_point", 8))
    top = bool(hs.get("top_frame", True))
    singles = [top_c] if top else []
    singles += list(furthest_point_sampling(X, n_point, initial=np.r_[bottom, singles]))
    # Weight solve with every bottom node a Dirichlet handle, then merge those columns:
    # the base handle has weight exactly 1 on the fixed face (Section 3.1 weights).
    nodes = np.r_[bottom, singles].astype(np.int64)
    frame_mask = np.r_[np.ones(len(bottom), bool), np.full(int(top), True), np.zeros(n_point, bool)]
    Wfull = biharmonic_weights(mesh, nodes, frame=frame_mask)
    nb = len(bottom)
    merge = sp.block_diag([sp.csr_matrix(np.ones((nb, 1))), sp.identity(len(singles))]).tocsr()
    W = sp.csr_matrix(Wfull @ merge)
    kinds = np.r_[[FRAME], np.where(frame_mask[nb:], FRAME, POINT)].astype(np.int8)
    centres = np.vstack([[0.0, 0.0, 0.0], X[singles]])
    names = ["base"] + (["top"] if top else []) + [f"p{i}" for i in range(n_point)]
    fixed = np.zeros(len(kinds), bool)
    fixed[0] = True
    edges = handle_graph(W, k=int(hs.get("graph_k", 4)))
    sub = LinearSubspace(X, kinds, centres, W, fixed=fixed, edges=edges, names=names)
    surf = boundary_surface(mesh)
    if var.render_subdivide > 0:
        v, f = surf.vertices, surf.faces
        for _ in range(var.render_subdivide):
            v, f = trimesh.remesh.subdivide(v, f)
        surf = RenderSurface(v, f, embed_surface(mesh, v))
    return mesh, surf, sub, None, bottom.astype(np.int64)


# ---- duck ---------------------------------------------------------------------------------------
def _duck_sdf(geom: dict):
    parts, lo, hi = [], [], []
    for e in geom["ellipsoids"].values():
        c, r = np.asarray(e["centre"], float), np.asarray(e["semi_axes"], float)
        parts.append(sdf_ellipsoid(c, r))
        lo.append(c - r)
        hi.append(c + r)
    b = float(geom.get("blend", 0.0))
    return sdf_smooth_union(parts, b), (np.min(lo, axis=0) - b, np.max(hi, axis=0) + b)


def _build_duck(spec: SceneSpec, var: VariantSpec):
    phi, bounds = _duck_sdf(spec.geometry)
    mesh = lattice_tet_mesh(phi, bounds, var.spacing)
    n_h = int(spec.handles.get("n_point", 29))
    hn = furthest_point_sampling(mesh.nodes, n_h)
    W = biharmonic_weights(mesh, hn)
    sub = LinearSubspace(mesh.nodes, np.full(n_h, POINT, np.int8), mesh.nodes[hn], W,
                         edges=handle_graph(W, k=int(spec.handles.get("graph_k", 4))),
                         names=[f"h{i}" for i in range(n_h)])
    surf = _sdf_surface(mesh, phi, bounds, var.render_spacing)
    return mesh, surf, sub, None, np.zeros(0, np.int64)


# ---- hand -------------------------------------------------------------------------------------------
def _hand_geometry(spec: SceneSpec):
    """Body SDF, bounds, bone names, parents, rest joints (B, 3), bone segments (B, 2, 3)."""
    joints = spec.skeleton or []
    names = [j["name"] for j in joints]
    index = {n: i for i, n in enumerate(names)}
    try:
        parents = np.array([-1 if j.get("parent") is None else index[j["parent"]] for j in joints])
    except KeyError as e:
        raise ConfigError(f"hand skeleton: unknown parent {e}; joints are {names}") from e
    P = np.array([j["position"] for j in joints], float)
    g = spec.geometry
    palm = g["palm"]
    parts = [sdf_rounded_box(palm["centre"], palm["half_extents"], float(palm["rounding"]))]
    lo = [np.subtract(palm["centre"], palm["half_extents"])]
    hi = [np.add(palm["centre"], palm["half_extents"])]
    seg = np.repeat(P[:, None], 2, axis=1)
    for finger, fs in g["fingers"].items():
        chain = [index[f"{finger}_{s}"] for s in ("mcp", "pip", "dip")]
        pts = np.vstack([P[chain], fs["tip"]])  # mcp, pip, dip, tip
        r0, r1 = (float(r) for r in fs["radius"])
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        r = r0 + (r1 - r0) * s / s[-1]
        for a in range(3):
            parts.append(sdf_capsule(pts[a], pts[a + 1], r[a], r[a + 1]))
            seg[chain[a]] = pts[a], pts[a + 1]
        lo.append(pts.min(axis=0) - r0)
        hi.append(pts.max(axis=0) + r0)
    root = int(np.flatnonzero(parents < 0)[0])
    kids = np.flatnonzero((parents == root) & ~np.char.startswith(np.array(names), "thumb"))
    seg[root, 1] = P[kids].mean(axis=0)  # the palm bone: wrist -> mean of the finger mcps
    b = float(g.get("blend", 0.0))
    bounds = (np.min(lo, axis=0) - b, np.max(hi, axis=0) + b)
    return sdf_smooth_union(parts, b), bounds, names, parents, P, seg


def _build_hand(spec: SceneSpec, var: VariantSpec):
    from .subspace.skeleton import Skeleton, skeleton_subspace  # FK, joint dofs, LBS glue

    phi, bounds, names, parents, P, seg = _hand_geometry(spec)
    skel = Skeleton.from_spec(spec.skeleton)
    if list(skel.names) != names:
        raise SceneError(f"skeleton bone order {list(skel.names)} differs from the spec {names}")
    mesh = lattice_tet_mesh(phi, bounds, var.spacing)
    W = skinning_weights(mesh, P, parents, segments=seg)
    sub = skeleton_subspace(mesh, skel, W)  # FRAME handle per bone at its rest joint
    surf = _sdf_surface(mesh, phi, bounds, var.render_spacing)
    return mesh, surf, sub, skel, np.zeros(0, np.int64)


_BUILDERS = {"jelly": _build_jelly, "duck": _build_duck, "hand": _build_hand}
_CACHE: dict[tuple[str, str, str], Scene] = {}


# ---- public API --------------------------------------------------------------------------------------
def load_specs(config: str = CONFIG_FILE) -> dict[str, SceneSpec]:
    """All scene specs of a scenes YAML file (config/ by default)."""
    data = read_yaml(config)
    return {name: from_dict(SceneSpec, sec, f"{config}:{name}") for name, sec in data.items()}


def list_scenes(config: str = CONFIG_FILE) -> list[str]:
    """Names of the scenes defined in the config, in file order."""
    return list(read_yaml(config))


def build_scene(name: str, variant: str = "full", *, config: str = CONFIG_FILE,
                cache: bool = True) -> Scene:
    """Build (or fetch from the per-process cache) scene ``name`` at ``variant``."""
    import time

    key = (name, variant, str(config))
    if cache and key in _CACHE:
        return _CACHE[key]
    data = read_yaml(config)
    if name not in data:
        raise SceneError(f"unknown scene {name!r}; known scenes: {sorted(data)}")
    spec = from_dict(SceneSpec, data[name], f"{config}:{name}")
    if variant not in spec.variants:
        raise SceneError(f"scene {name!r} has no variant {variant!r}; expected one of "
                         f"{sorted(spec.variants)}")
    if spec.kind not in _BUILDERS:
        raise ConfigError(f"scene {name!r}: unknown kind {spec.kind!r}; expected one of {sorted(_BUILDERS)}")
    t0 = time.perf_counter()
    mesh, surf, sub, skel, fixed = _BUILDERS[spec.kind](spec, spec.variants[variant])
    cols, depth = _colliders(spec)
    scene = Scene(name, variant, mesh, surf, spec.material, sub, skel, cols,
                  np.asarray(fixed, np.int64), depth, time.perf_counter() - t0)
    if cache:
        _CACHE[key] = scene
    return scene
