"""Candidate object configurations for training (paper Section 4.2).

The paper starts from "interactive contact simulations between the deformable object
and the collider, leveraging the speed of the subspace simulation model". Until the
runtime dynamics exist we use their quasi-static limit: a collider presses into the
object and slides along it, and at each step the subspace state q minimises

    E(q) = E_elastic(B q + o) + E_contact(B q + o)        (x = B q + o, Section 3.1)

over the free dofs (Newton on the dense D x D reduced Hessian B^T H B, Gauss-Newton
contact blocks: their missing curvature term makes convergence linear, ~0.75 per
iteration on the duck, which is plenty for candidates: the FEM later holds q fixed,
q need not be an exact equilibrium). Every step's
q is one candidate; ``sampling.select_configurations`` then keeps a few by
furthest-point selection. A free object (no anchored handle, no Dirichlet node: the
duck) would just be pushed away, so its six rigid modes are held: q is restricted to
C q = C q_rest with C = G B, G the mass-weighted rigid modes at rest (translations and
linearised rotations). That holds the rigid motion, as inertia does in a short push,
without resisting deformation.

The hand's configurations are joint poses: uniform within the skeleton's limits,
mapped to bone frames by forward kinematics.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..errors import ConfigError
from ..fem.contact import PenaltyContact, surface_areas
from ..fem.elastic import ElasticModel
from . import sampling


@dataclass
class CandidateSettings:
    """Quasi-static subspace pushes that produce candidate configurations."""

    paths: int = 6  # pushes, each at its own surface point / rotation / slide direction
    steps: int = 6  # quasi-static steps per push (each step's q is a candidate)
    push_depth: float = 1.0  # how deep each push goes, x the sampling max depth (deeper
    # than a sphere radius the collider swallows nodes and pushes nothing)
    slide: float = 0.15  # tangential slide in the second half of a push, x object diagonal
    stiffness: float = 2.0e7  # penalty stiffness k [Pa/m] (contact.py)
    newton_iterations: int = 12
    tolerance: float = 1e-4  # Newton stops when max |dq| < this x object diagonal
    pose_candidates: int = 200  # skeleton scenes: random joint poses drawn within limits


def rigid_modes(nodes: np.ndarray, masses: np.ndarray) -> np.ndarray:
    """(6, 3n) mass-weighted rigid modes at the rest nodes (n, 3): 3 translations, 3
    linearised rotations about the centre of mass."""
    n = len(nodes)
    com = masses @ nodes / masses.sum()
    G = np.zeros((6, n, 3))
    for a in range(3):
        G[a, :, a] = masses
        e = np.zeros(3)
        e[a] = 1.0
        G[3 + a] = masses[:, None] * np.cross(e, nodes - com)
    return G.reshape(6, 3 * n)


class SubspaceQuasiStatic:
    """Quasi-static contact solves restricted to the subspace (candidate generation).

    scene: a Scene (mesh, material, subspace, fixed_nodes); stiffness: penalty k [Pa/m].
    The reduced coordinates y map to q = q_ref + N y, N (D, D') a basis of the free,
    rigid-mode-holding directions.
    """

    def __init__(self, scene, stiffness: float):
        self.scene = scene
        sub = scene.subspace
        self.sub = sub
        self.elastic = ElasticModel(scene.mesh, scene.material)
        self.B = sp.csr_matrix(sub.basis)  # (3n, D)
        self.surf = scene.mesh.surface_nodes  # (s,) contact points
        rows = (3 * self.surf[:, None] + np.arange(3)).ravel()
        self.Bs = self.B[rows]  # (3s, D) basis rows of the surface nodes
        self.areas = surface_areas(scene.mesh.nodes, scene.mesh.faces)[self.surf]
        self.k = float(stiffness)
        free = ~sub.fixed_dofs()
        S = np.eye(sub.n_dof)[:, free]  # (D, D_free)
        anchored = bool(np.any(sub.fixed)) or len(scene.fixed_nodes) > 0
        if not anchored:
            G = rigid_modes(scene.mesh.nodes, scene.mesh.lumped_masses(scene.material.density))
            C = (self.B.T @ G.T).T @ S  # (6, D_free)
            S = S @ sla.null_space(C, rcond=1e-10)
        self.N = S  # (D, D')
        self.size = float(np.linalg.norm(np.ptp(scene.mesh.nodes, axis=0)))

    def solve(self, q0: np.ndarray, collider, pose, iterations: int = 12,
              tolerance: float = 1e-4) -> np.ndarray:
        """(D,) the quasi-static state near q0 (D,) with the collider at ``pose``."""
        contact = PenaltyContact(collider, pose, self.k, areas=self.areas)
        q = np.asarray(q0, dtype=np.float64).copy()
        N, B, Bs = self.N, self.B, self.Bs

        def total(qq):
            x = self.sub.deform(qq)
            return self.elastic.energy(x) + contact.energy(x[self.surf])

        for _ in range(iterations):
            x = self.sub.deform(q)
            E, g, Hd = self.elastic.energy_gradient_hessian(x, project=True)
            xs = x[self.surf]  # energy / gradient / Gauss-Newton blocks: the stable API
            Ec, gc, Hc = contact.energy(xs), contact.gradient(xs), contact.hessian_blocks(xs)
            H = self.elastic.matrix(Hd)
            gr = N.T @ (B.T @ g + Bs.T @ gc.ravel())
            m = len(Hc)
            Hc_s = sp.bsr_matrix((Hc, np.arange(m), np.arange(m + 1)), shape=(3 * m, 3 * m))
            K = (B.T @ (H @ B)).toarray() + (Bs.T @ (Hc_s.tocsr() @ Bs)).toarray()
            Kr = N.T @ K @ N
            Kr += 1e-12 * np.trace(Kr) / len(Kr) * np.eye(len(Kr))
            dy = -np.linalg.solve(Kr, gr)
            dq = N @ dy
            E0, slope, a = E + Ec, float(gr @ dy), 1.0
            while a > 1e-4 and total(q + a * dq) > E0 + 1e-4 * a * slope:
                a *= 0.5
            if a <= 1e-4:  # no decrease along the Newton direction: stalled
                break
            q = q + a * dq
            if a * np.abs(dq).max() < tolerance * self.size:
                break
        return q


def _surface_frame(normal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(3,) a random unit tangent to ``normal``."""
    v = rng.standard_normal(3)
    v -= (v @ normal) * normal
    return v / np.linalg.norm(v)


def pushing_candidates(scene, collider, max_depth: float, settings: CandidateSettings,
                       rng: np.random.Generator, region: np.ndarray | None = None) -> np.ndarray:
    """(1 + paths * steps, D) candidate states: the rest state, then every quasi-static
    step of ``paths`` pushes (press to push_depth * max_depth, then slide)."""
    sub = scene.subspace
    qs = SubspaceQuasiStatic(scene, settings.stiffness)
    X = scene.mesh.nodes
    starts = sampling.select_contact_nodes(X, scene.mesh.faces, settings.paths, region=region)
    normals = sampling.vertex_normals(X, scene.mesh.faces, smoothing=2)
    out = [sub.rest_state()]
    depth = settings.push_depth * max_depth
    n_press = max(1, settings.steps - settings.steps // 2)
    for node in starts:
        R = sampling.random_rotations(1, rng)[0]
        tangent = _surface_frame(normals[node], rng)
        q = sub.rest_state()
        for s in range(settings.steps):
            if s < n_press:
                dpt, off = depth * (s + 1) / n_press, 0.0
            else:
                dpt = depth
                frac = (s + 1 - n_press) / max(1, settings.steps - n_press)
                off = settings.slide * qs.size * frac
            pose = sampling.place_collider(collider, R, X[node] + off * tangent, normals[node], dpt)
            q = qs.solve(q, collider, pose, settings.newton_iterations, settings.tolerance)
            out.append(q.copy())
    return np.array(out)


def skeleton_candidates(scene, settings: CandidateSettings, rng: np.random.Generator) -> np.ndarray:
    """(1 + pose_candidates, D) states of joint poses: the rest pose (zero angles, clipped
    into the limits) first, then uniform draws within the limits, by forward kinematics."""
    sk = scene.skeleton
    if sk is None:
        raise ConfigError(f"scene {scene.name!r} has no skeleton: use pushing_candidates")
    lim = np.asarray(sk.limits, dtype=np.float64)  # (J, 2) [rad]
    rest = np.clip(np.zeros(len(lim)), lim[:, 0], lim[:, 1])
    u = rng.random((settings.pose_candidates, len(lim)))
    A = np.vstack([rest, lim[:, 0] + (lim[:, 1] - lim[:, 0]) * u])  # (N, J) joint angles
    return np.array([scene.subspace.state_from_frames(sk.fk(a)) for a in A])  # fk: (B, 3, 4)
