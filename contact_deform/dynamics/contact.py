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
only on those; the linearised map is composed with the basis once per substep, and each
energy call evaluates only the rows that can penetrate (SDF 1-Lipschitz bound).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
    substep); the rest of A is displaced by ``final``. ``col_max`` (d,): an upper bound of
    |basis entry| per dof over the render points (a bound on their motion; computed if None).
    """

    def __init__(self, point_basis: PointBasis, active: np.ndarray, xs0: np.ndarray,
                 areas: np.ndarray, stages: list[ColliderStage], stiffness: float,
                 taper_width: float, linearised: bool = False, hessian_rows: int = 0,
                 near: float = 0.01, col_max: np.ndarray | None = None):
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
                else:
                    phi, _ = st.collider.sdf_world(st.pose, self.x0[st.cand])
                keep[st.cand[phi < near]] = True
                phis.append(phi)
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
        self._fast = None
        if linearised:
            # x = xs0 + du0 + J0 (xs - xs0) on the near rows is affine in q: compose it with
            # the basis once, x = JB q[cols] + c (one einsum per energy call). Valid while
            # no |u| can exceed the clamp: |u| <= |du0| + |J0 - I|_F |xs - xs0| <= limit.
            nr = self.near
            J0n, xs0n = self.J0[nr], xs0[nr]
            du0 = self.x0[nr] - xs0n
            if any(st.field is not None for st in stages):
                JB = np.einsum("pij,pjl->pil", J0n, self.basis.vals)
                c = np.einsum("pij,pj->pi", J0n, self.basis.off) + du0 - \
                    np.einsum("pij,pj->pi", J0n - np.eye(3), xs0n)
                a = float(np.sqrt(np.einsum("ij,ij->i", du0, du0).max(initial=0.0)))
                b = float(np.sqrt(((J0n - np.eye(3)) ** 2).sum(axis=(1, 2)).max(initial=0.0)))
            else:  # subspace only: x = x_s
                JB, c, a, b = self.basis.vals, self.basis.off, 0.0, 0.0
            self._fast = [JB, c, a, b, col_max]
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
            cand, W = (st.cand, st.W) if st.fidx is None else (st.cand[st.fidx], st.W)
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
                p = len(drdz)  # Jr = R drdz R^T (p, 3, 3) as two GEMMs (stacked 3x3 matmul is slow)
                A = (drdz.reshape(-1, 3) @ R.T).reshape(p, 3, 3).transpose(1, 0, 2).reshape(3, -1)
                Jr = (R @ A).reshape(3, p, 3).transpose(1, 0, 2)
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
        fast = self._fast is not None and self.q0 is not None
        if fast:
            JB, c, a, b, colmax = self._fast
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

    def _energy_fast(self, q: np.ndarray, grad: bool, motion: float):
        """``energy`` on the composed affine map x = JB q + c. Only the rows that can
        penetrate are evaluated: |x - x0| <= motion and the SDF is 1-Lipschitz, so a row
        with phi(x0) >= motion has phi(x) >= 0 (no energy, gradient or Hessian)."""
        JB, c, _, _, _ = self._fast
        qe = np.append(q, 0.0)
        cols = self.basis.cols
        d = self.basis.n_dof
        E = 0.0
        hit_rows, hit_n, hit_k, hit_g = [], [], [], []
        for st, cn, phi0 in zip(self.stages, self.cand_near, self.phi0_near):
            sub = cn[phi0 < motion]
            if len(sub) == 0:
                continue
            JBs = JB[sub]  # (s, 3, L) gathered once, reused by the gradient and the Hessian
            cs = cols[sub]
            x = np.einsum("pal,pl->pa", JBs, qe[cs]) + c[sub]
            phi, n = st.collider.sdf_world(st.pose, x)
            hit = phi < 0
            if not hit.any():
                continue
            pen = phi[hit]
            ka = self.k_a[self.near[sub[hit]]]
            E += 0.5 * float(ka @ (pen * pen))
            if grad:
                hit_rows.append((JBs[hit], cs[hit], sub[hit]))
                hit_n.append(n[hit])
                hit_k.append(ka)
                hit_g.append((ka * pen)[:, None] * n[hit])
        if not grad:
            return E
        g = np.zeros(d)
        if not hit_rows:
            return E, g, np.zeros((d, d))
        if len(hit_rows) == 1:
            (JBr, cr, rows), nn, kk, gx = hit_rows[0], hit_n[0], hit_k[0], hit_g[0]
        else:
            JBr = np.concatenate([h[0] for h in hit_rows])
            cr = np.concatenate([h[1] for h in hit_rows])
            rows = np.concatenate([h[2] for h in hit_rows])
            nn, kk, gx = np.concatenate(hit_n), np.concatenate(hit_k), np.concatenate(hit_g)
        # g = sum over the hit rows of (J0 B)_i^T g_x,i
        w = np.einsum("pal,pa->pl", JBr, gx)
        g = np.bincount(cr.ravel(), weights=w.ravel(), minlength=d + 1)[:-1]
        if self.hessian_rows and len(rows) > self.hessian_rows:
            # an inexact Newton matrix: evenly strided rows, rescaled (the gradient stays exact)
            sel = np.linspace(0, len(rows) - 1, self.hessian_rows).astype(np.int64)
            kk = kk[sel] * (kk.sum() / kk[sel].sum())
            rows, nn, JBr = rows[sel], nn[sel], JBr[sel]
        # Gauss-Newton rows sqrt(k a) n^T (J0 B), one GEMM on the near rows' dofs U only
        gr = np.einsum("pal,pa->pl", JBr, nn * np.sqrt(kk)[:, None])  # (p, L)
        U = self._U
        G = np.zeros((len(rows), len(U) + 1))
        G[np.arange(len(rows))[:, None], self._loc[rows]] = gr
        G = G[:, :-1]
        H = np.zeros((d, d))
        H[np.ix_(U, U)] = G.T @ G
        return E, g, H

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
