"""The point's geometry inputs of the contact field (``FieldConfig.geometry_input``).

Section 3.2's field reads a point through its position in the collider frame and the
sparsified configuration W(X) q (Eq. 4): where the point is relative to the collider, and
which handles move it. Neither says what the object's surface looks like around the
point, and on a curved object (the duck's head, beak and tail) the dent a press leaves
depends on it: where the nodes under the collider slide to is set by the surface's slope
against the press and by its curvature (measured in session 19: half the duck's held-out
error lay in the tangential motion of the nodes under the sphere). The paper leaves the
point's inputs beyond X_c and W(X) q open; this adds three material attributes of the
point X, fixed like W(X) (they do not depend on q, so the field's derivatives are those of
Eq. 4):

- n(X) (3): the rest surface's outward unit normal at the surface node nearest X
  (area-weighted vertex normal); it enters the first layer in the field's frame, n R_f
  (``FieldRuntime.prepare`` turns its weights with the frame);
- phi(X) (1): X's depth below the rest surface, |(X - x_s) . n| against that node x_s [m];
- kappa(X) (1): a discrete mean curvature at that node, (x_s - mean of its surface
  neighbours) . n / h^2 with h the surface's mean edge length [1/m] (the umbrella
  operator; positive where the surface is convex).

A point on the simulation surface (every surface node, every render vertex the package
embeds) is its own nearest surface node; an off-surface point takes the nearest node's
normal and curvature (piecewise constant over the nodes' Voronoi cells).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sampling import vertex_normals

# [n (3) ; phi (1) ; kappa (1)]: the columns FieldConfig.geometry_input adds to a point's inputs
GEOMETRY_INPUTS = 5


def umbrella_curvature(x: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(n,) (x_i - mean of x_i's neighbours along the surface edges) . n_i / h^2, with h
    the mean surface edge length: a discrete mean curvature [1/m] (about 1 / (2 R) on a
    sphere of radius R meshed evenly; zero at nodes no face uses)."""
    x = np.asarray(x, np.float64)
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)  # each edge both ways, once
    nb = np.zeros_like(x)
    cnt = np.zeros(len(x))
    np.add.at(nb, e[:, 0], x[e[:, 1]])
    np.add.at(cnt, e[:, 0], 1.0)
    h = float(np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1).mean())
    kap = np.zeros(len(x))
    on = cnt > 0
    kap[on] = ((x[on] - nb[on] / cnt[on, None]) * normals[on]).sum(1) / h ** 2
    return kap


@dataclass
class PointGeometry:
    """The rest surface's geometry, for the inputs of any rest point (module docstring).

    nodes (n, 3) rest nodes; surface_nodes (s,) the boundary nodes; normals (n, 3) and
    curvature (n,) at every node (zero off the surface)."""

    nodes: np.ndarray
    surface_nodes: np.ndarray
    normals: np.ndarray
    curvature: np.ndarray

    @classmethod
    def build(cls, mesh) -> "PointGeometry":
        """From a TetMesh (its rest nodes and outward boundary faces)."""
        x = np.asarray(mesh.nodes, np.float64)
        vn = vertex_normals(x, mesh.faces)
        return cls(x, np.asarray(mesh.surface_nodes, np.int64), vn,
                   umbrella_curvature(x, mesh.faces, vn))

    def nearest_surface_node(self, points: np.ndarray) -> np.ndarray:
        """(k,) the surface node nearest each rest point (k, 3)."""
        from scipy.spatial import cKDTree

        tree = getattr(self, "_tree", None)
        if tree is None:
            tree = self._tree = cKDTree(self.nodes[self.surface_nodes])
        _, j = tree.query(np.asarray(points, np.float64).reshape(-1, 3))
        return self.surface_nodes[j]

    def inputs(self, points: np.ndarray | None = None) -> np.ndarray:
        """(k, 5) [n ; phi ; kappa] of the rest points (k, 3) (default: every node)."""
        pts = self.nodes if points is None else np.asarray(points, np.float64).reshape(-1, 3)
        s = self.nearest_surface_node(pts)
        n = self.normals[s]
        phi = np.abs(((pts - self.nodes[s]) * n).sum(1))
        return np.hstack([n, phi[:, None], self.curvature[s][:, None]])


def node_geometry(mesh) -> np.ndarray:
    """(n, 5) the geometry inputs at every node of ``mesh`` (cached on the mesh)."""
    g = getattr(mesh, "_field_geometry", None)
    if g is None:
        g = PointGeometry.build(mesh).inputs()
        try:
            mesh._field_geometry = g
        except AttributeError:  # a frozen mesh: no cache
            pass
    return g
