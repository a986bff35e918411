"""Smooth, bounded, sparse handle weights U(X) (paper Section 3.1).

The paper blends its handles with bounded generalized biharmonic coordinates (Wang et
al. 2015): weights that minimise the bi-Laplacian energy, interpolate the handles, sum
to one, stay in [0, 1] and have linear precision (sum_h w_h(X) c_h = X). The exact
construction is a large QP per handle (minutes here); we build the same properties in
three cheap, vectorised steps:

1. unbounded biharmonic weights: K = L M^-1 L (linear-FEM "cotangent" Laplacian L,
   lumped mass M), Dirichlet rows at the handles, one sparse LU for all handles;
2. bound to [0, 1], prune below a threshold, renormalise (partition of unity);
3. restore linear precision per point with *prior-weighted maximum-entropy
   coordinates* (Hormann & Sukumar 2008), the bounded weights as the prior:
   w_h(X) = m_h(X) exp(lam . (c_h - X)) / Z, with lam (3,) per point solved by a
   damped Newton iteration on the convex dual. The result is positive, keeps the
   prior's support (sparsity), is a partition of unity, and reproduces X exactly
   (to 1e-12 x diameter) wherever X lies in the convex hull of the handles: a point
   whose pruned support is too narrow retries with every handle in the prior, a
   point on the hull's boundary is restricted to the handles on that face / edge.
   At a handle node the prior is already exact (lam = 0). Outside the hull no
   non-negative weights can be linearly precise: there a relaxed solve (a small
   |lam|^2 penalty) brings the reproduction close to the hull, and
   `linear_precision_error` reports what is left. Choose handles whose hull covers
   the body (e.g. include extreme surface nodes) where this matters.

Skinning weights for a skeleton are the same biharmonic interpolation with whole rigid
regions (the core of each bone segment) as Dirichlet sets.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from ..errors import SceneError
from ..mesh import TetMesh


# ---- operators ---------------------------------------------------------------------------
def barycentric_gradients(mesh: TetMesh) -> np.ndarray:
    """(m, 3, 4) gradients of the 4 barycentric (hat) functions of each tet [1/m]."""
    P = mesh.nodes[mesh.tets]  # (m, 4, 3)
    Dm = np.transpose(P[:, 1:] - P[:, :1], (0, 2, 1))  # (m, 3, 3) columns p_k - p_0
    inv = np.linalg.inv(Dm)  # rows: grad of lambda_1..3
    G = np.empty((len(P), 3, 4))
    G[:, :, 1:] = np.transpose(inv, (0, 2, 1))
    G[:, :, 0] = -G[:, :, 1:].sum(axis=2)
    return G


def cotangent_laplacian(mesh: TetMesh) -> sp.csr_matrix:
    """(n, n) csr positive semi-definite linear-FEM Laplacian L = sum_e V_e G_e^T G_e.

    (The tet "cotangent" Laplacian; L x = 0 at interior nodes for any affine x.)"""
    G = barycentric_gradients(mesh)
    Ke = mesh.volumes[:, None, None] * np.einsum("eki,ekj->eij", G, G)  # (m, 4, 4)
    rows = np.repeat(mesh.tets, 4, axis=1).ravel()
    cols = np.tile(mesh.tets, (1, 4)).ravel()
    n = mesh.n_nodes
    return sp.coo_matrix((Ke.ravel(), (rows, cols)), shape=(n, n)).tocsr()


def lumped_mass(mesh: TetMesh) -> np.ndarray:
    """(n,) lumped (volume) mass: a quarter of each incident tet's volume [m^3]."""
    return mesh.lumped_masses(1.0)


def bilaplacian(mesh: TetMesh) -> sp.csr_matrix:
    """(n, n) csr K = L M^-1 L (natural boundary conditions), symmetric PSD."""
    L = cotangent_laplacian(mesh)
    return (L @ sp.diags(1.0 / lumped_mass(mesh)) @ L).tocsr()


