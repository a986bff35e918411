"""Quasi-static penalty-contact FEM solves: plain full space and null space of a subspace.

Paper Section 4.3: ground-truth contact displacements d are computed with the subspace
state held fixed, x = x_s(q) + d, d restricted to the null space of the basis U
(U^T d = 0), by Newton iterations whose linear solves are the filtered PCG of Ascher &
Boxerman 2003 (``pcg.py``). The same Newton loop without the constraint is the plain
full-space solver (verification against Hertz, speed baseline), and with a KKT solve it
is the Lagrange-multiplier reference.

Problem: minimise E(d) = E_elastic(x_s + d) + E_contact(x_s + d) over the free dofs
(Dirichlet nodes / dofs eliminated: d = 0 there), optionally subject to C^T d = 0 with
C = U restricted to the free dofs.

Newton step: CG on the exact Hessian (elastic + penalty with the collider-curvature term),
preconditioned by a factor of the PSD-projected Hessian (per-element analytic eigenvalue
clamp + Gauss-Newton contact blocks), kept across iterations and solves while CG stays
cheap. Clamped-only Newton converged linearly here (near rest the twist modes of compressed
stable Neo-Hookean elements are indefinite, and clamping them changed the Hessian action
along the Newton direction by ~50%); where the exact Hessian shows negative curvature
(far from equilibrium) the step is recomputed with the projected one.

Convergence (documented criteria, all in ``SolverSettings``):
  residual  ||S g||_2 <= newton_rtol * f_scale, where g is the gradient of the total
            energy on the free dofs, S the null-space projector (I for the full solve) and
            f_scale = max(sum_i |f_contact,i| + sum_i |f_elastic,i|, force_floor * E h^2):
            the total magnitude of the nodal contact and elastic forces on the free nodes
            (at a contact equilibrium the contact forces are balanced by elastic ones; the
            elastic term also scales the no-contact relaxation of a non-equilibrium x_s);
  step      after a line-search step alpha p: max_node |alpha p| <= newton_xtol * h
            (h = mean edge length) together with a residual below 100 x the tolerance
            also counts as converged (the residual is then dominated by round-off);
  stop      otherwise after max_iterations (converged = False) or when the line search
            cannot decrease the energy.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from .. import kernels
from ..colliders import Collider
from ..errors import SolverError
from ..geometry import Pose
from ..mesh import TetMesh
from .contact import PenaltyContact, lagged_friction, surface_areas
from .elastic import ElasticModel
from .material import Material
from .pcg import (BlockJacobiPreconditioner, LUPreconditioner, NullSpaceProjector,
                  SchurPreconditioner, projected_pcg)


_PROJECT = {"clamp": True, "abs": "abs", "none": False}


@dataclass
class SolverSettings:
    """Newton / line-search / CG / contact settings (see the module docstring)."""

    newton_rtol: float = 1e-6  # ||S g|| <= newton_rtol * f_scale
    newton_xtol: float = 1e-8  # step criterion, relative to the mean edge length h
    max_iterations: int = 60
    force_floor: float = 1e-9  # f_scale >= force_floor * young * h^2 [N] (no contact)
    cg_rtol: float = 1e-3  # inexact Newton: relative CG residual (also capped below)
    cg_max_iterations: int = 300
    preconditioner: str = "schur"  # schur | lu | jacobi (null-space PCG)
    hessian: str = "exact"  # exact: CG on the exact Hessian, preconditioned by the PSD-projected
    #                         one (truncated on negative curvature); projected: both projected
    exact_below: float = np.inf  # use the exact Hessian once the relative residual is below
    projection: str = "clamp"  # element Hessian PSD filter: clamp | abs (elastic.py)
    precond_shift: float = 1e-8  # relative diagonal shift of factored Hessians (rigid modes)
    refactor_cg_iterations: int = 30  # reuse the preconditioner while the last CG took at
    #                                   most this many iterations (0: refactor every time)
    penalty: float | None = None  # penalty stiffness k [Pa/m]; None: penalty_scale * E / h
    penalty_scale: float = 100.0
    area_weighted: bool = True  # a_i = lumped rest surface area; False: a_i = 1, k in N/m
    smoothing: float = 0.01  # C2 penalty smoothing width eps, relative to the mean edge
    #                          length h (contact.py); 0 on strongly graded meshes (Hertz)
    curvature: bool = True  # add the collider-curvature term to the contact Hessian operator
    load_steps: int = 1  # split a single pose into this many depth steps (warm-started)
    ls_c1: float = 1e-4  # Armijo constant of the backtracking line search
    ls_shrink: float = 0.5
    ls_max: int = 40
    ls_expand: int = 6  # step doublings tried after a PSD step met negative curvature
    # Coulomb friction (contact.py, "friction": lagged and smoothed as in IPC, Li et al.
    # 2020; our addition). 0: frictionless (every shipped data set). The points stick where
    # the solve starts them (``NullSpaceSolver.solve(d0_pose=)`` carries them with the
    # collider from the warm start's own pose), so a press in steps follows the collider.
    friction: float = 0.0  # mu
    friction_slip: float = 5e-5  # [m] slip below which friction acts as a spring (IPC eps_v h)
    friction_lags: int = 2  # solves per load step, the normal forces re-lagged between them
    friction_lag_slip: float = 1.0  # the smoothing slip of a step's first lag (of two or
    #                                 more) as a multiple of friction_slip: that lag only sets
    #                                 the next one's normal forces (10: 26 to 46% fewer
    #                                 Newton iterations on fingertip presses, STATUS s. 25)

    def __post_init__(self) -> None:
        if not (float(self.friction) >= 0 and float(self.friction_slip) > 0
                and int(self.friction_lags) >= 1 and float(self.friction_lag_slip) >= 1):
            raise SolverError(f"SolverSettings: friction must be >= 0, friction_slip > 0 [m], "
                              f"friction_lags >= 1 and friction_lag_slip >= 1, found "
                              f"{self.friction!r}, {self.friction_slip!r}, "
                              f"{self.friction_lags!r}, {self.friction_lag_slip!r}")


@dataclass
class FemResult:
    """One quasi-static contact solution.

    x: (n, 3) world nodes; d: (n, 3) extra displacement x - x_s (world) [m];
    force: (3,) total contact force the collider applies to the object [N] (world).
    """

    x: np.ndarray
    d: np.ndarray
    force: np.ndarray
    iterations: int
    cg_iterations: int
    residual: float  # final ||S g|| / f_scale
    converged: bool
    seconds: float
    max_penetration: float  # [m], over the surface nodes
    energy: float = 0.0  # total energy at the solution [J]
    factorizations: int = 0
    constraint_violation: float = 0.0  # ||U^T d|| / ||d|| (null-space solves)
    contact_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def mean_edge_length(mesh: TetMesh) -> float:
    e = mesh.edges()
    return float(np.mean(np.linalg.norm(mesh.nodes[e[:, 1]] - mesh.nodes[e[:, 0]], axis=1)))


def free_dof_mask(n: int, fixed_nodes=None, fixed_dofs=None) -> np.ndarray:
    """(3n,) bool, True where the dof is free. fixed_dofs: (3n,) bool or dof indices."""
    free = np.ones(3 * n, bool)
    if fixed_nodes is not None and len(fixed_nodes):
        fn = np.asarray(fixed_nodes, dtype=np.int64)
        free[(3 * fn[:, None] + np.arange(3)).ravel()] = False
    if fixed_dofs is not None:
        fd = np.asarray(fixed_dofs)
        if fd.dtype == bool:
            if fd.shape != (3 * n,):
                raise SolverError(f"fixed_dofs mask must be ({3 * n},), got {fd.shape}")
            free &= ~fd
        else:
            free[fd.astype(np.int64)] = False
    return free


class ContactProblem:
    """Energy, gradient and Hessian of elastic + penalty energy on the free dofs.

    x = x_base + d; d (N_f,) free-dof displacement (zero on Dirichlet dofs)."""

    def __init__(self, elastic: ElasticModel, free: np.ndarray, settings: SolverSettings):
        mesh = elastic.mesh
        self.elastic = elastic
        self.n = mesh.n_nodes
        self.free = np.flatnonzero(free)  # (N_f,) dof indices
        self._penalty_setup(mesh, settings)
        # reduced CSR pattern: positions of the free x free entries in the full data
        marker = elastic.matrix(np.arange(elastic.nnz, dtype=np.float64))
        red = marker[self.free][:, self.free].tocsr()
        red.sort_indices()
        self.sel = red.data.astype(np.int64)
        self.r_indices, self.r_indptr = red.indices, red.indptr
        self.diag_pos = elastic.diag_block_pos[self.contact_nodes]  # (s, 3, 3)
        self.x_base = mesh.nodes.copy()
        self.contact: PenaltyContact | None = None

    def _penalty_setup(self, mesh: TetMesh, settings: SolverSettings) -> None:
        """The penalty contact's constants: stiffness k from the mean edge length h, the
        candidate contact points (the surface nodes) and their area weights."""
        self.h = mean_edge_length(mesh)
        self.settings = settings
        young = self.elastic.material.young
        self.k = settings.penalty if settings.penalty is not None else \
            settings.penalty_scale * young / self.h
        self.contact_nodes = mesh.surface_nodes  # (s,) candidate contact points
        self.areas = (surface_areas(mesh.nodes, mesh.faces)[self.contact_nodes]
                      if settings.area_weighted else np.ones(len(self.contact_nodes)))
        self.f_floor = settings.force_floor * young * self.h ** 2

    @property
    def n_free(self) -> int:
        return len(self.free)

    def set_contact(self, x_base: np.ndarray, collider: Collider, pose: Pose) -> None:
        self.x_base = np.asarray(x_base, dtype=np.float64).reshape(self.n, 3)
        self.contact = PenaltyContact(collider, pose, self.k, self.areas,
                                      curvature=self.settings.curvature,
                                      smoothing=self.settings.smoothing * self.h)

    def positions(self, d: np.ndarray) -> np.ndarray:
        x = self.x_base.ravel().copy()
        x[self.free] += d
        return x.reshape(self.n, 3)

    def energy(self, d: np.ndarray) -> float:
        x = self.positions(d)
        return self.elastic.energy(x) + self.contact.energy(x[self.contact_nodes])

    def evaluate(self, d: np.ndarray):
        """(E, g (N_f,), A (N_f, N_f) csr operator, A_pre (N_f, N_f) csr PSD for the
        preconditioner (a callable building it on demand in "exact" mode), contact forces
        (s, 3), penetration (s,), f_scale): f_scale = sum of nodal |contact force| + sum of
        nodal |elastic force| on the free dofs (what the convergence test is relative to)."""
        st = self.settings
        x = self.positions(d)
        exact = st.hessian == "exact"
        Ee, ge, d_op = self.elastic.energy_gradient_hessian(
            x, project=False if exact else _PROJECT[st.projection])
        Ec, gc, Hgn, Hfull, pen = self.contact.all_terms(x[self.contact_nodes])
        ge_free = np.zeros(self._n_dofs)
        ge_free[self.free] = self._reduced_gradient(ge)
        f_scale = max(float(np.linalg.norm(gc, axis=1).sum())
                      + float(np.linalg.norm(ge_free.reshape(-1, 3), axis=1).sum()), self.f_floor)
        cdofs = (3 * self.contact_nodes[:, None] + np.arange(3)).ravel()
        ge[cdofs] += gc.ravel()
        d_op[self.diag_pos] += Hfull if exact else Hgn
        A = self._reduced(d_op)
        if exact:  # the PSD matrix is assembled only when a preconditioner is (re)built
            def A_pre():
                _, _, d_pre = self.elastic.energy_gradient_hessian(x, project=_PROJECT[st.projection])
                d_pre[self.diag_pos] += Hgn
                return self._reduced(d_pre)
        else:
            A_pre = A
        return Ee + Ec, self._reduced_gradient(ge), A, A_pre, -gc, pen, f_scale

    @property
    def _n_dofs(self) -> int:
        """Dofs the free ones index (every node's)."""
        return 3 * self.n

    def _reduced_gradient(self, g: np.ndarray) -> np.ndarray:
        return g[self.free]

    def _reduced(self, data: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix((data[self.sel], self.r_indices, self.r_indptr),
                             shape=(self.n_free, self.n_free))


class LinearSolver:
    """Newton-step solves: filtered PCG (S = projector, or identity for the full solve) on
    the operator A, preconditioned from A_pre; the preconditioner may be kept across Newton
    iterations and solves while CG stays cheap (``refactor_cg_iterations``)."""

    def __init__(self, settings: SolverSettings, S=None, C=None):
        self.s = settings
        self.S = S if S is not None else (lambda v: v)
        self.C = C
        self.M = None
        self.last_cg = np.inf
        self.factorizations = 0
        self.negative_curvature = False  # the last solve met negative curvature in A

    def _make(self, A_pre):
        """A_pre: the PSD matrix (N_f, N_f), or a callable returning it (built on demand)."""
        if callable(A_pre):
            A_pre = A_pre()
        p, shift = self.s.preconditioner, self.s.precond_shift
        self.factorizations += 1
        if p == "jacobi":
            return BlockJacobiPreconditioner(A_pre)
        if p == "schur" and self.C is not None:
            return SchurPreconditioner(A_pre, self.C, shift)
        return LUPreconditioner(A_pre, shift)

    def __call__(self, A, A_pre, b, rtol, atol):
        """Solve A p = b on the filtered space; where A shows negative curvature (far from
        equilibrium) the step is recomputed with the PSD matrix A_pre (projected Newton)."""
        s = self.s
        reuse = (self.M is not None and s.refactor_cg_iterations > 0
                 and self.last_cg <= s.refactor_cg_iterations)
        A_mat = None
        if not reuse:
            A_mat = A_pre() if callable(A_pre) else A_pre
            self.M = self._make(A_mat)
        if callable(A):  # the projected matrix as the operator
            A_mat = A_mat if A_mat is not None else A()
            A = A_pre = A_mat
        x, it, rn, neg = projected_pcg(A, b, self.S, self.M, rtol, atol, s.cg_max_iterations)
        if reuse and it >= s.cg_max_iterations:  # the lagged preconditioner failed: refresh
            A_mat = A_pre() if callable(A_pre) else A_pre
            self.M = self._make(A_mat)
            x, it2, rn, neg = projected_pcg(A, b, self.S, self.M, rtol, atol, s.cg_max_iterations)
            it += it2
        self.negative_curvature = bool(neg)
        if neg and A_pre is not A:
            A_mat = A_mat if A_mat is not None else (A_pre() if callable(A_pre) else A_pre)
            x, it2, rn, _ = projected_pcg(A_mat, b, self.S, self.M, rtol, atol,
                                          s.cg_max_iterations)
            it += it2
        self.last_cg = it
        return x, it


def _newton(prob: ContactProblem, d: np.ndarray, linear_solve, project, s: SolverSettings):
    """Projected Newton with Armijo backtracking. Returns (d, stats dict)."""
    E, g, A, A_pre, fc, pen, f_scale = prob.evaluate(d)
    it = cg_total = 0
    converged = False
    res = np.inf
    for it in range(1, s.max_iterations + 1):
        gp = project(g)
        res = float(np.linalg.norm(gp)) / f_scale
        if res <= s.newton_rtol:
            converged = True
            it -= 1
            break
        # inexact Newton: the CG tolerance tightens with the residual; far from equilibrium
        # (res > exact_below) the PSD-projected Hessian is the operator too
        A_use = A if res <= s.exact_below else A_pre
        p, cg_it = linear_solve(A_use, A_pre, -gp, min(s.cg_rtol, 0.1 * res),
                                0.1 * s.newton_rtol * f_scale)
        cg_total += cg_it
        slope = float(g @ p)
        if not slope < 0:  # not a descent direction: fall back to the projected gradient
            p, slope = -gp, -float(gp @ gp)
        alpha = 1.0
        for _ in range(s.ls_max):
            E_new = prob.energy(d + alpha * p)
            if E_new <= E + s.ls_c1 * alpha * slope:
                break
            alpha *= s.ls_shrink
        else:  # no decrease possible: stalled (round-off in the energy near the optimum)
            converged = res <= 100 * s.newton_rtol
            break
        if alpha == 1.0 and getattr(linear_solve, "negative_curvature", False):
            # the PSD step under-shoots where the energy curves down: extrapolate
            for _ in range(s.ls_expand):
                E_try = prob.energy(d + 2 * alpha * p)
                if not E_try < E_new:
                    break
                alpha, E_new = 2 * alpha, E_try
        step = alpha * p
        d = d + step
        E, g, A, A_pre, fc, pen, f_scale = prob.evaluate(d)
        small_step = np.abs(step).max() <= s.newton_xtol * prob.h
        if small_step:
            gp = project(g)
            res = float(np.linalg.norm(gp)) / f_scale
            if res <= 100 * s.newton_rtol:
                converged = True
                break
    else:
        gp = project(g)
        res = float(np.linalg.norm(gp)) / f_scale
        converged = res <= s.newton_rtol
    return d, dict(E=E, fc=fc, pen=pen, iterations=it, cg=cg_total, residual=res,
                   converged=converged)


def _result(prob: ContactProblem, d, st, t0, factorizations, violation=0.0) -> FemResult:
    x = prob.positions(d)
    dd = x - prob.x_base
    return FemResult(x=x, d=dd, force=st["fc"].sum(axis=0), iterations=st["iterations"],
                     cg_iterations=st["cg"], residual=st["residual"],
                     converged=st["converged"], seconds=time.perf_counter() - t0,
                     max_penetration=float(st["pen"].max(initial=0.0)), energy=st["E"],
                     factorizations=factorizations, constraint_violation=violation,
                     contact_nodes=prob.contact_nodes[st["pen"] > 0])


@kernels.numpy_only
def load_path(collider: Collider, pose: Pose, x_surface: np.ndarray, steps: int) -> list[Pose]:
    """``steps`` poses ending at ``pose``: the collider retracted along the contact normal
    of the deepest penetrating point by its depth, then advanced in equal steps."""
    if steps <= 1:
        return [pose]
    phi, n = collider.sdf_world(pose, x_surface)
    i = int(np.argmin(phi))
    if phi[i] >= 0:
        return [pose]
    back = phi[i] * n[i]  # moving the collider by this vector brings point i to phi = 0
    return [Pose(pose.R, pose.t + (1.0 - j / steps) * back) for j in range(1, steps + 1)]


def far_pose(x: np.ndarray) -> Pose:
    """A collider pose far out of reach of the nodes x (the no-contact solve)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    span = float(np.ptp(x, axis=0).max())
    return Pose(np.eye(3), x.mean(axis=0) + np.array([0.0, 0.0, 100.0 * span + 10.0]))


def _as_path(collider, pose, x_surface, settings) -> list[Pose]:
    if isinstance(pose, Pose):
        return load_path(collider, pose, x_surface, settings.load_steps)
    return list(pose)


def _solve_path(prob: ContactProblem, d: np.ndarray, path: list, collider, x_base, linear,
                project, s: SolverSettings, start_pose: Pose | None = None):
    """Newton at each pose of a load path, warm-started from the previous one. With
    friction every step carries the lagged friction of contact.py: stick positions from the
    previous step's end carried with the collider (for the first step: the start d's
    positions, carried from ``start_pose``, the collider pose at which d is an equilibrium,
    or held where they are when it is None: a press from first touch), normal forces from
    the step's start, then re-lagged from its solution (``friction_lags`` solves in all; of
    two or more, the first with the smoothing slip times ``friction_lag_slip``).
    Returns (d, stats of the last solve with iterations and CG summed)."""
    total_it = total_cg = 0
    prob.x_base = np.asarray(x_base, dtype=np.float64).reshape(prob.n, 3)
    end = None
    if s.friction > 0:
        end = (prob.positions(d)[prob.contact_nodes],
               path[0] if start_pose is None else start_pose)
    for p in path:
        prob.set_contact(x_base, collider, p)
        penalty = prob.contact
        frictional = s.friction > 0 and end is not None
        lags = int(s.friction_lags) if frictional else 1
        for j in range(lags):
            if frictional:  # a first lag of several only sets the next one's normal
                #             forces: solved with a wider smoothing slip (fewer cut steps)
                wide = j == 0 and lags > 1
                eps = s.friction_slip * (float(s.friction_lag_slip) if wide else 1.0)
                prob.contact = lagged_friction(penalty, end[0], end[1],
                                               prob.positions(d)[prob.contact_nodes],
                                               s.friction, eps)
            d, st = _newton(prob, d, linear, project, s)
            total_it += st["iterations"]
            total_cg += st["cg"]
        if s.friction > 0:
            end = (prob.positions(d)[prob.contact_nodes], p)
    st.update(iterations=total_it, cg=total_cg)
    return d, st


@kernels.numpy_only
def solve_full(mesh: TetMesh, material: Material, collider: Collider, pose,
               fixed_nodes=None, settings: SolverSettings | None = None, x0=None,
               fixed_dofs=None, elastic: ElasticModel | None = None) -> FemResult:
    """Plain full-space quasi-static Newton (direct sparse solves) from the rest shape.

    pose: a Pose, or a sequence of poses (a load path, each step warm-started; the result
    is the last one, with iterations summed). x0: (n, 3) initial guess (warm start); the
    Dirichlet dofs keep their x0 values (prescribed positions; default: rest). FemResult.d
    is x - rest here. fixed_dofs: extra Dirichlet dofs ((3n,) bool
    or indices), e.g. symmetry planes."""
    s = settings or SolverSettings()
    t0 = time.perf_counter()
    el = elastic or ElasticModel(mesh, material)
    prob = ContactProblem(el, free_dof_mask(mesh.n_nodes, fixed_nodes, fixed_dofs), s)
    x_base = mesh.nodes if x0 is None else np.asarray(x0, dtype=np.float64).reshape(-1, 3)
    d = np.zeros(prob.n_free)
    lin = LinearSolver(s)
    d, st = _solve_path(prob, d, _as_path(collider, pose, mesh.nodes[mesh.surface_nodes], s),
                        collider, x_base, lin, lambda v: v, s)
    res = _result(prob, d, st, t0, lin.factorizations)
    res.d = res.x - mesh.nodes  # full solve: displacement from the rest shape
    return res


class NullSpaceSolver:
    """Quasi-static contact with the subspace state held fixed (paper Section 4.3).

    basis: (3n, k) sparse subspace basis U (x.ravel() = U q + offset); fixed_nodes:
    Dirichlet nodes (d = 0); method: "pcg" (filtered PCG, Ascher & Boxerman 2003) or
    "kkt" (Lagrange multipliers, direct KKT solves; the verification reference).
    Reusable across many solves (pattern, projector, penalty set up once).

    tie: (n, n_ind) sparse, or None. With it, the mesh's nodes are tied to n_ind independent
    ones (x = x_base + T d: a locally refined mesh's hanging nodes, ``fem.refine.refine_local``;
    ``TiedContactProblem``), and ``basis`` (3 n_ind, k), ``fixed_nodes`` and a warm start d0
    (n_ind, 3) are on the independent nodes; x_s and the result's x and d are over every node."""

    def __init__(self, mesh: TetMesh, material: Material, basis: sp.spmatrix, fixed_nodes=None,
                 settings: SolverSettings | None = None, method: str = "pcg",
                 elastic: ElasticModel | None = None, tie: sp.spmatrix | None = None):
        self.mesh = mesh
        self.settings = settings or SolverSettings()
        if method not in ("pcg", "kkt"):
            raise SolverError(f"method must be 'pcg' or 'kkt', got {method!r}")
        if self.settings.preconditioner not in ("schur", "lu", "jacobi"):
            raise SolverError("preconditioner must be schur | lu | jacobi, got "
                              f"{self.settings.preconditioner!r}")
        self.method = method
        basis = sp.csr_matrix(basis)
        n_unknown = mesh.n_nodes if tie is None else sp.csr_matrix(tie).shape[1]
        if basis.shape[0] != 3 * n_unknown:
            raise SolverError(f"basis must have {3 * n_unknown} rows, got {basis.shape[0]}")
        self.elastic = elastic or ElasticModel(mesh, material)
        free = free_dof_mask(n_unknown, fixed_nodes)
        self.prob = (ContactProblem(self.elastic, free, self.settings) if tie is None else
                     TiedContactProblem(self.elastic, tie, free, self.settings))
        self.C = basis[self.prob.free]  # (N_f, k): U^T d = C^T d_free since d = 0 elsewhere
        self.S = NullSpaceProjector(self.C)
        self._kkt_C = None
        self.linear = LinearSolver(self.settings, self.S, self.C)  # keeps its preconditioner

    def _kkt_solve(self, A, A_pre, b, rtol, atol):
        """Direct KKT solve [[A, C], [C^T, 0]] (p, lambda) = (b, 0); the projected Hessian is
        used where the exact one gives no descent direction."""
        if self._kkt_C is None:  # independent constraint columns (range of C)
            Ginv = self.S.Ginv
            Cr = self.C @ Ginv.V if Ginv.V is not None else self.C
            self._kkt_C = sp.csr_matrix(Cr)
        Cr = self._kkt_C
        rhs = np.concatenate([b, np.zeros(Cr.shape[1])])
        for M in (A, A_pre):
            M = M() if callable(M) else M
            K = sp.bmat([[M, Cr], [Cr.T, None]], format="csc")
            self.linear.factorizations += 1
            p = spl.splu(K).solve(rhs)[: len(b)]
            if float(b @ p) > 0:  # descent: -g . p < 0 with b = -S g
                break
        return p, 0

    @kernels.numpy_only
    def solve(self, x_s: np.ndarray, collider: Collider, pose, d0=None,
              d0_pose: Pose | None = None) -> FemResult:
        """x_s: (n, 3) subspace positions (world); pose: a Pose or a load path of poses;
        d0: (n, 3) warm start (projected into the null space); d0_pose: the collider pose
        at which d0 is an equilibrium (with friction the points start stuck at x_s + d0,
        carried with the collider from d0_pose; None: held where they are). Returns the
        last result."""
        t0 = time.perf_counter()
        prob = self.prob
        x_s = np.asarray(x_s, dtype=np.float64).reshape(-1, 3)
        d = np.zeros(prob.n_free) if d0 is None else \
            self.S(np.asarray(d0, dtype=np.float64).ravel()[prob.free])
        f0 = self.linear.factorizations
        lin = self.linear if self.method == "pcg" else self._kkt_solve
        d, st = _solve_path(prob, d, _as_path(collider, pose, x_s[self.mesh.surface_nodes],
                                              self.settings),
                            collider, x_s, lin, self.S, self.settings, d0_pose)
        return _result(prob, d, st, t0, self.linear.factorizations - f0, self.S.violation(d))

    def solve_sequence(self, x_s: np.ndarray, collider: Collider, poses: Sequence[Pose],
                       d0=None, extrapolate: bool = True) -> list[FemResult]:
        """One result per pose (e.g. increasing depths at one contact), each warm-started
        from the previous solution; with ``extrapolate``, from the linear extrapolation of
        the two previous ones along the pose path (parameterised by the translation)."""
        out: list[FemResult] = []
        d = d0
        for k, p in enumerate(poses):
            if extrapolate and k >= 2 and out[-1].converged and out[-2].converged:
                s1 = np.linalg.norm(poses[k].t - poses[k - 1].t)
                s0 = np.linalg.norm(poses[k - 1].t - poses[k - 2].t)
                if s0 > 0:
                    d = out[-1].d + (s1 / s0) * (out[-1].d - out[-2].d)
            r = self.solve(x_s, collider, p, d)
            out.append(r)
            d = r.d
        return out


