"""Tet meshing by a clipped lattice, smooth render surfaces, and barycentric embedding.

The paper (Section 5) simulates coarse tet meshes and renders finer surfaces embedded in
them; here both come from one body description:

- ``lattice_tet_mesh``: a regular cubic lattice split into 6 congruent Kuhn tets per cell
  (dihedral angles 45/60/90 degrees: no slivers), clipped to the body by the tet
  centroids (signed distance of a procedural body, or ``trimesh.contains``), reduced to
  its largest face-connected piece and to the nodes the tets use.
- ``surface_nets``: a smooth closed triangle surface of an implicit body's zero level set
  (naive surface nets on a grid, each vertex then projected onto phi = 0 by Newton steps
  x -= phi grad / |grad|^2): regular triangles, deterministic, no extra dependency.
- ``embed_surface``: barycentric coordinates of render vertices in the tets (points
  outside the staircase mesh extrapolate from the tet they are least outside of; rows
  always sum to one, so rest positions are reproduced exactly).

Procedural bodies are signed distance callables ``phi(p (k,3)) -> (k,)`` built from the
primitives below (exact for spheres, capsules and rounded boxes, a first-order bound for
ellipsoids; the union is a polynomial smooth minimum, which is what makes them blobby).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import MeshError
from .mesh import _KUHN, TetMesh, orient_tets

SDF = Callable[[np.ndarray], np.ndarray]  # collider/body-frame points (k, 3) -> phi (k,)

# ---- implicit primitives (object frame, metres) --------------------------------------------


def sdf_ellipsoid(centre, semi_axes) -> SDF:
    """Ellipsoid (approximate distance k0 (k0 - 1) / k1, exact on the surface and for spheres)."""
    c, r = np.asarray(centre, float), np.asarray(semi_axes, float)

    def phi(p):
        q = (np.asarray(p) - c)
        k0 = np.linalg.norm(q / r, axis=1)
        k1 = np.linalg.norm(q / (r * r), axis=1)
        ratio = np.where(k1 > 0, k0 / np.where(k1 > 0, k1, 1.0), r.min())  # centre: -min(r)
        return ratio * (k0 - 1.0)

    return phi


def sdf_capsule(a, b, radius_a: float, radius_b: float | None = None) -> SDF:
    """Segment a-b swept by a ball (radius linearly tapered from radius_a to radius_b)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    rb = radius_a if radius_b is None else radius_b
    ab = b - a
    L2 = float(ab @ ab)

    def phi(p):
        t = np.clip((np.asarray(p) - a) @ ab / L2, 0.0, 1.0)
        d = np.linalg.norm(np.asarray(p) - (a + t[:, None] * ab), axis=1)
        return d - (radius_a + t * (rb - radius_a))

    return phi


def sdf_rounded_box(centre, half_extents, rounding: float) -> SDF:
    """Axis-aligned box with edges rounded by ``rounding`` (exact)."""
    c = np.asarray(centre, float)
    h = np.asarray(half_extents, float) - rounding

    def phi(p):
        q = np.abs(np.asarray(p) - c) - h
        return (np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
                - rounding)

    return phi


def sdf_smooth_union(parts: list[SDF], k: float) -> SDF:
    """Polynomial smooth minimum of the parts (blend width k [m]; k = 0: plain union)."""

    def phi(p):
        d = parts[0](p)
        for f in parts[1:]:
            e = f(p)
            if k <= 0:
                d = np.minimum(d, e)
                continue
            h = np.clip(0.5 + 0.5 * (e - d) / k, 0.0, 1.0)
            d = e * (1 - h) + d * h - k * h * (1 - h)
        return d

    return phi


def sdf_gradient(phi: SDF, p: np.ndarray, step: float = 1e-7, f0: np.ndarray | None = None
                 ) -> np.ndarray:
    """(k, 3) gradient of phi at p (k, 3): central differences, or forward differences
    from the given values f0 = phi(p) (one evaluation less per axis)."""
    p = np.asarray(p, float)
    g = np.empty_like(p)
    for a in range(3):  # three axes, vectorised over the points
        e = np.zeros(3)
        e[a] = step
        g[:, a] = ((phi(p + e) - phi(p - e)) / (2 * step) if f0 is None
                   else (phi(p + e) - f0) / step)
    return g


