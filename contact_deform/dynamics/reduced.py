"""The subspace elastic energy in reduced coordinates, on cubature elements (method.md Sec. 4).

For x = B q + o (LinearSubspace), each element's deformation gradient is affine in q:

    vec(F_e)(q) = G_e q + f_e,      G_e = S_e B (9 x n_dof),  f_e = S_e o,

with S_e the constant (9 x 12) map from the element's node positions to vec(F) (row-major,
vec(F)[3a + b] = F_ab, as in ``fem.elastic``). The reduced energy is

    E(q) = sum_{e in C} w_e V_e psi(F_e(q)),   g = G^T (w V vec P),   H = G^T blkdiag(w V dPdF) G,

summed over cubature elements C with non-negative weights w chosen once by greedy NNLS
against the full-mesh reduced forces and energies on sample poses (An, Kim, James 2008,
"Optimizing cubature for efficient integration of subspace deformations"). Each element
stays rotation invariant, so rigid motions of the subspace cost no energy exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.sparse as sp

from .. import kernels
from ..errors import SolverError
from ..fem.elastic import ElasticModel
from ..fem.material import Material
from ..mesh import TetMesh
from ..subspace.base import FRAME, LinearSubspace
from .basis import PointBasis


def deformation_operator(model: ElasticModel) -> sp.csr_matrix:
    """(9k, 3n) csr S with vec(F_e) = S_e x for the model's k elements (row-major vec)."""
    k = len(model.tets)
    e, v, a, b = np.meshgrid(np.arange(k), np.arange(4), np.arange(3), np.arange(3), indexing="ij")
    rows = 9 * e + 3 * a + b
    cols = 3 * model.tets[e, v] + a
    vals = model.D[e, v, b]
    return sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(9 * k, 3 * model.n))


@dataclass
class CubatureResult:
    """elements (c,) tet indices, weights (c,) >= 0, relative fit error on the training poses."""

    elements: np.ndarray
    weights: np.ndarray
    relative_error: float


