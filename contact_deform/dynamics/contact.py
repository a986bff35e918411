"""Contact on the render surface with the learned displacement, x = x_s + u (method.md Sec. 4).

Per collider c with pose (R_c, t_c) and field f_c (or None: subspace only):

    z_i = R_c^T (x_s,i - t_c)                     collider-frame point (paper Eq. 3 frame)
    u_c,i = s_c,i R_c r_c(z_i)                    learned collider-space displacement, rotated
    x_i = x_s,i + sum_c u_c,i                     one field per collider, summed
    E = sum_c sum_i k a_i / 2 min(0, phi_c(x_i))^2    penalty on every collider's SDF

s_c,i = taper(|z_i|) goes smoothly from 1 to 0 over the last ``taper_width`` of the
field's reach (a distance from the collider origin, the cheap bound), so points leaving
the evaluated set do not jump (no seam). The Jacobian used for the gradient and the
Gauss-Newton Hessian is exact in z:

    dx_i/dq = (I + sum_c [s R drdz R^T + (R r) s' n^T]) B_i,   n = R z_i / |z_i|

The field's handle features (the relative frames, Eq. 3) are prepared once per substep from
the state at its start and held during the Newton iterations (lagged), so the energy the
Newton solve minimises is a fixed function of q and its gradient is exact.

Cost (issue 6): the field runs only on points inside its reach (|z| < reach; the taper is
zero beyond), the contact terms only on points within ``near`` of a collider surface, dr/dz
only on those; each energy call evaluates only the rows that can penetrate (SDF 1-Lipschitz
bound) and returns the Gauss-Newton Hessian on the near rows' dofs only (``compact``).

With ``SimConfig.field_points = "nodes"`` (the default) the field runs at the tet nodes
within reach (where its training targets live) instead of the render vertices, and is
carried to them by the barycentric embedding E (render = E @ nodes):

    u_s,i = sum_j E_ij s(|z_j|) R r(z_j),    dx_i/dx_s = I + sum_j E_ij du_j/dx_j

(the taper s applied at the nodes, so u_s is smooth in space and in the collider pose: no
seam). The Jacobian is the embedding of the nodes' Jacobians -- the linearised path's
J0 -- and only the nodes the near rows use get dr/dz, from the first pass's activations.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from .. import kernels
from ..geometry import Pose
from .basis import PointBasis  # noqa: F401 - re-exported (simulator, reduced)


_I3 = np.arange(3)
_EYE9 = np.eye(3).ravel()


def taper_scalar(phi: float, reach: float, width: float) -> float:
    """``taper``'s s of one distance (no arrays)."""
    t = min(max((reach - phi) / width, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def taper(phi: np.ndarray, reach: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    """s (k,) in [0, 1] and ds/dphi (k,) of a distance phi (k,): 1 for phi <= reach - width,
    0 for phi >= reach, C1 smoothstep in between."""
    t = np.clip((reach - phi) / width, 0.0, 1.0)
    s = t * t * (3.0 - 2.0 * t)
    ds = -(6.0 * t * (1.0 - t)) / width
    return s, ds


@dataclass
class ContactInfo:
    """Contact of one collider this step.

    active: any point penetrating; n_points: how many; max_penetration [m] (>= 0);
    force (3,) [N] world: the total force the collider applies to the object;
    points (p, 3) world positions of the penetrating render points (x_s + u).
    """

    active: bool = False
    n_points: int = 0
    max_penetration: float = 0.0
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


@dataclass
class ColliderStage:
    """Per-substep data of one collider that can reach the object.

    cand: (p,) positions in the active set A of the points within reach of its centre
    """

    name: str
    collider: object
    pose: Pose
    field: object | None
    reach: float  # field reach about the collider origin [m]
    limit: float  # largest |r| allowed [m] (np.inf: none)
    cand: np.ndarray
    W: object = None  # (p, H) csr weight rows of the candidates (fields only)
    phi: np.ndarray | None = None  # (p,) SDF at the candidates' x_s, where already known
    fidx: np.ndarray | None = None  # positions into cand the field runs on (None: all); W's rows
    # field on the tet nodes (SimConfig.field_points = "nodes"; None: on the render points):
    nodes: np.ndarray | None = None  # (m,) node indices within reach
    xn: np.ndarray | None = None  # (m, 3) their world positions at the substep's first iterate
    Wn: object = None  # (m, H) csr their subspace weights (the field's W(X))
    E: tuple | None = None  # ((p, L) node indices, (p, L) weights) of cand: u_s = E u_nodes
    n_nodes: int = 0  # nodes in the mesh
    Un: np.ndarray | None = None  # (n + 1, 3) world u at the nodes (first pass; 0 off them)
    umax: float = 0.0  # the largest |u| at the nodes (first pass)
    n_evaluated: int = 0  # nodes the first pass evaluated
    gain: float = 1.0  # the field's fade-in for this substep (SimConfig.field_fade), held
    margin: float | None = None  # its contact rows' distance margin [m] (None: ``near``)
    # positions into A of the contact candidates when they are not cand (a tet-node field
    # displaces every active row, cand = all of A; None: cand)
    contact_rows: np.ndarray | None = None
    pass1: tuple | None = None  # the first (no-Jacobian) field pass, reused for dr/dz
    Rf: np.ndarray | None = None  # the field frame's rotation (None: the collider's, Eq. 2)
    # the scene's NullSpaceOutput for a field whose output is projected (field/nullspace.py):
    # the first pass's Un is taken into the null space of U, the correction held for the substep
    nullspace: object = None

    @property
    def field_R(self) -> np.ndarray:
        """The rotation the field is parameterised in: z = (x - t) R_f, u = r R_f^T."""
        return self.pose.R if self.Rf is None else self.Rf


class RadialField:
    """A small analytic field with the runtime interface, for tests and demos:
    r(z) = amp exp(-|z|^2 / sigma^2) z (collider frame, pushes points away from the centre).
    ``W`` scales it per point by (1 + gain * sum_h W_ih h / H) so the weights path is used."""

    def __init__(self, amp: float, sigma: float, gain: float = 0.0,
                 reach: float | None = None, max_displacement: float | None = None):
        self.amp, self.sigma, self.gain = float(amp), float(sigma), float(gain)
        self.reach = reach
        self.max_displacement = max_displacement
        self.frames = None
        self.accepts_padded_weights = True  # W also as padded rows (idx, val)

    def prepare(self, frames: np.ndarray, R: np.ndarray, t: np.ndarray) -> None:
        self.frames = frames

    def evaluate(self, z: np.ndarray, W, grad: bool = False):
        e = self.amp * np.exp(-np.einsum("ij,ij->i", z, z) / self.sigma ** 2)
        if self.gain and W is not None:
            if isinstance(W, tuple):  # padded rows (idx, val); padding idx = H, val 0
                H = len(self.frames) if self.frames is not None else int(W[0].max()) + 1
                e = e * (1.0 + self.gain * (W[1] * W[0]).sum(axis=1) / H)
            else:
                H = W.shape[1]
                e = e * (1.0 + self.gain * (W @ np.arange(H, dtype=float)) / H)
        r = e[:, None] * z
        if not grad:
            return r, None
        drdz = e[:, None, None] * (np.eye(3)[None] - 2.0 / self.sigma ** 2 * z[:, :, None] * z[:, None, :])
        return r, drdz


@lru_cache(maxsize=4096)
def _strided(n: int, k: int) -> np.ndarray:
    """(k,) evenly strided positions into n rows, np.linspace(0, n - 1, k) truncated (the
    inexact Newton matrix's rows), cached (read-only): the same few counts recur."""
    a = np.linspace(0, n - 1, k).astype(np.int64)
    a.flags.writeable = False
    return a


def _rows(W, idx):
    """Rows idx of a weight matrix: csr, or padded rows (idx (k, L), val (k, L))."""
    return (W[0][idx], W[1][idx]) if isinstance(W, tuple) else W[idx]


def _embed_apply(Ei: np.ndarray, Ew: np.ndarray, Un: np.ndarray,
                 rows: np.ndarray | None = None) -> np.ndarray:
    """(p, c) sum_l Ew[:, l] Un[Ei[:, l]] for padded embedding rows: node indices Ei (p, L)
    (padding: a zero row of Un), weights Ew (p, L), Un (n + 1, c) -- a csr product
    (scipy's kernel directly where available: the matrix constructor's checks cost more
    than the product at a few thousand rows). ``rows``: only those rows of Ei / Ew (read in
    place by the compiled kernel for three columns, gathered otherwise)."""
    kn = kernels.get()
    if rows is not None:
        if kn is not None and Ei.dtype == np.int64 and np.shape(Un)[1] == 3:
            out = np.empty((len(rows), 3))
            kn.embed_rows(Ei, kernels.f64(Ew), kernels.i64(rows),
                          np.ascontiguousarray(Un, np.float64), out)
            return out
        Ei, Ew = Ei[rows], Ew[rows]
    p, L = Ei.shape
    Un = np.ascontiguousarray(Un, np.float64)
    if kn is not None and Ei.dtype == np.int64:
        out = np.empty((p, Un.shape[1]))
        kn.embed(np.ascontiguousarray(Ei), kernels.f64(Ew), Un, out)
        return out
    ip = np.arange(0, p * L + 1, L, dtype=np.int64)
    if _csr_matvecs is not None and Ei.dtype == np.int64:
        out = np.zeros((p, Un.shape[1]))
        _csr_matvecs(p, Un.shape[0], Un.shape[1], ip, np.ascontiguousarray(Ei).ravel(),
                     np.ascontiguousarray(Ew, np.float64).ravel(), Un.ravel(), out.ravel())
        return out
    return sp.csr_matrix((Ew.ravel(), Ei.ravel(), ip), shape=(p, Un.shape[0])) @ Un


try:  # scipy's csr kernel (private; the public product above is the fallback)
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover
    _csr_matvecs = None


def _clamp(du: np.ndarray, J: np.ndarray | None, limit: float):
    """Clamp |u| per point to ``limit`` (stability), with the exact Jacobian of the clamp
    applied to J = dx/dx_s (identity plus du/dx_s). Returns du, J (copied where changed)."""
    un = np.sqrt(np.einsum("ij,ij->i", du, du))
    over = un > limit
    if not over.any():
        return du, J
    sc = limit / un[over]
    uh = du[over] / un[over, None]
    if J is not None:
        J = J.copy()
        D = J[over] - np.eye(3)
        J[over] = np.eye(3) + sc[:, None, None] * ((np.eye(3) - uh[:, :, None] * uh[:, None, :]) @ D)
    du = du.copy()
    du[over] *= sc[:, None]
    return du, J


def _clamp_field(r: np.ndarray, drdz: np.ndarray | None, limit: float) -> None:
    """In place: clamp implausible field outputs |r| to ``limit`` (stability), with the exact
    Jacobian of the clamp applied to drdz (k, 3, 3) when given."""
    rn = np.sqrt(np.einsum("ij,ij->i", r, r))
    over = rn > limit
    if not over.any():
        return
    sc = limit / rn[over]
    rh = r[over] / rn[over, None]
    if drdz is not None:
        Pm = np.eye(3)[None] - rh[:, :, None] * rh[:, None, :]
        drdz[over] = sc[:, None, None] * (Pm @ drdz[over])
    r[over] = r[over] * sc[:, None]


def _world_field(r: np.ndarray, drdz: np.ndarray | None, R: np.ndarray, s: np.ndarray,
                 ds: np.ndarray, zc: np.ndarray, dist: np.ndarray):
    """(u (m, 3), du/dx (m, 3, 3) or None) in world of a field's (clamped) output r (m, 3)
    and dr/dz at collider-frame points zc (m, 3), |zc| = dist, tapered by s (ds = s'):
    u = s R r, du/dx = s R drdz R^T + (R r) s' n^T with n = R zc / |zc|."""
    rw = r @ R.T  # (m, 3) world
    u = s[:, None] * rw
    if drdz is None:
        return u, None
    m = len(drdz)  # R drdz R^T as two GEMMs (a stacked 3x3 matmul is slow)
    A = (drdz.reshape(-1, 3) @ R.T).reshape(m, 3, 3).transpose(1, 0, 2).reshape(3, -1)
    Jr = (R @ A).reshape(3, m, 3).transpose(1, 0, 2)
    nw = (zc / np.maximum(dist, 1e-12)[:, None]) @ R.T
    return u, s[:, None, None] * Jr + (ds[:, None] * rw)[:, :, None] * nw[:, None, :]


def node_first_pass(st: ColliderStage, taper_width: float) -> int:
    """The first (no-Jacobian) pass of a tet-node field: st.Un (n + 1, 3) its world
    displacement s R r at every live node (zero elsewhere and on the padding row n; taken
    into the null space of U over every node where ``st.nullspace`` is set),
    st.umax its largest |u|; the pass is kept for dr/dz (``drdz_at``). Returns the nodes
    evaluated."""
    Un, m = _node_values(st, st.nodes, st.xn, st.Wn, False, taper_width, keep=True)
    if st.nullspace is not None and m:
        # P u over every node (field/nullspace.py): the correction -U a is a function of this
        # pass and held for the substep, like the field's frame (dr/dz is the local part's)
        Un[:-1] += st.nullspace.correction(Un[:-1])
    st.Un = Un
    st.umax = float(np.sqrt(np.einsum("ij,ij->i", Un, Un).max(initial=0.0)))
    st.n_evaluated = m
    return m


def _node_values(st: ColliderStage, nodes, xn, Wn, grad: bool, taper_width: float,
                 keep: bool = False):
    """(Un (n + 1, 3 | 12): per node u [| du/dx], zero off the live nodes; nodes evaluated)
    for the field of stage st at ``nodes`` (positions xn, weights Wn); ``keep``: store the
    pass in st.pass1 (for dr/dz from its activations)."""
    n_all = st.n_nodes
    R, t = st.field_R, st.pose.t  # the field's frame (features.frame_rotation)
    p1 = st.pass1
    fld = st.field
    zero = (np.zeros((n_all + 1, 12 if grad else 3)), 0)
    if len(nodes) == 0:
        return zero
    kn = kernels.get()
    if grad and p1 is not None and p1[-1] is getattr(fld, "_cache", None):
        # the rows' nodes were all in the first pass (a superset): reuse its forward
        # pass, dr/dz from its cached activations (the runtime's ``drdz_at``)
        n1, zc1, dist1, s1, ds1, r1, _ = p1
        at = np.searchsorted(n1, nodes)
        at = at[(at < len(n1)) & (n1[np.minimum(at, len(n1) - 1)] == nodes)]
        if len(at) == 0:
            return zero
        nodes, zc, dist, s, ds, r = n1[at], zc1[at], dist1[at], s1[at], ds1[at], r1[at]
        drdz = fld.drdz_at(at)
    else:
        if kn is not None:  # the frame, |z| and the taper in one pass
            R64, m = kernels.f64(R), len(xn)
            zc, dist, s, ds = np.empty((m, 3)), np.empty(m), np.empty(m), np.empty(m)
            n_live = kn.field_frame(kernels.f64(xn), kernels.f64(t), R64, float(st.reach),
                                    float(taper_width), zc, dist, s, ds)
            live = np.flatnonzero(s > 0) if n_live < m else None
        else:
            zc = (xn - t) @ R  # (m, 3) collider frame
            dist = np.sqrt(np.einsum("ij,ij->i", zc, zc))
            s, ds = taper(dist, st.reach, taper_width)
            live = np.flatnonzero(s > 0)
            n_live = len(live)
        if n_live == 0:
            return zero
        if n_live < len(nodes):
            zc, dist, s, ds, nodes, Wn = zc[live], dist[live], s[live], ds[live], \
                nodes[live], _rows(Wn, live)
        r, drdz = fld.evaluate(zc, Wn, grad=grad)
        if kn is None:
            r = np.asarray(r, np.float64)
            drdz = np.asarray(drdz, np.float64) if grad else None
        if keep and not grad and callable(getattr(fld, "drdz_at", None)):
            st.pass1 = (nodes, zc, dist, s, ds, np.array(r, np.float64),
                        getattr(fld, "_cache", None))
    if kn is not None and r.dtype in (np.float32, np.float64):
        # the clamp, the world frame, the taper and the scatter into Un in one pass (r and
        # drdz are read, not changed)
        Un = np.zeros((n_all + 1, 12 if grad else 3))
        r = np.ascontiguousarray(r)
        dr = np.ascontiguousarray(drdz, r.dtype) if grad else np.zeros((0, 3, 3), r.dtype)
        kn.field_world(r, dr, kernels.f64(zc), dist, s, ds, float(st.gain), kernels.f64(R),
                       float(st.limit), kernels.i64(nodes), Un)
        return Un, len(nodes)
    r = np.array(r, np.float64)  # (a copy: the clamp below is in place)
    drdz = np.array(drdz, np.float64) if grad else None
    _clamp_field(r, drdz, st.limit)
    if st.gain != 1.0:  # the fade-in (constant within the substep)
        s, ds = st.gain * s, st.gain * ds
    u, J = _world_field(r, drdz, R, s, ds, zc, dist)
    Un = np.zeros((n_all + 1, 12 if grad else 3))
    Un[nodes, :3] = u
    if grad:
        Un[nodes, 3:] = J.reshape(len(nodes), 9)
    return Un, len(nodes)


class SurfaceContact:
    """Contact energy on the active render points A (within some collider's reach), for one
    substep.

    point_basis: the render surface's PointBasis; active (|A|,) render indices; xs0 (|A|, 3)
    x_s at the substep's first iterate; areas (|A|,) [m^2]; stages: colliders in reach
    (``cand``: positions into A, ``W``: their weight rows).

    ``linearised``: each field is evaluated once here, at xs0 (with its Jacobian J0), and
    x = x0 + J0 (x_s - xs0) afterwards -- one field evaluation per substep, and the Newton
    solve minimises this (consistent) energy. The contact terms then run only on the points
    within ``near`` [m] of a collider surface at xs0 (the others cannot touch within a
    substep); the rest of A is displaced by ``final``. ``col_max`` (d,): an upper bound of
    |basis entry| per dof over the render points (a bound on their motion; computed if None).
    """

    def __init__(self, point_basis: PointBasis, active: np.ndarray, xs0: np.ndarray,
                 areas: np.ndarray, stages: list[ColliderStage], stiffness: float,
                 taper_width: float, linearised: bool = False, hessian_rows: int = 0,
                 near: float = 0.01, col_max: np.ndarray | None = None,
                 embed_all: tuple | None = None):
        if not linearised and any(st.nodes is not None for st in stages):
            raise ValueError("a field on the tet nodes (ColliderStage.nodes) needs the linearised "
                             "path (it is evaluated at xs0 only); got linearised=False")
        if any(st.nodes is not None and len(st.cand) != len(active) for st in stages):
            raise ValueError("a field on the tet nodes displaces every active row: its "
                             "ColliderStage.cand must be all of A (the contact rows go in "
                             "contact_rows)")
        self.active = active
        self.stages = stages
        # ((k, L) node indices, (k, L) weights): the embedding of every render point, when
        # the tet-node fields displace points outside A too (``output``; None: they do not)
        self.embed_all = embed_all
        # the smallest per-stage margin where stages set one (the caller checks the solve's
        # motion against it: ``candidate_motion``), else None
        ms = [st.margin for st in stages if st.margin is not None]
        self.margin_min = min(ms) if ms else None
        self.taper_width = taper_width
        self.linearised = linearised
        self.hessian_rows = hessian_rows  # > 0: GN Hessian from at most this many rows
        self.k_a = stiffness * areas  # (|A|,) [N/m]
        lims = [st.limit for st in stages if st.field is not None]
        self.limit = max(lims) if lims else np.inf  # |u| bound in the linearised path [m]
        self.n_field_points = 0
        self.xs0 = xs0
        self._x0 = None  # (|A|, 3) x at xs0 (the ``x0`` property; computed when asked)
        self._du_surf = None  # (|A|, 3) the render-point fields' part of u(xs0), if any
        self._Usum = None  # [(n + 1, 3) or None]: ``_node_u``, once computed
        if linearised:
            # first pass, no Jacobian: u(xs0). A field on the tet nodes is evaluated at its
            # live nodes only (st.Un) and carried to a render row when that row is needed;
            # a field on the render points runs on every candidate (x0 over A)
            if any(st.field is not None and st.nodes is None for st in stages):
                self._du_surf = self._field_at(xs0, False)[0] - xs0
            for st in stages:
                if st.field is not None and st.nodes is not None:
                    self.n_field_points += node_first_pass(st, taper_width) if st.Un is None \
                        else st.n_evaluated
            # a bound on |u(xs0)| at any row (a sum of per-stage displacements)
            ub = sum(st.umax for st in stages if st.nodes is not None and st.field is not None)
            if self._du_surf is not None:
                ub += float(np.sqrt(np.einsum("ij,ij->i", self._du_surf, self._du_surf)
                                    .max(initial=0.0)))
            # the contact terms run on the rows near a collider surface at x0 = x(xs0); the
            # others keep the constant displacement u(xs0) (J0 = I there; their motion within
            # one substep times dr/dz is far below the output tolerance)
            keep = np.zeros(len(active), bool)
            phis = []  # per stage: phi (p,) at x0 of its candidates
            own = []  # per stage: its contact rows (positions into A)
            for st in stages:
                cr = st.cand if st.contact_rows is None else st.contact_rows
                mg = near if st.margin is None else st.margin
                if st.phi is not None and st.field is None and self._du_surf is None and \
                        ub == 0.0:  # x0 = x_s there: known already
                    phi = st.phi
                else:  # the SDF only where the bounding sphere allows phi < margin
                    dc = xs0[cr] - st.pose.t
                    rb = st.collider.radius + mg + ub  # |x0 - xs0| <= ub
                    inb = np.flatnonzero(np.einsum("ij,ij->i", dc, dc) < rb * rb)
                    phi = np.full(len(cr), np.inf)
                    if len(inb):
                        rows = cr[inb]
                        phi[inb] = st.collider.sdf_world(st.pose, xs0[rows] + self._du(rows))[0]
                keep[cr[phi < mg]] = True
                phis.append(phi)
                own.append(cr[phi < mg])
            self.near = np.flatnonzero(keep)
            # x0 and J0 on the near rows (I elsewhere: those keep the constant u(xs0))
            nr = self.near
            self.J0n = np.zeros((len(nr), 3, 3))
            self.J0n[:, _I3, _I3] = 1.0
            self.x0n = xs0[nr].copy()
            if any(st.field is not None for st in stages) and len(nr):
                if self._du_surf is None:
                    # tet-node fields: x0 from their first passes; each field's Jacobian on
                    # its own collider's contact rows only (another collider's rows keep its
                    # u(xs0) constant over the substep, as every row off the near set does)
                    self.x0n += self._du(nr)
                    for st, rows in zip(stages, own):
                        if st.field is None or st.umax == 0.0 or not len(rows):
                            continue
                        _, dJ, _ = self._node_eval(st, rows, True)  # cand = all of A here
                        self.J0n[np.searchsorted(nr, rows)] += dJ
                else:
                    nf = self.n_field_points
                    self.x0n, self.J0n, _ = self._field_at(xs0, True, rows=nr)
                    self.n_field_points = nf
        else:
            self.near = np.arange(len(active))
        # the energy / gradient rows: their basis rows are gathered when first needed (the
        # compiled path reads them in place)
        self._point_basis, self._basis_rows, self._basis = point_basis, active[self.near], None
        self._fast = None
        self._kn = None
        self.q0 = None  # the state at xs0 (set by the caller: enables the composed map)
        pos = -np.ones(len(active), np.int64)
        pos[self.near] = np.arange(len(self.near))
        self.cand_near = []  # per stage: positions into near of its candidates
        self.phi0_near = []  # per stage: phi at x0 of those (-inf: unknown)
        for i, st in enumerate(stages):
            pn = pos[st.cand if st.contact_rows is None else st.contact_rows]
            ok = pn >= 0
            self.cand_near.append(pn[ok])
            self.phi0_near.append(phis[i][ok] if linearised else np.full(int(ok.sum()), -np.inf))
        # the near rows' dofs: their union U and each entry's position in U (padding -> |U|)
        d = point_basis.n_dof
        kn = kernels.get()
        cols = point_basis.cols_of(self._basis_rows, trim=True)
        used = np.zeros(d + 1, bool)
        used[cols.ravel()] = True
        U = np.flatnonzero(used[:d])
        lookup = np.full(d + 1, len(U), np.int64)
        lookup[U] = np.arange(len(U))
        self._U, self._loc = U, lookup[cols]
        if linearised:
            # x = x0 + J0 (x_s - xs0) on the near rows is affine in q: with x_s = B q + o,
            # x = x0 + A (q - q0)_U, A_i = J0_i B_i on the near rows' dofs U only (dense:
            # each energy call is then a few GEMVs). Valid while no |u| can exceed the
            # clamp: |u| <= |du0| + |J0 - I|_F |xs - xs0|.
            p, L = self._loc.shape
            with_fields = any(st.field is not None for st in stages)
            if with_fields:
                du0 = self.x0n - xs0[nr]
                a = float(np.sqrt(np.einsum("ij,ij->i", du0, du0).max(initial=0.0)))
                dJ = self.J0n.reshape(-1, 9) - _EYE9
                b = float(np.sqrt(np.einsum("ij,ij->i", dJ, dJ).max(initial=0.0)))
            else:  # subspace only: x = x_s
                a, b = 0.0, 0.0
            w = len(U) + 1
            if kn is not None:
                # the compiled kernels apply A = J0 B row by row from its factors, the basis
                # rows read in place (no (p, 3, |U| + 1) array; without fields J0 = I)
                Amap = (kernels.f64(self.J0n), kernels.f64(point_basis.vals),
                        kernels.i64(self._basis_rows), kernels.i64(self._loc))
                self._kn = kn  # the map's kernels, whatever the switch says later
            else:  # scattered into (p, 3, |U| + 1): the last column takes the padding (zeros)
                V = self.basis.vals  # (p, 3, L) on the padded dofs
                if with_fields:
                    V = np.matmul(self.J0n, V)
                flat = (np.arange(0, 3 * p * w, w).reshape(p, 3, 1) + self._loc[:, None, :]).ravel()
                Amap = np.zeros((p, 3, w))
                Amap.ravel()[flat] = V.ravel()
            self._fast = [Amap, a, b, col_max]
        self.x_near = None  # (|near|, 3) the near rows' x at the last ``final`` / ``output``
        self.umax = 0.0

    @property
    def basis(self) -> PointBasis:
        """The near rows' PointBasis (padded to their longest row), gathered on first use."""
        if self._basis is None:
            self._basis = self._point_basis.take(self._basis_rows, trim=True)
        return self._basis

    @property
    def x0(self) -> np.ndarray:
        """(|A|, 3) the displaced active points at xs0, x(xs0) (linearised path)."""
        if self._x0 is None:
            self._x0 = self.xs0 + self._du(None)
        return self._x0

    def _du(self, rows: np.ndarray | None) -> np.ndarray:
        """(len(rows), 3) u(xs0) at rows of A (None: every row), from each stage's first
        pass: the tet-node fields carried by the embedding, plus the render-point fields."""
        n = len(self.active) if rows is None else len(rows)
        du = np.zeros((n, 3)) if self._du_surf is None else \
            (self._du_surf.copy() if rows is None else self._du_surf[rows])
        Un = self._node_u()  # the tet-node fields' sum (each one's cand and E: all of A)
        if Un is None:
            return du
        Ei, Ew = next(st.E for st in self.stages if st.field is not None and
                      st.nodes is not None)
        du += _embed_apply(Ei, Ew, Un, rows)
        return du

    # ---- the displaced points ----------------------------------------------------------
    def _field_at(self, xs: np.ndarray, grad: bool, rows: np.ndarray | None = None):
        """x (|A|, 3) = xs + sum_c u_c, J (|A|, 3, 3) dx/dxs (None unless grad), max |u|,
        for xs (|A|, 3) at the active points (exact field evaluations) of the render-point
        fields. ``rows``: only these positions of A (sorted; x and J then have len(rows)
        rows; xs stays (|A|, 3)). The tet-node fields are not here: they need the linearised
        path (checked in __init__), which carries them by ``_du`` and ``_node_eval``."""
        if rows is not None:
            pos = -np.ones(len(xs), np.int64)
            pos[rows] = np.arange(len(rows))
            xs = xs[rows]
        x = xs.copy()
        J = np.broadcast_to(np.eye(3), (len(xs), 3, 3)).copy() if grad else None
        nf = 0
        for st in self.stages:
            if st.field is None or st.nodes is not None:
                continue
            cand, W = (st.cand, st.W) if st.fidx is None else (st.cand[st.fidx], st.W)
            if rows is not None:
                pc = pos[cand]
                sel = pc >= 0
                cand, W = pc[sel], W[sel]
            R, t = st.field_R, st.pose.t  # the field's frame (features.frame_rotation)
            zc = (xs[cand] - t) @ R  # (p, 3) collider frame
            dist = np.sqrt(np.einsum("ij,ij->i", zc, zc))
            s, ds = taper(dist, st.reach, self.taper_width)  # reach about the collider origin
            live = s > 0
            if not live.any():
                continue
            # only the live points are evaluated: outside the reach the taper is exactly zero
            if not live.all():
                zc, dist, s, ds, cand, W = zc[live], dist[live], s[live], ds[live], cand[live], W[live]
            r, drdz = st.field.evaluate(zc, W, grad=grad)
            nf += len(zc)
            r = np.asarray(r, np.float64)
            drdz = np.asarray(drdz, np.float64) if grad else None
            _clamp_field(r, drdz, st.limit)
            u, dJ = _world_field(r, drdz, R, s, ds, zc, dist)
            x[cand] += u  # world; cand unique within one collider
            if grad:
                J[cand] += dJ
        self.n_field_points = max(self.n_field_points, nf)
        du = x - xs
        un = np.einsum("ij,ij->i", du, du)
        return x, J, float(np.sqrt(un.max(initial=0.0)))

    def _node_eval(self, st: ColliderStage, sel: np.ndarray | None, grad: bool):
        """(E u_n (p, 3), E du_n/dx_n (p, 3, 3) or None, nodes evaluated) at the candidates
        ``sel`` (positions into st.cand; None: all) from the field at the nodes they use."""
        Ei, Ew = st.E  # (p, L) node indices and barycentric weights of the candidates
        if sel is not None:
            Ei, Ew = Ei[sel], Ew[sel]
        p, n_all = len(Ei), st.n_nodes
        nodes, xn, Wn = st.nodes, st.xn, st.Wn
        if sel is not None and len(nodes):  # only the nodes these rows use
            used = np.zeros(n_all + 1, bool)
            used[Ei] = True
            keep = np.flatnonzero(used[nodes])
            if len(keep) < len(nodes):
                nodes, xn, Wn = nodes[keep], xn[keep], _rows(Wn, keep)
        if len(nodes) == 0 or p == 0:
            return np.zeros((p, 3)), (np.zeros((p, 3, 3)) if grad else None), 0
        Un, m = _node_values(st, nodes, xn, Wn, grad, self.taper_width)
        out = _embed_apply(Ei, Ew, Un)
        return out[:, :3], (out[:, 3:].reshape(p, 3, 3) if grad else None), m

    def _linear(self, xs: np.ndarray, rows, grad: bool):
        """Linearised x (and J) at rows of A for xs (len(rows), 3): rows = self.near (J0n),
        or slice(None) (all of A; J0 = I off the near rows)."""
        nr = self.near
        if isinstance(rows, slice):
            du = self._du(None)  # u(xs0): constant off the near rows
            J = None
            if len(nr):
                du[nr] = (self.x0n - self.xs0[nr]) + np.einsum(
                    "pij,pj->pi", self.J0n - np.eye(3), xs[nr] - self.xs0[nr])
            if grad:
                J = np.broadcast_to(np.eye(3), (len(xs), 3, 3)).copy()
                J[nr] = self.J0n
            du, J = _clamp(du, J, self.limit)
            return xs + du, J
        J0 = self.J0n
        xs0n = self.xs0[nr]
        du = (self.x0n - xs0n) + np.einsum("pij,pj->pi", J0 - np.eye(3), xs - xs0n)
        du, J = _clamp(du, J0 if grad else None, self.limit)
        return xs + du, J

    def final(self, xs_active: np.ndarray) -> np.ndarray:
        """(|A|, 3) displaced active points for their x_s (|A|, 3) at the solved state."""
        if self.linearised:
            x, _ = self._linear(xs_active, slice(None), False)
        else:
            x = self._field_at(xs_active, False)[0]
        du = x - xs_active
        self.umax = float(np.sqrt(np.einsum("ij,ij->i", du, du).max(initial=0.0)))
        self.x_near = x[self.near]
        return x

    def candidate_motion(self, nodes: np.ndarray) -> float:
        """The largest distance [m] an active point's x_s moved from xs0, for the tet nodes
        (n + 1, 3) at the solved state (padding row zero; needs ``embed_all``). Off the near
        rows u is constant, so x moved exactly as far: a point that was further than its
        margin from a collider cannot touch it unless this reaches the margin."""
        if not len(self.active):
            return 0.0
        Ei, Ew = self.embed_all
        kn = kernels.get()
        if kn is not None and Ei.dtype == np.int64:
            return float(kn.max_embed_distance(Ei, kernels.f64(Ew), kernels.i64(self.active),
                                               kernels.f64(nodes), kernels.f64(self.xs0)))
        d = _embed_apply(Ei[self.active], Ew[self.active], nodes) - self.xs0
        return float(np.sqrt(np.einsum("ij,ij->i", d, d).max()))

    def _node_u(self) -> np.ndarray | None:
        """(n + 1, 3) the sum of the tet-node fields' first-pass displacements, or None
        (summed once: the first passes do not change within the substep)."""
        c = self._Usum
        if c is None:
            Un = [st.Un for st in self.stages if st.field is not None and st.nodes is not None
                  and st.umax > 0.0]
            c = self._Usum = [None if not Un else
                              np.ascontiguousarray(Un[0] if len(Un) == 1 else sum(Un))]
        return c[0]

    def u0_render(self) -> np.ndarray:
        """(k, 3) u(xs0) at every render point (``embed_all``: the tet-node fields carried by
        the embedding, clamped as in ``output``)."""
        Ei, Ew = self.embed_all
        Un = self._node_u()
        if Un is None:
            return np.zeros((len(Ei), 3))
        du = _embed_apply(Ei, Ew, Un)
        return _clamp(du, None, self.limit)[0]

    def output(self, nodes: np.ndarray) -> np.ndarray:
        """(k, 3) the displaced render surface at the solved state, from its tet nodes
        (n + 1, 3) there (padding row zero): x = E (nodes + u_nodes) for every render point
        (one product; u(xs0) is constant off the near rows, linearised there as in ``final``).
        Needs ``embed_all``; sets umax (the largest |u| over every render point)."""
        Ei, Ew = self.embed_all
        Un = self._node_u()
        kn = kernels.get() if Un is not None and Ei.dtype == np.int64 else None
        fused = self._embed_output(kn, Ei, Ew, nodes, Un) if kn is not None else None
        if Un is None:
            x = _embed_apply(Ei, Ew, nodes)
            un2 = None
        elif fused is not None:
            x, un2 = fused
        else:
            out = _embed_apply(Ei, Ew, np.hstack([nodes, Un]))  # (k, 6): x_s | u(xs0)
            du = out[:, 3:]
            un2 = np.einsum("ij,ij->i", du, du)
            if un2.max(initial=0.0) > self.limit * self.limit:  # (overlapping fields)
                du = _clamp(np.ascontiguousarray(du), None, self.limit)[0]
                un2 = np.einsum("ij,ij->i", du, du)
            x = out[:, :3] + du
        # the near rows: x = x0 + J0 (x_s - xs0), as in ``final``
        rows = self.active[self.near]
        if len(rows):
            xs = _embed_apply(Ei, Ew, nodes, rows)
            x[rows], _ = self._linear(xs, self.near, False)
            dn = x[rows] - xs
            if un2 is None:
                un2 = np.zeros(len(x))
            un2[rows] = np.einsum("ij,ij->i", dn, dn)
        self.umax = float(np.sqrt(un2.max(initial=0.0))) if un2 is not None else 0.0
        self.x_near = x[rows]
        return x

    def _embed_output(self, kn, Ei, Ew, nodes, Un):
        """``output``'s embedding product by the compiled kernel: (x (k, 3), |u|^2 (k,)), or
        None where a row exceeds the clamp (overlapping fields: the numpy path clamps)."""
        x, un2 = np.empty((len(Ei), 3)), np.empty(len(Ei))
        top = kn.embed_output(Ei, kernels.f64(Ew), kernels.f64(nodes), kernels.f64(Un), x, un2)
        return None if top > self.limit * self.limit else (x, un2)

    # ---- energy ----------------------------------------------------------------------
    def energy(self, q: np.ndarray, grad: bool = False, compact: bool = False):
        """E [J]; with grad also g (d,) and the Gauss-Newton Hessian H (d, d) -- or, with
        ``compact``, H as (dofs U (u,), H_UU (u, u)): zero outside U (the Newton solve's
        Schur complement works on U only)."""
        out = self._energy(q, grad)
        if not grad or compact:
            return out
        E, g, (U, HU) = out
        d = self.basis.n_dof
        if len(U) == d:
            return E, g, HU
        H = np.zeros((d, d))
        H[np.ix_(U, U)] = HU
        return E, g, H

    def _energy(self, q: np.ndarray, grad: bool):
        fast = self._fast is not None and self.q0 is not None
        if fast:
            _, a, b, colmax = self._fast
            if colmax is None:  # the largest |basis entry| per dof over the near rows
                colmax = np.zeros(self.basis.n_dof + 1)
                np.maximum.at(colmax, self.basis.cols.ravel(),
                              np.abs(self.basis.vals).max(axis=1).ravel())
                colmax = self._fast[3] = colmax[:-1]
            mot = np.sqrt(3.0) * float(colmax @ np.abs(q - self.q0))  # >= |xs - xs0| per point
            if b > 0 and a + b * mot > self.limit:
                fast = False
        if fast:
            return self._energy_fast(q, grad, (1.0 + b) * mot)
        xs = self.basis.apply(q)  # (|near|, 3)
        if self.linearised:
            x, J = self._linear(xs, self.near, grad)
        else:
            x, J, _ = self._field_at(xs, grad)
        E = 0.0
        gx = np.zeros_like(x) if grad else None
        hit_rows, hit_n, hit_k = [], [], []
        for st, cn in zip(self.stages, self.cand_near):
            if len(cn) == 0:
                continue
            phi, n = st.collider.sdf_world(st.pose, x[cn])
            pen = np.minimum(phi, 0.0)
            ka = self.k_a[self.near[cn]]
            E += 0.5 * float(ka @ (pen * pen))
            if grad:
                hit = pen < 0
                ih = cn[hit]
                gx[ih] += (ka[hit] * pen[hit])[:, None] * n[hit]
                hit_rows.append(ih)
                hit_n.append(n[hit])
                hit_k.append(ka[hit])
        if not grad:
            return E
        gs = np.einsum("pji,pj->pi", J, gx)  # J^T g_x
        g = self.basis.grad(gs)
        d = self.basis.n_dof
        if not hit_rows:
            return E, g, (self._U[:0], np.zeros((0, 0)))
        rows, nn, kk = np.concatenate(hit_rows), np.concatenate(hit_n), np.concatenate(hit_k)
        if self.hessian_rows and len(rows) > self.hessian_rows:
            # an inexact Newton matrix: evenly strided rows, rescaled (the gradient stays exact)
            sel = _strided(len(rows), self.hessian_rows)
            kk = kk[sel] * (kk.sum() / kk[sel].sum())
            rows, nn = rows[sel], nn[sel]
        # Gauss-Newton: each penetrating (point, collider) is rank one, k a (J^T n)(J^T n)^T
        m = np.einsum("pji,pj->pi", J[rows], nn) * np.sqrt(kk)[:, None]
        return E, g, (np.arange(d), self.basis.gram(rows, m[:, :, None]))

    def _energy_fast(self, q: np.ndarray, grad: bool, motion: float):
        """``energy`` on the affine map x = x0 + A (q - q0)_U of the near rows (A = J0 B dense on
        their dofs U: one GEMV; with the compiled kernels, applied from its factors). Only the rows that can penetrate go through the SDF:
        |x - x0| <= motion and the SDF is 1-Lipschitz, so a row with phi(x0) >= motion has
        phi(x) >= 0 (no energy, gradient or Hessian)."""
        A = self._fast[0]  # (p, 3, |U| + 1), the last column zero (padding), or its factors
        kn = self._kn if isinstance(A, tuple) else None  # factors: (J0, vals, rows, loc)
        U = self._U
        w = len(U) + 1
        d = self._point_basis.n_dof
        x_all = None
        E = 0.0
        hit_rows, hit_n, hit_k, hit_g = [], [], [], []
        dq = None
        for st, cn, phi0 in zip(self.stages, self.cand_near, self.phi0_near):
            sub = cn[phi0 < motion]
            if len(sub) == 0:
                continue
            if dq is None:
                dq = np.zeros(w)
                dq[:-1] = q[U] - self.q0[U]
            shape = st.collider.kernel_shape if kn is not None else None
            if shape is not None:  # x, the SDF and the hit test in one pass over sub
                rows, nb_, pen = np.empty(len(sub), np.int64), np.empty((len(sub), 3)), \
                    np.empty(len(sub))
                nh = kn.affine_hits(shape[0], shape[1], kernels.f64(st.pose.R),
                                    kernels.f64(st.pose.t), *A, self.x0n, dq,
                                    kernels.i64(sub), rows, nb_, pen)
                if nh == 0:
                    continue
                rows, n, pen = rows[:nh], nb_[:nh], pen[:nh]
            else:
                if x_all is None and kn is not None:  # a collider without a kernel SDF
                    x_all = np.empty_like(self.x0n)
                    kn.affine_points(*A, self.x0n, dq, x_all)
                elif x_all is None:  # every near row at once (cheaper than gathering subsets)
                    x_all = self.x0n + (A.reshape(-1, w) @ dq).reshape(-1, 3)
                phi, n = st.collider.sdf_world(st.pose, x_all[sub])
                hit = phi < 0
                if not hit.any():
                    continue
                pen, rows, n = phi[hit], sub[hit], n[hit]
            ka = self.k_a[self.near[rows]]
            E += 0.5 * float(ka @ (pen * pen))
            if grad:
                hit_rows.append(rows)
                hit_n.append(n)
                hit_k.append(ka)
                hit_g.append((ka * pen)[:, None] * n)
        if not grad:
            return E
        if not hit_rows:
            return E, np.zeros(d), (U[:0], np.zeros((0, 0)))
        if len(hit_rows) == 1:
            rows, nn, kk, gx = hit_rows[0], hit_n[0], hit_k[0], hit_g[0]
        else:
            rows = np.concatenate(hit_rows)
            nn, kk, gx = np.concatenate(hit_n), np.concatenate(hit_k), np.concatenate(hit_g)
        g = np.zeros(d)
        if kn is not None:  # the same sums, row by row from A's factors
            rows = kernels.i64(rows)
            gw = np.empty(w)
            kn.rows_gradient(*A, rows, kernels.f64(gx), gw)
            g[U] = gw[:-1]
            if self.hessian_rows and len(rows) > self.hessian_rows:
                sel = _strided(len(rows), self.hessian_rows)
                kk = kk[sel] * (kk.sum() / kk[sel].sum())
                nn, rows = nn[sel], rows[sel]
            m = nn * np.sqrt(kk)[:, None]
            G = np.empty((len(rows), w - 1))
            kn.rows_project(*A, rows, kernels.f64(m), G)
            return E, g, (U, G.T @ G)
        # g = sum over the hit rows of A_i^T g_x,i
        Ar = A[rows]  # (p, 3, |U| + 1), gathered once
        g[U] = (gx.ravel() @ Ar.reshape(-1, w))[:-1]
        if self.hessian_rows and len(rows) > self.hessian_rows:
            # an inexact Newton matrix: evenly strided rows, rescaled (the gradient stays exact)
            sel = _strided(len(rows), self.hessian_rows)
            kk = kk[sel] * (kk.sum() / kk[sel].sum())
            nn, Ar = nn[sel], Ar[sel]
        # Gauss-Newton rows sqrt(k a) n^T A_i, one GEMM on the near rows' dofs U only
        m = nn * np.sqrt(kk)[:, None]  # (p, 3)
        G = np.matmul(m[:, None, :], Ar)[:, 0, :-1]  # (p, |U|)
        return E, g, (U, G.T @ G)

    def report(self, names: list[str]) -> dict[str, ContactInfo]:
        """Per-collider ContactInfo at the state of the last ``final``."""
        out = {n: ContactInfo() for n in names}
        if self.x_near is None:
            return out
        for st, cn in zip(self.stages, self.cand_near):
            xc = self.x_near[cn]  # only points near a collider surface can touch it
            if len(xc) == 0:
                continue
            phi, n = st.collider.sdf_world(st.pose, xc)
            hit = phi < 0
            if not hit.any():
                continue
            f = -(self.k_a[self.near[cn]][hit] * phi[hit])[:, None] * n[hit]  # on the object
            out[st.name] = ContactInfo(True, int(hit.sum()), float(-phi[hit].min()),
                                       f.sum(axis=0), xc[hit].copy())
        return out