def _narrow_band_values(phi: SDF, G: np.ndarray, spacing: float, c: int = 4) -> np.ndarray:
    """phi on the grid G (..., 3), evaluated exactly only near the zero level set.

    phi is first sampled every c-th node; a node whose nearest coarse sample is further
    than twice the (distance-bound) reach of that sample from the surface keeps the
    coarse value (same sign, and no crossing edge touches it)."""
    Fc = phi(G[::c, ::c, ::c].reshape(-1, 3)).reshape(G[::c, ::c, ::c].shape[:3])
    idx = [np.minimum((np.arange(G.shape[a]) + c // 2) // c, Fc.shape[a] - 1) for a in range(3)]
    F = Fc[np.ix_(*idx)]
    band = np.abs(F) < 2.0 * (0.5 * c * np.sqrt(3.0) + 1.0) * spacing
    F[band] = phi(G[band])
    return F


# ---- tet lattice ------------------------------------------------------------------------


def _grid(bounds, spacing: float):
    lo, hi = (np.asarray(b, float) for b in bounds)
    if spacing <= 0 or np.any(hi <= lo):
        raise MeshError(f"need spacing > 0 and lo < hi, got spacing={spacing}, bounds={lo}, {hi}")
    n = np.maximum(np.ceil((hi - lo) / spacing).astype(int), 1)
    lo = 0.5 * (lo + hi) - 0.5 * n * spacing  # centre the lattice on the bounds
    return lo, n


def lattice_tet_mesh(body: SDF | trimesh.Trimesh, bounds, spacing: float, *,
                     offset: float = 0.0, largest_piece: bool = True) -> TetMesh:
    """A Kuhn-split cubic lattice of cell size ``spacing`` over ``bounds = (lo (3,), hi (3,))``,
    keeping the tets whose centroid is inside the body.

    body: a signed distance callable (inside: phi(centroid) < offset) or a closed
    trimesh.Trimesh (inside: ``contains``, ``offset`` ignored; ``bounds=None``: its own).
    """
    if bounds is None:
        if not isinstance(body, trimesh.Trimesh):
            raise MeshError("lattice_tet_mesh: a procedural (SDF) body needs explicit bounds")
        bounds = body.bounds
    lo, (nx, ny, nz) = _grid(bounds, spacing)
    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz),
                                              indexing="ij"))

    def nid(a, b, c):
        return (a * (ny + 1) + b) * (nz + 1) + c

    corners = np.stack([nid(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1))
                        for c in range(8)], axis=1)
    tets = corners[:, _KUHN].reshape(-1, 4)
    gi, gj, gk = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij")
    nodes = lo + spacing * np.stack([gi.ravel(), gj.ravel(), gk.ravel()], axis=1).astype(float)
    cen = nodes[tets].mean(axis=1)
    if isinstance(body, trimesh.Trimesh):
        keep = body.contains(cen)
    else:
        keep = np.asarray(body(cen)) < offset
    tets = tets[keep]
    if len(tets) == 0:
        raise MeshError(f"no lattice tet lies inside the body (bounds {bounds}, spacing {spacing})")
    if largest_piece:
        tets = tets[_largest_face_connected(tets)]
    used, inv = np.unique(tets, return_inverse=True)
    tets = inv.reshape(-1, 4)
    nodes = nodes[used]
    return TetMesh(nodes, orient_tets(nodes, tets))


def _largest_face_connected(tets: np.ndarray) -> np.ndarray:
    """(m,) bool mask of the tets in the largest piece connected through shared faces."""
    m = len(tets)
    faces = np.sort(tets[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]].reshape(-1, 3), axis=1)
    owner = np.repeat(np.arange(m), 4)
    _, inv, cnt = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    shared = cnt[inv[order]] == 2  # interior faces appear twice, consecutively once sorted
    a = owner[order][shared][0::2]
    b = owner[order][shared][1::2]
    g = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m))
    _, label = connected_components(g, directed=False)
    return label == np.argmax(np.bincount(label))


# ---- render surface ---------------------------------------------------------------------


