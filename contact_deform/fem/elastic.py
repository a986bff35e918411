"""Stable Neo-Hookean tetrahedral FEM: energy, forces and a PSD-projected sparse Hessian.

Energy density (Smith, de Goes, Kim 2018, in the form of Kim & Eberle's "Dynamic
Deformables" notes, without the log term):

    psi(F) = mu/2 (I_C - 3) - mu (J - 1) + lam'/2 (J - 1)^2,   lam' = lam + mu,

with I_C = |F|_F^2, J = det F. It is rest-stable (P(I) = 0), defined for inverted
elements, and its linearisation at F = I is linear elasticity with Lame (mu, lam):
psi ~ mu |eps|^2 + lam/2 tr(eps)^2 (which is why lam' = lam + mu).

The PSD projection of each element Hessian uses the analytic eigensystem of
isotropic energies (Smith et al. 2019): in the frame of the (rotation-variant) SVD
F = U diag(sigma) V^T, 6 twist/flip modes have closed-form eigenvalues
mu +/- c sigma_k (c = lam'(J - 1) - mu), the 3 scaling modes come from a 3x3
eigenproblem. This replaces a batched 9x9 eigh (measured ~3x more expensive).

Flattening conventions: F (m, 3, 3) row-major, vec(F)[3a + b] = F_ab; dPdF (m, 9, 9)
in that order; element dofs (v, a) -> 3 * tet[v] + a, 12 per element.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import MeshError
from ..mesh import TetMesh
from .material import Material

_EPS3 = np.zeros((3, 3, 3))
_EPS3[0, 1, 2] = _EPS3[1, 2, 0] = _EPS3[2, 0, 1] = 1.0
_EPS3[0, 2, 1] = _EPS3[2, 1, 0] = _EPS3[1, 0, 2] = -1.0

# d^2 det / dF_ab dF_cd = sum_ef eps_ace eps_bdf F_ef, as a (81, 9) map from vec(F)
_HJ_MAP = np.einsum("ace,bdf->abcdef", _EPS3, _EPS3).reshape(81, 9)

# Twist / flip mode matrices in the SVD frame, and the sigma index each one scales with.
_S2 = 1.0 / np.sqrt(2.0)
_TWIST = np.zeros((3, 3, 3))
_FLIP = np.zeros((3, 3, 3))
for _k, (_i, _j) in enumerate(((1, 2), (2, 0), (0, 1))):
    _TWIST[_k, _i, _j], _TWIST[_k, _j, _i] = -_S2, _S2
    _FLIP[_k, _i, _j], _FLIP[_k, _j, _i] = _S2, _S2


def cofactor(F: np.ndarray) -> np.ndarray:
    """(m, 3, 3) dJ/dF = J F^-T, from cross products of F's columns (valid for any F)."""
    f0, f1, f2 = F[:, :, 0], F[:, :, 1], F[:, :, 2]
    return np.stack([np.cross(f1, f2), np.cross(f2, f0), np.cross(f0, f1)], axis=2)


def _signed_svd(F: np.ndarray):
    """F = U diag(s) V^T with U, V proper rotations; the smallest s carries det's sign."""
    U, s, Vt = np.linalg.svd(F)
    dU = np.linalg.det(U) < 0
    dV = np.linalg.det(Vt) < 0
    U[dU, :, 2] *= -1.0
    s[dU, 2] *= -1.0
    Vt[dV, 2, :] *= -1.0
    s[dV, 2] *= -1.0
    return U, s, Vt


