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
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..geometry import Pose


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

    def take(self, idx: np.ndarray) -> "PointBasis":
        return PointBasis(self.cols[idx], self.vals[idx], self.off[idx], self.n_dof)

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
        p, R = len(rows), m.shape[2]
        if p * R == 0:
            return np.zeros((self.n_dof, self.n_dof))
        g = np.einsum("pal,par->prl", self.vals[rows], m).reshape(p * R, -1)  # (pR, L)
        G = np.zeros((p * R, self.n_dof + 1))
        G[np.arange(p * R)[:, None], np.repeat(self.cols[rows], R, axis=0)] = g
        G = G[:, :-1]
        return G.T @ G

    def dense(self) -> np.ndarray:
        """(k, block, d) the basis as a dense array (for small k)."""
        k, b, L = self.vals.shape
        D = np.zeros((k, b, self.n_dof + 1))
        D[np.arange(k)[:, None, None], np.arange(b)[None, :, None], self.cols[:, None, :]] = self.vals
        return D[:, :, :-1]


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

    def prepare(self, frames: np.ndarray, R: np.ndarray, t: np.ndarray) -> None:
        self.frames = frames

    def evaluate(self, z: np.ndarray, W, grad: bool = False):
        e = self.amp * np.exp(-np.einsum("ij,ij->i", z, z) / self.sigma ** 2)
        if self.gain and W is not None:
            H = W.shape[1]
            e = e * (1.0 + self.gain * (W @ np.arange(H, dtype=float)) / H)
        r = e[:, None] * z
        if not grad:
            return r, None
        drdz = e[:, None, None] * (np.eye(3)[None] - 2.0 / self.sigma ** 2 * z[:, :, None] * z[:, None, :])
        return r, drdz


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
    substep); the rest of A is displaced by ``final``.
    """

    def __init__(self, point_basis: PointBasis, active: np.ndarray, xs0: np.ndarray,
                 areas: np.ndarray, stages: list[ColliderStage], stiffness: float,
                 taper_width: float, linearised: bool = False, hessian_rows: int = 0,
                 near: float = 0.01):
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
            for st in stages:
                phi, _ = st.collider.sdf_world(st.pose, self.x0[st.cand])
                keep[st.cand[phi < near]] = True
            self.near = np.flatnonzero(keep)
            self.J0 = np.broadcast_to(np.eye(3), (len(active), 3, 3)).copy()
            if any(st.field is not None for st in stages) and len(self.near):
                nf = self.n_field_points
                xn, Jn, _ = self._field_at(xs0, True, rows=self.near)
                self.n_field_points = nf
                self.J0[self.near] = Jn
        else:
            self.near = np.arange(len(active))
        self.basis = point_basis.take(active[self.near])  # energy / gradient rows
        pos = -np.ones(len(active), np.int64)
        pos[self.near] = np.arange(len(self.near))
        self.cand_near = []  # per stage: (positions into near, the same into the stage's cand)
        for st in stages:
            pn = pos[st.cand]
            ok = pn >= 0
            self.cand_near.append(pn[ok])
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
            cand, W = st.cand, st.W
            if rows is not None:
                pc = pos[cand]
                sel = pc >= 0
                cand, W = pc[sel], W[sel]
            R, t = st.pose.R, st.pose.t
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
            rn = np.linalg.norm(r, axis=1)
            over = rn > st.limit
            if over.any():  # clamp implausible outputs (stability), exact Jacobian of the clamp
                sc = st.limit / rn[over]
                rh = r[over] / rn[over, None]
                if grad:
                    Pm = np.eye(3)[None] - rh[:, :, None] * rh[:, None, :]
                    drdz[over] = sc[:, None, None] * (Pm @ drdz[over])
                r[over] = r[over] * sc[:, None]
            sl = s[live]
            x[idx] += sl[:, None] * (r @ R.T)  # world; idx unique within one collider
            if grad:
                # z-derivative, in world: R drdz R^T, plus the taper's: (R r) s' (d|z|/dx_s)^T
                Jr = R @ drdz @ R.T  # (p, 3, 3)
                nw = (zc[live] / np.maximum(dist[live], 1e-12)[:, None]) @ R.T
                J[idx] += sl[:, None, None] * Jr + (ds[live, None] * (r @ R.T))[:, :, None] * nw[:, None, :]
        self.n_field_points = max(self.n_field_points, nf)
        du = x - xs
        un = np.einsum("ij,ij->i", du, du)
        return x, J, float(np.sqrt(un.max(initial=0.0)))

    def _linear(self, xs: np.ndarray, rows, grad: bool):
        """Linearised x (and J) at rows of A for xs (len(rows), 3)."""
        J0 = self.J0[rows]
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
    def energy(self, q: np.ndarray, grad: bool = False):
        """E [J]; with grad also g (d,) and the Gauss-Newton Hessian H (d, d)."""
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
            return E, g, np.zeros((d, d))
        rows, nn, kk = np.concatenate(hit_rows), np.concatenate(hit_n), np.concatenate(hit_k)
        if self.hessian_rows and len(rows) > self.hessian_rows:
            # an inexact Newton matrix: evenly strided rows, rescaled (the gradient stays exact)
            sel = np.linspace(0, len(rows) - 1, self.hessian_rows).astype(np.int64)
            kk = kk[sel] * (kk.sum() / kk[sel].sum())
            rows, nn = rows[sel], nn[sel]
        # Gauss-Newton: each penetrating (point, collider) is rank one, k a (J^T n)(J^T n)^T
        m = np.einsum("pji,pj->pi", J[rows], nn) * np.sqrt(kk)[:, None]
        return E, g, self.basis.gram(rows, m[:, :, None])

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
