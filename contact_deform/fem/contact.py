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


# ---- friction ---------------------------------------------------------------------------
# Our addition (the paper's text names no contact model beyond the collider's signed
# distance): frictionless contact of the 8 mm fingertip capsule on the duck has several
# equilibria at one pose, and a press from first touch lands on one or another between
# poses 0.5 mm apart (docs/STATUS.md, session 24; fem/neighbours.py), so the ground truth is
# no function of the pose there. Coulomb friction holds the nodes under the collider where a
# press puts them. Lagged, smoothed friction in the manner of IPC (Li et al. 2020, Sec. 5):
# over one load step the normal force lam_i and the tangent basis T_i are those of the
# previous iterate (``friction_lags`` re-lags per step), so the friction is a potential
#     D(x) = mu sum_i lam_i f0(|T_i^T (x_i - y_i)|)
# with y_i the node's position at the end of the previous step carried with the collider
# (the point of the collider it touched: pure stick gives zero slip; in a solve's first step
# its starting position, fem/solver.py _solve_path) and f0 the C1 smoothed
# |s|: s^2/eps - s^3/(3 eps^2) + eps/3 below a slip eps, |s| above.


def friction_profile(s: np.ndarray, eps: float):
    """f0, f1 = f0', f1 / s of the smoothed slip magnitude s (k,) >= 0 [m] (IPC's f0 and
    f1 with eps_v h replaced by a slip eps [m]): f1 = 2 s/eps - s^2/eps^2 below eps, 1 above."""
    lo = s < eps
    f0 = np.where(lo, s * s / eps - s ** 3 / (3 * eps * eps) + eps / 3, s)
    f1 = np.where(lo, 2 * s / eps - s * s / (eps * eps), 1.0)
    f1_s = np.where(lo, 2 / eps - s / (eps * eps), 1.0 / np.maximum(s, 1e-300))
    return f0, f1, f1_s


def tangent_bases(normals: np.ndarray) -> np.ndarray:
    """(k, 3, 2) orthonormal bases of the planes normal to the unit normals (k, 3)."""
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    a = np.where(np.abs(n[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(n, a)
    e1 /= np.maximum(np.linalg.norm(e1, axis=1), 1e-300)[:, None]
    return np.stack([e1, np.cross(n, e1)], axis=2)


class FrictionalContact:
    """A ``PenaltyContact`` plus the lagged friction potential D (section comment above):
    y (k, 3) the points' stick positions [m], lam (k,) their lagged normal forces [N], T
    (k, 3, 2) their lagged tangent bases, mu the Coulomb coefficient, eps the smoothing slip
    [m]. Same interface as PenaltyContact (energy, gradient, forces, all_terms): the
    friction's Hessian blocks (3x3 per point) are exact and PSD (the lagged potential's
    Hessian: below eps its slip-direction curvature is w (2/eps - 2 s/eps^2) >= 0, above
    w/s across the slip direction and 0 along it), in both the Gauss-Newton and the full
    blocks."""

    def __init__(self, penalty: PenaltyContact, y, lam, T, mu: float, eps: float):
        self.penalty = penalty
        self.pose = penalty.pose
        self.y = np.asarray(y, np.float64).reshape(-1, 3)
        self.lam = np.asarray(lam, np.float64).reshape(-1)
        self.T = np.asarray(T, np.float64).reshape(-1, 3, 2)
        self.mu, self.eps = float(mu), float(eps)
        if not (self.mu >= 0 and self.eps > 0):
            raise ValueError(f"friction needs mu >= 0 and a slip eps > 0, got {mu}, {eps}")
        self.on = np.flatnonzero(self.lam > 0)  # points touching at the lag

    def friction_terms(self, x: np.ndarray):
        """(D, g (k, 3), H (k, 3, 3)) of the friction potential at the points x (k, 3)."""
        x = np.asarray(x, np.float64).reshape(-1, 3)
        g = np.zeros_like(x)
        H = np.zeros((len(x), 3, 3))
        i = self.on
        if not len(i):
            return 0.0, g, H
        Ti = self.T[i]
        u = np.einsum("kia,ki->ka", Ti, x[i] - self.y[i])  # (m, 2) slip in the tangent plane
        s = np.linalg.norm(u, axis=1)
        f0, _, f1_s = friction_profile(s, self.eps)
        w = self.mu * self.lam[i]
        g[i] = np.einsum("kia,ka->ki", Ti, (w * f1_s)[:, None] * u)
        # d/du (f1_s u) = f1_s I + s (f1_s)' uh uh^T, (f1_s)' = -1/s^2 above eps (|s|: no
        # curvature along the slip) and -1/eps^2 below (along the slip w (2/eps - 2 s/eps^2)
        # >= 0): exact and PSD in both regimes; uh = 0 where the point is stuck exactly
        uh = u / np.maximum(s, 1e-300)[:, None]
        along = w * np.where(s >= self.eps, f1_s, s / self.eps ** 2)  # -w s (f1_s)'
        H2 = (w * f1_s)[:, None, None] * np.eye(2)[None] \
            - along[:, None, None] * uh[:, :, None] * uh[:, None, :]
        H[i] = np.einsum("kia,kab,kjb->kij", Ti, H2, Ti)
        return float(w @ f0), g, H

    def evaluate(self, x):
        return self.penalty.evaluate(x)

    def energy(self, x: np.ndarray) -> float:
        return self.penalty.energy(x) + self.friction_terms(x)[0]

    def gradient(self, x: np.ndarray) -> np.ndarray:
        return self.penalty.gradient(x) + self.friction_terms(x)[1]

    def forces(self, x: np.ndarray) -> np.ndarray:
        return -self.gradient(x)

    def all_terms(self, x: np.ndarray):
        E, g, H, H_full, pen = self.penalty.all_terms(x)
        D, gf, Hf = self.friction_terms(x)
        return E + D, g + gf, H + Hf, H_full + Hf, pen


def lagged_friction(penalty: PenaltyContact, x_end: np.ndarray, pose_end: Pose,
                    x_lag: np.ndarray, mu: float, eps: float) -> FrictionalContact:
    """The friction of one load step at ``penalty``'s pose: stick positions from the points'
    positions ``x_end`` (k, 3) at the end of the previous step, whose collider pose was
    ``pose_end``, carried with the collider to this pose; normal forces and tangent bases
    from the penalty at ``x_lag`` (k, 3) (the step's start, or its last iterate when
    re-lagged)."""
    x_end = np.asarray(x_end, np.float64).reshape(-1, 3)
    y = (x_end - pose_end.t) @ pose_end.R @ penalty.pose.R.T + penalty.pose.t
    _, n, _ = penalty.evaluate(x_lag)
    lam = np.linalg.norm(penalty.gradient(x_lag), axis=1)
    return FrictionalContact(penalty, y, lam, tangent_bases(n), mu, eps)
