"""Mesh convergence of the ground truth: the same contact solve on a uniformly refined copy
of the simulation mesh, read back at the simulation nodes.

The training targets (paper Section 4.3) are FEM solutions on the simulation mesh itself.
Where a collider's contact patch spans only a few tets, that solution is far from the
continuum one; how far is measured by solving again on the mesh refined 1:8 (every edge
split at its midpoint), where the simulation nodes are still nodes (the first n) and
the subspace carries over exactly: the refined basis is U_f = P U and x_s,f = P x_s, P the
linear interpolation from the simulation nodes (the refined subspace is the coarse one
interpolated linearly over each tet: both meshes describe the same motion x_s). The
null-space constraint is U_f^T d_f = 0 on the refined mesh, the same discrete constraint at
the finer resolution. A node is fixed (Dirichlet) on the refined mesh where all its parents
are.

Red refinement after J. Bey, "Tetrahedral grid refinement" (Computing 55, 1995): the four
corner tets, and the inner octahedron cut along its shortest diagonal. All eight children
have 1/8 of the parent's volume, and neighbouring tets split their shared face the same
way, so the refined mesh is conforming.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import MeshError
from ..mesh import TetMesh, orient_tets

# a tet's six edges, in the order (ab, ac, ad, bc, bd, cd)
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
# the octahedron's three diagonals (pairs of opposite edge midpoints, as indices into
# _EDGES) and, for each, the other four midpoints in cyclic order around it
_DIAGONALS = np.array([[0, 5], [1, 4], [2, 3]], dtype=np.int64)  # ab-cd, ac-bd, ad-bc
_CYCLES = np.array([[1, 2, 4, 3], [0, 3, 5, 2], [0, 1, 5, 4]], dtype=np.int64)


def _red_children(Xf: np.ndarray, T: np.ndarray, mid: np.ndarray) -> np.ndarray:
    """(8 m, 4) Bey's eight children of the tets T (m, 4), whose six edge midpoints (in
    _EDGES order) are the nodes mid (m, 6) of Xf (unoriented)."""
    a, b, c, d = T.T
    ab, ac, ad, bc, bd, cd = mid.T
    corners = [np.stack(v, axis=1) for v in ((a, ab, ac, ad), (ab, b, bc, bd),
                                             (ac, bc, c, cd), (ad, bd, cd, d))]
    # the octahedron: cut along its shortest diagonal (the best-shaped children)
    length = np.stack([np.linalg.norm(Xf[mid[:, i]] - Xf[mid[:, j]], axis=1)
                       for i, j in _DIAGONALS], axis=1)
    k = np.argmin(length, axis=1)
    p, q = (np.take_along_axis(mid, _DIAGONALS[k][:, [i]], axis=1)[:, 0] for i in (0, 1))
    cyc = np.take_along_axis(mid, _CYCLES[k], axis=1)  # (m, 4)
    inner = [np.stack([p, q, cyc[:, i], cyc[:, (i + 1) % 4]], axis=1) for i in range(4)]
    return np.concatenate(corners + inner)


def _midpoint_map(n: int, edges: np.ndarray) -> sp.csr_matrix:
    """(n + m, n): the identity on n nodes, then each edge's midpoint from its two ends."""
    m = len(edges)
    rows = np.concatenate([np.arange(n), n + np.arange(m), n + np.arange(m)])
    cols = np.concatenate([np.arange(n), edges[:, 0], edges[:, 1]])
    vals = np.concatenate([np.ones(n), np.full(2 * m, 0.5)])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n + m, n))


def refine_tets(mesh: TetMesh) -> tuple[TetMesh, sp.csr_matrix]:
    """(refined mesh, P): the 1:8 red refinement of ``mesh`` and the (n_f, n) linear
    interpolation P from its nodes (x_f = P x). The first n refined nodes are the
    original nodes, in order; the others are the edge midpoints."""
    X, T = mesh.nodes, mesh.tets
    n = len(X)
    if len(T) == 0:
        raise MeshError("refine_tets: the mesh has no tets")
    e = np.sort(T[:, _EDGES].reshape(-1, 2), axis=1)
    edges, inv = np.unique(e, axis=0, return_inverse=True)
    mid = inv.reshape(-1, 6) + n  # (m, 6) midpoint node of each tet edge
    Xf = np.vstack([X, 0.5 * (X[edges[:, 0]] + X[edges[:, 1]])])
    fine = TetMesh(Xf, orient_tets(Xf, _red_children(Xf, T, mid)))
    return fine, _midpoint_map(n, edges)


