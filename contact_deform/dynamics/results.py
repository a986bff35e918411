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
    fallback: the frame was solved without the learned fields, or held (then ok is False)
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


def _interp_pose(a: Pose, b: Pose, s: float) -> Pose:
    """Pose a -> b at fraction s (translation linear, rotation along the geodesic)."""
    if s >= 1.0:
        return b
    w = matrix_to_axis_angle(a.R.T @ b.R)
    return Pose(a.R @ axis_angle_to_matrix(s * w), (1 - s) * a.t + s * b.t)
