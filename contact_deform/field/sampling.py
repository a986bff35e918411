"""Sampling the contact displacement function's arguments (paper Section 4.2).

The sampled space is the Cartesian product of four subspaces, each sampled on its own:
rigid-free object configuration x contact location on the surface x collider rotation
in SO(3) x penetration depth. Depths are evenly spaced up to a maximum with a little
noise; the other three are picked from a large candidate set by greedy furthest-point
selection under their own distance:

- contact locations: geodesic distance on the surface, approximated by Dijkstra
  (scipy.sparse.csgraph) over the surface edges plus one "unfolded" link across each
  pair of adjacent triangles. Measured against exact geodesics (test_sampling.py):
  on a flat Kuhn-split lattice face mean +3.1 %, worst +8.2 % (edges alone: +15.9 %,
  +41 %, since the lattice's diagonals are all parallel); on a 2562-vertex icosphere
  mean +1.4 %, worst +4.6 % (edges alone: +6.7 %, +22 %). Furthest-point selection only
  needs a faithful ordering, so this is enough (potpourri3d's heat method would be
  exact to ~1 % but is another dependency).
- collider rotations: the norm of the relative axis-angle ||log(R_i^T R_j)||, the
  angle of R_i^T R_j (a bi-invariant metric on SO(3)).
- configurations: the Euclidean distance between per-entry-normalised relative
  handle transforms F_i^-1 F_j over the edges (i, j) of the handle graph. Point
  handles get a rotation estimated from their graph neighbours (a local Kabsch fit),
  so the features are invariant to rigid motions of the whole object for every
  handle kind ("rigid-free configurations").

Pure numpy / scipy; nothing here solves physics (see ``configurations.py``).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from ..errors import ConfigError
from ..geometry import Pose

DistanceSource = Callable[[int], np.ndarray] | np.ndarray


# ---- greedy furthest-point selection ------------------------------------------------------
def furthest_point_indices(dist: DistanceSource, n: int, start: int = 0) -> np.ndarray:
    """Greedy furthest-point selection of ``n`` items among N candidates.

    dist: an (N, N) distance matrix, or a function i -> (N,) distances from candidate i
          to every candidate (only the n selected rows are ever computed).
    start: the first pick. Each next pick maximises its distance to the picks so far
          (ties: the lowest index, so the result is deterministic).
    Returns (n,) int64 candidate indices in pick order.
    """
    row = (lambda i: np.asarray(dist[i], dtype=np.float64)) if isinstance(dist, np.ndarray) \
        else (lambda i: np.asarray(dist(i), dtype=np.float64))
    d0 = row(int(start))
    N = len(d0)
    if not 1 <= n <= N:
        raise ConfigError(f"furthest-point selection: expected 1 <= n <= {N} candidates, "
                          f"found n={n}")
    picks = np.empty(n, np.int64)
    picks[0] = int(start)
    mind = d0.copy()
    mind[picks[0]] = -np.inf
    for k in range(1, n):
        picks[k] = int(np.argmax(mind))
        mind = np.minimum(mind, row(picks[k]))
        mind[picks[:k + 1]] = -np.inf  # never pick twice, even at distance zero
    return picks


# ---- contact locations: geodesic FPS on the surface ---------------------------------------
def surface_graph(nodes: np.ndarray, faces: np.ndarray, unfold: bool = True) -> sp.csr_matrix:
    """(n, n) symmetric csr of surface path lengths [m] between neighbouring nodes.

    nodes (n, 3), faces (f, 3). Links: every triangle edge, weighted by its length, and
    (``unfold``) for every edge shared by two triangles the link between their two
    opposite vertices, weighted by the straight line across the pair unfolded into a
    plane (kept only where that line crosses the shared edge, so it is a true surface
    path). The unfolded links cut Dijkstra's error on lattice surfaces, whose parallel
    diagonals otherwise make some directions Manhattan-like (up to +41 %).
    """
    n = len(nodes)
    he = faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)  # (3f, 2) half-edges
    opp = faces[:, [2, 0, 1]].reshape(-1)  # (3f,) the vertex opposite each half-edge
    key = np.sort(he, axis=1)
    e, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    w = np.linalg.norm(nodes[e[:, 0]] - nodes[e[:, 1]], axis=1)
    rows, cols, vals = [e[:, 0]], [e[:, 1]], [w]
    if unfold:
        order = np.argsort(inv, kind="stable")
        cnt = np.bincount(inv, minlength=len(e))
        start = np.r_[0, np.cumsum(cnt)[:-1]]
        two = np.flatnonzero(cnt == 2)  # manifold interior edges
        c = opp[order[start[two]]]
        d = opp[order[start[two] + 1]]
        a, b = nodes[e[two, 0]], nodes[e[two, 1]]
        L = np.linalg.norm(b - a, axis=1)
        u = (b - a) / L[:, None]
        cp = np.einsum("ij,ij->i", nodes[c] - a, u)
        dp = np.einsum("ij,ij->i", nodes[d] - a, u)
        ch = np.linalg.norm(nodes[c] - a - cp[:, None] * u, axis=1)
        dh = np.linalg.norm(nodes[d] - a - dp[:, None] * u, axis=1)
        hs = ch + dh
        ok = hs > 1e-15
        cross = cp + (dp - cp) * ch / np.where(ok, hs, 1.0)
        ok &= (cross >= 0) & (cross <= L) & (c != d)
        rows.append(c[ok])
        cols.append(d[ok])
        vals.append(np.sqrt((cp - dp) ** 2 + hs ** 2)[ok])
    r, cl, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    G = sp.coo_matrix((np.r_[v, v], (np.r_[r, cl], np.r_[cl, r])), shape=(n, n)).tocsr()
    G.sum_duplicates()
    return G


def geodesic_distances(graph: sp.csr_matrix, sources: np.ndarray) -> np.ndarray:
    """(len(sources), n) approximate geodesic distances (Dijkstra over surface edges)."""
    return dijkstra(graph, directed=False, indices=np.asarray(sources, np.int64))


def vertex_normals(nodes: np.ndarray, faces: np.ndarray, smoothing: int = 0) -> np.ndarray:
    """(n, 3) unit area-weighted vertex normals of the surface (zero for non-surface nodes).

    ``smoothing`` rounds of averaging over surface edges soften the normals of a
    staircase (lattice) boundary, whose raw vertex normals jump by 45 degrees.
    """
    fn = np.cross(nodes[faces[:, 1]] - nodes[faces[:, 0]], nodes[faces[:, 2]] - nodes[faces[:, 0]])
    N = np.zeros_like(nodes)
    for c in range(3):
        np.add.at(N, faces[:, c], fn)
    if smoothing > 0:
        A = surface_graph(nodes, faces)
        A.data[:] = 1.0
        A = A + sp.identity(len(nodes), format="csr")
        on = np.zeros(len(nodes))
        on[np.unique(faces)] = 1.0
        A = A @ sp.diags(on)  # average over surface neighbours only
        for _ in range(int(smoothing)):
            N = A @ N
    L = np.linalg.norm(N, axis=1)
    out = np.zeros_like(N)
    ok = L > 1e-300
    out[ok] = N[ok] / L[ok, None]
    return out


def contact_region(nodes: np.ndarray, faces: np.ndarray, fixed_nodes=None,
                   min_z_fraction: float = 0.0, box=None) -> np.ndarray:
    """(n,) bool mask of surface nodes allowed as contact locations: not Dirichlet
    nodes, and at least ``min_z_fraction`` of the object's height above its lowest
    point (the jelly: its top and sides, not the fixed bottom and its rim), and inside
    ``box`` [[x0, y0, z0], [x1, y1, z1]] (rest frame [m]) when given: the part of the
    object a scene's colliders touch (the hand: its palm), so only that is modelled."""
    mask = np.zeros(len(nodes), bool)
    mask[np.unique(faces)] = True
    if fixed_nodes is not None and len(fixed_nodes):
        mask[np.asarray(fixed_nodes, np.int64)] = False
    if min_z_fraction > 0:
        z = nodes[:, 2]
        mask &= z >= z.min() + min_z_fraction * np.ptp(z) - 1e-12
    if box is not None:
        b = np.asarray(box, np.float64)
        if b.shape != (2, 3) or not np.all(b[0] <= b[1]):
            raise ConfigError(f"contact region box must be [[x0, y0, z0], [x1, y1, z1]] with "
                              f"x0 <= x1 etc., found {box!r}")
        mask &= np.all((nodes >= b[0]) & (nodes <= b[1]), axis=1)
    return mask