def _dirichlet_solve(K: sp.csr_matrix, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n, H) dense minimiser of tr(W^T K W) with W[fixed] = values (k, H): one LU."""
    n = K.shape[0]
    is_fixed = np.zeros(n, bool)
    is_fixed[fixed] = True
    free = np.flatnonzero(~is_fixed)
    W = np.zeros((n, values.shape[1]))
    W[fixed] = values
    if len(free):
        Kff = K[free][:, free].tocsc()
        rhs = -(K[free][:, fixed] @ values)
        lu = spla.splu(Kff, permc_spec="COLAMD")  # measured faster than MMD here
        W[free] = lu.solve(np.asarray(rhs))
    return W


# ---- bounding, pruning, linear precision ---------------------------------------------------
def _bound_prune(W: np.ndarray, prune: float) -> np.ndarray:
    """(n, H) weights clipped to [0, 1], entries below ``prune`` dropped, rows renormalised."""
    W = np.clip(W, 0.0, 1.0)
    rs = W.sum(axis=1, keepdims=True)
    W = W / np.where(rs > 0, rs, 1.0)
    keep = W >= prune
    # never empty a row: keep its largest entry
    keep[np.arange(len(W)), np.argmax(W, axis=1)] = True
    W = np.where(keep, W, 0.0)
    return W / W.sum(axis=1, keepdims=True)


def _maxent(prior: np.ndarray, D: np.ndarray, iters: int = 150, tol: float = 1e-13,
            lam_max: float = 1e3, reg: float = 0.0, trust: float = 4.0) -> np.ndarray:
    """Prior-weighted max-entropy weights (Hormann & Sukumar 2008), vectorised over points.

    prior: (k, H) non-negative prior weights m_h(X_i), rows sum to one
    D:     (k, H, 3) (c_h - X_i) / scale (dimensionless); zero rows are unconstrained
    reg:   > 0 relaxes the constraint (for points outside the hull, where F is unbounded
           below): minimise F + reg/2 |lam|^2, whose residual -> the distance to the hull
    Returns (k, H) w = m exp(lam . D) / Z; with reg = 0 the minimiser of KL(w || m) s.t.
    sum_h w_h D_h = 0, by damped Newton on the convex dual F = log sum_h m_h e^(lam . D_h).
    """
    k = len(prior)
    lam = np.zeros((k, 3))
    logm = np.where(prior > 0, np.log(np.where(prior > 0, prior, 1.0)), -np.inf)

    def objective(lam_, logm_, D_):
        w_, F_ = _softmax_F(lam_, logm_, D_)
        return w_, F_ + 0.5 * reg * np.einsum("id,id->i", lam_, lam_)

    w_out = np.empty_like(prior)
    idx = np.arange(k)  # working set: rows still iterating (compacted, no fancy indexing)
    w, F = objective(lam, logm, D)
    for _ in range(iters):
        g = _mean_dir(w, D) + reg * lam  # dF/dlam (reg = 0: the reproduction residual)
        gn = np.linalg.norm(g, axis=1)
        act = gn > tol
        if not act.all():  # retire converged rows
            w_out[idx[~act]] = w[~act]
            idx, lam, w, F, D, logm, g, gn = (a[act] for a in (idx, lam, w, F, D, logm, g, gn))
        if not len(idx):
            break
        r = g - reg * lam
        Hs = np.matmul(np.transpose(w[:, :, None] * D, (0, 2, 1)), D) - r[:, :, None] * r[:, None, :]
        Hs += (reg + 1e-12) * np.eye(3)  # 1e-12: degenerate (flat) supports
        step = -np.linalg.solve(Hs, g[:, :, None])[:, :, 0]
        sn = np.linalg.norm(step, axis=1, keepdims=True)  # trust region: weights change by
        step = np.where(sn > trust, step * trust / np.maximum(sn, 1e-300), step)  # <= e^(2 trust)
        # backtracking (Armijo); |lam| bounded (X outside the support's hull: F is unbounded
        # below and lam -> inf, we stop at lam_max)
        lam_try = lam + step
        if np.isfinite(lam_max):
            nrm = np.linalg.norm(lam_try, axis=1, keepdims=True)
            lam_try = np.where(nrm > lam_max, lam_try * lam_max / np.maximum(nrm, 1e-300), lam_try)
        delta = lam_try - lam
        alpha = np.ones(len(idx))
        done = np.zeros(len(idx), bool)
        pend = np.arange(len(idx))
        while len(pend):
            w_new, F_new = objective(lam_try[pend], logm[pend], D[pend])
            ok = F_new <= F[pend] + 1e-4 * np.einsum("id,id->i", g[pend], lam_try[pend] - lam[pend])
            # near the optimum F stops resolving (round-off): accept a smaller gradient too
            g_new = _mean_dir(w_new, D[pend]) + reg * lam_try[pend]
            ok |= np.linalg.norm(g_new, axis=1) < 0.5 * gn[pend]
            acc = pend[ok]
            lam[acc], w[acc], F[acc] = lam_try[acc], w_new[ok], F_new[ok]
            done[acc] = True
            pend = pend[~ok]
            alpha[pend] *= 0.5
            pend = pend[alpha[pend] >= 1e-10]
            lam_try[pend] = lam[pend] + alpha[pend, None] * delta[pend]
        # stop: no decrease even at tiny steps, or lam at its bound
        stop = ~done | (np.linalg.norm(lam, axis=1) >= lam_max * (1 - 1e-9))
        if stop.any():
            w_out[idx[stop]] = w[stop]
            keep = ~stop
            idx, lam, w, F, D, logm = (a[keep] for a in (idx, lam, w, F, D, logm))
    w_out[idx] = w
    return w_out


def _mean_dir(w: np.ndarray, D: np.ndarray) -> np.ndarray:
    """(k, 3) sum_h w_ih D_ih (batched matmul; einsum is slow here)."""
    return np.matmul(w[:, None, :], D)[:, 0]


def _softmax_F(lam, logm, D):
    """w (k, H) = m exp(lam . D) / Z and the convex dual F (k,) = log sum_h m_h exp(lam . D_h)."""
    a = logm + np.matmul(D, lam[:, :, None])[:, :, 0]
    amax = a.max(axis=1, keepdims=True)
    e = np.exp(a - amax)
    Z = e.sum(axis=1, keepdims=True)
    return e / Z, (np.log(Z) + amax).ravel()


def linear_precision_error(weights: sp.spmatrix, X: np.ndarray, centres: np.ndarray,
                           point: np.ndarray | None = None) -> np.ndarray:
    """(k,) |sum_h w_h (c_h - X)| over the point handles (frame handles need none) [m]."""
    W = sp.csr_matrix(weights)
    if point is not None:
        W = W @ sp.diags(np.asarray(point, float))
    wsum = np.asarray(W.sum(axis=1)).ravel()
    return np.linalg.norm(W @ centres - wsum[:, None] * X, axis=1)


def in_hull(C: np.ndarray, X: np.ndarray, tol: float) -> np.ndarray:
    """(n,) bool: X (n, 3) in the convex hull of C (k, 3) (boundary included, up to tol)."""
    if len(C) < 4 or np.linalg.matrix_rank(C[1:] - C[0], tol=tol) < 3:
        return np.zeros(len(X), bool)  # flat hull: nothing is strictly inside
    from scipy.spatial import ConvexHull
    eq = ConvexHull(C).equations  # (f, 4): n . x + d <= 0 inside
    return np.all(X @ eq[:, :3].T + eq[:, 3] <= tol, axis=1)


def _hull_support_mask(centres: np.ndarray, point: np.ndarray, X: np.ndarray, tol: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(n, H) bool: handles allowed for each point = those on every hull facet plane the
    point lies on (all handles for points off the hull's boundary; frame handles always);
    (n,) bool: the point is outside the point handles' hull (no exact w >= 0 exists)."""
    n, H = len(X), len(centres)
    C = centres[point]
    allowed = np.ones((n, H), bool)
    if len(C) < 4 or np.linalg.matrix_rank(C[1:] - C[0], tol=tol) < 3:
        return allowed, np.zeros(n, bool)
    from scipy.spatial import ConvexHull
    eq = ConvexHull(C).equations  # (f, 4) unit normals
    sd = X @ eq[:, :3].T + eq[:, 3]  # (n, f) signed distances to the facet planes
    on = (np.abs(sd) < tol) & np.all(sd < tol, axis=1, keepdims=True)  # on the boundary
    hon = np.ones((H, len(eq)), bool)
    hon[point] = np.abs(C @ eq[:, :3].T + eq[:, 3]) < tol  # (H, f)
    allowed = (on.astype(np.int32) @ (~hon).T.astype(np.int32)) == 0
    return allowed, np.any(sd >= tol, axis=1)


