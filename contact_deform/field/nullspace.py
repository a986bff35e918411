"""The contact displacement taken into the null space of the subspace basis.

Paper Section 4.3 (method.md 3): the ground-truth contact displacement d of every training
sample lies in the null space of the subspace basis U, U^T d = 0 on the free dofs (d = 0 on
the Dirichlet ones), so that the subspace state q alone carries what the subspace can
represent. A field that is zero beyond its reach cannot produce the far part of d (the
counter-displacement the constraint spreads over the object: 17% of |d|^2 on the jelly's
held-out samples lies beyond 68.6 mm of the collider). Taking the field's output
into the same null space,

    P u = u - U (U^T U)^+ U^T u   (on the free dofs; 0 on the Dirichlet dofs),

lets a local field stand for a non-local d: the field may carry any component in the span
of U, and P replaces it by the counter-displacement (``evaluate.reach_ceiling`` measures what
this allows). P is linear and constant (the subspace is linear in q), so a sum of fields is
projected field by field, and the run time applies it as a correction -U a with
a = (U^T U)^+ U^T u, computed once per substep from the field's first pass (held for the
substep, as the contact frame is: ``Simulator._contact_stage_nodes``).

The stiffness-oblique variant (``projection: nullspace_stiffness``, ours, not the paper's):

    P_K u = u - Y (U^T Y)^+ U^T u,   Y = K^-1 U   (K: the rest-shape stiffness, free dofs),

the displacement nearest to u in the elastic energy norm among those with U^T d = 0: the
minimiser of 1/2 (d - u)^T K (d - u) subject to U^T d = 0. Its range is the same null space,
and for linear elasticity it maps the unconstrained response u = K^-1 f to a force f onto the
constrained one exactly (the null-space solve of Sec. 4.3 about the rest shape). So the far
part of d that the Euclidean P only approximates by -U a (a smooth blend of the handles'
weights) is the elastic response to the constraint's forces, -Y a. Measured on the jelly's
held-out set (docs/STATUS.md, session 14): the best any field within 70 mm reaches is 0.19
with P and 0.07 with P_K, and the trained field's held-out error drops by 0.03 to 0.05.
Y is dense (3n x D), computed once per scene (0.3 s on the jelly); applying P_K costs 0.15 ms
against P's 0.05 ms per collider and substep there (a dense product instead of a sparse one).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

PROJECTIONS = (None, "nullspace", "nullspace_stiffness")  # a field checkpoint's meta["projection"]
PROJECTED = PROJECTIONS[1:]  # the projections that take the output into the null space
# relative diagonal shift of K before factoring it (fem/pcg.factor_spd) for an object without
# Dirichlet nodes, whose K is singular on its rigid modes (``_stiffness_factors``)
STIFFNESS_SHIFT = 1e-10


class NullSpaceOutput:
    """P on (n, 3) nodal displacements for basis U (3n, D) and the free dofs ``free`` (3n,) bool;
    with ``stiffness`` K (3n, 3n), the stiffness-oblique P_K instead (``rest``: the (n, 3)
    rest nodes, needed where no dof is fixed). Both act as P u = u - Y M U^T u on the free
    dofs (Y = U, M = (U^T U)^+; or Y = K^-1 U, M = (U^T Y)^+; Y (3n, D) dense then) and as 0
    on the Dirichlet dofs."""

    def __init__(self, basis: sp.spmatrix, free: np.ndarray, rcond: float = 1e-10,
                 stiffness: sp.spmatrix | None = None, rest: np.ndarray | None = None):
        free = np.asarray(free, bool).reshape(-1)
        U = sp.csr_matrix(basis, dtype=np.float64)
        if U.shape[0] != len(free):
            raise ValueError(f"basis has {U.shape[0]} rows, the free-dof mask {len(free)}")
        self.n = U.shape[0] // 3
        self.fixed = (~free).reshape(self.n, 3).astype(np.float64)  # 1 on the Dirichlet dofs
        self.any_fixed = bool(self.fixed.any())
        self.C = sp.csr_matrix(sp.diags(free.astype(np.float64)) @ U)  # rows of fixed dofs: 0
        self.CT = sp.csr_matrix(self.C.T)
        G = (self.CT @ self.C).toarray()
        w, V = np.linalg.eigh(G)
        keep = w > rcond * max(float(w.max(initial=0.0)), 1e-300)
        self.Ginv = (V[:, keep] / w[keep]) @ V[:, keep].T  # (U^T U)^+ on the free rows
        self.rank = int(keep.sum())
        self.kind = "nullspace"
        self.Y, self.M = self.C, self.Ginv
        if stiffness is not None:
            self.kind = "nullspace_stiffness"
            self.Y, self.M = _stiffness_factors(U, free, stiffness, rcond, rest)

    @classmethod
    def for_scene(cls, scene, projection: str = "nullspace") -> "NullSpaceOutput":
        """The scene's projector of kind ``projection`` (PROJECTED); "nullspace_stiffness"
        uses the stiffness of the scene's material at the rest shape."""
        return cls.build(scene.subspace.basis, scene.mesh, scene.fixed_nodes, projection,
                         scene.material)

    @classmethod
    def build(cls, basis, mesh, fixed_nodes, projection: str = "nullspace",
              material=None) -> "NullSpaceOutput":
        """The projector of kind ``projection`` for ``basis`` on ``mesh`` with Dirichlet nodes
        ``fixed_nodes``; "nullspace_stiffness" needs ``material`` (its rest stiffness)."""
        from ..fem.solver import free_dof_mask

        if projection not in PROJECTED:
            raise ValueError(f"projection must be one of {PROJECTED}, found {projection!r}")
        K = None
        if projection == "nullspace_stiffness":
            from ..fem.elastic import ElasticModel

            if material is None:
                raise ValueError("the stiffness projector needs the material")
            K = ElasticModel(mesh, material).hessian(mesh.nodes, project=True)
        return cls(basis, free_dof_mask(mesh.n_nodes, fixed_nodes), stiffness=K, rest=mesh.nodes)

    def coefficients(self, u: np.ndarray) -> np.ndarray:
        """(D,) a = M U^T u over the free dofs (M = (U^T U)^+, or (U^T K^-1 U)^+ for P_K)."""
        return self.M @ (self.CT @ np.asarray(u, np.float64).reshape(-1))

    def correction(self, u: np.ndarray) -> np.ndarray:
        """(n, 3) P u - u = -Y a on the free dofs (Y = U, or K^-1 U), and -u on the
        Dirichlet dofs."""
        u = np.asarray(u, np.float64).reshape(self.n, 3)
        c = -(self.Y @ self.coefficients(u)).reshape(self.n, 3)
        if self.any_fixed:
            c -= u * self.fixed
        return c

    def apply(self, u: np.ndarray) -> np.ndarray:
        """(n, 3) P u."""
        u = np.asarray(u, np.float64).reshape(self.n, 3)
        return u + self.correction(u)