def select_contact_nodes(nodes: np.ndarray, faces: np.ndarray, n: int,
                         region: np.ndarray | None = None, start: int | None = None) -> np.ndarray:
    """(n,) node indices of contact locations: geodesic furthest-point selection.

    nodes (k, 3) object frame (rest or deformed), faces (f, 3) the outward boundary;
    region: optional (k,) bool mask of allowed contact nodes (e.g. not the fixed bottom).
    Geodesic paths may cross the whole surface; only the picks are restricted.
    start: first node (default: the allowed node closest to the region's centroid,
    which makes the result deterministic and independent of node numbering quirks).
    """
    surf = np.unique(faces)
    cand = surf if region is None else surf[np.asarray(region, bool)[surf]]
    if len(cand) == 0:
        raise ConfigError("contact region is empty: no surface node is allowed")
    if start is None:
        c = nodes[cand].mean(axis=0)
        start = int(cand[np.argmin(np.linalg.norm(nodes[cand] - c, axis=1))])
    pos = np.searchsorted(cand, start)
    if pos >= len(cand) or cand[pos] != start:
        raise ConfigError(f"start node {start} is not an allowed contact node")
    G = surface_graph(nodes, faces)
    picks = furthest_point_indices(lambda i: geodesic_distances(G, [cand[i]])[0, cand], n, int(pos))
    return cand[picks]


