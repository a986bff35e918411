"""The linear handle subspace shared by handle-based and skeleton objects (paper Section 3.1).

Every subspace in this package is linear in its state ``q``:

    x(X) = sum_h w_h(X) (A_h (X - c_h) + t_h)                                  (LBS form)

- a point handle h has A_h = I fixed and 3 dofs (t_h, its current position);
- a frame handle (or a skeleton bone) has 12 dofs: A_h (3x3, row-major) then t_h;
- c_h is the handle's rest position (for a bone: its joint), so the rest state
  (A = I, t = c) reproduces X exactly because the weights sum to one.

So x = B q + o with a constant sparse basis B (3k x n_dof, rows x0 y0 z0 x1 ...) and a
constant offset o = sum_{point h} w_h (X - c_h) (zero for weights with linear precision;
kept so that any weights reproduce the rest shape exactly). The
skeleton's forward kinematics only produces target frames for the bones
(see ``skeleton.py``); dynamics, the null-space FEM and the field all work on q.
The handle frame F_h = [A_h | t_h] (3x4) is what the field sees, in the collider
frame (Eq. 3): for a point handle, its position with the identity rotation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import SceneError

POINT, FRAME = 0, 1


@dataclass
class LinearSubspace:
    """Handles (point or frame) blended by sparse weights.

    rest:     (n, 3) float64 rest nodes, object frame [m]
    kinds:    (H,) int8, POINT or FRAME per handle
    centres:  (H, 3) float64 rest handle positions c_h [m]
    weights:  (n, H) csr, w_h(X_i) >= 0, rows sum to one (partition of unity)
    fixed:    (H,) bool, anchored handles (their dofs never move in dynamics)
    edges:    (E, 2) int64 handle connectivity graph (Section 4.2 configuration sampling)
    names:    handle names (bones: joint names)
    """

    rest: np.ndarray
    kinds: np.ndarray
    centres: np.ndarray
    weights: sp.csr_matrix
    fixed: np.ndarray | None = None
    edges: np.ndarray | None = None
    names: list[str] | None = None
    # derived
    offsets: np.ndarray = field(init=False)  # (H+1,) dof offset of each handle in q
    basis: sp.csr_matrix = field(init=False)  # (3n, n_dof) x.ravel() = basis @ q + offset
    offset: np.ndarray = field(init=False)  # (3n,) constant part from point handles

    def __post_init__(self) -> None:
        self.rest = np.ascontiguousarray(self.rest, dtype=np.float64)
        self.kinds = np.asarray(self.kinds, dtype=np.int8)
        self.centres = np.ascontiguousarray(self.centres, dtype=np.float64)
        self.weights = sp.csr_matrix(self.weights, dtype=np.float64)
        H = len(self.kinds)
        n = len(self.rest)
        if self.centres.shape != (H, 3):
            raise SceneError(f"centres must be ({H}, 3), got {self.centres.shape}")
        if self.weights.shape != (n, H):
            raise SceneError(f"weights must be ({n}, {H}), got {self.weights.shape}")
        if self.weights.nnz and self.weights.data.min() < -1e-12:
            raise SceneError("weights must be non-negative")
        rowsum = np.asarray(self.weights.sum(axis=1)).ravel()
        if np.max(np.abs(rowsum - 1.0)) > 1e-8:
            raise SceneError(f"weights must sum to one per point; worst row sums to "
                             f"{rowsum[np.argmax(np.abs(rowsum - 1))]:.6g}")
        self.fixed = np.zeros(H, bool) if self.fixed is None else np.asarray(self.fixed, bool)
        self.edges = np.zeros((0, 2), np.int64) if self.edges is None else np.asarray(self.edges, np.int64)
        self.names = self.names or [f"h{h}" for h in range(H)]
        sizes = np.where(self.kinds == FRAME, 12, 3)
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.basis = self.basis_at(self.weights, self.rest)
        self.offset = self.offset_at(self.weights, self.rest)

    # ---- sizes ---------------------------------------------------------------------------
    @property
    def n_handles(self) -> int:
        return len(self.kinds)

    @property
    def n_dof(self) -> int:
        return int(self.offsets[-1])

    def fixed_dofs(self) -> np.ndarray:
        """(n_dof,) bool mask of the dofs of anchored handles."""
        mask = np.zeros(self.n_dof, bool)
        for h in np.flatnonzero(self.fixed):
            mask[self.offsets[h]:self.offsets[h + 1]] = True
        return mask

    # ---- state <-> frames ----------------------------------------------------------------
    def rest_state(self) -> np.ndarray:
        """(n_dof,) q at rest: A = I, t = c."""
        F = np.zeros((self.n_handles, 3, 4))
        F[:, :, :3] = np.eye(3)
        F[:, :, 3] = self.centres
        return self.state_from_frames(F)

    def frames(self, q: np.ndarray) -> np.ndarray:
        """(H, 3, 4) handle frames [A_h | t_h], object/world frame."""
        q = np.asarray(q, dtype=np.float64)
        F = np.zeros((self.n_handles, 3, 4))
        F[:, :, :3] = np.eye(3)
        pt = self.kinds == POINT
        o = self.offsets[:-1]
        if pt.any():
            F[pt, :, 3] = q[o[pt, None] + np.arange(3)]
        fr = ~pt
        if fr.any():
            blk = q[o[fr, None] + np.arange(12)]
            F[fr, :, :3] = blk[:, :9].reshape(-1, 3, 3)
            F[fr, :, 3] = blk[:, 9:]
        return F

    def state_from_frames(self, F: np.ndarray) -> np.ndarray:
        """(n_dof,) q from (H, 3, 4) frames (point handles keep only the translation)."""
        F = np.asarray(F, dtype=np.float64)
        q = np.zeros(self.n_dof)
        o = self.offsets[:-1]
        pt = self.kinds == POINT
        if pt.any():
            q[o[pt, None] + np.arange(3)] = F[pt, :, 3]
        fr = ~pt
        if fr.any():
            q[o[fr, None] + np.arange(12)] = np.concatenate(
                [F[fr, :, :3].reshape(-1, 9), F[fr, :, 3]], axis=1)
        return q

    # ---- deformation ---------------------------------------------------------------------
    def offset_at(self, W: sp.spmatrix, X: np.ndarray) -> np.ndarray:
        """(3k,) constant term sum_{point h} w_h (X - c_h) for points X (k, 3), weights W (k, H)."""
        W = sp.csr_matrix(W)
        Wp = W @ sp.diags((self.kinds == POINT).astype(float))
        X = np.asarray(X, dtype=np.float64)
        wsum = np.asarray(Wp.sum(axis=1)).ravel()
        return (wsum[:, None] * X - Wp @ self.centres).ravel()

    def basis_at(self, W: sp.spmatrix, X: np.ndarray) -> sp.csr_matrix:
        """(3k, n_dof) csr basis for points X (k, 3) with weights W (k, H):
        x.ravel() = B q + offset_at(W, X)."""
        W = sp.coo_matrix(W)
        X = np.asarray(X, dtype=np.float64)
        i, h, w = W.row, W.col, W.data
        o = self.offsets[h]
        rows, cols, vals = [], [], []
        frame = self.kinds[h] == FRAME
        for a in range(3):  # output coordinate
            # translation part: x_a += w t_a
            t_col = np.where(frame, o + 9 + a, o + a)
            rows.append(3 * i + a)
            cols.append(t_col)
            vals.append(w)
            # linear part (frame handles only): x_a += w A_ab (X_b - c_b)
            if frame.any():
                ifr, hfr, ofr, wfr = i[frame], h[frame], o[frame], w[frame]
                rel = X[ifr] - self.centres[hfr]
                for b in range(3):
                    rows.append(3 * ifr + a)
                    cols.append(ofr + 3 * a + b)
                    vals.append(wfr * rel[:, b])
        B = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(3 * len(X), self.n_dof),
        )
        return B.tocsr()

    def deform(self, q: np.ndarray) -> np.ndarray:
        """(n, 3) deformed nodes x_s(q)."""
        return (self.basis @ q + self.offset).reshape(-1, 3)

    def jacobian(self, q: np.ndarray | None = None) -> sp.csr_matrix:
        """d x.ravel() / d q at the nodes: the constant basis (the subspace is linear in q)."""
        return self.basis