def project_to_level_set(phi: SDF, x: np.ndarray, steps: int = 4,
                         grad: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """(k, 3) points moved onto phi = 0 by Newton steps x -= phi grad / |grad|^2."""
    x = np.array(x, dtype=float, copy=True)
    for _ in range(steps):
        f = phi(x)
        g = sdf_gradient(phi, x, f0=f) if grad is None else grad(x)
        x -= (f / np.maximum(np.einsum("ij,ij->i", g, g), 1e-12))[:, None] * g
    return x


_GRID_SHIFTS = (0.0, 0.37, 0.71, 0.19, 0.53)  # fractions of a cell, tried in order


def surface_nets(phi: SDF, bounds, spacing: float, *, newton_steps: int = 3,
                 smooth_iters: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """A closed, manifold, outward triangle surface of phi = 0: vertices (v, 3), faces (f, 3).

    Naive surface nets (one vertex per sign-changing grid cell at the mean of its edge
    crossings, one quad per sign-changing grid edge, split along its shorter diagonal),
    then ``smooth_iters`` rounds of Laplacian smoothing, each followed by a Newton
    projection back onto the level set. The body must be positive on the grid border.
    A grid face with a checkerboard sign pattern (a ridge grazing a grid plane) makes a
    non-manifold edge; the grid is then shifted by a fixed fraction of a cell and rebuilt
    (deterministic), up to ``len(_GRID_SHIFTS)`` times.
    """
    for shift in _GRID_SHIFTS:
        verts, quads = _surface_nets_quads(phi, bounds, spacing, shift)
        if not _manifold(quads, 4):  # decided by the topology alone: retry before projecting
            continue
        verts = project_to_level_set(phi, verts, newton_steps)
        for _ in range(smooth_iters):
            verts = project_to_level_set(phi, _laplacian_smooth(verts, quads), newton_steps)
        d02 = np.linalg.norm(verts[quads[:, 0]] - verts[quads[:, 2]], axis=1)
        d13 = np.linalg.norm(verts[quads[:, 1]] - verts[quads[:, 3]], axis=1)
        use02 = (d02 <= d13)[:, None]
        faces = np.concatenate([np.where(use02, quads[:, [0, 1, 2]], quads[:, [0, 1, 3]]),
                                np.where(use02, quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])])
        if _manifold(faces, 3):
            return verts, faces
    raise MeshError(f"surface_nets: no manifold surface at spacing {spacing} after "
                    f"{len(_GRID_SHIFTS)} grid shifts; the body has features thinner than a cell")


def _manifold(polys: np.ndarray, k: int) -> bool:
    """Every edge of the closed polygon soup (p, k) is shared by exactly two polygons."""
    e = np.sort(polys[:, np.c_[np.arange(k), (np.arange(k) + 1) % k]].reshape(-1, 2), axis=1)
    _, cnt = np.unique(e, axis=0, return_counts=True)
    return bool(np.all(cnt == 2))


def _surface_nets_quads(phi, bounds, spacing, shift):
    """Surface-nets vertices (v, 3) (unprojected) and outward quads (q, 4) on a grid
    shifted by ``shift`` cells."""
    margin = 2.0 * spacing
    lo, hi = (np.asarray(b, float) for b in bounds)
    lo, n = _grid((lo - margin, hi + margin + spacing), spacing)
    lo = lo + shift * spacing
    axes = [lo[a] + spacing * np.arange(n[a] + 1) for a in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # (nx+1, ny+1, nz+1, 3)
    F = _narrow_band_values(phi, G, spacing)
    if (F[[0, -1]] <= 0).any() or (F[:, [0, -1]] <= 0).any() or (F[:, :, [0, -1]] <= 0).any():
        raise MeshError("surface_nets: the body reaches the grid border; enlarge the bounds")
    inside = F < 0
    ncell = tuple(n)
    acc = np.zeros(ncell + (3,))
    cnt = np.zeros(ncell)
    edge_cross = []
    for a in range(3):  # grid edges along axis a
        s0 = [slice(None)] * 3
        s1 = [slice(None)] * 3
        s0[a], s1[a] = slice(0, -1), slice(1, None)
        f0, f1 = F[tuple(s0)], F[tuple(s1)]
        cross = (f0 < 0) != (f1 < 0)
        t = np.where(cross, f0 / np.where(cross, f0 - f1, 1.0), 0.0)
        pos = G[tuple(s0)] + t[..., None] * (G[tuple(s1)] - G[tuple(s0)])
        edge_cross.append((cross, inside[tuple(s0)]))
        b, c = [d for d in range(3) if d != a]
        for ob in (0, 1):  # each edge touches the 4 cells around it
            for oc in (0, 1):
                sl = [slice(None)] * 3
                sl[b] = slice(ob, ob + ncell[b])
                sl[c] = slice(oc, oc + ncell[c])
                acc += (pos * cross[..., None])[tuple(sl)]
                cnt += cross[tuple(sl)]
    active = cnt > 0
    vid = -np.ones(ncell, dtype=np.int64)
    vid[active] = np.arange(int(active.sum()))
    verts = acc[active] / cnt[active][:, None]
    quads = []
    for a, (cross, low_inside) in enumerate(edge_cross):
        b, c = (a + 1) % 3, (a + 2) % 3  # (a, b, c) right-handed: quad normal along +a
        idx = np.argwhere(cross)
        idx = idx[(idx[:, b] >= 1) & (idx[:, b] < ncell[b]) & (idx[:, c] >= 1) & (idx[:, c] < ncell[c])]
        cells = []
        for db, dc in ((-1, -1), (0, -1), (0, 0), (-1, 0)):  # counter-clockwise in (b, c)
            ci = idx.copy()
            ci[:, b] += db
            ci[:, c] += dc
            cells.append(vid[ci[:, 0], ci[:, 1], ci[:, 2]])
        q = np.stack(cells, axis=1)
        flip = ~low_inside[idx[:, 0], idx[:, 1], idx[:, 2]]  # outside -> inside along +a
        q[flip] = q[flip][:, ::-1]
        quads.append(q)
    quads = np.concatenate(quads)
    if (quads < 0).any():
        raise MeshError("surface_nets: a crossing edge lies on the grid border")
    return verts, quads


def _laplacian_smooth(verts: np.ndarray, quads: np.ndarray, lam: float = 0.5) -> np.ndarray:
    """One step of umbrella smoothing over the quad edges."""
    e = np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]], quads[:, [3, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    n = len(verts)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    mean = (A @ verts) / np.maximum(deg, 1)[:, None]
    return verts + lam * (mean - verts)


# ---- embedding ----------------------------------------------------------------------------


def barycentric(mesh: TetMesh, tet_ids: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(k, 4) barycentric coordinates of points (k, 3) in tets tet_ids (k,)."""
    T = mesh.nodes[mesh.tets[tet_ids]]  # (k, 4, 3)
    D = np.transpose(T[:, 1:] - T[:, :1], (0, 2, 1))  # (k, 3, 3) columns b-a, c-a, d-a
    l123 = np.linalg.solve(D, (points - T[:, 0])[..., None])[..., 0]
    return np.concatenate([1.0 - l123.sum(axis=1, keepdims=True), l123], axis=1)


def embed_surface(mesh: TetMesh, vertices: np.ndarray, candidates: int = 32) -> sp.csr_matrix:
    """(k, n) csr barycentric embedding of points (k, 3) in the tet mesh: x = E @ nodes.

    Each point takes the first of its ``candidates`` nearest tets (by centroid; a lattice
    node touches up to 24 tets, hence the default) that contains it; a point in none of them (outside the staircase boundary) takes the
    candidate it is least outside of (largest minimum coordinate) and extrapolates.
    """
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"vertices must be (k, 3), got {V.shape}")
    kq = min(candidates, len(mesh.tets))
    tree = cKDTree(mesh.nodes[mesh.tets].mean(axis=1))
    _, cand = tree.query(V, k=kq)
    cand = np.asarray(cand).reshape(len(V), kq)
    T = mesh.nodes[mesh.tets]  # (m, 4, 3)
    Dinv = np.linalg.inv(np.transpose(T[:, 1:] - T[:, :1], (0, 2, 1)))  # (m, 3, 3)
    l123 = np.einsum("kcij,kcj->kci", Dinv[cand], V[:, None, :] - T[cand, 0])  # (k, c, 3)
    lam = np.concatenate([1.0 - l123.sum(axis=2, keepdims=True), l123], axis=2)
    score = lam.min(axis=2)  # >= 0 inside
    inside = score >= -1e-12
    first_in = np.argmax(inside, axis=1)
    best = np.where(inside.any(axis=1), first_in, np.argmax(score, axis=1))
    rows = np.arange(len(V))
    tid = cand[rows, best]
    w = lam[rows, best]
    return sp.csr_matrix((w.ravel(), (np.repeat(rows, 4), mesh.tets[tid].ravel())),
                         shape=(len(V), mesh.n_nodes))
