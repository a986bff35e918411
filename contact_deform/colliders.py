"""Rigid colliders as signed distance functions, evaluated in the collider's own frame.

Every collider answers ``sdf(p) -> (phi, grad)`` for collider-frame points p (k, 3):
phi (k,) signed distance [m] (negative inside), grad (k, 3) its gradient (unit
almost everywhere). World queries go through ``sdf_world`` with the collider pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Pose


class Collider:
    """Base class. Subclasses implement ``sdf`` and set ``radius``."""

    name: str = "collider"
    kind: str = "collider"
    radius: float = 0.0  # bounding radius about the collider origin [m] (reach culling)

    def sdf(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def contains(self, p: np.ndarray) -> np.ndarray:
        """(k,) bool, points strictly inside."""
        return self.sdf(p)[0] < 0

    def sdf_world(self, pose: Pose, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """phi (k,), grad (k, 3) in the world frame, for world points x (k, 3)."""
        phi, g = self.sdf(pose.apply_inverse(x))
        return phi, g @ pose.R.T


@dataclass
class Sphere(Collider):
    r: float
    name: str = "sphere"
    kind: str = "sphere"

    def __post_init__(self) -> None:
        self.radius = float(self.r)

    def sdf(self, p):
        p = np.asarray(p, dtype=np.float64)
        d = np.linalg.norm(p, axis=1)
        g = p / np.maximum(d, 1e-12)[:, None]
        g[d < 1e-12] = (0.0, 0.0, 1.0)
        return d - self.r, g