class StableNeoHookean:
    """Element-level constitutive law; mu, lam are the Lame parameters [Pa]."""

    def __init__(self, mu: float, lam: float):
        self.mu = float(mu)
        self.lam_ = float(lam) + float(mu)  # lam' (see module docstring)

    def terms(self, F: np.ndarray, project=False, hessian: bool = True):
        """psi (m,) [J/m^3], P (m, 3, 3) [Pa], dPdF (m, 9, 9) (None if not ``hessian``).
        project: False (exact Hessian), True / "clamp" (PSD by clamping eigenvalues at 0),
        "abs" (absolute eigenvalues)."""
        mu, lm = self.mu, self.lam_
        J = np.linalg.det(F)
        G = cofactor(F)
        Ic = np.einsum("mij,mij->m", F, F)
        psi = 0.5 * mu * (Ic - 3.0) - mu * (J - 1.0) + 0.5 * lm * (J - 1.0) ** 2
        c = lm * (J - 1.0) - mu
        P = mu * F + c[:, None, None] * G
        if not hessian:
            return psi, P, None
        if project == "both":  # (exact, clamped) from one eigensystem
            return psi, P, self._projected_hessian(F, c, "both")
        if project:
            return psi, P, self._projected_hessian(F, c, "abs" if project == "abs" else "clamp")
        g = G.reshape(-1, 9)
        HJ = (F.reshape(-1, 9) @ _HJ_MAP.T).reshape(-1, 9, 9)
        H = mu * np.eye(9) + lm * g[:, :, None] * g[:, None, :] + c[:, None, None] * HJ
        return psi, P, H

    def _projected_hessian(self, F: np.ndarray, c: np.ndarray, mode: str = "clamp") -> np.ndarray:
        """(m, 9, 9) sum_i f(lambda_i) q_i q_i^T over the 9 analytic eigenpairs, with
        f = max(., 0) ("clamp") or |.| ("abs": absolute eigenvalue filtering, Chen et al.
        2024, often fewer Newton iterations under compression)."""
        mu, lm = self.mu, self.lam_
        m = len(F)
        U, s, Vt = _signed_svd(F)
        # scaling modes: 3x3 Hessian of psi(sigma)
        gs = np.stack([s[:, 1] * s[:, 2], s[:, 2] * s[:, 0], s[:, 0] * s[:, 1]], axis=1)
        A = mu * np.eye(3) + lm * gs[:, :, None] * gs[:, None, :]
        off = c[:, None] * s  # h_ij = sigma_k for i != j
        A[:, 1, 2] += off[:, 0]
        A[:, 2, 1] += off[:, 0]
        A[:, 2, 0] += off[:, 1]
        A[:, 0, 2] += off[:, 1]
        A[:, 0, 1] += off[:, 2]
        A[:, 1, 0] += off[:, 2]
        ls, es = np.linalg.eigh(A)  # (m, 3), (m, 3, 3) columns = eigenvectors
        lam = np.empty((m, 9))
        lam[:, :3] = ls
        lam[:, 3:6] = mu + c[:, None] * s
        lam[:, 6:9] = mu - c[:, None] * s
        lam_neg = np.minimum(lam, 0.0) if mode == "both" else None
        if mode == "abs":
            np.abs(lam, out=lam)
        else:
            np.maximum(lam, 0.0, out=lam)
        modes = np.zeros((m, 9, 3, 3))
        idx = np.arange(3)
        modes[:, :3, idx, idx] = es.transpose(0, 2, 1)  # mode k = diag(es[:, :, k])
        modes[:, 3:6] = _TWIST
        modes[:, 6:9] = _FLIP
        Q = (U[:, None] @ modes @ Vt[:, None]).reshape(m, 9, 9)  # (m, mode, vecF)
        Hp = (Q.transpose(0, 2, 1) * lam[:, None, :]) @ Q
        if mode != "both":
            return Hp
        neg = np.flatnonzero(lam_neg.min(axis=1) < 0)  # only indefinite elements differ
        H = Hp.copy()
        Qn = Q[neg]
        H[neg] += (Qn.transpose(0, 2, 1) * lam_neg[neg][:, None, :]) @ Qn
        return H, Hp