def sample_poses(subspace: LinearSubspace, n_poses: int, scale: float, rng: np.random.Generator,
                 skeleton=None) -> np.ndarray:
    """(P, n_dof) training states for cubature: rest-state perturbations of relative size
    ``scale`` (translations scaled by the object size, affine parts by 1), plus random
    rigid rotations of frames so that rotation-dominated poses are represented."""
    q0 = subspace.rest_state()
    size = float(np.linalg.norm(np.ptp(subspace.rest, axis=0)))
    frames0 = subspace.frames(q0)
    out = []
    for p in range(n_poses):
        F = frames0.copy()
        amp = scale * (0.5 + p / max(n_poses - 1, 1))
        F[:, :, 3] += amp * size * 0.3 * rng.standard_normal((len(F), 3))
        fr = subspace.kinds == FRAME
        if fr.any():
            F[fr, :, :3] += amp * rng.standard_normal((int(fr.sum()), 3, 3))
        out.append(subspace.state_from_frames(F))
    if skeleton is not None:  # articulated poses from the skeleton's own range
        try:
            lo, hi = _joint_limits(skeleton)
            for _ in range(max(2, n_poses // 2)):
                ang = lo + (hi - lo) * rng.random(len(lo))
                out.append(subspace.state_from_frames(skeleton.fk(ang)))
        except Exception:  # noqa: BLE001 - a skeleton without limits: perturbations only
            pass
    return np.asarray(out)


def _joint_limits(skeleton) -> tuple[np.ndarray, np.ndarray]:
    lim = getattr(skeleton, "limits", None)
    n = len(skeleton.dof_names)
    if lim is None:
        return -0.5 * np.ones(n), 0.5 * np.ones(n)
    lim = np.asarray(lim, dtype=float).reshape(n, 2)
    return lim[:, 0], lim[:, 1]


def fit_cubature(model: ElasticModel, G: sp.csr_matrix, f0: np.ndarray, poses: np.ndarray,
                 n_elements: int, rng: np.random.Generator, candidates: int = 3000,
                 batch: int = 8, tol: float = 1e-3, free: np.ndarray | None = None) -> CubatureResult:
    """Greedy NNLS cubature (An et al. 2008): columns are per-element reduced forces (on the
    free dofs) and energies on the sample poses, each pose's rows scaled by its full-mesh
    total, target the full-mesh totals."""
    k = len(model.tets)
    d = G.shape[1]
    free = np.ones(d, bool) if free is None else free
    cand = np.arange(k) if k <= candidates else np.sort(rng.choice(k, candidates, replace=False))
    blocks, target = [], []
    rows9 = (9 * cand[:, None] + np.arange(9)).ravel()
    Gc = G[rows9]
    for q in poses:
        F = (G @ q + f0).reshape(-1, 3, 3)
        psi, P, _ = model.law.terms(F, hessian=False)
        vP = (model.rest_volumes[:, None] * P.reshape(-1, 9))  # (k, 9)
        full_g = G.T @ vP.ravel()  # (d,)
        full_e = float(model.rest_volumes @ psi)
        # per-candidate reduced forces: (c, d) = sum over its 9 rows of vP * G rows
        ge = (Gc.multiply(vP[cand].reshape(-1, 1))).tocsr()
        agg = sp.csr_matrix((np.ones(9 * len(cand)), (np.repeat(np.arange(len(cand)), 9),
                                                       np.arange(9 * len(cand)))))
        A_g = (agg @ ge).toarray()[:, free].T  # (d_free, c)
        A_e = (model.rest_volumes[cand] * psi[cand])[None, :]
        s = 1.0 / max(np.linalg.norm(full_g[free]), 1e-300)
        se = 1.0 / max(abs(full_e), 1e-300)
        blocks.append(np.vstack([A_g * s, A_e * se]))
        target.append(np.concatenate([full_g[free] * s, [full_e * se]]))
    A = np.vstack(blocks)
    b = np.concatenate(target)
    # the full sum reproduces b exactly with w = k / c on a random subset only on average; the
    # greedy NNLS then selects a small set. Column norms for the selection score:
    cn = np.linalg.norm(A, axis=0) + 1e-300
    sel: list[int] = []
    w = np.zeros(0)
    r = b.copy()
    bn = np.linalg.norm(b)
    while len(sel) < min(n_elements, len(cand)):
        score = (A.T @ r) / cn
        score[sel] = -np.inf
        add = np.argsort(-score)[:min(batch, n_elements - len(sel))]
        sel.extend(int(i) for i in add)
        w, _ = scipy.optimize.nnls(A[:, sel], b, maxiter=50 * len(sel))
        r = b - A[:, sel] @ w
        if np.linalg.norm(r) <= tol * bn:
            break
    keep = w > 0
    elems = cand[np.asarray(sel)[keep]]
    return CubatureResult(elems, w[keep], float(np.linalg.norm(r) / bn))


def _cofactor_det(F: np.ndarray):
    """(m, 3, 3) cofactor J F^-T and (m,) J = det F from explicit 2x2 minors (no np.cross:
    its per-call overhead dominated the step at a few hundred elements)."""
    a, b, c = F[:, 0, 0], F[:, 0, 1], F[:, 0, 2]
    d, e, f = F[:, 1, 0], F[:, 1, 1], F[:, 1, 2]
    g, h, i = F[:, 2, 0], F[:, 2, 1], F[:, 2, 2]
    C = np.empty_like(F)
    C[:, 0, 0] = e * i - f * h
    C[:, 0, 1] = f * g - d * i
    C[:, 0, 2] = d * h - e * g
    C[:, 1, 0] = c * h - b * i
    C[:, 1, 1] = a * i - c * g
    C[:, 1, 2] = b * g - a * h
    C[:, 2, 0] = b * f - c * e
    C[:, 2, 1] = c * d - a * f
    C[:, 2, 2] = a * e - b * d
    J = a * C[:, 0, 0] + b * C[:, 0, 1] + c * C[:, 0, 2]
    return C, J


class ReducedElastic:
    """E(q), dE/dq, d2E/dq2 (PSD-projected per element) of the subspace on cubature elements.

    mesh, material: the tet mesh and its material; subspace: the LinearSubspace.
    elements (c,), weights (c,): cubature (default: every element, weight one).
    """

    def __init__(self, mesh: TetMesh, material: Material, subspace: LinearSubspace,
                 elements: np.ndarray | None = None, weights: np.ndarray | None = None):
        self.model = ElasticModel(mesh, material, elements, weights)
        S = deformation_operator(self.model)
        self.G = (S @ subspace.basis).tocsr()  # (9c, d) vec F = G q + f0
        self.f0 = S @ subspace.offset  # (9c,)
        self.GT = self.G.T.tocsr()  # (d, 9c)
        self.wvol = self.model.wvol  # (c,) weight x rest volume [m^3]
        pb = PointBasis.from_csr(self.G, self.f0, block=9)
        self.Gd = pb.dense()  # (c, 9, d) dense G
        # (indptr, indices, data, f0, wvol) of G for the compiled energy (``_kernel``)
        self._csr = None
        # the Hessian by groups of elements touching the same dofs: each group one GEMM on
        # its own dofs (an element's F depends on ~1/8 of the hand's dofs), scattered once
        d = self.G.shape[1]
        groups: dict[bytes, list[int]] = {}
        for e in range(len(pb.cols)):
            groups.setdefault(pb.cols[e].tobytes(), []).append(e)
        self._groups = []  # (elements (g,), dofs (l,), G on them (g, 9, l))
        for es in groups.values():
            es = np.asarray(es, np.int64)
            cc = pb.cols[es[0]]
            m = cc < d
            self._groups.append((es, cc[m], np.ascontiguousarray(pb.vals[es][:, :, m])))
        # only where it pays: the dense GEMM's flops against the groups' (+ ~3e5 per group
        # for its Python and scatter overhead); the small scenes keep the one GEMM
        grouped = sum(9.0 * len(es) * len(cc) ** 2 + 3e5 for es, cc, _ in self._groups)
        if grouped >= 9.0 * len(pb.cols) * d * d:
            self._groups = None

    @classmethod
    def with_cubature(cls, mesh: TetMesh, material: Material, subspace: LinearSubspace,
                      n_elements: int, seed: int = 0, n_poses: int = 8, scale: float = 0.1,
                      tol: float = 1e-3, skeleton=None) -> tuple["ReducedElastic", CubatureResult]:
        """Fit a cubature of at most ``n_elements`` tets (all tets if the mesh has fewer)."""
        if n_elements <= 0 or n_elements >= len(mesh.tets):
            full = cls(mesh, material, subspace)
            return full, CubatureResult(np.arange(len(mesh.tets)), np.ones(len(mesh.tets)), 0.0)
        rng = np.random.default_rng(seed)
        model = ElasticModel(mesh, material)
        S = deformation_operator(model)
        G = (S @ subspace.basis).tocsr()
        f0 = S @ subspace.offset
        poses = sample_poses(subspace, n_poses, scale, rng, skeleton)
        res = fit_cubature(model, G, f0, poses, n_elements, rng, tol=tol,
                           free=~subspace.fixed_dofs())
        if len(res.elements) == 0:
            raise SolverError("cubature fit selected no elements (expected at least one)")
        return cls(mesh, material, subspace, res.elements, res.weights), res

    def deformation_gradients(self, q: np.ndarray) -> np.ndarray:
        """(c, 3, 3) F of the cubature elements at state q (n_dof,)."""
        return (self.G @ q + self.f0).reshape(-1, 3, 3)

    def _psi_P(self, F: np.ndarray, grad: bool):
        """Stable Neo-Hookean exactly as ``fem.elastic.StableNeoHookean`` (psi, and P)."""
        mu, lm = self.model.law.mu, self.model.law.lam_
        C, J = _cofactor_det(F)
        Fv = F.reshape(-1, 9)
        Ic = np.einsum("ij,ij->i", Fv, Fv)
        psi = 0.5 * mu * (Ic - 3.0) - mu * (J - 1.0) + 0.5 * lm * (J - 1.0) ** 2
        if not grad:
            return psi, None
        return psi, mu * Fv + (lm * (J - 1.0) - mu)[:, None] * C.reshape(-1, 9)

    def _kernel(self, q: np.ndarray, grad: bool):
        """(E, g or None) by the compiled kernel (``kernels``), or None without it."""
        kn = kernels.get()
        if kn is None:
            return None
        G = self.G
        if self._csr is None:
            self._csr = (kernels.i64(G.indptr), kernels.i64(G.indices), kernels.f64(G.data),
                         kernels.f64(self.f0), kernels.f64(self.wvol))
        ip, ix, dv, f0, wv = self._csr
        g = np.empty(G.shape[1])
        E = kn.elastic_energy_gradient(ip, ix, dv, f0, kernels.f64(q), wv,
                                       float(self.model.law.mu), float(self.model.law.lam_),
                                       grad, g)
        return float(E), (g if grad else None)

    def energy(self, q: np.ndarray) -> float:
        k = self._kernel(q, False)
        if k is not None:
            return k[0]
        psi, _ = self._psi_P(self.deformation_gradients(q), False)
        return float(self.wvol @ psi)

    def energy_gradient(self, q: np.ndarray) -> tuple[float, np.ndarray]:
        k = self._kernel(q, True)
        if k is not None:
            return k
        psi, P = self._psi_P(self.deformation_gradients(q), True)
        return float(self.wvol @ psi), self.GT @ (self.wvol[:, None] * P).ravel()

    def energy_gradient_hessian(self, q: np.ndarray, project: bool = True):
        """(E, g (d,), H (d, d) dense)."""
        psi, P, H9 = self.model.law.terms(self.deformation_gradients(q), project=project)
        g = self.GT @ (self.wvol[:, None] * P.reshape(-1, 9)).ravel()
        # H = sum_e G_e^T (w V dPdF)_e G_e, per group of elements with the same dofs
        Hw = H9 * self.wvol[:, None, None]
        d = self.G.shape[1]
        if self._groups is None:  # one GEMM (dense: the subspace couples widely)
            Gd = self.Gd
            H = Gd.reshape(-1, d).T @ (Hw @ Gd).reshape(-1, d)
            return float(self.wvol @ psi), g, H
        H = np.zeros((d, d))
        for es, cc, V in self._groups:
            n = len(cc)
            H[np.ix_(cc, cc)] += V.reshape(-1, n).T @ (Hw[es] @ V).reshape(-1, n)
        return float(self.wvol @ psi), g, H
