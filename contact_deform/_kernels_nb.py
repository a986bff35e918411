"""numba kernels of the real-time step (issue 6): the same arithmetic as the numpy code they
replace, one loop per row instead of a dozen array passes. Imported lazily by ``kernels``;
every function here has a numpy reference in the package, and the tests compare them.

All are single-threaded (the step runs on one core) and compiled on first use, cached
beside this file (or in numba's user cache where that is read-only).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .kernels import BOX, CAPSULE, SPHERE  # noqa: F401 - shape codes (Collider.kernel_shape)

_EPS = 1e-12
_jit = nb.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _to_local(x0, x1, x2, R, t):
    """R^T (x - t) (Pose.apply_inverse) as three scalars."""
    d0, d1, d2 = x0 - t[0], x1 - t[1], x2 - t[2]
    return (d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0],
            d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1],
            d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2])


@_jit
def _sdf_local(code, prm, p0, p1, p2):
    """(phi, g0, g1, g2) of a collider-frame point: the numpy ``sdf`` of colliders.Sphere
    (prm: r), Box (half extents; inside: the axis of the largest w, the first of equals) and
    Capsule (r, half length; axis z), with the same degenerate-point gradients."""
    if code == SPHERE:
        d = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        if d < _EPS:
            return d - prm[0], 0.0, 0.0, 1.0
        return d - prm[0], p0 / d, p1 / d, p2 / d
    if code == CAPSULE:
        hl = prm[1]
        v2 = p2 - min(max(p2, -hl), hl)
        d = np.sqrt(p0 * p0 + p1 * p1 + v2 * v2)
        if d < _EPS:
            return d - prm[0], 1.0, 0.0, 0.0
        return d - prm[0], p0 / d, p1 / d, v2 / d
    s0 = 1.0 if p0 >= 0 else -1.0
    s1 = 1.0 if p1 >= 0 else -1.0
    s2 = 1.0 if p2 >= 0 else -1.0
    w0, w1, w2 = abs(p0) - prm[0], abs(p1) - prm[1], abs(p2) - prm[2]
    q0, q1, q2 = max(w0, 0.0), max(w1, 0.0), max(w2, 0.0)
    out = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    if out <= 0.0:
        if w0 >= w1 and w0 >= w2:
            return w0, s0, 0.0, 0.0
        if w1 >= w2:
            return w1, 0.0, s1, 0.0
        return w2, 0.0, 0.0, s2
    return out, s0 * q0 / out, s1 * q1 / out, s2 * q2 / out


@_jit
def sdf_world(code, prm, x, R, t, phi, g):
    """Collider.sdf_world: phi (k,), g (k, 3) world, for world points x (k, 3)."""
    for i in range(x.shape[0]):
        p0, p1, p2 = _to_local(x[i, 0], x[i, 1], x[i, 2], R, t)
        phi[i], g0, g1, g2 = _sdf_local(code, prm, p0, p1, p2)
        for b in range(3):
            g[i, b] = R[b, 0] * g0 + R[b, 1] * g1 + R[b, 2] * g2


@_jit
def embed(Ei, Ew, U, out):
    """out (p, c) = sum_l Ew[i, l] U[Ei[i, l]] (contact._embed_apply; padding: a zero row)."""
    p, L = Ei.shape
    c = U.shape[1]
    for i in range(p):
        for a in range(c):
            out[i, a] = 0.0
        for l in range(L):
            j = Ei[i, l]
            w = Ew[i, l]
            for a in range(c):
                out[i, a] += w * U[j, a]


@_jit
def _embed3(Ei, Ew, i, U):
    """sum_l Ew[i, l] U[Ei[i, l]] of a 3-column U, as three scalars."""
    s0, s1, s2 = 0.0, 0.0, 0.0
    for l in range(Ei.shape[1]):
        j = Ei[i, l]
        w = Ew[i, l]
        s0 += w * U[j, 0]
        s1 += w * U[j, 1]
        s2 += w * U[j, 2]
    return s0, s1, s2


@_jit
def max_embed_distance(Ei, Ew, rows, U, ref):
    """max_k |sum_l Ew[r_k, l] U[Ei[r_k, l]] - ref_k| (SurfaceContact.candidate_motion)."""
    best = 0.0
    for k in range(rows.shape[0]):
        s0, s1, s2 = _embed3(Ei, Ew, rows[k], U)
        d0, d1, d2 = s0 - ref[k, 0], s1 - ref[k, 1], s2 - ref[k, 2]
        d = d0 * d0 + d1 * d1 + d2 * d2
        if d > best:
            best = d
    return np.sqrt(best)


@_jit
def _map_row(J, vals, r, loc, i, dq):
    """J_i (V_r dq[loc_i]): row i of the near rows' affine map x = x0 + J0 B (q - q0)_U
    applied to dq (|U| + 1,), from the basis row r in place (vals (k, 3, L0), loc (p, L)
    positions into dq; the padding entries point at dq's last, zero, entry)."""
    v0, v1, v2 = 0.0, 0.0, 0.0
    for l in range(loc.shape[1]):
        d = dq[loc[i, l]]
        v0 += vals[r, 0, l] * d
        v1 += vals[r, 1, l] * d
        v2 += vals[r, 2, l] * d
    return (J[i, 0, 0] * v0 + J[i, 0, 1] * v1 + J[i, 0, 2] * v2,
            J[i, 1, 0] * v0 + J[i, 1, 1] * v1 + J[i, 1, 2] * v2,
            J[i, 2, 0] * v0 + J[i, 2, 1] * v1 + J[i, 2, 2] * v2)


@_jit
def affine_points(J, vals, brow, loc, x0, dq, out):
    """out (p, 3) = x0 + J0 B dq at every near row (SurfaceContact._energy_fast)."""
    for i in range(x0.shape[0]):
        a, b, c = _map_row(J, vals, brow[i], loc, i, dq)
        out[i, 0] = x0[i, 0] + a
        out[i, 1] = x0[i, 1] + b
        out[i, 2] = x0[i, 2] + c


@_jit
def affine_hits(code, prm, R, t, J, vals, brow, loc, x0, dq, sub, rows, n, pen):
    """The contact rows that penetrate one collider (SurfaceContact._energy_fast): of the
    candidates ``sub`` (positions into the near rows), those with phi(x_i) < 0 at
    x_i = x0_i + J0_i B_i dq go into rows, their world normals into n and phi into pen
    (buffers of len(sub)). Returns how many."""
    nh = 0
    for k in range(sub.shape[0]):
        i = sub[k]
        a, b, c = _map_row(J, vals, brow[i], loc, i, dq)
        p0, p1, p2 = _to_local(x0[i, 0] + a, x0[i, 1] + b, x0[i, 2] + c, R, t)
        phi, g0, g1, g2 = _sdf_local(code, prm, p0, p1, p2)
        if phi < 0:
            rows[nh] = i
            pen[nh] = phi
            for e in range(3):
                n[nh, e] = R[e, 0] * g0 + R[e, 1] * g1 + R[e, 2] * g2
            nh += 1
    return nh


@_jit
def _jt(J, i, v, k):
    """J_i^T v_k as three scalars."""
    return (J[i, 0, 0] * v[k, 0] + J[i, 1, 0] * v[k, 1] + J[i, 2, 0] * v[k, 2],
            J[i, 0, 1] * v[k, 0] + J[i, 1, 1] * v[k, 1] + J[i, 2, 1] * v[k, 2],
            J[i, 0, 2] * v[k, 0] + J[i, 1, 2] * v[k, 1] + J[i, 2, 2] * v[k, 2])


@_jit
def rows_gradient(J, vals, brow, loc, rows, gx, g):
    """g (|U| + 1,) = sum_k (J0 B)_rk^T gx_k over the hit rows r (zeroed here; the last entry
    takes the padding)."""
    for c in range(g.shape[0]):
        g[c] = 0.0
    for k in range(rows.shape[0]):
        i = rows[k]
        r = brow[i]
        y0, y1, y2 = _jt(J, i, gx, k)
        for l in range(loc.shape[1]):
            g[loc[i, l]] += vals[r, 0, l] * y0 + vals[r, 1, l] * y1 + vals[r, 2, l] * y2


@_jit
def rows_project(J, vals, brow, loc, rows, m, G):
    """G (k, |U|) = m_k^T (J0 B)_rk on the near rows' dofs U (the Gauss-Newton rows; the
    padding entries, at |U|, are left out); zeroed here."""
    u = G.shape[1]
    for k in range(rows.shape[0]):
        for c in range(u):
            G[k, c] = 0.0
        i = rows[k]
        r = brow[i]
        y0, y1, y2 = _jt(J, i, m, k)
        for l in range(loc.shape[1]):
            c = loc[i, l]
            if c < u:
                G[k, c] += vals[r, 0, l] * y0 + vals[r, 1, l] * y1 + vals[r, 2, l] * y2


@_jit
def embed_output(Ei, Ew, nodes, Un, x, un2):
    """x (k, 3) = E nodes + E Un and un2 (k,) = |E Un|^2 for every render point (the output's
    one embedding product, SurfaceContact.output); returns max un2."""
    best = 0.0
    for i in range(Ei.shape[0]):
        s0, s1, s2, u0, u1, u2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        for l in range(Ei.shape[1]):  # one pass over the row for both products
            j = Ei[i, l]
            w = Ew[i, l]
            s0 += w * nodes[j, 0]
            s1 += w * nodes[j, 1]
            s2 += w * nodes[j, 2]
            u0 += w * Un[j, 0]
            u1 += w * Un[j, 1]
            u2 += w * Un[j, 2]
        x[i, 0] = s0 + u0
        x[i, 1] = s1 + u1
        x[i, 2] = s2 + u2
        d = u0 * u0 + u1 * u1 + u2 * u2
        un2[i] = d
        if d > best:
            best = d
    return best



@_jit
def sq_dist(V, t, out):
    """out (k,) = |V_i - t|^2 for points V (k, 3) and a centre t (3,)."""
    t0, t1, t2 = t[0], t[1], t[2]
    for i in range(V.shape[0]):
        d0, d1, d2 = V[i, 0] - t0, V[i, 1] - t1, V[i, 2] - t2
        out[i] = d0 * d0 + d1 * d1 + d2 * d2


@_jit
def elastic_energy_gradient(indptr, indices, data, f0, q, wvol, mu, lm, grad, g):
    """The reduced stable Neo-Hookean energy (returned) and, with ``grad``, its gradient
    into g (d,) (zeroed here) on the cubature elements (dynamics.reduced.ReducedElastic
    .energy_gradient): vec F = G q + f0 with G (9c, d) as csr (indptr, indices, data)."""
    c = wvol.shape[0]
    if grad:
        for j in range(g.shape[0]):
            g[j] = 0.0
    F = np.empty(9)
    E = 0.0
    for e in range(c):
        for a in range(9):
            r = 9 * e + a
            s = f0[r]
            for k in range(indptr[r], indptr[r + 1]):
                s += data[k] * q[indices[k]]
            F[a] = s
        a_, b_, c_, d_, e_, f_, g_, h_, i_ = F[0], F[1], F[2], F[3], F[4], F[5], F[6], F[7], F[8]
        C0, C1, C2 = e_ * i_ - f_ * h_, f_ * g_ - d_ * i_, d_ * h_ - e_ * g_
        C3, C4, C5 = c_ * h_ - b_ * i_, a_ * i_ - c_ * g_, b_ * g_ - a_ * h_
        C6, C7, C8 = b_ * f_ - c_ * e_, c_ * d_ - a_ * f_, a_ * e_ - b_ * d_
        J = a_ * C0 + b_ * C1 + c_ * C2
        Ic = 0.0
        for a in range(9):
            Ic += F[a] * F[a]
        E += wvol[e] * (0.5 * mu * (Ic - 3.0) - mu * (J - 1.0) + 0.5 * lm * (J - 1.0) ** 2)
        if grad:  # g += G_e^T (w P_e), P = mu F + (lm (J - 1) - mu) cof F
            k_ = lm * (J - 1.0) - mu
            C = (C0, C1, C2, C3, C4, C5, C6, C7, C8)
            for a in range(9):
                r = 9 * e + a
                wp = wvol[e] * (mu * F[a] + k_ * C[a])
                for k in range(indptr[r], indptr[r + 1]):
                    g[indices[k]] += data[k] * wp
    return E


@_jit
def field_frame(xn, t, R, reach, width, zc, dist, s, ds):
    """The tet-node field's inputs (contact._node_values): zc (m, 3) = (xn - t) R, dist (m,)
    = |zc|, and the taper s, ds/dphi of dist (contact.taper); returns how many have s > 0."""
    live = 0
    for i in range(xn.shape[0]):
        a0, a1, a2 = xn[i, 0] - t[0], xn[i, 1] - t[1], xn[i, 2] - t[2]
        z0 = a0 * R[0, 0] + a1 * R[1, 0] + a2 * R[2, 0]
        z1 = a0 * R[0, 1] + a1 * R[1, 1] + a2 * R[2, 1]
        z2 = a0 * R[0, 2] + a1 * R[1, 2] + a2 * R[2, 2]
        zc[i, 0], zc[i, 1], zc[i, 2] = z0, z1, z2
        d = np.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
        dist[i] = d
        u = min(max((reach - d) / width, 0.0), 1.0)
        s[i] = u * u * (3.0 - 2.0 * u)
        ds[i] = -(6.0 * u * (1.0 - u)) / width
        if s[i] > 0.0:
            live += 1
    return live


@_jit
def field_world(r, drdz, zc, dist, s, ds, gain, R, limit, nodes, Un):
    """The field's world displacement at its nodes (contact._clamp_field, then _world_field):
    |r| clamped to ``limit`` (with the clamp's Jacobian on drdz), u = g s R r into Un[nodes,
    :3] and, when drdz has rows, du/dx = g (s R drdz R^T + s' (R r) n^T), n = R zc / |zc|,
    into Un[nodes, 3:12] (row-major). r, drdz are read, not changed. Returns max |u|^2."""
    grad = drdz.shape[0] > 0
    lim2 = limit * limit
    best = 0.0
    D = np.empty((3, 3))
    for i in range(r.shape[0]):
        # float64 arithmetic on float32 outputs, as the numpy path's cast
        r0, r1, r2 = np.float64(r[i, 0]), np.float64(r[i, 1]), np.float64(r[i, 2])
        if grad:
            for a in range(3):
                for b in range(3):
                    D[a, b] = drdz[i, a, b]
        rn2 = r0 * r0 + r1 * r1 + r2 * r2
        if rn2 > lim2:
            rn = np.sqrt(rn2)
            sc = limit / rn
            if grad:  # sc (I - rh rh^T) D
                h0, h1, h2 = r0 / rn, r1 / rn, r2 / rn
                for b in range(3):
                    c = h0 * D[0, b] + h1 * D[1, b] + h2 * D[2, b]
                    D[0, b] = sc * (D[0, b] - h0 * c)
                    D[1, b] = sc * (D[1, b] - h1 * c)
                    D[2, b] = sc * (D[2, b] - h2 * c)
            r0, r1, r2 = r0 * sc, r1 * sc, r2 * sc
        w0 = R[0, 0] * r0 + R[0, 1] * r1 + R[0, 2] * r2
        w1 = R[1, 0] * r0 + R[1, 1] * r1 + R[1, 2] * r2
        w2 = R[2, 0] * r0 + R[2, 1] * r1 + R[2, 2] * r2
        si, dsi = gain * s[i], gain * ds[i]
        j = nodes[i]
        u0, u1, u2 = si * w0, si * w1, si * w2
        Un[j, 0], Un[j, 1], Un[j, 2] = u0, u1, u2
        d2 = u0 * u0 + u1 * u1 + u2 * u2
        if d2 > best:
            best = d2
        if grad:
            inv = 1.0 / max(dist[i], _EPS)
            n0 = (R[0, 0] * zc[i, 0] + R[0, 1] * zc[i, 1] + R[0, 2] * zc[i, 2]) * inv
            n1 = (R[1, 0] * zc[i, 0] + R[1, 1] * zc[i, 1] + R[1, 2] * zc[i, 2]) * inv
            n2 = (R[2, 0] * zc[i, 0] + R[2, 1] * zc[i, 1] + R[2, 2] * zc[i, 2]) * inv
            for a in range(3):
                # (R D)_a. then (R D R^T)_ab
                e0 = R[a, 0] * D[0, 0] + R[a, 1] * D[1, 0] + R[a, 2] * D[2, 0]
                e1 = R[a, 0] * D[0, 1] + R[a, 1] * D[1, 1] + R[a, 2] * D[2, 1]
                e2 = R[a, 0] * D[0, 2] + R[a, 1] * D[1, 2] + R[a, 2] * D[2, 2]
                wa = w0 if a == 0 else (w1 if a == 1 else w2)
                for b in range(3):
                    jr = e0 * R[b, 0] + e1 * R[b, 1] + e2 * R[b, 2]
                    nb_ = n0 if b == 0 else (n1 if b == 1 else n2)
                    Un[j, 3 + 3 * a + b] = si * jr + dsi * wa * nb_
    return best


@_jit
def lbs_nodes(Wi, Wv, X, q, offsets, kinds, centres, out):
    """out (n, 3) = x(X_i) = sum_h w_h(X_i) (A_h (X_i - c_h) + t_h), the LinearSubspace's
    LBS form (= B q + o, subspace.base), from its padded weight rows (Wi (n, L) handle
    indices, padding = H; Wv (n, L)), the rest points X (n, 3) and the state q: a point
    handle's 3 dofs are t_h (A_h = I), a frame handle's 12 are A_h (row-major) then t_h."""
    H = kinds.shape[0]
    M = np.zeros((H + 1, 3, 4))  # [A_h | t_h - A_h c_h]; row H: the padding (zero)
    for h in range(H):
        o = offsets[h]
        if kinds[h] == 0:  # POINT
            for a in range(3):
                M[h, a, a] = 1.0
                M[h, a, 3] = q[o + a] - centres[h, a]
        else:
            for a in range(3):
                for b in range(3):
                    M[h, a, b] = q[o + 3 * a + b]
            for a in range(3):
                M[h, a, 3] = q[o + 9 + a] - (M[h, a, 0] * centres[h, 0] + M[h, a, 1] *
                                             centres[h, 1] + M[h, a, 2] * centres[h, 2])
    for i in range(X.shape[0]):
        x0, x1, x2 = X[i, 0], X[i, 1], X[i, 2]
        s0, s1, s2 = 0.0, 0.0, 0.0
        for l in range(Wi.shape[1]):
            h = Wi[i, l]
            w = Wv[i, l]
            s0 += w * (M[h, 0, 0] * x0 + M[h, 0, 1] * x1 + M[h, 0, 2] * x2 + M[h, 0, 3])
            s1 += w * (M[h, 1, 0] * x0 + M[h, 1, 1] * x1 + M[h, 1, 2] * x2 + M[h, 1, 3])
            s2 += w * (M[h, 2, 0] * x0 + M[h, 2, 1] * x1 + M[h, 2, 2] * x2 + M[h, 2, 3])
        out[i, 0], out[i, 1], out[i, 2] = s0, s1, s2


@_jit
def embed_rows(Ei, Ew, rows, U, out):
    """out (p, 3) = sum_l Ew[r, l] U[Ei[r, l]] for r = rows[i] (``embed`` on a row subset,
    without gathering the rows first)."""
    for i in range(rows.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = _embed3(Ei, Ew, rows[i], U)
