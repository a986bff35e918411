"""Penalty contact against a rigid collider through its signed distance (paper Section 4.3).

    E(x) = k/2 sum_i a_i max(0, -phi(x_i))^2      (optionally C2-smoothed near zero:
                                                    ``penalty_profile``)

phi: the collider's signed distance (negative inside), evaluated in the world frame at
the posed collider; k [Pa/m] the penalty stiffness; a_i [m^2] optional area weights (the
lumped surface area of node i), so that k * penetration is a pressure and the contact
force converges under mesh refinement.

Gradient: dE/dx_i = -k a_i max(0, -phi_i) grad phi_i.
Hessian (block diagonal, 3x3 per point):
    Gauss-Newton  k a_i [phi_i < 0] n_i n_i^T           (PSD; the default)
    + curvature   -k a_i max(0, -phi_i) d^2 phi_i        (optional; needs the collider's
                                                        Hessian, approximated here by
                                                        finite differences of grad phi)
"""
from __future__ import annotations

import numpy as np

from ..colliders import Collider
from ..geometry import Pose


def penalty_profile(pen: np.ndarray, eps: float):
    """f, f', f'' of the penalty profile at penetrations pen (k,) >= 0 [m].

    eps = 0: f = p^2 / 2 (the plain quadratic penalty, C1 at p = 0).
    eps > 0: C2 smoothing, f = p^3 / (6 eps) for p < eps, then p^2/2 - eps p/2 + eps^2/6:
    the stiffness f'' rises linearly over the first eps of penetration, so the Hessian is
    continuous when points enter or leave contact (Newton no longer chatters on the
    active set); beyond eps the force is the quadratic one's shifted by eps/2."""
    if eps <= 0:
        return 0.5 * pen * pen, pen, (pen > 0).astype(np.float64)
    lo = pen < eps
    f = np.where(lo, pen ** 3 / (6 * eps), 0.5 * pen * pen - 0.5 * eps * pen + eps * eps / 6)
    f1 = np.where(lo, pen * pen / (2 * eps), pen - 0.5 * eps)
    f2 = np.where(lo, pen / eps, 1.0)
    return f, f1, f2


