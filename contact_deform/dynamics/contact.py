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

import numpy as np
import scipy.sparse as sp

from ..geometry import Pose
from .basis import PointBasis  # noqa: F401 - re-exported (simulator, reduced)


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
    du: np.ndarray | None = None  # (p, 3) E u_n of cand (computed once)
    pass1: tuple | None = None  # the first (no-Jacobian) field pass, reused for dr/dz
    Rf: np.ndarray | None = None  # the field frame's rotation (None: the collider's, Eq. 2)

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


def _rows(W, idx):
    """Rows idx of a weight matrix: csr, or padded rows (idx (k, L), val (k, L))."""
    return (W[0][idx], W[1][idx]) if isinstance(W, tuple) else W[idx]


def _embed_apply(Ei: np.ndarray, Ew: np.ndarray, Un: np.ndarray) -> np.ndarray:
    """(p, c) sum_l Ew[:, l] Un[Ei[:, l]] for padded embedding rows: node indices Ei (p, L)
    (padding: a zero row of Un), weights Ew (p, L), Un (n + 1, c) -- a csr product
    (scipy's kernel directly where available: the matrix constructor's checks cost more
    than the product at a few thousand rows)."""
    p, L = Ei.shape
    ip = np.arange(0, p * L + 1, L, dtype=np.int64)
    Un = np.ascontiguousarray(Un, np.float64)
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
                 near: float = 0.01, col_max: np.ndarray | None = None):
        if not linearised and any(st.nodes is not None for st in stages):
            raise ValueError("a field on the tet nodes (ColliderStage.nodes) needs the linearised "
                             "path (it is evaluated at xs0 only); got linearised=False")
        self.active = active
        self.stages = stages
        self.taper_width = taper_width
        self.linearised = linearised
        self.hessian_rows = hessian_rows  # > 0: GN Hessian from at most this many rows
        self.k_a = stiffness * areas  # (|A|,) [N/m]
        lims = [st.limit for st in stages if st.field is not None]
        self.limit = max(lims) if lims else np.inf  # |u| bound in the linearised path [m]
        self.n_field_points = 0
        self.xs0 = xs0
        if linearised:
            # two passes: r at every live point (no Jacobian), then dr/dz only at the points
            # near a collider surface -- the only ones in the contact energy. The others keep
            # the constant displacement u(xs0) (J0 = I there; their motion within one
            # substep times dr/dz is far below the output tolerance).
            self.x0, _, _ = self._field_at(xs0, False)
            keep = np.zeros(len(active), bool)
            phis = []  # per stage: phi (p,) at x0 of its candidates
            for st in stages:
                if st.phi is not None and st.field is None:  # x0 = x_s there: known already
                    phi = st.phi
                else:  # the SDF only where the bounding sphere allows phi < near
                    xc = self.x0[st.cand]
                    dc = xc - st.pose.t
                    rb = st.collider.radius + near
                    inb = np.flatnonzero(np.einsum("ij,ij->i", dc, dc) < rb * rb)
                    phi = np.full(len(xc), np.inf)
                    if len(inb):
                        phi[inb] = st.collider.sdf_world(st.pose, xc[inb])[0]
                keep[st.cand[phi < near]] = True
                phis.append(phi)
            self.near = np.flatnonzero(keep)
            # J0 on the near rows only (I elsewhere: those keep the constant u(xs0))
            self.J0n = np.broadcast_to(np.eye(3), (len(self.near), 3, 3)).copy()
            if any(st.field is not None for st in stages) and len(self.near):
                nf = self.n_field_points
                xn, Jn, _ = self._field_at(xs0, True, rows=self.near)
                self.n_field_points = nf
                self.J0n = Jn
        else:
            self.near = np.arange(len(active))
        self.basis = point_basis.take(active[self.near], trim=True)  # energy / gradient rows
        self._fast = None
        self.q0 = None  # the state at xs0 (set by the caller: enables the composed map)
        pos = -np.ones(len(active), np.int64)
        pos[self.near] = np.arange(len(self.near))
        self.cand_near = []  # per stage: positions into near of its candidates
        self.phi0_near = []  # per stage: phi at x0 of those (-inf: unknown)
        for i, st in enumerate(stages):
            pn = pos[st.cand]
            ok = pn >= 0
            self.cand_near.append(pn[ok])
            self.phi0_near.append(phis[i][ok] if linearised else np.full(int(ok.sum()), -np.inf))
        # the near rows' dofs: their union U and each entry's position in U (padding -> |U|)
        d = self.basis.n_dof
        used = np.zeros(d + 1, bool)
        used[self.basis.cols.ravel()] = True
        U = np.flatnonzero(used[:d])
        lookup = np.full(d + 1, len(U), np.int64)
        lookup[U] = np.arange(len(U))
        self._U, self._loc = U, lookup[self.basis.cols]
        if linearised:
            # x = x0 + J0 (xs - xs0) on the near rows is affine in q: x = J0 xs + c with
            # xs = B q + o (the padded basis rows; J0 applied per row, no composed copy).
            # Valid while no |u| can exceed the clamp: |u| <= |du0| + |J0 - I|_F |xs - xs0|.
            nr = self.near
            J0n, xs0n = self.J0n, xs0[nr]
            du0 = self.x0[nr] - xs0n
            if any(st.field is not None for st in stages):
                c = self.x0[nr] - np.einsum("pij,pj->pi", J0n, xs0n)
                a = float(np.sqrt(np.einsum("ij,ij->i", du0, du0).max(initial=0.0)))
                b = float(np.sqrt(((J0n - np.eye(3)) ** 2).sum(axis=(1, 2)).max(initial=0.0)))
                J = J0n
            else:  # subspace only: x = x_s
                c, a, b, J = None, 0.0, 0.0, None
            self._fast = [J, c, a, b, col_max]
        self.x_last = None
        self.umax = 0.0

    # ---- the displaced points ----------------------------------------------------------
    def _field_at(self, xs: np.ndarray, grad: bool, rows: np.ndarray | None = None):
        """x (|A|, 3) = xs + sum_c u_c, J (|A|, 3, 3) dx/dxs (None unless grad), max |u|,
        for xs (|A|, 3) at the active points (exact field evaluations). ``rows``: only
        these positions of A (sorted; x and J then have len(rows) rows; xs stays (|A|, 3))."""
        if rows is not None:
            pos = -np.ones(len(xs), np.int64)
            pos[rows] = np.arange(len(rows))
            xs = xs[rows]
        x = xs.copy()
        J = np.broadcast_to(np.eye(3), (len(xs), 3, 3)).copy() if grad else None
        nf = 0
        for st in self.stages:
            if st.field is None:
                continue
            if st.nodes is not None:
                nf += self._node_field(st, x, J, None if rows is None else pos)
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
            live = slice(None)
            idx = cand
            _clamp_field(r, drdz, st.limit)
            sl = s[live]
            x[idx] += sl[:, None] * (r @ R.T)  # world; idx unique within one collider
            if grad:
                # z-derivative, in world: R drdz R^T, plus the taper's: (R r) s' (d|z|/dx_s)^T
                p = len(drdz)  # Jr = R drdz R^T (p, 3, 3) as two GEMMs (stacked 3x3 matmul is slow)
                A = (drdz.reshape(-1, 3) @ R.T).reshape(p, 3, 3).transpose(1, 0, 2).reshape(3, -1)
                Jr = (R @ A).reshape(3, p, 3).transpose(1, 0, 2)
                nw = (zc[live] / np.maximum(dist[live], 1e-12)[:, None]) @ R.T
                J[idx] += sl[:, None, None] * Jr + (ds[live, None] * (r @ R.T))[:, :, None] * nw[:, None, :]
        self.n_field_points = max(self.n_field_points, nf)
        du = x - xs
        un = np.einsum("ij,ij->i", du, du)
        return x, J, float(np.sqrt(un.max(initial=0.0)))

    def _node_field(self, st: ColliderStage, x: np.ndarray, J: np.ndarray | None,
                    pos: np.ndarray | None) -> int:
        """Add the displacement of a field evaluated at the tet nodes to x (and its Jacobian
        to J): u_s = E u_n, dx/dx_s = I + E (du_n/dx_n) -- the embedding is linear, and the
        taper is applied at the nodes (smooth in space and time: no seam). ``pos``: (|A|,)
        position of each active point in the output rows (-1: not wanted), or None (all).
        The nodes are at their positions at xs0 (the linearised path evaluates there only):
        u_n once for every candidate, du_n/dx_n only at the nodes the wanted rows use.
        Returns the nodes evaluated."""
        nf = 0
        if st.du is None:
            st.du, _, nf = self._node_eval(st, None, False)
        cand, du, sel = st.cand, st.du, None
        if pos is not None:
            pc = pos[cand]
            sel = np.flatnonzero(pc >= 0)
            cand, du = pc[sel], du[sel]
        whole = len(cand) == len(x)  # cand is sorted and unique: then it is every row
        if whole:
            x += du
        else:
            x[cand] += du
        if J is not None:
            _, dJ, nf = self._node_eval(st, sel, True)
            if whole:
                J += dJ
            else:
                J[cand] += dJ
        return nf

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
        zero = (np.zeros((p, 3)), np.zeros((p, 3, 3)) if grad else None, 0)
        if len(nodes) == 0 or p == 0:
            return zero
        R, t = st.field_R, st.pose.t  # the field's frame (features.frame_rotation)
        p1 = st.pass1
        fld = st.field
        if grad and p1 is not None and p1[-1] is getattr(fld, "_cache", None):
            # the rows' nodes were all in the first pass (a superset): reuse its forward
            # pass, dr/dz from its cached activations (the runtime's ``drdz_at``)
            n1, zc1, dist1, s1, ds1, r1, _ = p1
            at = np.searchsorted(n1, nodes)
            at = at[(at < len(n1)) & (n1[np.minimum(at, len(n1) - 1)] == nodes)]
            if len(at) == 0:
                return zero
            nodes, zc, dist, s, ds, r = n1[at], zc1[at], dist1[at], s1[at], ds1[at], r1[at].copy()
            drdz = np.asarray(fld.drdz_at(at), np.float64)
        else:
            zc = (xn - t) @ R  # (m, 3) collider frame
            dist = np.sqrt(np.einsum("ij,ij->i", zc, zc))
            s, ds = taper(dist, st.reach, self.taper_width)
            live = np.flatnonzero(s > 0)
            if len(live) == 0:
                return zero
            if len(live) < len(nodes):
                zc, dist, s, ds, nodes, Wn = zc[live], dist[live], s[live], ds[live], \
                    nodes[live], _rows(Wn, live)
            r, drdz = fld.evaluate(zc, Wn, grad=grad)
            r = np.asarray(r, np.float64)
            drdz = np.asarray(drdz, np.float64) if grad else None
            if not grad and sel is None and callable(getattr(fld, "drdz_at", None)):
                st.pass1 = (nodes, zc, dist, s, ds, r.copy(), getattr(fld, "_cache", None))
        _clamp_field(r, drdz, st.limit)
        rw = r @ R.T  # (m, 3) world
        m = len(nodes)
        # per node u (3) [| du/dx (9)], zero off the live nodes (and on the padding row n)
        Un = np.zeros((n_all + 1, 12 if grad else 3))
        Un[nodes, :3] = s[:, None] * rw
        if grad:  # R drdz R^T as two GEMMs, plus the taper's (R r) s' n^T
            A = (drdz.reshape(-1, 3) @ R.T).reshape(m, 3, 3).transpose(1, 0, 2).reshape(3, -1)
            Jr = (R @ A).reshape(3, m, 3).transpose(1, 0, 2)
            nw = (zc / np.maximum(dist, 1e-12)[:, None]) @ R.T
            Un[nodes, 3:] = (s[:, None, None] * Jr + (ds[:, None] * rw)[:, :, None] *
                             nw[:, None, :]).reshape(m, 9)
        out = _embed_apply(Ei, Ew, Un)
        return out[:, :3], (out[:, 3:].reshape(p, 3, 3) if grad else None), m

    def _linear(self, xs: np.ndarray, rows, grad: bool):
        """Linearised x (and J) at rows of A for xs (len(rows), 3): rows = self.near (J0n),
        or slice(None) (all of A; J0 = I off the near rows)."""
        if isinstance(rows, slice):
            du = self.x0 - self.xs0
            nr = self.near
            J = None
            if len(nr):
                du[nr] += np.einsum("pij,pj->pi", self.J0n - np.eye(3), xs[nr] - self.xs0[nr])
            if grad:
                J = np.broadcast_to(np.eye(3), (len(xs), 3, 3)).copy()
                J[nr] = self.J0n
            du, J = _clamp(du, J, self.limit)
            return xs + du, J
        J0 = self.J0n
        du = (self.x0[rows] - self.xs0[rows]) + np.einsum("pij,pj->pi", J0 - np.eye(3),
                                                         xs - self.xs0[rows])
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
        self.x_last = x
        return x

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
            _, c, a, b, colmax = self._fast
            if colmax is None:  # the largest |basis entry| per dof over the near rows
                colmax = np.zeros(self.basis.n_dof + 1)
                np.maximum.at(colmax, self.basis.cols.ravel(),
                              np.abs(self.basis.vals).max(axis=1).ravel())
                colmax = self._fast[4] = colmax[:-1]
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
            sel = np.linspace(0, len(rows) - 1, self.hessian_rows).astype(np.int64)
            kk = kk[sel] * (kk.sum() / kk[sel].sum())
            rows, nn = rows[sel], nn[sel]
        # Gauss-Newton: each penetrating (point, collider) is rank one, k a (J^T n)(J^T n)^T
        m = np.einsum("pji,pj->pi", J[rows], nn) * np.sqrt(kk)[:, None]
        return E, g, (np.arange(d), self.basis.gram(rows, m[:, :, None]))

    def _energy_fast(self, q: np.ndarray, grad: bool, motion: float):
        """``energy`` on the affine map x = J0 (B q + o) + c of the near rows (one einsum
        over their padded basis rows, J0 per row). Only the rows that can penetrate go
        through the SDF: |x - x0| <= motion and the SDF is 1-Lipschitz, so a row with
        phi(x0) >= motion has phi(x) >= 0 (no energy, gradient or Hessian)."""
        J0, c = self._fast[0], self._fast[1]
        vals, cols = self.basis.vals, self.basis.cols
        d = self.basis.n_dof
        x_all = None
        E = 0.0
        hit_rows, hit_n, hit_k, hit_g = [], [], [], []
        for st, cn, phi0 in zip(self.stages, self.cand_near, self.phi0_near):
            sub = cn[phi0 < motion]
            if len(sub) == 0:
                continue
            if x_all is None:  # every near row at once (cheaper than gathering subsets)
                qe = np.append(q, 0.0)
                x_all = np.einsum("pal,pl->pa", vals, qe[cols]) + self.basis.off
                if J0 is not None:
                    x_all = np.einsum("pij,pj->pi", J0, x_all) + c
            phi, n = st.collider.sdf_world(st.pose, x_all[sub])
            hit = phi < 0
            if not hit.any():
                continue
            pen = phi[hit]
            rows = sub[hit]
            ka = self.k_a[self.near[rows]]
            E += 0.5 * float(ka @ (pen * pen))
            if grad:
                hit_rows.append(rows)
                hit_n.append(n[hit])
                hit_k.append(ka)
                hit_g.append((ka * pen)[:, None] * n[hit])
        if not grad:
            return E
        if not hit_rows:
            return E, np.zeros(d), (self._U[:0], np.zeros((0, 0)))
        if len(hit_rows) == 1:
            rows, nn, kk, gx = hit_rows[0], hit_n[0], hit_k[0], hit_g[0]
        else:
            rows = np.concatenate(hit_rows)
            nn, kk, gx = np.concatenate(hit_n), np.concatenate(hit_k), np.concatenate(hit_g)
        # g = sum over the hit rows of B_i^T J0_i^T g_x,i
        J0r = J0[rows] if J0 is not None else None
        if J0r is not None:
            gx = np.einsum("pji,pj->pi", J0r, gx)
        Vr = vals[rows]  # (p, 3, L) gathered once for the gradient and the Hessian
        w = np.einsum("pal,pa->pl", Vr, gx)
        g = np.bincount(cols[rows].ravel(), weights=w.ravel(), minlength=d + 1)[:-1]
        if self.hessian_rows and len(rows) > self.hessian_rows:
            # an inexact Newton matrix: evenly strided rows, rescaled (the gradient stays exact)
            sel = np.linspace(0, len(rows) - 1, self.hessian_rows).astype(np.int64)
            kk = kk[sel] * (kk.sum() / kk[sel].sum())
            rows, nn, Vr = rows[sel], nn[sel], Vr[sel]
            J0r = J0r[sel] if J0r is not None else None
        # Gauss-Newton rows sqrt(k a) n^T J0 B, one GEMM on the near rows' dofs U only
        m = nn * np.sqrt(kk)[:, None]
        if J0r is not None:
            m = np.einsum("pji,pj->pi", J0r, m)
        gr = np.einsum("pal,pa->pl", Vr, m)  # (p, L)
        U = self._U
        G = np.zeros((len(rows), len(U) + 1))
        G[np.arange(len(rows))[:, None], self._loc[rows]] = gr
        G = G[:, :-1]
        return E, g, (U, G.T @ G)

    def report(self, names: list[str]) -> dict[str, ContactInfo]:
        """Per-collider ContactInfo at the state of the last ``final``."""
        out = {n: ContactInfo() for n in names}
        if self.x_last is None:
            return out
        x = self.x_last
        for st, cn in zip(self.stages, self.cand_near):
            xc = x[self.near[cn]]  # only points near a collider surface can touch it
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
