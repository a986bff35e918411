"""numba kernels of the real-time step (issue 6): the same arithmetic as the numpy code they
replace, one loop per row instead of a dozen array passes. Imported lazily by ``kernels``;
every function here has a numpy reference in the package, and the tests compare them.

All are single-threaded (the step runs on one core) and compiled on first use, cached
beside this file (or in numba's user cache where that is read-only).
"""
from __future__ import annotations

import numba as nb
import numpy as np

_EPS = 1e-12
_jit = nb.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _to_local(x, R, t, i):
    """R^T (x_i - t) (Pose.apply_inverse) as three scalars."""
    d0, d1, d2 = x[i, 0] - t[0], x[i, 1] - t[1], x[i, 2] - t[2]
    return (d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0],
            d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1],
            d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2])


@_jit
def _to_world(g, R, i, g0, g1, g2):
    """g_i = R (g0, g1, g2) (a collider-frame gradient in world: g @ R^T)."""
    for b in range(3):
        g[i, b] = R[b, 0] * g0 + R[b, 1] * g1 + R[b, 2] * g2


@_jit
def sdf_sphere(x, R, t, r, phi, g):
    """colliders.Sphere.sdf_world: phi (k,), g (k, 3) world, for world points x (k, 3)."""
    for i in range(x.shape[0]):
        p0, p1, p2 = _to_local(x, R, t, i)
        d = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        phi[i] = d - r
        if d < _EPS:
            _to_world(g, R, i, 0.0, 0.0, 1.0)
        else:
            _to_world(g, R, i, p0 / d, p1 / d, p2 / d)


@_jit
def sdf_box(x, R, t, h, phi, g):
    """colliders.Box.sdf_world (inside: the axis of the largest w, the first of equals)."""
    for i in range(x.shape[0]):
        p0, p1, p2 = _to_local(x, R, t, i)
        s0 = 1.0 if p0 >= 0 else -1.0
        s1 = 1.0 if p1 >= 0 else -1.0
        s2 = 1.0 if p2 >= 0 else -1.0
        w0, w1, w2 = abs(p0) - h[0], abs(p1) - h[1], abs(p2) - h[2]
        q0, q1, q2 = max(w0, 0.0), max(w1, 0.0), max(w2, 0.0)
        out = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
        if out <= 0.0:
            if w0 >= w1 and w0 >= w2:
                phi[i] = w0
                _to_world(g, R, i, s0, 0.0, 0.0)
            elif w1 >= w2:
                phi[i] = w1
                _to_world(g, R, i, 0.0, s1, 0.0)
            else:
                phi[i] = w2
                _to_world(g, R, i, 0.0, 0.0, s2)
        else:
            phi[i] = out
            _to_world(g, R, i, s0 * q0 / out, s1 * q1 / out, s2 * q2 / out)


@_jit
def sdf_capsule(x, R, t, r, hl, phi, g):
    """colliders.Capsule.sdf_world (axis z, half length hl)."""
    for i in range(x.shape[0]):
        p0, p1, p2 = _to_local(x, R, t, i)
        v2 = p2 - min(max(p2, -hl), hl)
        d = np.sqrt(p0 * p0 + p1 * p1 + v2 * v2)
        phi[i] = d - r
        if d < _EPS:
            _to_world(g, R, i, 1.0, 0.0, 0.0)
        else:
            _to_world(g, R, i, p0 / d, p1 / d, v2 / d)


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
def max_embed_distance(Ei, Ew, rows, U, ref):
    """max_k |sum_l Ew[r_k, l] U[Ei[r_k, l]] - ref_k| (SurfaceContact.candidate_motion)."""
    L = Ei.shape[1]
    best = 0.0
    for k in range(rows.shape[0]):
        i = rows[k]
        s0, s1, s2 = 0.0, 0.0, 0.0
        for l in range(L):
            j = Ei[i, l]
            w = Ew[i, l]
            s0 += w * U[j, 0]
            s1 += w * U[j, 1]
            s2 += w * U[j, 2]
        d0, d1, d2 = s0 - ref[k, 0], s1 - ref[k, 1], s2 - ref[k, 2]
        d = d0 * d0 + d1 * d1 + d2 * d2
        if d > best:
            best = d
    return np.sqrt(best)


@_jit
def dense_map(J, vals, rows, loc, Ad):
    """Ad (p, 3, w) (zeroed here) with Ad[i, :, loc[i, l]] = J_i vals[rows[i], :, l]: the near
    rows' affine map x = x0 + A (q - q0)_U (SurfaceContact); J (p, 3, 3), vals the full
    padded basis (k, 3, L0), loc (p, L) with L <= L0 (the rows' entries past L are padding)."""
    p, L = loc.shape
    w = Ad.shape[2]
    for i in range(p):
        r = rows[i]
        for a in range(3):
            for c in range(w):
                Ad[i, a, c] = 0.0
        for l in range(L):
            c = loc[i, l]
            v0, v1, v2 = vals[r, 0, l], vals[r, 1, l], vals[r, 2, l]
            for a in range(3):
                Ad[i, a, c] = J[i, a, 0] * v0 + J[i, a, 1] * v1 + J[i, a, 2] * v2


@_jit
def dense_map_identity(vals, rows, loc, Ad):
    """``dense_map`` with J = I (subspace only: x = x_s)."""
    p, L = loc.shape
    w = Ad.shape[2]
    for i in range(p):
        r = rows[i]
        for a in range(3):
            for c in range(w):
                Ad[i, a, c] = 0.0
        for l in range(L):
            c = loc[i, l]
            for a in range(3):
                Ad[i, a, c] = vals[r, a, l]


@_jit
def rows_gradient(A, rows, gx, g):
    """g (w,) = sum_k A_rk^T gx_k over rows r of the affine map A (p, 3, w); zeroed here."""
    w = A.shape[2]
    for c in range(w):
        g[c] = 0.0
    for k in range(rows.shape[0]):
        i = rows[k]
        x0, x1, x2 = gx[k, 0], gx[k, 1], gx[k, 2]
        for c in range(w):
            g[c] += x0 * A[i, 0, c] + x1 * A[i, 1, c] + x2 * A[i, 2, c]


@_jit
def rows_project(A, rows, m, G):
    """G (k, w - 1) = m_k^T A_rk without the padding column (the Gauss-Newton rows)."""
    w = A.shape[2]
    for k in range(rows.shape[0]):
        i = rows[k]
        m0, m1, m2 = m[k, 0], m[k, 1], m[k, 2]
        for c in range(w - 1):
            G[k, c] = m0 * A[i, 0, c] + m1 * A[i, 1, c] + m2 * A[i, 2, c]


@_jit
def embed_output(Ei, Ew, nodes, Un, x, un2):
    """x (k, 3) = E nodes + E Un and un2 (k,) = |E Un|^2 for every render point (the output's
    one embedding product, SurfaceContact.output); returns max un2."""
    k, L = Ei.shape
    best = 0.0
    for i in range(k):
        s0, s1, s2, u0, u1, u2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        for l in range(L):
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