class PenaltyContact:
    """collider: any Collider (``sdf_world(pose, x) -> (phi (k,), grad (k, 3))``);
    pose: its world Pose; stiffness: k [Pa/m] with area weights (a pressure per metre of
    penetration), [N/m] without; areas: (k,) weights a_i for the points passed to every
    call (None: ones); smoothing: eps [m] of ``penalty_profile`` (0: plain quadratic).

    E = k sum_i a_i f(max(0, -phi_i)), f = p^2/2 for smoothing = 0 (module docstring)."""

    def __init__(self, collider: Collider, pose: Pose, stiffness: float, areas=None,
                 curvature: bool = False, fd_step: float = 1e-7, smoothing: float = 0.0):
        self.collider = collider
        self.pose = pose
        self.k = float(stiffness)
        self.areas = None if areas is None else np.asarray(areas, dtype=np.float64)
        self.curvature = bool(curvature)
        self.fd_step = float(fd_step)
        self.eps = float(smoothing)

    def _a(self, n: int) -> np.ndarray:
        return np.ones(n) if self.areas is None else self.areas

    def evaluate(self, x: np.ndarray):
        """phi (k,), grad (k, 3), penetration max(0, -phi) (k,) at world points x (k, 3)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        phi, n = self.collider.sdf_world(self.pose, x)
        return phi, n, np.maximum(-phi, 0.0)

    def energy(self, x: np.ndarray) -> float:
        """Contact energy [J]."""
        _, _, pen = self.evaluate(x)
        return self.k * float(self._a(len(pen)) @ penalty_profile(pen, self.eps)[0])

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """(k, 3) dE/dx_i [N]; the contact force on the object is its negative."""
        _, n, pen = self.evaluate(x)
        f1 = penalty_profile(pen, self.eps)[1]
        return -(self.k * self._a(len(pen)) * f1)[:, None] * n

    def forces(self, x: np.ndarray) -> np.ndarray:
        """(k, 3) contact force the collider applies to each point [N] (world frame)."""
        return -self.gradient(x)

    def _curvature_blocks(self, x, idx, w) -> np.ndarray:
        """(len(idx), 3, 3) -w_i d^2 phi_i (d^2 phi by central differences of grad phi)."""
        h = self.fd_step
        Hphi = np.empty((len(idx), 3, 3))
        for c in range(3):  # 3 vectorised evaluations, not a loop over points
            e = np.zeros(3)
            e[c] = h
            gp = self.collider.sdf_world(self.pose, x[idx] + e)[1]
            gm = self.collider.sdf_world(self.pose, x[idx] - e)[1]
            Hphi[:, :, c] = (gp - gm) / (2 * h)
        Hphi = 0.5 * (Hphi + Hphi.transpose(0, 2, 1))
        return -w[:, None, None] * Hphi

    def hessian_blocks(self, x: np.ndarray) -> np.ndarray:
        """(k, 3, 3) per-point Hessian blocks (Gauss-Newton, + curvature if enabled)."""
        return self.all_terms(x)[3]

    def all_terms(self, x: np.ndarray):
        """(E, g (k, 3), H_gn (k, 3, 3), H_full (k, 3, 3), pen (k,)) in one evaluation:
        Gauss-Newton blocks k a f'' n n^T (PSD) and the blocks with the curvature term
        -k a f' d^2 phi if enabled (else the same array)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        phi, n, pen = self.evaluate(x)
        ka = self.k * self._a(len(pen))
        f, f1, f2 = penalty_profile(pen, self.eps)
        E = float(ka @ f)
        g = -(ka * f1)[:, None] * n
        H = (ka * f2)[:, None, None] * n[:, :, None] * n[:, None, :]
        H_full = H
        if self.curvature and np.any(pen > 0):
            idx = np.flatnonzero(pen > 0)
            H_full = H.copy()
            H_full[idx] += self._curvature_blocks(x, idx, (ka * f1)[idx])
        return E, g, H, H_full, pen


def surface_areas(nodes: np.ndarray, faces: np.ndarray, n_nodes: int | None = None) -> np.ndarray:
    """(n,) lumped area per node: a third of every incident boundary triangle [m^2]."""
    nodes = np.asarray(nodes, dtype=np.float64)
    a, b, c = (nodes[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = len(nodes) if n_nodes is None else n_nodes
    return np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)


def surface_normals(nodes: np.ndarray, faces: np.ndarray, n_nodes: int | None = None) -> np.ndarray:
    """(n, 3) unit outward area-weighted vertex normals of a triangle surface (zero for
    nodes off the surface)."""
    nodes = np.asarray(nodes, dtype=np.float64)
    a, b, c = (nodes[faces[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)  # (f, 3), |fn| = 2 area
    n = len(nodes) if n_nodes is None else n_nodes
    out = np.zeros((n, 3))
    for i in range(3):  # 3 vectorised scatters
        np.add.at(out, faces[:, i], fn)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


def contact_pose(collider: Collider, point, normal, depth: float, R=None) -> Pose:
    """The collider pose (rotation R, default identity) whose surface, approached against the
    object's outward ``normal`` at ``point`` (world), penetrates the object by ``depth`` [m].

    The collider's surface point along -normal from its origin (found by bisection of phi on
    that ray; assumes the collider is star-shaped about its origin) is placed at
    point - depth * normal."""
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    u = R.T @ -n  # ray direction in the collider frame
    lo, hi = 0.0, max(float(collider.radius), 1e-9) * 1.5 + 1e-9
    if collider.sdf(np.array([lo * u]))[0][0] >= 0:
        lo = 0.0  # origin outside the collider: fall back to the bounding radius below
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if collider.sdf(np.array([mid * u]))[0][0] < 0:
            lo = mid
        else:
            hi = mid
    t_surf = 0.5 * (lo + hi)
    return Pose(R, np.asarray(point, dtype=np.float64) - depth * n + t_surf * n)