def refined_fixed_nodes(fixed_nodes, P: sp.spmatrix) -> np.ndarray:
    """Refined nodes that are fixed: those whose parents (the nonzeros of their row of P)
    are all fixed nodes."""
    P = sp.csr_matrix(P)
    fixed = np.zeros(P.shape[1], bool)
    if fixed_nodes is not None and len(fixed_nodes):
        fixed[np.asarray(fixed_nodes, dtype=np.int64)] = True
    parents = np.diff(P.indptr)
    fixed_parents = np.add.reduceat(fixed[P.indices].astype(np.int64), P.indptr[:-1]) \
        if P.nnz else np.zeros(P.shape[0], np.int64)
    return np.flatnonzero((parents > 0) & (fixed_parents == parents))


class RefinedProblem:
    """A simulation mesh refined ``levels`` times (1:8 each), with its subspace basis and
    Dirichlet nodes carried over: ``mesh``, ``P`` (n_f, n), ``basis`` (3 n_f, k),
    ``fixed_nodes``. ``lift`` and ``restrict`` move node arrays between the meshes."""

    def __init__(self, mesh: TetMesh, basis: sp.spmatrix, fixed_nodes=None, levels: int = 1):
        if int(levels) != levels or levels < 1:
            raise MeshError(f"refinement levels must be an integer >= 1, got {levels!r}")
        self.coarse, self.levels = mesh, int(levels)
        P = sp.identity(mesh.n_nodes, format="csr")
        fine = mesh
        for _ in range(self.levels):
            fine, Pk = refine_tets(fine)
            P = sp.csr_matrix(Pk @ P)
        self.mesh, self.P = fine, P
        self.basis = sp.csr_matrix(sp.kron(P, sp.identity(3), format="csr") @ sp.csr_matrix(basis))
        self.fixed_nodes = refined_fixed_nodes(fixed_nodes, P)

    def lift(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n_f, 3): linear interpolation (exact for x_s, which is linear in X)."""
        return np.asarray(self.P @ np.asarray(x, dtype=np.float64).reshape(-1, 3))

    def restrict(self, x: np.ndarray) -> np.ndarray:
        """(n_f, 3) -> (n, 3): the values at the simulation nodes (the first n)."""
        return np.asarray(x).reshape(-1, 3)[: self.coarse.n_nodes]


def relative_difference(d_refined: np.ndarray, d: np.ndarray) -> float:
    """||d - d_refined|| / ||d_refined|| over the simulation nodes (0 when both vanish)."""
    ref = float(np.linalg.norm(d_refined))
    diff = float(np.linalg.norm(np.asarray(d) - np.asarray(d_refined)))
    return diff / ref if ref > 0 else (0.0 if diff == 0 else float("inf"))


class RefinedSolver:
    """The null-space contact solve (``NullSpaceSolver``, Sec. 4.3) on the refined mesh of a
    ``RefinedProblem``. ``solve`` takes simulation-mesh x_s (n, 3) and a warm start on the
    refined mesh (n_f, 3) or None; ``free_relaxation`` is the solve with no collider in reach
    (what the generator subtracts from a deformed configuration's targets)."""

    def __init__(self, mesh: TetMesh, material, basis: sp.spmatrix, fixed_nodes=None,
                 settings=None, levels: int = 1):
        from .solver import NullSpaceSolver

        self.problem = RefinedProblem(mesh, basis, fixed_nodes, levels)
        pr = self.problem
        self.solver = NullSpaceSolver(pr.mesh, material, pr.basis, pr.fixed_nodes, settings)

    def solve(self, x_s: np.ndarray, collider, pose, d0=None, d0_pose=None):
        return self.solver.solve(self.problem.lift(x_s), collider, pose, d0, d0_pose)

    def free_relaxation(self, x_s: np.ndarray, collider):
        from .solver import far_pose

        x = self.problem.lift(x_s)
        return self.solver.solve(x, collider, far_pose(x))


# ---------------------------------------------------------------------------------------
# Local refinement: only the tets near a contact are split (one level), the others are
# kept, and the midpoints on a kept tet's edge hang there (x_h = (x_a + x_b) / 2). With
# linear tets that makes the displacement continuous across the interface: a refined face
# next to a kept tet is linear on its four children exactly when its edge midpoints are
# the means of the edge ends. The unknowns are the independent nodes (the simulation nodes
# and the midpoints that do not hang); T maps them to every node.

# a tet's four faces (as node sets: their keys are sorted)
_TET_FACE_IDX = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


def _edge_keys(e: np.ndarray, n: int) -> np.ndarray:
    e = np.sort(np.asarray(e, dtype=np.int64).reshape(-1, 2), axis=1)
    return e[:, 0] * n + e[:, 1]


@dataclass
class LocalRefinement:
    """The simulation mesh refined 1:8 in some tets (``refine_local``), the others kept.
    ``mesh``: every node (the n simulation nodes first, then the midpoints) and tet
    (the kept tets, then the children), with the true boundary (a kept tet's face against a
    refined neighbour is not boundary). ``P`` (n_all, n): linear interpolation from the
    simulation nodes. ``T`` (n_all, n_ind): every node from the independent ones
    (``independent``, node indices; a hanging node is the mean of its edge's ends).
    ``hanging``: the midpoints that lie on a kept tet's edge."""

    mesh: TetMesh
    P: sp.csr_matrix
    T: sp.csr_matrix
    independent: np.ndarray
    hanging: np.ndarray


def refine_local(mesh: TetMesh, refined) -> LocalRefinement:
    """Split the tets where ``refined`` (a (m,) bool mask) is True (Bey's red refinement),
    keep the others; see ``LocalRefinement``."""
    X, tets = mesh.nodes, mesh.tets
    n = len(X)
    mask = np.asarray(refined, dtype=bool).reshape(-1)
    if mask.shape != (len(tets),):
        raise MeshError(f"refine_local: the mask must have one entry per tet ({len(tets)}), "
                        f"got {mask.shape}")
    if not mask.any():
        raise MeshError("refine_local: no tet is marked for refinement")
    Rt, Kt = tets[mask], tets[~mask]
    edges, inv = np.unique(np.sort(Rt[:, _EDGES].reshape(-1, 2), axis=1), axis=0,
                           return_inverse=True)
    mid = inv.reshape(-1, 6) + n
    Xf = np.vstack([X, 0.5 * (X[edges[:, 0]] + X[edges[:, 1]])])
    children = _red_children(Xf, Rt, mid)
    all_tets = orient_tets(Xf, np.concatenate([Kt, children]))
    ekey = _edge_keys(edges, n)
    kept_keys = np.unique(_edge_keys(Kt[:, _EDGES], n)) if len(Kt) else np.zeros(0, np.int64)
    hang = np.isin(ekey, kept_keys)  # (e,) midpoint lies on a kept tet's edge
    hanging = n + np.flatnonzero(hang)
    independent = np.concatenate([np.arange(n), n + np.flatnonzero(~hang)])
    n_all, n_ind = len(Xf), len(independent)
    col = np.full(n_all, -1, dtype=np.int64)
    col[independent] = np.arange(n_ind)
    h_edges = edges[hang]
    rows = np.concatenate([independent, hanging, hanging])
    cols = np.concatenate([col[independent], col[h_edges[:, 0]], col[h_edges[:, 1]]])
    vals = np.concatenate([np.ones(n_ind), np.full(2 * len(hanging), 0.5)])
    T = sp.csr_matrix((vals, (rows, cols)), shape=(n_all, n_ind))
    # the boundary: the simulation mesh's triangles, those of refined tets split in four
    faces = mesh.faces
    fkey = np.sort(faces, axis=1)
    rkeys = np.unique(np.sort(Rt[:, _TET_FACE_IDX].reshape(-1, 3), axis=1), axis=0)
    in_r = _rows_in(fkey, rkeys)
    order = np.argsort(ekey)

    def midpoint(a, b):
        k = _edge_keys(np.stack([a, b], axis=1), n)
        return n + order[np.searchsorted(ekey[order], k)]

    # a refined triangle (a, b, c) split in four with the parent's orientation
    fs = faces[in_r]
    a, b, c = fs.T
    ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
    split = np.concatenate([np.stack(v, axis=1) for v in
                            ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    fine = TetMesh(Xf, all_tets)
    fine.faces = np.concatenate([faces[~in_r], split])
    fine.surface_nodes = np.unique(fine.faces)
    return LocalRefinement(fine, _midpoint_map(n, edges), T, independent, hanging)


def _rows_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) whether each row of the int array a (k, 3) is a row of b."""
    dt = np.dtype([("", a.dtype)] * a.shape[1])
    return np.isin(np.ascontiguousarray(a).view(dt).ravel(), np.ascontiguousarray(b).view(dt).ravel())


def tets_near(mesh: TetMesh, points, radius: float) -> np.ndarray:
    """(m,) tets with a node within ``radius`` of any of ``points`` (rest frame)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d, _ = cKDTree(pts).query(mesh.nodes)
    near = d <= float(radius)
    return near[mesh.tets].any(axis=1)


class LocalRefinedSolver:
    """The null-space contact solve (Sec. 4.3) on the simulation mesh refined once in a
    region (``refined``, a tet mask, e.g. ``tets_near`` a contact): the ground truth
    resolved where the contact is, at a fraction of the cost of refining everywhere. The
    subspace is the simulation mesh's, interpolated (x_s,f = P x_s), and the null-space
    constraint is U^T d = 0 at the simulation nodes, so a solution read at them
    (``restrict``) lies in the null space the field's output is projected onto. A node is
    fixed where all its parents are. ``solve`` takes simulation-mesh x_s (n, 3) and a warm
    start on the simulation nodes (n, 3) or on every node (n_all, 3), or None."""

    def __init__(self, mesh: TetMesh, material, basis: sp.spmatrix, fixed_nodes, refined,
                 settings=None):
        from .solver import NullSpaceSolver

        self.coarse = mesh
        self.local = lr = refine_local(mesh, refined)
        n, n_ind = mesh.n_nodes, len(lr.independent)
        basis = sp.csr_matrix(basis)
        C = sp.vstack([basis, sp.csr_matrix((3 * (n_ind - n), basis.shape[1]))]).tocsr()
        fixed_all = refined_fixed_nodes(fixed_nodes, lr.P)
        pos = np.full(lr.mesh.n_nodes, -1, dtype=np.int64)
        pos[lr.independent] = np.arange(n_ind)
        fixed_ind = pos[fixed_all]
        self.solver = NullSpaceSolver(lr.mesh, material, C, fixed_ind[fixed_ind >= 0], settings,
                                      tie=lr.T)

    def lift(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.local.P @ np.asarray(x, dtype=np.float64).reshape(-1, 3))

    def restrict(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x).reshape(-1, 3)[: self.coarse.n_nodes]

    def _warm(self, d0):
        if d0 is None:
            return None
        d0 = np.asarray(d0, dtype=np.float64).reshape(-1, 3)
        if len(d0) == self.coarse.n_nodes:
            d0 = self.lift(d0)
        return d0[self.local.independent]

    def solve(self, x_s: np.ndarray, collider, pose, d0=None, d0_pose=None):
        return self.solver.solve(self.lift(x_s), collider, pose, self._warm(d0), d0_pose)

    def free_relaxation(self, x_s: np.ndarray, collider):
        from .solver import far_pose

        x = self.lift(x_s)
        return self.solver.solve(x, collider, far_pose(x))
