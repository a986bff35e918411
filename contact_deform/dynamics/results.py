"""The Simulator's per-frame output and small geometric helpers (``simulator.py``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Pose, axis_angle_to_matrix, matrix_to_axis_angle
from .contact import ContactInfo


@dataclass
class StepResult:
    """One frame's output.

    vertices: (k, 3) float64 deformed render surface, world [m] (x_s + u)
    t: simulation time after the step [s]
    ok: the vertices are a valid simulation result (finite, plausible)
    recovered: the frame needed a retry with more substeps
    fallback: the frame was solved without the learned fields although config.use_fields
        asked for them (a failed step's recovery), or held (then ok is False)
    step_seconds: wall time of step() [s]
    contacts: collider name -> ContactInfo
    max_displacement: largest learned contact displacement |u| this frame [m]
    """

    vertices: np.ndarray
    t: float
    ok: bool
    recovered: bool
    fallback: bool
    step_seconds: float
    contacts: dict[str, ContactInfo]
    max_displacement: float
    field_points: int = 0  # points the fields were evaluated at
    newton_iterations: int = 0
    cpu_seconds: float = 0.0  # thread CPU time of step() [s] (robust on a shared machine)


def _vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(k,) lumped vertex areas [m^2]: a third of each incident triangle's area."""
    a = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    return np.bincount(F.ravel(), weights=np.repeat(a / 3.0, 3), minlength=len(V))


def contact_samples(V: np.ndarray, F: np.ndarray, areas: np.ndarray,
                    spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(mask (k,), areas (k,)): about one render vertex per ``spacing`` for the contact energy.

    The rest surface V (k, 3) is binned in a voxel grid of that size, each bin split further
    by the octant of the vertex normals (so the two sides of a part thinner than a voxel stay
    apart). Per bin the vertex nearest the bin's centroid is kept and carries the bin's total
    area (the penalty integral sum_i k a_i phi_i^2 / 2 keeps its total area); every other
    vertex gets area 0 and is not a contact row. spacing <= 0: every vertex, areas as given."""
    k = len(V)
    if spacing <= 0:
        return np.ones(k, bool), np.asarray(areas, float)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # area-weighted normals
    n = np.zeros((k, 3))
    for c in range(3):
        np.add.at(n, F[:, c], fn)
    octant = (n > 0).astype(np.int64) @ np.array([1, 2, 4])
    cell = np.floor((V - V.min(axis=0)) / spacing).astype(np.int64)
    dims = cell.max(axis=0) + 1
    key = ((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]) * 8 + octant
    _, bin_of, counts = np.unique(key, return_inverse=True, return_counts=True)
    bin_of = bin_of.ravel()
    cen = np.zeros((len(counts), 3))
    np.add.at(cen, bin_of, V)
    cen /= counts[:, None]
    d2 = np.einsum("ij,ij->i", V - cen[bin_of], V - cen[bin_of])
    order = np.lexsort((d2, bin_of))  # per bin, nearest its centroid first
    first = order[np.r_[0, np.flatnonzero(np.diff(bin_of[order])) + 1]]
    mask = np.zeros(k, bool)
    mask[first] = True
    out = np.zeros(k)
    out[first] = np.bincount(bin_of, weights=areas, minlength=len(counts))[bin_of[first]]
    return mask, out


def _interp_pose(a: Pose, b: Pose, s: float) -> Pose:
    """Pose a -> b at fraction s (translation linear, rotation along the geodesic)."""
    if s >= 1.0:
        return b
    w = matrix_to_axis_angle(a.R.T @ b.R)
    return Pose(a.R @ axis_angle_to_matrix(s * w), (1 - s) * a.t + s * b.t)