def _restrict(prior: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """(n, H) prior restricted to ``allowed`` and renormalised (uniform if nothing is left)."""
    p = np.where(allowed, prior, 0.0)
    s = p.sum(axis=1, keepdims=True)
    uni = allowed / np.maximum(allowed.sum(axis=1, keepdims=True), 1)
    return np.where(s > 0, p / np.where(s > 0, s, 1.0), uni)


def restore_linear_precision(priors: list[np.ndarray], X: np.ndarray, centres: np.ndarray,
                             point: np.ndarray | None = None, prune: float = 0.0,
                             tol: float = 1e-12, reg: float = 1e-5) -> np.ndarray:
    """(n, H) weights with sum_{point h} w_h (c_h - X) = 0 where a non-negative solution exists.

    priors: (n, H) priors, rows sum to one, tried in order (narrow support first) for the
            rows the previous ones could not make exact to ``tol`` x diameter;
    X (n, 3) points; centres (H, 3); point: (H,) bool, handles that need linear precision
    (default all). After each max-ent solve, entries below ``prune`` are dropped and the
    solve repeated on the smaller support, kept where it stays exact.
    """
    point = np.ones(priors[0].shape[1], bool) if point is None else np.asarray(point, bool)
    scale = max(float(np.ptp(X, axis=0).max()), 1e-12)
    tol_rel = tol  # D is scaled by the diameter

    def dirs(rows):  # (k, H, 3) (c_h - X_i) / scale; frame handles unconstrained
        D = (centres[None, :, :] - X[rows, None, :]) / scale
        D[:, ~point] = 0.0
        return D

    def residual(Wr, D):
        return np.linalg.norm(_mean_dir(Wr, D), axis=1)

    # A point on the boundary of the handles' hull can only be reproduced by the handles
    # on the same supporting planes (max-ent would need lam -> inf): restrict to those.
    allowed, outside = _hull_support_mask(centres, point, X, 1e-9 * scale)
    priors = [_restrict(p, allowed) for p in priors]
    out = priors[0].copy()
    rows = np.arange(len(out))
    res = residual(out, dirs(rows))

    def solve(prior_rows, D, out_r):
        w = np.empty_like(prior_rows)
        w[~out_r] = _maxent(prior_rows[~out_r], D[~out_r])
        if out_r.any():  # relaxed: the residual -> (about) the distance to the support's hull
            w[out_r] = _maxent(prior_rows[out_r], D[out_r], iters=30, reg=reg, tol=1e-9,
                               lam_max=np.inf, trust=1e4)
        return w

    for prior in priors:
        # (outside the hull exactness is impossible: wider priors get it nearer)
        rows = np.flatnonzero(res > tol_rel)
        if not len(rows):
            break
        D, out_r = dirs(rows), outside[rows]
        w = solve(prior[rows], D, out_r)
        if prune > 0:  # re-sparsify: prune, renormalise, solve again on the smaller support
            wp = np.where(w >= prune, w, 0.0)
            wp[np.arange(len(wp)), np.argmax(w, axis=1)] = np.max(w, axis=1)
            w2 = solve(wp / wp.sum(axis=1, keepdims=True), D, out_r)
            r1, r2 = residual(w, D), residual(w2, D)
            w = np.where(((r2 <= tol_rel) | (r2 <= r1))[:, None], w2, w)
        r = residual(w, D)
        better = r < res[rows]
        out[rows[better]], res[rows[better]] = w[better], r[better]
    return out


# ---- public builders -----------------------------------------------------------------------
def biharmonic_weights(mesh: TetMesh, handle_nodes: np.ndarray, *, prune: float = 1e-3,
                       frame: np.ndarray | None = None) -> sp.csr_matrix:
    """(n, H) csr bounded biharmonic weights with linear precision (Section 3.1, BGBC-like).

    handle_nodes: (H,) distinct node indices; handle h sits at c_h = mesh.nodes[handle_nodes[h]]
    frame: optional (H,) bool, frame handles (excluded from the linear-precision constraint:
           a frame handle reproduces affine maps by the partition of unity alone)
    Weights are exactly 1 at a handle's own node and 0 at the other handles' nodes, lie in
    [0, 1], sum to one per node, are pruned below ``prune`` (then re-solved on the smaller
    support where that stays exact; a few entries below ``prune`` survive where a point
    needs them for linear precision) and reproduce sum_{point h} w_h c_h = X to 1e-12 x
    diameter at every node inside the point handles' convex hull (see the module notes).
    """
    handle_nodes = np.asarray(handle_nodes, dtype=np.int64).ravel()
    H, n = len(handle_nodes), mesh.n_nodes
    if H == 0:
        raise SceneError("biharmonic_weights needs at least one handle, got 0")
    if handle_nodes.min() < 0 or handle_nodes.max() >= n:
        raise SceneError(f"handle nodes must lie in [0, {n}), got "
                         f"[{handle_nodes.min()}, {handle_nodes.max()}]")
    if len(np.unique(handle_nodes)) != H:
        raise SceneError(f"handle nodes must be distinct, got {H - len(np.unique(handle_nodes))} "
                         "duplicates")
    if frame is not None and np.shape(frame) != (H,):
        raise SceneError(f"frame mask must be ({H},), got {np.shape(frame)}")
    if H == 1:
        return sp.csr_matrix(np.ones((n, 1)))
    W0 = _dirichlet_solve(bilaplacian(mesh), handle_nodes, np.eye(H))
    Wb = _bound_prune(W0, 0.0)
    Wp = _bound_prune(W0, prune)
    point = None if frame is None else ~np.asarray(frame, bool)
    centres = mesh.nodes[handle_nodes]
    floor = Wb + 1e-6  # last resort: every handle in the support (e.g. points on hull faces)
    floor /= floor.sum(axis=1, keepdims=True)
    W = restore_linear_precision([Wp, floor], mesh.nodes, centres, point, prune=prune)
    W[W < 1e-15] = 0.0  # changes sum w c by < 1e-15 x diameter
    W /= W.sum(axis=1, keepdims=True)
    return sp.csr_matrix(W)


def handle_graph(weights: sp.spmatrix, k: int = 4) -> np.ndarray:
    """(E, 2) int64 undirected handle edges (i < j): each handle's k most overlapping
    neighbours (overlap = sum_X w_i w_j), plus a maximum-overlap spanning tree so that
    the graph is connected (handles with disjoint supports are joined by their
    best available overlap, or arbitrarily if none)."""
    W = sp.csr_matrix(weights)
    H = W.shape[1]
    if H < 2:
        return np.zeros((0, 2), np.int64)
    O = (W.T @ W).toarray()
    np.fill_diagonal(O, 0.0)
    kk = min(k, H - 1)
    nbr = np.argsort(-O, axis=1, kind="stable")[:, :kk]
    i = np.repeat(np.arange(H), kk)
    j = nbr.ravel()
    sel = O[i, j] > 0
    pairs = [np.stack([i[sel], j[sel]], axis=1)]
    # spanning tree on distance 1 / overlap (complete graph; disjoint pairs get a big distance)
    dist = np.where(O > 0, 1.0 / np.where(O > 0, O, 1.0), 0.0)
    big = (dist.max() + 1.0) * 10.0
    dist = np.where(O > 0, dist, big)
    np.fill_diagonal(dist, 0.0)
    T = csgraph.minimum_spanning_tree(sp.csr_matrix(dist)).tocoo()
    pairs.append(np.stack([T.row, T.col], axis=1))
    E = np.sort(np.concatenate(pairs).astype(np.int64), axis=1)
    return np.unique(E, axis=0)


def bone_segments(joints: np.ndarray, parents: np.ndarray, leaf_extension: float = 0.8
                  ) -> np.ndarray:
    """(B, 2, 3) bone segments [start, end]: start = the bone's joint, end = the mean of its
    children's joints; a leaf extends along parent->joint by ``leaf_extension`` x the parent's
    bone length; a childless root is a point."""
    joints = np.asarray(joints, float)
    parents = np.asarray(parents, np.int64)
    B = len(joints)
    seg = np.repeat(joints[:, None, :], 2, axis=1)
    nchild = np.bincount(parents[parents >= 0], minlength=B)
    csum = np.zeros((B, 3))
    np.add.at(csum, parents[parents >= 0], joints[parents >= 0])
    has = nchild > 0
    seg[has, 1] = csum[has] / nchild[has, None]
    for b in np.flatnonzero(~has & (parents >= 0)):  # leaves (a few): parents come first
        p = parents[b]
        d = joints[b] - joints[p]
        plen = np.linalg.norm(seg[p, 1] - seg[p, 0])
        if np.linalg.norm(d) > 0:
            seg[b, 1] = joints[b] + d / np.linalg.norm(d) * plen * leaf_extension
    return seg


def _segment_distance(X: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (n, B) from points X (n, 3) to segments (B, 2, 3), and the parameter s (n, B)."""
    a, d = seg[:, 0], seg[:, 1] - seg[:, 0]
    dd = np.einsum("bd,bd->b", d, d)
    s = np.einsum("nbd,bd->nb", X[:, None, :] - a[None], d) / np.where(dd > 0, dd, 1.0)
    s = np.clip(s, 0.0, 1.0)
    P = a[None] + s[:, :, None] * d[None]
    return np.linalg.norm(X[:, None, :] - P, axis=2), s


def skinning_weights(mesh: TetMesh, joints: np.ndarray, parents: np.ndarray, *,
                     prune: float = 1e-3, radius: float | None = None, core: float = 0.25,
                     segments: np.ndarray | None = None) -> sp.csr_matrix:
    """(n, B) csr smooth skinning weights for linear blend skinning.

    joints: (B, 3) rest joint positions (object frame); parents: (B,) parent index, -1 root.
    Each bone's rigid region: the nodes nearest to that bone's segment (see
    `bone_segments`), within ``radius`` of it (default 0.3 x the bone length), and not
    within ``core`` x length of a joint shared with another bone. Those nodes get weight
    exactly 1 for their bone; elsewhere biharmonic interpolation, bounded, pruned,
    renormalised.
    """
    joints = np.asarray(joints, float)
    parents = np.asarray(parents, np.int64).ravel()
    B, n = len(joints), mesh.n_nodes
    if joints.shape != (B, 3) or parents.shape != (B,):
        raise SceneError(f"joints must be (B, 3) and parents (B,), got {joints.shape}, "
                         f"{parents.shape}")
    if np.any(parents >= np.arange(B)) or np.any(parents < -1):
        raise SceneError("parents must come before their children (parents[b] < b, root -1)")
    if B == 1:
        return sp.csr_matrix(np.ones((n, 1)))
    seg = bone_segments(joints, parents) if segments is None else np.asarray(segments, float)
    X = mesh.nodes
    dist, s = _segment_distance(X, seg)
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    diam = float(np.ptp(X, axis=0).max())
    r = np.where(length > 0, 0.3 * length, 0.05 * diam) if radius is None else np.full(B, radius)
    nchild = np.bincount(parents[parents >= 0], minlength=B)
    s_lo = np.where(parents < 0, 0.0, core)
    s_hi = np.where(nchild == 0, 1.0, 1.0 - core)
    nearest = np.argmin(dist, axis=1)
    cand = (dist <= r) & (s >= s_lo) & (s <= s_hi)
    cand &= nearest[:, None] == np.arange(B)[None]
    own = np.where(cand.any(axis=1), nearest, -1)
    for b in np.flatnonzero(np.bincount(own[own >= 0], minlength=B) == 0):
        mid = seg[b].mean(axis=0)  # a bone with no node in its region: its nearest free node
        order = np.argsort(np.linalg.norm(X - mid, axis=1))
        own[order[np.argmax(own[order] < 0)]] = b
    fixed = np.flatnonzero(own >= 0)
    values = np.zeros((len(fixed), B))
    values[np.arange(len(fixed)), own[fixed]] = 1.0
    W0 = _dirichlet_solve(bilaplacian(mesh), fixed, values)
    W0[fixed] = values  # exact 1 / 0 in the rigid regions
    return sp.csr_matrix(_bound_prune(W0, prune))