def rigid_modes(nodes: np.ndarray) -> np.ndarray:
    """(3n, 6) orthonormal infinitesimal rigid motions of ``nodes`` (n, 3): three translations
    and three rotations about the centroid."""
    X = np.asarray(nodes, np.float64) - np.mean(nodes, axis=0)
    n = len(X)
    R = np.zeros((n, 3, 6))
    for k in range(3):
        R[:, k, k] = 1.0
        w = np.zeros(3)
        w[k] = 1.0
        R[:, :, 3 + k] = np.cross(w, X)
    return np.linalg.qr(R.reshape(3 * n, 6))[0]


def _stiffness_factors(U: sp.csr_matrix, free: np.ndarray, stiffness, rcond: float,
                       rest: np.ndarray | None = None):
    """(Y (3n, D) dense, zero on the Dirichlet rows; M = (U^T Y)^+ (D, D)) with
    Y = K_ff^-1 U_f on the free dofs. Where no dof is fixed, K is singular on the rigid modes
    R of ``rest`` (n, 3): the energy-nearest null-space displacement is then u - w with
    K w = U lam, so span(Y) = [K^+ U Lam, R], Lam spanning the lam with R^T U lam = 0 (the
    load must be balanced); K^+ from K shifted by STIFFNESS_SHIFT x its mean diagonal, which
    on balanced loads only rounds."""
    from ..fem.pcg import factor_spd

    K = sp.csr_matrix(stiffness, dtype=np.float64)
    if K.shape != (U.shape[0], U.shape[0]):
        raise ValueError(f"stiffness is {K.shape}, expected {(U.shape[0], U.shape[0])}")
    fi = np.flatnonzero(free)
    Uf = U[fi].toarray()
    if len(fi) < len(free):  # Dirichlet dofs: K_ff is positive definite
        Yf = factor_spd(K[fi][:, fi], 0.0).solve(Uf)
    else:
        if rest is None:
            raise ValueError("the stiffness projector of an object without Dirichlet dofs "
                             "needs its rest nodes (its rigid modes)")
        R = rigid_modes(rest)
        _, sv, Vt = np.linalg.svd(R.T @ Uf)
        Lam = Vt[int((sv > 1e-10 * max(float(sv.max(initial=0.0)), 1e-300)).sum()):].T
        B = Uf @ Lam
        B -= R @ (R.T @ B)  # balanced to rounding
        Yf = np.hstack([factor_spd(K, STIFFNESS_SHIFT).solve(B), R])
    S = Uf.T @ Yf
    M = np.linalg.pinv(S, rcond=rcond)
    Y = np.zeros((U.shape[0], Yf.shape[1]))
    Y[fi] = Yf
    return Y, M
