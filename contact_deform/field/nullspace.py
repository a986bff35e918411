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
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

PROJECTIONS = (None, "nullspace")  # a field checkpoint's meta["projection"]


class NullSpaceOutput:
    """P on (n, 3) nodal displacements for basis U (3n, D) and the free dofs ``free`` (3n,) bool."""

    def __init__(self, basis: sp.spmatrix, free: np.ndarray, rcond: float = 1e-10):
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

    @classmethod
    def for_scene(cls, scene) -> "NullSpaceOutput":
        from ..fem.solver import free_dof_mask

        return cls(scene.subspace.basis, free_dof_mask(scene.mesh.n_nodes, scene.fixed_nodes))

    def coefficients(self, u: np.ndarray) -> np.ndarray:
        """(D,) a = (U^T U)^+ U^T u over the free dofs."""
        return self.Ginv @ (self.CT @ np.asarray(u, np.float64).reshape(-1))

    def correction(self, u: np.ndarray) -> np.ndarray:
        """(n, 3) P u - u = -U a on the free dofs, and -u on the Dirichlet dofs."""
        u = np.asarray(u, np.float64).reshape(self.n, 3)
        c = -(self.C @ self.coefficients(u)).reshape(self.n, 3)
        if self.any_fixed:
            c -= u * self.fixed
        return c

    def apply(self, u: np.ndarray) -> np.ndarray:
        """(n, 3) P u."""
        u = np.asarray(u, np.float64).reshape(self.n, 3)
        return u + self.correction(u)