# ---- collider rotations: FPS on SO(3) -------------------------------------------------------
def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def rotation_distances(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(a, b) angles ||log(Ra_i^T Rb_j)|| [rad] in [0, pi]; Ra (a, 3, 3), Rb (b, 3, 3).

    tr(Ra^T Rb) = sum of the elementwise product, so the whole matrix is one matmul.
    Near 0 the arccos form loses precision (~1e-8 rad); the chord form is used there.
    Rotation matrices with rounding errors give angles accurate to ~1e-15 rad near 0.
    """
    A = Ra.reshape(len(Ra), 9)
    B = Rb.reshape(len(Rb), 9)
    c = np.clip((A @ B.T - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(c)
    i, j = np.nonzero(c > 0.99)
    if len(i):  # ||Ra - Rb||_F = 2 sqrt(2) sin(theta / 2), from the differences themselves
        chord = np.linalg.norm(A[i] - B[j], axis=1)
        ang[i, j] = 2.0 * np.arcsin(np.minimum(chord / np.sqrt(8.0), 1.0))
    return ang


def select_rotations(n: int, rng: np.random.Generator, candidates: int = 2000,
                     include_identity: bool = True) -> np.ndarray:
    """(n, 3, 3) collider rotations by furthest-point selection on SO(3).

    Candidates: ``candidates`` uniform random rotations (seeded by ``rng``), with the
    identity first when ``include_identity`` (then the identity is the first pick).
    """
    C = random_rotations(candidates, rng)
    if include_identity:
        C[0] = np.eye(3)
    picks = furthest_point_indices(lambda i: rotation_distances(C[i:i + 1], C)[0], n, 0)
    return C[picks]


# ---- depths -----------------------------------------------------------------------------------
def depth_schedule(max_depth: float, m: int, noise: float, rng: np.random.Generator) -> np.ndarray:
    """(m,) increasing depths [m] in (0, max_depth]: evenly spaced (k / m) max_depth,
    k = 1..m, each moved shallower by uniform noise in [0, noise) of the spacing (so the
    maximum is never exceeded: a sphere's max depth may be its radius)."""
    if m < 1 or max_depth <= 0 or not 0 <= noise < 1:
        raise ConfigError(f"depth schedule: expected m >= 1, max_depth > 0, 0 <= noise < 1; "
                          f"found m={m}, max_depth={max_depth}, noise={noise}")
    h = max_depth / m
    return h * np.arange(1, m + 1) - h * noise * rng.random(m)


# ---- collider placement ---------------------------------------------------------------------
def place_collider(collider, R: np.ndarray, point: np.ndarray, normal: np.ndarray,
                   depth: float) -> Pose:
    """Collider pose (world) pressing ``depth`` [m] into the surface at ``point`` (3,).

    The collider comes from outside along -normal (normal: (3,) outward unit, world);
    its support point along -normal, s = R support(R^T (-normal)) + t, is put at
    point - depth * normal, so the collider's leading point is ``depth`` below the
    surface point. For a locally flat leading face (sphere, box face) the surface
    point's signed distance to the posed collider is then exactly -depth.
    """
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    nrm = np.asarray(normal, dtype=np.float64).reshape(3)
    nrm = nrm / np.linalg.norm(nrm)
    dl = R.T @ (-nrm)
    dl[np.abs(dl) < 1e-9] = 0.0  # rounding must not turn a face-aligned direction into a corner
    s_local = np.asarray(collider.support(dl), dtype=np.float64).reshape(3)
    t = np.asarray(point, dtype=np.float64).reshape(3) - depth * nrm - R @ s_local
    return Pose(R, t)


# ---- rigid-free object configurations --------------------------------------------------------
def _polar_rotations(M: np.ndarray) -> np.ndarray:
    """(k, 3, 3) closest proper rotations to the matrices M (k, 3, 3) (Kabsch)."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def handle_frames_rigid_free(subspace, Q: np.ndarray) -> np.ndarray:
    """(N, H, 4, 4) homogeneous handle frames whose relative transforms are rigid-free.

    Q: (N, D) subspace states. Frame handles / bones keep their affine [A | t]; a point
    handle h gets the rotation R_h best fitting its graph neighbours' displacement from
    rest (Kabsch of sum_j (t_j - t_h)(c_j - c_h)^T, plus a tiny share of the whole
    object's fit so isolated handles are defined). Under a rigid motion T of the whole
    configuration every frame becomes T F_h, so F_i^-1 F_j is unchanged.
    """
    Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
    F = np.stack([subspace.frames(q) for q in Q])  # (N, H, 3, 4)
    N, H = F.shape[:2]
    point = np.asarray(subspace.kinds) == 0
    if point.any():
        c = subspace.centres  # (H, 3) rest handle positions
        t = F[:, :, :, 3]  # (N, H, 3)
        E = np.asarray(subspace.edges, np.int64).reshape(-1, 2)
        i, j = np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]]
        dt = t[:, j] - t[:, i]  # (N, 2E, 3)
        dc = c[j] - c[i]  # (2E, 3)
        M = np.zeros((N, H, 3, 3))
        np.add.at(M, (slice(None), i), dt[:, :, :, None] * dc[None, :, None, :])
        tg = t - t.mean(axis=1, keepdims=True)
        cg = c - c.mean(axis=0)
        Mg = np.einsum("nha,hb->nab", tg, cg)
        ni = np.linalg.norm(M.reshape(N, H, 9), axis=2)  # (N, H)
        ng = np.linalg.norm(Mg.reshape(N, 9), axis=1)  # (N,)
        w = (1e-3 * ni + 1e-12) / np.maximum(ng, 1e-300)[:, None]  # rotation-invariant weights
        M = M + w[:, :, None, None] * Mg[:, None]
        Rp = _polar_rotations(M[:, point].reshape(-1, 3, 3)).reshape(N, int(point.sum()), 3, 3)
        F[:, point, :, :3] = Rp
    out = np.zeros((N, H, 4, 4))
    out[:, :, :3] = F
    out[:, :, 3, 3] = 1.0
    return out


def configuration_features(subspace, Q: np.ndarray) -> np.ndarray:
    """(N, E, 12) relative handle transforms F_i^-1 F_j over the handle-graph edges
    (i, j) (rows 0..2 of the 4x4 product, row-major): rigid-free (Section 4.2)."""
    T = handle_frames_rigid_free(subspace, Q)
    E = np.asarray(subspace.edges, np.int64).reshape(-1, 2)
    if len(E) == 0:
        raise ConfigError("configuration distance needs a handle graph: subspace.edges is empty")
    rel = np.linalg.solve(T[:, E[:, 0]], T[:, E[:, 1]])  # (N, E, 4, 4)
    return rel[:, :, :3, :].reshape(len(T), len(E), 12)


def normalise_features(feat: np.ndarray) -> np.ndarray:
    """(N, E * 12) features with each entry standardised over the N candidates; entries
    that do not vary (std below 1e-9 of their magnitude, e.g. a point handle pair's
    fixed rotation) are set to zero instead of amplifying rounding noise."""
    X = feat.reshape(len(feat), -1)
    mu = X.mean(axis=0)
    sd = X.std(axis=0)
    live = sd > 1e-9 * (np.abs(X).max(axis=0) + 1e-12)
    Z = np.zeros_like(X)
    Z[:, live] = (X[:, live] - mu[live]) / sd[live]
    return Z


def configuration_distances(subspace, Q: np.ndarray) -> np.ndarray:
    """(N, N) Euclidean distances between normalised relative handle transforms."""
    Z = normalise_features(configuration_features(subspace, Q))
    sq = (Z ** 2).sum(1)
    return np.sqrt(np.maximum(sq[:, None] + sq[None] - 2 * Z @ Z.T, 0.0))


def select_configurations(subspace, Q: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """(n,) indices into the candidate states Q (N, D) by furthest-point selection."""
    return furthest_point_indices(configuration_distances(subspace, Q), n, start)