class ElasticModel:
    """Hyperelastic energy of a tet mesh, optionally on a weighted subset of its elements.

    E(x) = sum_e w_e V_e psi(F_e(x)),   F_e = D_s(x) D_m^-1.

    mesh: the TetMesh (rest nodes = reference configuration)
    elements: (k,) element indices (default: all); weights: (k,) w_e (default: ones),
    dimensionless multipliers of the element energies (cubature weights).
    """

    def __init__(self, mesh: TetMesh, material: Material, elements=None, weights=None):
        self.mesh = mesh
        self.material = material
        mu, lam = material.lame()
        self.law = StableNeoHookean(mu, lam)
        m_all = len(mesh.tets)
        self.elements = (np.arange(m_all) if elements is None
                         else np.asarray(elements, dtype=np.int64).ravel())
        k = len(self.elements)
        w = np.ones(k) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
        if w.shape != (k,):
            raise MeshError(f"weights must be ({k},) for {k} elements, got {w.shape}")
        if k and (self.elements.min() < 0 or self.elements.max() >= m_all):
            raise MeshError(f"element indices must lie in [0, {m_all})")
        self.weights = w
        self.n = mesh.n_nodes
        tets = mesh.tets[self.elements]  # (k, 4)
        self.tets = tets
        X = mesh.nodes
        Dm = (X[tets[:, 1:]] - X[tets[:, [0]]]).transpose(0, 2, 1)  # (k, 3, 3) columns
        self.DmInv = np.linalg.inv(Dm)  # (k, 3, 3)
        self.rest_volumes = np.abs(np.linalg.det(Dm)) / 6.0  # (k,) [m^3]
        self.wvol = self.weights * self.rest_volumes  # (k,) effective volumes
        # D (k, 4, 3): dF_ab/dx_{v,c} = delta_ac D_vb
        D = np.empty((k, 4, 3))
        D[:, 1:, :] = self.DmInv
        D[:, 0, :] = -self.DmInv.sum(axis=1)
        self.D = D
        self.dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(k, 12)  # (k, 12)
        self._build_pattern()

    # ---- assembly pattern -------------------------------------------------------------
    def _build_pattern(self) -> None:
        """CSR pattern of the (3n, 3n) Hessian and the COO->CSR map, computed once."""
        N = 3 * self.n
        k = len(self.elements)
        rows = np.repeat(self.dofs, 12, axis=1).ravel()
        cols = np.tile(self.dofs, (1, 12)).ravel()
        # every node's own 3x3 diagonal block is in the pattern, even if no element touches it
        base = 3 * np.arange(self.n)[:, None, None]
        drows = np.broadcast_to(base + np.arange(3)[None, :, None], (self.n, 3, 3)).ravel()
        dcols = np.broadcast_to(base + np.arange(3)[None, None, :], (self.n, 3, 3)).ravel()
        key = np.concatenate([rows * N + cols, drows * N + dcols])
        uniq, inv = np.unique(key, return_inverse=True)
        self._coo_to_csr = inv[: 144 * k]  # (144 k,) position in the CSR data
        r, cidx = uniq // N, uniq % N
        self.indices = cidx.astype(np.int32 if N < 2**31 else np.int64)
        self.indptr = np.searchsorted(r, np.arange(N + 1)).astype(self.indices.dtype)
        self.nnz = len(uniq)
        self.diag_block_pos = inv[144 * k:].reshape(self.n, 3, 3)  # (n, 3, 3) CSR positions

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """(3n, 3n) csr from data on this pattern (no copy of the pattern arrays)."""
        N = 3 * self.n
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(N, N))

    # ---- kinematics ---------------------------------------------------------------------
    def deformation_gradients(self, x: np.ndarray) -> np.ndarray:
        """(k, 3, 3) F per element for world nodes x (n, 3)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        Ds = (x[self.tets[:, 1:]] - x[self.tets[:, [0]]]).transpose(0, 2, 1)
        return Ds @ self.DmInv

    def element_terms(self, F: np.ndarray, project: bool = False):
        """psi (m,), P (m, 3, 3), dPdF (m, 9, 9) for deformation gradients F (m, 3, 3)."""
        return self.law.terms(np.asarray(F, dtype=np.float64), project=project)

    # ---- global quantities --------------------------------------------------------------
    def energy(self, x: np.ndarray) -> float:
        """Total elastic energy [J] at world nodes x (n, 3)."""
        psi, _, _ = self.law.terms(self.deformation_gradients(x), hessian=False)
        return float(self.wvol @ psi)

    def element_gradients(self, x: np.ndarray) -> np.ndarray:
        """(k, 12) per-element dE_e/dx on the element's dofs (``self.dofs``), weighted [N]."""
        _, P, _ = self.law.terms(self.deformation_gradients(x), hessian=False)
        f = self.D @ P.transpose(0, 2, 1)  # (k, 4, 3): f_va = sum_b D_vb P_ab
        return (self.wvol[:, None] * f.reshape(-1, 12))

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """(3n,) dE/dx [N] (the negative elastic force), rows x0 y0 z0 x1 ..."""
        ge = self.element_gradients(x)
        return np.bincount(self.dofs.ravel(), weights=ge.ravel(), minlength=3 * self.n)

    def energy_gradient_hessian(self, x: np.ndarray, project=True):
        """(E, g (3n,), H data on the pattern (nnz,)) in one pass over the elements.
        project: False | True ("clamp") | "abs" | "both" (then the data is a tuple
        (exact, clamped), both from one analytic eigensystem)."""
        F = self.deformation_gradients(x)
        psi, P, dPdF = self.law.terms(F, project=project)
        f = self.D @ P.transpose(0, 2, 1)
        g = np.bincount(self.dofs.ravel(), weights=(self.wvol[:, None] * f.reshape(-1, 12)).ravel(),
                        minlength=3 * self.n)
        if project == "both":
            data = tuple(self._assemble(h) for h in dPdF)
        else:
            data = self._assemble(dPdF)
        return float(self.wvol @ psi), g, data

    def _assemble(self, dPdF: np.ndarray) -> np.ndarray:
        """(nnz,) CSR data of sum_e K_e (one bincount through the precomputed COO->CSR map)."""
        Ke = self._element_stiffness(dPdF)  # (k, 12, 12)
        return np.bincount(self._coo_to_csr, weights=Ke.ravel(), minlength=self.nnz)

    def _element_stiffness(self, dPdF: np.ndarray) -> np.ndarray:
        """(k, 12, 12) K_{va,wc} = w V sum_bd D_vb dPdF[ab,cd] D_wd."""
        k = len(dPdF)
        D = self.D
        T = dPdF.reshape(k, 27, 3) @ D.transpose(0, 2, 1)  # (k, [a b c], w)
        T = T.reshape(k, 3, 3, 3, 4).transpose(0, 2, 1, 3, 4).reshape(k, 3, 36)  # (k, b, [a c w])
        K = (D @ T).reshape(k, 4, 3, 3, 4)  # (k, v, a, c, w)
        K = K.transpose(0, 1, 2, 4, 3).reshape(k, 12, 12)
        return K * self.wvol[:, None, None]

    def element_stiffness(self, x: np.ndarray, project=True) -> np.ndarray:
        """(k, 12, 12) weighted element Hessians on ``self.dofs`` (for reduced / cubature
        assembly: sum_e B_e^T K_e B_e)."""
        _, _, dPdF = self.law.terms(self.deformation_gradients(x), project=project)
        return self._element_stiffness(dPdF)

    def hessian(self, x: np.ndarray, project: bool = True) -> sp.csr_matrix:
        """(3n, 3n) csr d^2E/dx^2; ``project`` clamps each element Hessian to PSD."""
        return self.matrix(self.energy_gradient_hessian(x, project)[2])

    def subset(self, elements, weights=None) -> "ElasticModel":
        """The same energy restricted to elements (k,) of this model's mesh with weights (k,)
        (cubature: E ~ sum_e w_e E_e). Indices refer to the mesh's tets."""
        return ElasticModel(self.mesh, self.material, elements, weights)
