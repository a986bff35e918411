"""Tetrahedral volume meshes and embedded render surfaces.

Conventions used across the package:
- object (rest) frame, metres, float64 for geometry, int64 for indices;
- a tet ``(a, b, c, d)`` is positively oriented: det[b-a, c-a, d-a] > 0;
- boundary faces are oriented outward (right-hand rule).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import MeshError

# The 6 tets of the Kuhn (Freudenthal) split of a unit cube; corner index = i + 2 j + 4 k.
_KUHN = np.array(
    [[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]],
    dtype=np.int64,
)

# Faces of tet (a, b, c, d) opposite to d, c, b, a, oriented outward for a positive tet.
_TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)


def tet_signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m,) signed volumes of the tets."""
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def orient_tets(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Return tets with every element positively oriented (swaps two indices where needed)."""
    tets = np.array(tets, dtype=np.int64, copy=True)
    neg = tet_signed_volumes(nodes, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(f, 3) outward boundary triangles of a positively oriented tet mesh (vectorised)."""
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inv.ravel()] == 1]


@dataclass
class TetMesh:
    """A tetrahedral volume mesh.

    nodes: (n, 3) float64 rest positions, object frame [m]
    tets:  (m, 4) int64 node indices, positively oriented
    """

    nodes: np.ndarray
    tets: np.ndarray
    faces: np.ndarray = field(init=False)  # (f, 3) outward boundary triangles
    surface_nodes: np.ndarray = field(init=False)  # (s,) sorted indices of boundary nodes

    def __post_init__(self) -> None:
        self.nodes = np.ascontiguousarray(self.nodes, dtype=np.float64)
        self.tets = np.ascontiguousarray(self.tets, dtype=np.int64)
        if self.nodes.ndim != 2 or self.nodes.shape[1] != 3:
            raise MeshError(f"nodes must be (n, 3), got {self.nodes.shape}")
        if self.tets.ndim != 2 or self.tets.shape[1] != 4:
            raise MeshError(f"tets must be (m, 4), got {self.tets.shape}")
        if self.tets.size and (self.tets.min() < 0 or self.tets.max() >= len(self.nodes)):
            raise MeshError(f"tet indices must lie in [0, {len(self.nodes)}), got "
                            f"[{self.tets.min()}, {self.tets.max()}]")
        if not np.all(np.isfinite(self.nodes)):
            raise MeshError("nodes contain non-finite values")
        vol = tet_signed_volumes(self.nodes, self.tets)
        if np.any(vol <= 0):
            raise MeshError(f"{int(np.sum(vol <= 0))} tets are degenerate or inverted "
                            "(call orient_tets first)")
        self.faces = boundary_faces(self.tets)
        self.surface_nodes = np.unique(self.faces)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def volumes(self) -> np.ndarray:
        """(m,) rest volumes [m^3]."""
        return tet_signed_volumes(self.nodes, self.tets)

    def edges(self) -> np.ndarray:
        """(e, 2) unique undirected edges of the tets, sorted per row."""
        pairs = self.tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2)
        return np.unique(np.sort(pairs, axis=1), axis=0)

    def lumped_masses(self, density: float) -> np.ndarray:
        """(n,) lumped nodal masses [kg]: a quarter of each incident tet's mass."""
        m = np.zeros(self.n_nodes)
        np.add.at(m, self.tets.ravel(), np.repeat(self.volumes * density / 4.0, 4))
        return m

    def digest(self) -> str:
        """A short content hash (nodes rounded to 1e-9 m, tets): identifies the mesh in files."""
        h = hashlib.sha256()
        h.update(np.round(self.nodes, 9).tobytes())
        h.update(self.tets.tobytes())
        return h.hexdigest()[:16]


def box_tet_mesh(lo, hi, shape) -> TetMesh:
    """A regular lattice of ``shape = (nx, ny, nz)`` cells over the box [lo, hi], 6 tets per cell."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    nx, ny, nz = (int(s) for s in shape)
    if min(nx, ny, nz) < 1 or np.any(hi <= lo):
        raise MeshError(f"need a non-empty box and at least one cell per axis, got {lo}, {hi}, {shape}")
    gx, gy, gz = (np.linspace(lo[i], hi[i], n + 1) for i, n in enumerate((nx, ny, nz)))
    X, Y, Z = np.meshgrid(gx, gy, gz, indexing="ij")
    nodes = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    corners = np.stack(
        [nid(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)) for c in range(8)], axis=1
    )
    tets = corners[:, _KUHN].reshape(-1, 4)
    return TetMesh(nodes, orient_tets(nodes, tets))


@dataclass
class RenderSurface:
    """A triangle surface embedded in a tet mesh by barycentric coordinates.

    vertices: (k, 3) float64 rest positions, object frame [m]
    faces:    (f, 3) int64, outward
    embed:    (k, n_nodes) csr barycentric matrix: x_render = embed @ x_nodes
    """

    vertices: np.ndarray
    faces: np.ndarray
    embed: sp.csr_matrix

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def edges(self) -> np.ndarray:
        """(e, 2) unique undirected edges of the triangles."""
        pairs = self.faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
        return np.unique(np.sort(pairs, axis=1), axis=0)


def boundary_surface(mesh: TetMesh) -> RenderSurface:
    """The tet boundary as a render surface (vertices re-indexed, identity embedding)."""
    idx = mesh.surface_nodes
    remap = -np.ones(mesh.n_nodes, dtype=np.int64)
    remap[idx] = np.arange(len(idx))
    embed = sp.csr_matrix(
        (np.ones(len(idx)), (np.arange(len(idx)), idx)), shape=(len(idx), mesh.n_nodes)
    )
    return RenderSurface(mesh.nodes[idx].copy(), remap[mesh.faces], embed)
