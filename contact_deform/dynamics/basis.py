"""Render-point bases in a padded per-point layout (the contact terms' rows, no scipy in the
step), and the Gauss-Newton Gram matrix of rank-R rows on their touched dofs only."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class PointBasis:
    """The subspace basis at points in a padded per-point layout (no scipy in the step).

    cols: (k, L) int64 dofs touching each point (padded with n_dof, value 0)
    vals: (k, 3, L) float64 dx_i/dq on those dofs; off: (k, 3) constant part
    x_i = vals_i @ q[cols_i] + off_i
    """

    def __init__(self, cols: np.ndarray, vals: np.ndarray, off: np.ndarray, n_dof: int):
        self.cols, self.vals, self.off, self.n_dof = cols, vals, off, n_dof

    @classmethod
    def from_csr(cls, B: sp.csr_matrix, offset: np.ndarray, block: int = 3) -> "PointBasis":
        """From a (block k, d) csr basis (rows x0 y0 z0 x1 ..., or 9 rows of vec F per
        element with block=9) and its (block k,) offset."""
        C = sp.coo_matrix(B)
        k, d = B.shape[0] // block, B.shape[1]
        pt, a = C.row // block, C.row % block
        key, inv = np.unique(pt.astype(np.int64) * d + C.col, return_inverse=True)
        kp = key // d
        start = np.searchsorted(kp, np.arange(k))
        slot = np.arange(len(key)) - start[kp]
        L = int(slot.max()) + 1 if len(slot) else 1
        cols = np.full((k, L), d, np.int64)
        cols[kp, slot] = key % d
        vals = np.zeros((k, block, L))
        np.add.at(vals, (pt, a, slot[inv.ravel()]), C.data)
        return cls(cols, vals, np.asarray(offset, float).reshape(k, block), d)

    def take(self, idx: np.ndarray, trim: bool = False) -> "PointBasis":
        """The rows idx; ``trim``: padded only to the longest of those rows (the padding
        is at the end of each row), so fewer columns for every later product."""
        if not trim:
            return PointBasis(self.cols[idx], self.vals[idx], self.off[idx], self.n_dof)
        L = self._width(idx)
        return PointBasis(self.cols[idx, :L], self.vals[idx, :, :L], self.off[idx], self.n_dof)

    def _width(self, idx: np.ndarray) -> int:
        """The longest row of idx (``take``'s trim)."""
        counts = getattr(self, "_counts", None)
        if counts is None:
            counts = self._counts = (self.cols < self.n_dof).sum(axis=1)
        return max(int(counts[idx].max(initial=1)), 1)

    def cols_of(self, idx: np.ndarray, trim: bool = False) -> np.ndarray:
        """``take(idx, trim).cols`` without gathering the values."""
        return self.cols[idx, :self._width(idx)] if trim else self.cols[idx]

    def apply(self, q: np.ndarray) -> np.ndarray:
        """(p, block) x = B q + o."""
        qe = np.append(q, 0.0)
        return np.einsum("pal,pl->pa", self.vals, qe[self.cols]) + self.off

    def grad(self, v: np.ndarray) -> np.ndarray:
        """(d,) B^T v for v (p, block)."""
        w = np.einsum("pal,pa->pl", self.vals, v)
        return np.bincount(self.cols.ravel(), weights=w.ravel(), minlength=self.n_dof + 1)[:-1]

    def gram(self, rows: np.ndarray, m: np.ndarray) -> np.ndarray:
        """(d, d) sum_j (B_rj^T m_j)(B_rj^T m_j)^T for rows r (p,) and m (p, block, R):
        the Gauss-Newton Hessian of rank-R terms, one dense GEMM (syrk) over the p rows."""
        return gram_rows(self.vals[rows], self.cols[rows], m, self.n_dof)

    def dense(self) -> np.ndarray:
        """(k, block, d) the basis as a dense array (for small k)."""
        k, b, L = self.vals.shape
        D = np.zeros((k, b, self.n_dof + 1))
        D[np.arange(k)[:, None, None], np.arange(b)[None, :, None], self.cols[:, None, :]] = self.vals
        return D[:, :, :-1]


def gram_rows(vals: np.ndarray, cols: np.ndarray, m: np.ndarray, n_dof: int) -> np.ndarray:
    """(d, d) sum_j (V_j^T m_j)(V_j^T m_j)^T for rows V (p, block, L) on dofs cols (p, L)
    (padded with n_dof) and m (p, block, R): one GEMM on the union U of the touched dofs
    only (|U| << d near a contact), scattered into the (d, d) result."""
    p, R = len(cols), m.shape[2]
    H = np.zeros((n_dof, n_dof))
    if p * R == 0:
        return H
    g = np.einsum("pal,par->prl", vals, m).reshape(p * R, -1)  # (pR, L)
    U, loc = np.unique(cols, return_inverse=True)  # padding (n_dof, value 0) sorts last
    G = np.zeros((p * R, len(U)))
    G[np.arange(p * R)[:, None], np.repeat(loc.reshape(cols.shape), R, axis=0)] = g
    if U[-1] == n_dof:
        U, G = U[:-1], G[:, :-1]
    H[np.ix_(U, U)] = G.T @ G
    return H