class TiedContactProblem(ContactProblem):
    """``ContactProblem`` on a mesh whose nodes are tied to fewer independent ones:
    x = x_base + T d, with T (n_all, n_ind) sparse (a locally refined mesh's hanging nodes,
    ``fem.refine.refine_local``) and d on the free dofs of the independent nodes. The
    gradient and Hessian are T^T g and T^T H T; the energy is the same function."""

    def __init__(self, elastic: ElasticModel, T: sp.spmatrix, free: np.ndarray,
                 settings: SolverSettings):
        mesh = elastic.mesh
        self.elastic = elastic
        self.n = mesh.n_nodes
        T = sp.csr_matrix(T)
        if T.shape[0] != self.n:
            raise SolverError(f"T must have {self.n} rows (one per node), got {T.shape[0]}")
        self.n_ind = T.shape[1]
        free = np.asarray(free, dtype=bool)
        if free.shape != (3 * self.n_ind,):
            raise SolverError(f"free must be a mask of {3 * self.n_ind} dofs, got {free.shape}")
        self.free = np.flatnonzero(free)
        self.Tf = sp.csr_matrix(sp.kron(T, sp.identity(3), format="csr")[:, self.free])
        self.TfT = self.Tf.T.tocsr()
        self._penalty_setup(mesh, settings)
        self.diag_pos = elastic.diag_block_pos[self.contact_nodes]
        self.x_base = mesh.nodes.copy()
        self.contact = None

    def positions(self, d: np.ndarray) -> np.ndarray:
        return (self.x_base.ravel() + self.Tf @ d).reshape(self.n, 3)

    @property
    def _n_dofs(self) -> int:
        return 3 * self.n_ind

    def _reduced_gradient(self, g: np.ndarray) -> np.ndarray:
        return self.TfT @ g

    def _reduced(self, data: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix(self.TfT @ self.elastic.matrix(data) @ self.Tf)


def solve_nullspace(mesh: TetMesh, material: Material, basis: sp.spmatrix, fixed_nodes,
                    x_s: np.ndarray, collider: Collider, pose,
                    settings: SolverSettings | None = None, d0=None) -> FemResult:
    """One null-space solve (builds a NullSpaceSolver; keep one for many solves)."""
    return NullSpaceSolver(mesh, material, basis, fixed_nodes, settings).solve(
        x_s, collider, pose, d0)


def solve_lagrange(mesh: TetMesh, material: Material, basis: sp.spmatrix, fixed_nodes,
                   x_s: np.ndarray, collider: Collider, pose,
                   settings: SolverSettings | None = None, d0=None) -> FemResult:
    """The null-space problem solved with Lagrange multipliers (KKT with U^T d = 0):
    for verification on small meshes."""
    return NullSpaceSolver(mesh, material, basis, fixed_nodes, settings, method="kkt").solve(
        x_s, collider, pose, d0)


def with_settings(settings: SolverSettings, **changes) -> SolverSettings:
    """A copy of ``settings`` with fields changed."""
    return replace(settings, **changes)
