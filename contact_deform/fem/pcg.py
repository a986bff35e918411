"""Linear algebra for the null-space contact solve (paper Section 4.3).

- ``NullSpaceProjector``: S = I - C (C^T C)^+ C^T applied implicitly through the sparse
  constraint matrix C (the subspace basis U restricted to the free dofs) and a small
  dense factor of C^T C (Cholesky; an eigen pseudo-inverse if C is rank deficient, e.g.
  a handle whose weights live only on Dirichlet nodes). S is never formed.
- ``projected_pcg``: the filtered (modified) preconditioned conjugate gradient of
  Ascher & Boxerman 2003: every residual and preconditioned residual is projected by
  S, so the iterates stay in null(C^T) and CG works on S A S restricted to that space.
- Preconditioners: ``LUPreconditioner`` (sparse LU of the Hessian, then filtered),
  ``SchurPreconditioner`` (the same LU plus the small Schur complement C^T A^-1 C: the
  exact inverse of A on null(C^T), the "constraint preconditioner"; with a current
  factor CG converges in one iteration, with a lagged one in a few),
  ``BlockJacobiPreconditioner`` (3x3 diagonal blocks; cheap, many iterations).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from ..errors import SolverError


class SymInverse:
    """Applies M^+ for a small symmetric PSD matrix M (k, k): Cholesky, else eigen pinv."""

    def __init__(self, M: np.ndarray, rtol: float = 1e-12):
        M = 0.5 * (M + M.T)
        self.k = len(M)
        self.chol = None
        self.V = None
        if self.k == 0:
            return
        try:
            self.chol = la.cho_factor(M, lower=True, check_finite=False)
            # reject a numerically singular factor (tiny pivots)
            d = np.abs(np.diag(self.chol[0]))
            if d.min() < np.sqrt(rtol) * d.max():
                self.chol = None
        except la.LinAlgError:
            self.chol = None
        if self.chol is None:
            w, V = np.linalg.eigh(M)
            keep = w > rtol * max(w.max(), 1e-300)
            self.V = V[:, keep]
            self.winv = 1.0 / w[keep]
        self.rank = self.k if self.chol is not None else int(self.V.shape[1])

    def __call__(self, b: np.ndarray) -> np.ndarray:
        if self.k == 0:
            return np.zeros_like(b)
        if self.chol is not None:
            return la.cho_solve(self.chol, b, check_finite=False)
        return self.V @ (self.winv[:, None] * (self.V.T @ b)) if b.ndim == 2 else \
            self.V @ (self.winv * (self.V.T @ b))


class NullSpaceProjector:
    """S v = v - C (C^T C)^+ C^T v for C (N, k) sparse; v (N,) or (N, r)."""

    def __init__(self, C: sp.spmatrix):
        self.C = sp.csr_matrix(C)
        self.Ct = self.C.T.tocsr()
        G = (self.Ct @ self.C).toarray()
        self.Ginv = SymInverse(G)

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return v - self.C @ self.Ginv(self.Ct @ v)

    def violation(self, v: np.ndarray) -> float:
        """||C^T v|| / ||v|| (0 for v = 0)."""
        nv = np.linalg.norm(v)
        return float(np.linalg.norm(self.Ct @ v) / nv) if nv > 0 else 0.0


def factor_spd(A: sp.spmatrix, shift: float = 0.0):
    """Sparse LU of a symmetric (positive definite) matrix A + shift * mean(diag A) I:
    symmetric ordering, no pivoting where possible (measured faster than COLAMD here).
    The small relative shift makes the factor of a PSD Hessian with rigid null modes (an
    object without Dirichlet nodes) usable as a preconditioner."""
    if shift > 0:
        A = A + sp.identity(A.shape[0], format="csr") * (shift * float(np.mean(A.diagonal())))
    try:
        return spl.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                        options=dict(SymmetricMode=True))
    except RuntimeError as exc:  # singular in symmetric mode: fall back to partial pivoting
        try:
            return spl.splu(sp.csc_matrix(A))
        except RuntimeError:
            raise SolverError(f"Hessian factorisation failed ({exc}); expected a positive "
                              "definite matrix on the free dofs") from exc


class LUPreconditioner:
    """z = A^-1 r with a sparse LU (the caller filters by S)."""

    def __init__(self, A: sp.spmatrix, shift: float = 0.0):
        self.lu = factor_spd(A, shift)

    def __call__(self, r: np.ndarray) -> np.ndarray:
        return self.lu.solve(r)


class SchurPreconditioner:
    """z = A^-1 r - Y T^+ C^T A^-1 r, Y = A^-1 C, T = C^T Y: the inverse of A on null(C^T)."""

    def __init__(self, A: sp.spmatrix, C: sp.spmatrix, shift: float = 0.0):
        self.lu = factor_spd(A, shift)
        C = sp.csc_matrix(C)
        self.Ct = C.T.tocsr()
        self.Y = self.lu.solve(C.toarray()) if C.shape[1] else np.zeros((A.shape[0], 0))
        self.Tinv = SymInverse(self.Ct @ self.Y)

    def __call__(self, r: np.ndarray) -> np.ndarray:
        z = self.lu.solve(r)
        return z - self.Y @ self.Tinv(self.Ct @ z)


class BlockJacobiPreconditioner:
    """z_i = A_ii^-1 r_i with the 3x3 diagonal blocks of A (N = 3 b)."""

    def __init__(self, A: sp.spmatrix):
        N = A.shape[0]
        if N % 3:
            raise SolverError(f"block Jacobi needs 3 dofs per node, got N = {N}")
        A = sp.coo_matrix(A)
        on = (A.row // 3) == (A.col // 3)
        blocks = np.zeros((N // 3, 3, 3))
        np.add.at(blocks, (A.row[on] // 3, A.row[on] % 3, A.col[on] % 3), A.data[on])
        self.inv = np.linalg.inv(blocks)

    def __call__(self, r: np.ndarray) -> np.ndarray:
        return np.einsum("bij,bj->bi", self.inv, r.reshape(-1, 3)).ravel()


def projected_pcg(A: sp.spmatrix, b: np.ndarray, S, M, rtol: float, atol: float,
                  maxiter: int, x0: np.ndarray | None = None):
    """Solve S A S x = S b, x in range(S), by filtered PCG (Ascher & Boxerman 2003).

    A (N, N) SPD on null(C^T); S the projector; M the preconditioner (callable).
    Stops when ||S(b - A x)|| <= max(rtol ||S b||, atol). A may be indefinite (the exact
    Hessian far from equilibrium): on a direction of non-positive curvature CG stops and
    returns the current iterate, or the preconditioned residual if that is still zero
    (truncated Newton-CG, Steihaug 1983: both are descent directions for -b = gradient).
    Returns (x (N,), iterations, final residual norm, negative_curvature: bool)."""
    x = np.zeros_like(b) if x0 is None else S(x0)
    r = S(b - A @ x) if x0 is not None else S(b)
    rn = np.linalg.norm(r)
    stop = max(rtol * rn, atol)
    if rn <= stop:
        return x, 0, rn, False
    z = S(M(r))
    negative = False
    p = z.copy()
    rz = float(r @ z)
    it = 0
    for it in range(1, maxiter + 1):
        q = S(A @ p)
        pq = float(p @ q)
        if not pq > 0:  # negative curvature: truncate
            negative = True
            if it == 1 and x0 is None:
                x = p.copy()
            break
        alpha = rz / pq
        x += alpha * p
        r -= alpha * q
        rn = np.linalg.norm(r)
        if rn <= stop:
            break
        z = S(M(r))
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, it, rn, negative
