"""The runtime Simulator: implicit subspace dynamics with the learned contact field (method.md Sec. 4;
the paper's Section 5 is not in our text, so this is our design).

Backward Euler as an energy minimisation over the free subspace dofs q (Martin et al. 2011,
"Example-based elastic materials", variational implicit Euler):

    q_{n+1} = argmin_q  1/(2h^2) |q - q_n - h v_n|^2_M + 1/(2h) |q - q_n|^2_D
                        + E_el(q) - f_g.q + 1/2 |q - q_T|^2_K + E_contact(q)

- M = B^T M_lumped B (constant, precomputed), f_g = B^T M_lumped g;
- D = alpha M + beta K_0 (Rayleigh, K_0 the rest reduced stiffness);
- E_el: reduced Stable Neo-Hookean on cubature tets (``reduced.py``);
- K: springs of bones to their FK targets q_T (skeleton scenes; 12 dofs per bone,
  mass-weighted) and an optional tether of free handles to rest;
- E_contact: penalty on x_s + u against every collider in reach (``contact.py``).

Newton iterations on the dense (d x d) system with a backtracking (Armijo) line search; a
trial point is evaluated with its gradient and Hessian (accepted, they serve the next
iteration), and the system is solved by block elimination on the contact's dofs
(``_newton_step``: the base Hessian's Schur complement is factored once per base Hessian
and contact dof set, each iteration factors only |U| x |U|).
A frame whose result is non-finite or implausible is retried with more substeps, then
without the learned fields, then held; the failed output is never returned as ok.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack

from .. import kernels
from ..errors import ConfigError
from ..field.features import CONTACT_CUTOFF
from ..field.nullspace import PROJECTED
from ..geometry import Pose
from .contact import (ColliderStage, ContactInfo, PointBasis, RadialField, SurfaceContact,
                      _embed_apply, node_first_pass, taper_scalar)
from .fields import load_fields
from .reduced import ReducedElastic
from .results import StepResult, _interp_pose, _vertex_areas, contact_samples
from .settings import SimConfig

__all__ = ["Simulator", "SimConfig", "StepResult", "ContactInfo", "RadialField", "load_fields"]


def _padded_rows(A: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """(k, L) column indices (padding: the column count) and (k, L) values (padding 0) of
    the rows of a csr (k, n), L its largest row length."""
    A = sp.csr_matrix(A)
    k, n = A.shape
    cnt = np.diff(A.indptr)
    L = max(int(cnt.max(initial=0)), 1)
    idx = np.full((k, L), n, np.int64)
    val = np.zeros((k, L))
    row = np.repeat(np.arange(k), cnt)
    slot = np.arange(A.nnz) - A.indptr[row]
    idx[row, slot] = A.indices
    val[row, slot] = A.data
    return idx, val


# node weights as dense rows up to this many handles (Simulator._node_weights)
DENSE_WEIGHT_HANDLES = 64


def _chol(A: np.ndarray) -> np.ndarray:
    """The upper Cholesky factor of A (LAPACK potrf, as scipy.linalg.cho_factor without its
    checks: the Newton step calls it a few times per substep)."""
    if A.shape[0] == 0:
        return np.zeros((0, 0))
    c, info = lapack.dpotrf(A, lower=False, clean=False)
    if info != 0:
        raise np.linalg.LinAlgError(f"Cholesky factorisation failed (potrf info {info})")
    return c


def _chol_solve(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve A x = b from ``_chol``'s factor (potrs, as scipy.linalg.cho_solve)."""
    if c.shape[0] == 0:
        return np.zeros(b.shape)
    x, info = lapack.dpotrs(c, b, lower=False)
    if info != 0:
        raise ValueError(f"Cholesky solve failed (potrs info {info})")
    return x


class Simulator:
    """Subspace dynamics of one scene with per-collider learned contact fields.

    scene: a contact_deform.scenes.Scene (or any object with its attributes);
    fields: collider name -> FieldRuntime-like (prepare / evaluate) or None (subspace only);
    config: SimConfig; material: optional override of the scene's material.
    """

    def __init__(self, scene, fields: dict | None = None, config: SimConfig | None = None,
                 material=None):
        self.scene = scene
        self.config = cfg = config or SimConfig.load(scene=getattr(scene, "name", None))
        self.fields = {n: (fields or {}).get(n) for n in scene.colliders}
        self._nullspace = {}  # the scene's NullSpaceOutput per projection, for projected fields
        self._check_projected(cfg)
        for fld in self.fields.values():  # built now, not in the first contact step (P_K's
            self._projector(fld)          # factorisation takes ~0.3 s on the full scenes)
        unknown = set(fields or {}) - set(scene.colliders)
        if unknown:
            raise ConfigError(f"fields for unknown colliders {sorted(unknown)}; the scene has "
                              f"{sorted(scene.colliders)}")
        self.material = material or scene.material
        sub = scene.subspace
        self.subspace = sub
        d = sub.n_dof
        self.collider_names = list(scene.colliders)
        self.skeleton = getattr(scene, "skeleton", None)
        self.joint_names = list(self.skeleton.dof_names) if self.skeleton is not None else []
        self._joint_index = {n: i for i, n in enumerate(self.joint_names)}
        # ---- static reduced model (built and checked once) ----
        mass = scene.mesh.lumped_masses(self.material.density)  # (n,) [kg]
        m3 = np.repeat(mass, 3)
        B = sub.basis  # (3n, d)
        self.M = (B.T @ sp.diags(m3) @ B).toarray()  # (d, d) reduced mass
        self.f_g = B.T @ (m3 * np.tile(np.asarray(cfg.gravity, float), len(mass)))  # (d,)
        self.elastic, self.cubature = ReducedElastic.with_cubature(
            scene.mesh, self.material, sub, cfg.cubature_elements, seed=cfg.cubature_seed,
            n_poses=cfg.cubature_poses, skeleton=self.skeleton)
        self.q_rest = sub.rest_state()
        _, _, K0 = self.elastic.energy_gradient_hessian(self.q_rest)
        self.D = cfg.damping_mass * self.M + cfg.damping_stiffness * K0  # (d, d) Rayleigh
        # render surface: x_s = E (B q + o), E the barycentric embedding
        surf = scene.surface
        Ek = sp.kron(sp.csr_matrix(surf.embed), sp.eye(3), format="csr")
        self.B_surf = (Ek @ B).tocsr()  # (3k, d)
        # the same map factored, x_s = E (B q + o): ~5x fewer nonzeros than B_surf (a render
        # point's row couples every dof of its tet's four nodes)
        self._embed = sp.csr_matrix(surf.embed)  # (k, n)
        # the same embedding padded per render point: (k, L) node indices (padding: n, the
        # zero row of the node arrays) and (k, L) weights (padding: 0)
        self._emb_idx, self._emb_w = _padded_rows(self._embed)
        # (n,) the tet nodes some render point is embedded in: a tet-node field's displacement
        # reaches the output and the contact rows only through these (the rest of the
        # interior needs no evaluation: 7% of the hand's nodes, 32% of the duck's)
        self._surf_nodes = scene.mesh.surface_nodes  # the "contact" frames' points
        self._surf_mask = np.zeros(scene.mesh.n_nodes, bool)
        self._surf_mask[self._surf_nodes] = True
        self._emb_nodes = np.zeros(scene.mesh.n_nodes + 1, bool)
        self._emb_nodes[self._emb_idx[self._emb_w != 0]] = True
        self._emb_nodes = self._emb_nodes[:-1]
        self._B_nodes = sp.csr_matrix(B)  # (3n, d)
        # the nodes B q + o in the subspace's LBS form (subspace.base), for the compiled
        # kernel: (weight rows' handles, their weights, rest X, dof offsets, kinds, centres)
        Wi, Wv = _padded_rows(sub.weights)
        self._lbs = (Wi, Wv, kernels.f64(sub.rest), kernels.i64(sub.offsets),
                     np.ascontiguousarray(sub.kinds, np.int8), kernels.f64(sub.centres)) \
            if sub.rest.shape == (scene.mesh.n_nodes, 3) else None
        self._o_nodes = np.asarray(sub.offset, float)  # (3n,)
        self.o_surf = Ek @ sub.offset  # (3k,)
        self.W_surf = sp.csr_matrix(scene.render_weights())  # (k, H) Eq. 4 weights
        self._W_cast = {}  # dtype -> W_surf in that dtype (the field runtime's)
        self.point_basis = PointBasis.from_csr(self.B_surf, self.o_surf)
        self._col_max = np.asarray(abs(self.B_surf).max(axis=0).todense()).ravel()  # (d,)
        k = surf.n_vertices
        self._probe = self.point_basis.take(np.unique(np.linspace(0, k - 1, min(k, 512)).astype(int)))
        self.surface_faces = np.asarray(surf.faces)
        self.rest_vertices = (self.B_surf @ self.q_rest + self.o_surf).reshape(-1, 3)
        self.areas = _vertex_areas(self.rest_vertices, self.surface_faces)  # (k,) [m^2]
        # the contact rows of the default path: a subset of the render vertices carrying the
        # areas of the ones left out (SimConfig.contact_spacing; all of them at 0)
        self._contact_sets = {}  # spacing -> (mask, areas), see contact_set
        self.contact_set(cfg.contact_spacing)
        # ---- which dofs are solved ----
        self.bone_dofs = np.zeros(d, bool)  # dofs pulled to (or set to) the FK targets
        if self.skeleton is not None:
            nb = len(self.skeleton.fk(np.zeros(len(self.joint_names))))
            for h in range(min(nb, sub.n_handles)):
                self.bone_dofs[sub.offsets[h]:sub.offsets[h + 1]] = True
        self.prescribed = sub.fixed_dofs() | (self.bone_dofs if cfg.kinematic_bones else False)
        self.free = ~self.prescribed
        self.K_spring = np.zeros((d, d))
        self._add_springs(cfg.bone_spring_frequency if not cfg.kinematic_bones else 0.0,
                          self.bone_dofs)
        self._add_springs(cfg.tether_frequency, ~self.bone_dofs & self.free)
        # cumulative; contact_resolves: substeps whose contact rows were found again because
        # the solve moved a point as far as its margin (SimConfig.contact_margin)
        self.stats = {"steps": 0, "recovered": 0, "fallback": 0, "failed": 0,
                      "contact_resolves": 0}
        self._sweep = {}  # collider -> its motion since the last substep (_advance)
        self._nodes_q = None  # (q, (n + 1, 3) nodes): the last state's nodes (_nodes_at)
        self._all_free = bool(self.free.all())
        self._Mh = (None, None)  # (h, M/h^2 + D/h + K_spring)
        self._H_base = (None, None, None)  # (h, H_el, M/h^2 + D/h + K_spring + H_el)
        self._He = None  # (d, d) lagged elastic Hessian
        self._schur = None  # (base Hessian, contact dofs, its block factors): _newton_step
        self._free_pos = np.cumsum(self.free) - 1  # (d,) position of a free dof among them
        self.last_failure = ""  # why the last rejected attempt was rejected (diagnostics)
        self._n_substeps = 0
        # the step's compiled kernels (contact_deform.kernels), compiled or loaded now rather
        # than at the first contact (a stall of seconds there on a fresh install)
        kernels.warm()
        self.reset()

    def _add_springs(self, freq: float, mask: np.ndarray) -> None:
        """Mass-weighted springs omega^2 M_hh on each handle block in ``mask`` (natural
        frequency ``freq`` [Hz] for that handle alone)."""
        if freq <= 0 or not mask.any():
            return
        w2 = (2 * np.pi * freq) ** 2
        sub = self.subspace
        for h in range(sub.n_handles):
            a, b = sub.offsets[h], sub.offsets[h + 1]
            if mask[a:b].all():
                self.K_spring[a:b, a:b] += w2 * self.M[a:b, a:b]

    # ---- construction helpers -------------------------------------------------------------
    @classmethod
    def from_scene_name(cls, name: str, variant: str = "full", models="default",
                        config: SimConfig | None = None) -> "Simulator":
        """Build the scene and load its fields: ``models`` "default" (shipped
        models/<scene>_<collider>.pt where present), a dict name -> path/runtime, or None."""
        from ..scenes import build_scene

        scene = build_scene(name, variant)
        fields = load_fields(scene, models)
        return cls(scene, fields, config or SimConfig.load(scene=name))

    # ---- inputs ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to rest, t = 0, colliders parked far away, joint targets at zero."""
        d = self.subspace.n_dof
        self.angles = np.zeros(len(self.joint_names))
        self.q_target = self._target(self.angles)
        self._target_angles = self.angles.copy()  # the angles q_target is for (None: stale)
        self.q = self.q_target.copy()
        self.v = np.zeros(d)
        self.t = 0.0
        far = Pose(np.eye(3), np.array([0.0, 0.0, 1e3]))
        self.poses = {n: far for n in self.collider_names}
        self._prev_poses = dict(self.poses)
        self._prev_target = self.q_target.copy()
        self.vertices = self.surface(self.q)  # (k, 3) last output
        self._out_q, self._out_u = self.q.copy(), 0.0  # its state and largest |u| [m]
        self._He = None

    def _target(self, angles: np.ndarray) -> np.ndarray:
        """(d,) state: bones at FK(angles), other handles at rest."""
        q = self.q_rest.copy()
        if self.skeleton is not None:
            F = self.skeleton.fk(angles)
            qb = self.subspace.state_from_frames(
                np.concatenate([F, self.subspace.frames(self.q_rest)[len(F):]]))
            q[self.bone_dofs] = qb[self.bone_dofs]
        return q

    def set_collider_pose(self, name: str, pose: Pose) -> None:
        """The pose the collider reaches at the end of the next step (world frame); the
        substeps interpolate from the previous one. ConfigError for an unknown name or a
        non-finite pose (the last good pose is kept)."""
        if name not in self.poses:
            raise ConfigError(f"unknown collider {name!r}; expected one of {self.collider_names}")
        if not (np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t))):
            raise ConfigError(f"collider {name!r}: expected a finite pose, got R={pose.R.tolist()}, "
                              f"t={pose.t.tolist()}")
        self.poses[name] = pose

    def set_joint_targets(self, targets: dict[str, float]) -> list[str]:
        """Set named joint angles [rad]; returns the names that are not joints (ignored).
        Joints not named keep their last target. ConfigError for a non-finite value. The
        bones' targets (forward kinematics) are computed once, at the next step."""
        index = self._joint_index
        unknown = [n for n in targets if n not in index]
        bad = {n: v for n, v in targets.items() if n in index and not np.isfinite(v)}
        if bad:
            raise ConfigError(f"joint targets must be finite, got {bad}")
        for n, v in targets.items():
            if n in index:
                self.angles[index[n]] = float(v)
        if self.skeleton is not None:
            self._target_angles = None  # FK at the next step (inputs may come faster)
        return unknown

    # ---- the step -------------------------------------------------------------------------
    def step(self) -> StepResult:
        """Advance one frame of ``config.dt`` (see the module docstring for recovery)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cfg = self.config
        if self._target_angles is None:  # joint targets changed since the last step
            self.q_target = self._target(self.angles)
            self._target_angles = self.angles.copy()
        state = (self.q.copy(), self.v.copy())
        fields = bool(cfg.use_fields)
        attempts = [(cfg.substeps, fields, False),
                    (cfg.substeps * cfg.recovery_substeps, fields, True),
                    (cfg.substeps * cfg.recovery_substeps, False, True)]
        res = None
        self._start_q = state[0]
        for n_sub, use_fields, retry in attempts:
            self.q, self.v = state[0].copy(), state[1].copy()
            out = self._advance(n_sub, use_fields)
            if out is not None:
                res = out
                break
        self.stats["steps"] += 1
        recovered = retry and res is not None
        fallback = res is not None and not use_fields and fields  # fields asked for, dropped
        if res is None:  # hold the last good state, at rest velocity; not ok
            self.q, self.v = state[0], np.zeros_like(state[1])
            self.stats["failed"] += 1
            verts, contacts, umax, nf, nit = self.vertices.copy(), {n: ContactInfo() for n in
                                                                    self.collider_names}, 0.0, 0, 0
            ok = False
        else:
            verts, contacts, umax, nf, nit = res
            self.vertices = verts
            self._out_q, self._out_u = self.q.copy(), float(umax)
            ok = True
        self.stats["recovered"] += int(recovered and not fallback)
        self.stats["fallback"] += int(fallback or res is None)
        self._prev_poses = dict(self.poses)
        self._prev_target = self.q_target.copy()
        self.t += cfg.dt
        return StepResult(verts.copy() if ok else verts, self.t, ok, bool(recovered),
                          bool(fallback or not ok), time.perf_counter() - t0, contacts, umax, nf, nit,
                          time.thread_time() - c0)

    def _advance(self, n_sub: int, use_fields: bool):
        """Run n_sub substeps from (self.q, self.v); None if the result is not acceptable."""
        cfg = self.config
        h = cfg.dt / n_sub
        nit = 0
        contact = None
        poses = self._prev_poses  # the colliders at the start of the next substep
        for s in range(1, n_sub + 1):
            frac = s / n_sub
            prev = poses
            poses = {n: _interp_pose(self._prev_poses[n], self.poses[n], frac) for n in self.poses}
            # how far any point of each collider moved since the last substep (a bound:
            # |dt| + |dR|_F radius); the contact rows' margin grows by it
            self._sweep = {n: float(np.linalg.norm(poses[n].t - prev[n].t) + np.linalg.norm(
                poses[n].R - prev[n].R) * self.scene.colliders[n].radius) for n in poses}
            q_t = (1 - frac) * self._prev_target + frac * self.q_target
            with np.errstate(all="ignore"):
                q_new, contact, it = self._substep(h, poses, q_t, use_fields)
            nit += it
            if q_new is None:
                self.last_failure = "newton: non-finite or no descent"
                return None
            self.v = (q_new - self.q) / h
            self.q = q_new
        umax, nf = 0.0, 0
        contacts = {n: ContactInfo() for n in self.collider_names}
        if contact is not None and contact.embed_all is not None:
            # every render point from one embedding product: x = E (B q + o + u_nodes),
            # the near rows linearised (SurfaceContact.output)
            xs = contact.output(self._nodes_at(self.q))  # (cached: the solve's last check)
        else:
            xs = self.surface(self.q)
            if contact is not None:
                xs[contact.active] = contact.final(xs[contact.active])
        if contact is not None:
            umax, nf = contact.umax, contact.n_field_points
            contacts = contact.report(self.collider_names)
        # plausibility (Sec. 4 "stability is part of the method"); x_s is finite where q is
        # (and moderate); the displacement is finite where its largest norm is
        finite = np.all(np.isfinite(self.v)) and np.all(np.isfinite(self.q)) and \
            float(np.abs(self.q).max(initial=0.0)) < 1e100 and np.isfinite(umax)
        if finite and contact is not None and contact.embed_all is None:
            finite = bool(np.all(np.isfinite(xs[contact.active])))
        if not finite:
            self.last_failure = "non-finite output"
            return None
        # a cheap bound first: |B (q - q_out)|_inf + both frames' largest |u|
        bound = self.point_basis_motion_from(self._out_q, self.q) + self._out_u + umax
        allowed = cfg.max_vertex_step
        if bound > allowed and self.bone_dofs.any():
            # motion toward the commanded pose is not implausible
            goal = np.where(self.bone_dofs, self._start_q - self.q_target, 0.0)
            allowed += float(np.abs(self._probe.apply(goal) - self._probe.off).max())
        moved = float(np.max(np.abs(xs - self.vertices))) if bound > allowed else 0.0
        if moved > allowed:
            self.last_failure = f"a vertex moved {moved:.4g} m in one frame (limit {allowed:.4g} m)"
            return None
        ke = 0.5 * self.v @ self.M @ self.v
        if ke > cfg.max_kinetic_energy:
            self.last_failure = f"kinetic energy {ke:.4g} J (limit {cfg.max_kinetic_energy:.4g} J)"
            return None
        return xs, contacts, umax, nf, nit

    def _check_projected(self, cfg: SimConfig) -> None:
        """A field whose output is projected into the null space of U (its checkpoint's
        ``projection``) needs the fields on the tet nodes, linearised: P acts on every node."""
        if any(getattr(f, "projection", None) in PROJECTED for f in self.fields.values()) \
                and not (cfg.field_points == "nodes" and cfg.field_linearised):
            raise ConfigError("a null-space projected field runs on the tet nodes only: set "
                              "field_points: nodes and field_linearised: true (found "
                              f"{cfg.field_points!r}, {cfg.field_linearised!r})")

    def _projector(self, fld):
        """The NullSpaceOutput of this scene for a projected field (of its projection), else None."""
        kind = getattr(fld, "projection", None)
        if kind not in PROJECTED:
            return None
        if kind not in self._nullspace:
            from ..field.nullspace import NullSpaceOutput

            self._nullspace[kind] = NullSpaceOutput.for_scene(self.scene, kind)
        return self._nullspace[kind]

    def _contact_stage(self, q_pred: np.ndarray, poses: dict, use_fields: bool):
        """SurfaceContact over the points a collider can reach this substep, or None."""
        cfg = self.config
        if use_fields:  # the config may have been replaced (or changed) since __init__
            self._check_projected(cfg)
        if cfg.culling:  # a cheap first test on last frame's box, grown by this step's motion
            grow = cfg.reach_margin + float(np.abs(self.point_basis_motion(q_pred)))
            # the tet nodes' box holds the embedded surface's (barycentric combinations)
            lo, hi = self._node_box(self.q)
            grow += self._out_u
            lo, hi = lo - grow, hi + grow
            if not any(self._may_reach(n, poses[n], lo, hi, use_fields) for n in self.collider_names):
                return None
        on_nodes = cfg.field_points == "nodes" and cfg.field_linearised
        if on_nodes and cfg.culling:
            return self._contact_stage_nodes(q_pred, poses, use_fields, lo, hi)
        xs = self.surface(q_pred)
        nodes = self._nodes_at(q_pred)[:-1]  # (n, 3) tet nodes at q_pred
        lo, hi = self._node_box(q_pred)  # holds the surface's box (cheaper than its min/max)
        frames = None
        stages, cands = [], []
        for name in self.collider_names:
            col, pose = self.scene.colliders[name], poses[name]
            fld = self.fields[name] if use_fields else None
            reach, bound = self._reach(name, use_fields)
            if cfg.culling:
                gap = np.maximum(np.maximum(lo - pose.t, pose.t - hi), 0.0)
                if gap @ gap > bound * bound:  # the bounding sphere cannot reach the object's box
                    continue
                # exact culling: the points the field can displace (|z| < reach: the taper
                # is zero beyond) and, of the rest, those within reach_margin of the
                # collider surface (the only ones the contact terms can see this substep)
                dd = xs - pose.t
                r2 = np.einsum("ij,ij->i", dd, dd)
                rn = col.radius + cfg.reach_margin  # phi < margin implies |z| < rn
                live = r2 < reach * reach if fld is not None else np.zeros(len(xs), bool)
                n_live = int(np.count_nonzero(live))
                pre = np.flatnonzero(~live & (r2 < rn * rn))
                phi_pre = None
                if len(pre):
                    phi_pre, _ = col.sdf_world(pose, xs[pre])
                sph = live.copy() if len(pre) and fld is not None else live
                if len(pre):
                    live[pre[phi_pre < cfg.reach_margin]] = True
                idx = np.flatnonzero(live)
                if len(idx) == 0:
                    continue
                # the field runs on the points inside its reach only (positions into idx)
                fidx = None if fld is None or n_live == len(idx) else np.flatnonzero(sph[idx])
            else:  # reference mode: every collider, every point, no taper
                reach = np.inf
                idx = np.arange(len(xs))
                fidx = None
                node_idx = np.arange(len(nodes))
            if fld is not None and frames is None:
                frames = self.subspace.frames(self.q)
            st = self._stage(name, fld, pose, reach, idx, frames, nodes)
            st.fidx = fidx
            if fld is not None and on_nodes:  # field at the nodes, carried by E (k, n)
                st.nodes, st.xn = node_idx, nodes[node_idx]
                st.Wn = self._node_weights(fld, node_idx)
                st.E = (self._emb_idx, self._emb_w) if len(idx) == len(xs) else \
                    (self._emb_idx[idx], self._emb_w[idx])  # every render point: no copy
                st.n_nodes = len(nodes)
            if fld is None and cfg.culling and phi_pre is not None:
                st.phi = phi_pre[phi_pre < cfg.reach_margin]  # at x_s = x0 of every candidate
            stages.append(st)
            cands.append(idx)
        if not stages:
            return None
        active = cands[0] if len(cands) == 1 else np.unique(np.concatenate(cands))
        for st in stages:
            if st.field is not None and st.nodes is None:
                st.W = self._weights_for(st.field)[st.cand if st.fidx is None else
                                                   st.cand[st.fidx]]
            st.cand = np.searchsorted(active, st.cand)
        every = len(active) == len(xs)  # a large reach (real fields): no gathers
        return SurfaceContact(self.point_basis, active, xs if every else xs[active],
                              self.areas if every else self.areas[active], stages,
                              cfg.contact_stiffness, cfg.taper_width,
                              linearised=cfg.field_linearised,
                              hessian_rows=cfg.contact_hessian_rows, near=cfg.reach_margin,
                              col_max=self._col_max)

    def _stage(self, name: str, fld, pose: Pose, reach: float, cand: np.ndarray,
               frames, nodes: np.ndarray, in_reach: np.ndarray | None = None) -> ColliderStage:
        """The ColliderStage of collider ``name`` (its field prepared for this substep).
        nodes: (>= n, 3) the tet nodes at this substep's predicted state; in_reach: (n,) bool,
        those within ``reach`` of the collider origin, if known."""
        col = self.scene.colliders[name]
        st = ColliderStage(name, col, pose, fld, reach, self._limit(fld), cand)
        if fld is not None:
            st.nullspace = self._projector(fld)
            # the field's frame: the collider's (Eq. 2), the world axes ("translation"), or
            # the "contact" frame from x_s's surface nodes near the collider at the predicted
            # state, held for the substep (features.contact_frame), or the "axis" frame from
            # the contact direction there (features.axis_frame)
            depth = direction = None
            if getattr(fld, "needs_surface", False):
                # only surface nodes within radius + the weights' cutoff carry weight
                # (features.surface_contact_frame), and the depth's minimum of phi is near
                # the collider; within reach when reach covers that
                sn = self._surf_nodes
                margin = getattr(fld, "frame_margin", 0.0)
                if in_reach is not None and reach >= col.radius + CONTACT_CUTOFF * margin:
                    sn = np.flatnonzero(in_reach & self._surf_mask)
                # the frame, the press depth (and the direction) into x_s at the predicted
                # state, held for the substep (FieldRuntime.surface_inputs)
                Rf, depth, direction = fld.surface_inputs(pose.R, pose.t, nodes[sn], col)
                st.Rf = np.asarray(Rf, float)
            else:
                fr = getattr(fld, "field_rotation", None)
                st.Rf = np.asarray(fr(pose.R), float) if callable(fr) else pose.R
            if direction is not None:
                fld.prepare(frames, st.Rf, pose.t, depth, direction)
            elif depth is not None:
                fld.prepare(frames, st.Rf, pose.t, depth)
            else:
                fld.prepare(frames, st.Rf, pose.t)
        return st

    def _contact_stage_nodes(self, q_pred: np.ndarray, poses: dict, use_fields: bool,
                             lo: np.ndarray, hi: np.ndarray):
        """The default path (culling, fields at the tet nodes, linearised): SurfaceContact
        on the render points that can touch a collider this substep, or None.

        Each field runs once at its live tet nodes (|z| < reach); its displacement reaches
        the render surface through the embedding, for every render point at output
        (SurfaceContact.output) and for the contact rows here. The contact rows are found
        from last frame's output: a render point is at most ``grow`` from it (the subspace
        motion bound plus last frame's largest |u|), and this substep's fields move it at
        most ``ub`` further, so only points within radius + margin + ub + grow of a
        collider's centre can come within reach_margin of its surface. [lo, hi]: a box
        holding the object this substep (the caller's grown one)."""
        cfg = self.config
        n = self.scene.mesh.n_nodes
        nodes = self._nodes_at(q_pred)  # (n + 1, 3): + the padding row of the embedding
        frames = None
        stages, r2s = [], []
        ub = 0.0  # bound on |u| from this substep's fields at any render point
        # how far a render point can be from last frame's output this substep
        grow = np.sqrt(3.0) * float(self._col_max @ np.abs(q_pred - self._out_q)) + self._out_u
        fade = cfg.field_fade
        v2 = None  # |x|^2 of last frame's output (k,), for every collider's distances
        for name in self.collider_names:
            pose = poses[name]
            fld = self.fields[name] if use_fields else None
            reach, bound = self._reach(name, use_fields)
            gap = np.maximum(np.maximum(lo - pose.t, pose.t - hi), 0.0)
            if gap @ gap > bound * bound:  # the bounding sphere cannot reach the object's box
                continue
            col = self.scene.colliders[name]
            # (k,) squared distance of last frame's output from the collider centre
            kn = kernels.get()
            if kn is not None:
                r2 = np.empty(len(self.vertices))
                kn.sq_dist(kernels.f64(self.vertices), kernels.f64(pose.t), r2)
            else:
                if v2 is None:
                    v2 = np.einsum("ij,ij->i", self.vertices, self.vertices)
                # as |x|^2 - 2 x.t + |t|^2 (one GEMV; its rounding, ~1e-16 |x|^2, is far
                # below the margins it is compared with)
                r2 = v2 - 2.0 * (self.vertices @ pose.t) + float(pose.t @ pose.t)
            gain = 1.0
            if fld is not None and fade > 0:
                # the fade-in: the clearance c between the collider and the subspace surface
                # (the training targets' depth is measured against it), held for the substep
                near = np.flatnonzero(r2 < (col.radius + fade + grow) ** 2)
                c = np.inf
                if len(near):
                    xn = _embed_apply(self._emb_idx, self._emb_w, nodes, near)
                    c = float(col.sdf_world(pose, xn)[0].min())
                gain = taper_scalar(c, fade, fade)  # 1 at c <= 0, 0 at fade
                if gain == 0.0:
                    fld = None  # clear of the object: no field this substep (not evaluated)
            if fld is not None and frames is None:
                frames = self.subspace.frames(self.q)
            inr = None
            if fld is not None:  # the tet nodes within the field's reach
                dn = nodes[:-1] - pose.t
                inr = np.einsum("ij,ij->i", dn, dn) < reach * reach
            st = self._stage(name, fld, pose, reach, np.zeros(0, np.int64), frames, nodes, inr)
            if cfg.contact_margin > 0:  # the contact rows: within margin + this substep's sweep
                st.margin = min(cfg.reach_margin, cfg.contact_margin + self._sweep.get(name, 0.0))
            if fld is not None:
                st.gain = gain
                idx = np.flatnonzero(inr & self._emb_nodes)
                st.nodes, st.xn, st.n_nodes = idx, nodes[idx], n
                st.Wn = self._node_weights(fld, idx)
                node_first_pass(st, cfg.taper_width)
                ub += st.umax
            stages.append(st)
            r2s.append(r2)
        if not stages:
            return None
        masks = []  # per stage: the render points that are its contact candidates
        cmask, careas = self.contact_set(cfg.contact_spacing)
        sub = None if cfg.contact_spacing <= 0 else cmask
        for st, r2 in zip(stages, r2s):
            rc = st.collider.radius + cfg.reach_margin + ub + grow
            m = r2 < rc * rc
            masks.append(m if sub is None else m & sub)
        union = masks[0] if len(masks) == 1 else np.logical_or.reduce(masks)
        active = np.flatnonzero(union)
        if len(active) == 0 and ub == 0.0:
            return None  # nothing can touch, and no field displaces anything
        Ei, Ew = self._emb_idx[active], self._emb_w[active]
        xs0 = _embed_apply(Ei, Ew, nodes)  # (|A|, 3) x_s at q_pred
        for st, m in zip(stages, masks):
            pos = np.flatnonzero(m[active])  # its candidates' positions in A
            if st.field is None:
                st.cand = pos
            else:  # the field displaces every row; its contact candidates are its own
                st.cand, st.E, st.contact_rows = np.arange(len(active)), (Ei, Ew), pos
        return SurfaceContact(self.point_basis, active, xs0, careas[active], stages,
                              cfg.contact_stiffness, cfg.taper_width, linearised=True,
                              hessian_rows=cfg.contact_hessian_rows, near=cfg.reach_margin,
                              col_max=self._col_max, embed_all=(self._emb_idx, self._emb_w))

    def contact_set(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """(mask (k,), areas (k,)): the render vertices that are contact rows at this
        ``contact_spacing`` and the area each carries (``results.contact_samples``), built
        once per spacing (the config may change it between steps: the node's catch-up)."""
        key = float(max(spacing, 0.0))
        if key not in self._contact_sets:
            self._contact_sets[key] = contact_samples(self.rest_vertices, self.surface_faces,
                                                      self.areas, key)
        return self._contact_sets[key]

    @property
    def contact_mask(self) -> np.ndarray:
        """(k,) the contact rows at the current config's contact_spacing."""
        return self.contact_set(self.config.contact_spacing)[0]

    @property
    def contact_areas(self) -> np.ndarray:
        """(k,) the area each render vertex carries at the current contact_spacing [m^2]."""
        return self.contact_set(self.config.contact_spacing)[1]

    def _weights_for(self, fld, nodes: bool = False) -> sp.csr_matrix:
        """(k, H) csr render weights (nodes: (n, H) the subspace's node weights) in the field
        runtime's dtype (cast once, cached); for a field with the geometry input, the rows of
        its ``point_rows``: (k, H + 5), the points' geometry inputs after the weights."""
        dt = np.dtype(getattr(fld, "dtype", np.float64))
        geo = bool(getattr(fld, "geometry_input", False))
        W = self._W_cast.get((dt, nodes, geo))
        if W is None:
            W = (self.subspace.weights if nodes else self.W_surf).astype(dt)
            if geo:
                W = fld.point_rows(W, self._point_geometry(nodes))
            self._W_cast[(dt, nodes, geo)] = W
        return W

    def _point_geometry(self, nodes: bool) -> np.ndarray:
        """(n, 5) the geometry inputs (field/geometry.py) of the tet nodes, or (k, 5) of the
        render vertices at rest (cached)."""
        key = ("geometry", nodes)
        G = self._W_cast.get(key)
        if G is None:
            from ..field.geometry import PointGeometry, node_geometry

            G = self._W_cast[key] = (node_geometry(self.scene.mesh) if nodes else
                                     PointGeometry.build(self.scene.mesh).inputs(self.rest_vertices))
        return G

    def _node_weights(self, fld, idx: np.ndarray):
        """The subspace weights of nodes idx in the field runtime's dtype: dense rows (m, H)
        for up to DENSE_WEIGHT_HANDLES handles (W P is then one GEMM: 3x scipy's csr kernel
        at the duck's 29 handles, 15 nonzeros per node), else padded rows (idx (m, L),
        val (m, L)) where the runtime takes them, else csr rows. A field with the geometry
        input gets its nodes' geometry inputs after the weights (``_weights_for``)."""
        if not getattr(fld, "accepts_padded_weights", False):
            return self._weights_for(fld, nodes=True)[idx]
        dt = np.dtype(getattr(fld, "dtype", np.float64))
        geo = bool(getattr(fld, "geometry_input", False))
        if self.subspace.n_handles <= DENSE_WEIGHT_HANDLES:
            Wd = self._W_cast.get(("dense", dt, geo))
            if Wd is None:
                Wd = self._W_cast[("dense", dt, geo)] = np.ascontiguousarray(
                    self._weights_for(fld, nodes=True).toarray(), dt)
            return Wd[idx]
        key = ("padded", dt, geo)
        Wp = self._W_cast.get(key)
        if Wp is None:
            Wi, Wv = _padded_rows(self._weights_for(fld, nodes=True))
            Wp = self._W_cast[key] = (Wi, Wv.astype(dt))
        return Wp[0][idx], Wp[1][idx]

    def surface(self, q: np.ndarray) -> np.ndarray:
        """(k, 3) render surface x_s = E (B q + o) at state q, world [m]."""
        return self._embed @ self._nodes_at(q)[:-1]

    def _nodes_at(self, q: np.ndarray) -> np.ndarray:
        """(n + 1, 3) the tet nodes B q + o at state q plus the embedding's padding row
        (zero), for the last state asked (a step asks for the same state several times:
        culling box, contact stage, the solve's check, output). Read only."""
        c = self._nodes_q
        if c is not None and np.array_equal(c[0], q):
            return c[1]
        nodes = np.zeros((self.scene.mesh.n_nodes + 1, 3))
        kn = kernels.get()
        if kn is not None and self._lbs is not None:  # the LBS form: ~5x less to read
            kn.lbs_nodes(*self._lbs[:3], kernels.f64(q), *self._lbs[3:], nodes[:-1])
        else:
            nodes[:-1] = (self._B_nodes @ q + self._o_nodes).reshape(-1, 3)
        self._nodes_q = (q.copy(), nodes)
        return nodes

    def _node_box(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) bounding box of the tet nodes at q."""
        nodes = self._nodes_at(q)[:-1]
        return nodes.min(axis=0), nodes.max(axis=0)

    def point_basis_motion_from(self, qa: np.ndarray, qb: np.ndarray) -> float:
        """A bound on max_i |x_s,i(qb) - x_s,i(qa)|_inf over render points [m]."""
        return float(self._col_max @ np.abs(qb - qa))

    def point_basis_motion(self, q: np.ndarray) -> float:
        """A bound on how far any render point moves from the current state to q [m]:
        sum over dofs of |dq| x the largest basis entry of that dof (precomputed)."""
        return float(self._col_max @ np.abs(q - self.q))

    def _reach(self, name: str, use_fields: bool) -> tuple[float, float]:
        """(field reach about the collider origin, candidate radius) [m]: the field's own
        reach (checkpoint meta) or collider radius + config.reach; plus reach_margin."""
        col = self.scene.colliders[name]
        fld = self.fields[name] if use_fields else None
        reach = float(fld.reach) if fld is not None and getattr(fld, "reach", None) else \
            col.radius + self.config.reach
        return reach, max(reach, col.radius) + self.config.reach_margin

    def _may_reach(self, name: str, pose: Pose, lo, hi, use_fields: bool) -> bool:
        """Can collider ``name``'s bounding sphere (plus reach) touch the box [lo, hi]?"""
        bound = self._reach(name, use_fields)[1]
        gap = np.maximum(np.maximum(lo - pose.t, pose.t - hi), 0.0)
        return bool(gap @ gap <= bound * bound)

    def _limit(self, fld) -> float:
        if fld is None:
            return np.inf
        m = getattr(fld, "max_displacement", None)
        if m is None:
            m = (getattr(fld, "meta", None) or {}).get("max_displacement")
        cfg = self.config
        return cfg.displacement_limit_factor * float(m) if m else cfg.max_contact_displacement

    def _substep(self, h: float, poses: dict, q_t: np.ndarray, use_fields: bool):
        """One backward-Euler substep: (q_{n+1} or None, SurfaceContact | None, iterations)."""
        q_n, v_n = self.q, self.v
        q_pred = q_n + h * v_n
        pres = self.prescribed
        q = q_pred.copy()
        q[pres] = q_t[pres]  # anchors (q_t = rest there) and kinematic bones
        contact = self._contact_stage(q, poses, use_fields)
        if contact is not None:
            contact.q0 = q.copy()  # the state of its xs0 (the composed linear map)
        cref = [contact]
        if self._Mh[0] != h:  # (h, M/h^2 + D/h + K_spring: the quadratic terms' Hessian)
            self._Mh = (h, self.M / (h * h) + self.D / h + self.K_spring)
        A_in = self._Mh[1]
        # backward Euler's quadratic terms about the prediction, d = q - q_pred:
        #   E_q = |q - q_pred|_M^2 / 2h^2 + |q - q_n|_D^2 / 2h + |q - q_t|_K^2 / 2 - f_g q
        #       = d^T A_in d / 2 + l^T d + const (const dropped: only differences within
        #         the substep are used), one GEMV per evaluation instead of three
        l_in = self.D @ (q_pred - q_n) / h + self.K_spring @ (q_pred - q_t) - self.f_g

        def total(q, grad):
            dq = q - q_pred
            Ad = A_in @ dq  # reused by the gradient
            E = dq @ (0.5 * Ad + l_in)
            if grad:
                if refresh[0]:  # modified Newton: the elastic Hessian is lagged (see SimConfig)
                    Ee, ge, self._He = self.elastic.energy_gradient_hessian(q)
                    self._q_He = q.copy()
                    refresh[0] = False
                else:
                    Ee, ge = self.elastic.energy_gradient(q)
                g = Ad + l_in + ge
                hb = self._H_base  # (M/h^2 + D/h + K_spring) + H_el, while both hold
                if hb[0] != h or hb[1] is not self._He:  # holds H_el itself: no id reuse
                    hb = self._H_base = (h, self._He, A_in + self._He)
                H = None  # the Hessian is hb[2] + the contact's on its dofs (see _newton_step)
            else:
                Ee = self.elastic.energy(q)
            E += Ee
            contact = cref[0]
            if contact is not None:
                if grad:
                    Ec, gc, H = contact.energy(q, grad=True, compact=True)
                    g += gc
                else:
                    Ec = contact.energy(q)
                E += Ec
            return (E, g, H) if grad else E

        refresh = [self._He is None or self.config.elastic_hessian_every <= 1 or
                   self._refresh_due()]
        self._n_substeps += 1
        q, it = self._newton(q, total, refresh)
        if q is not None and contact is not None and contact.margin_min is not None:
            # the contact rows were those within their margin of a collider at the start:
            # if the solve moved a candidate point that far, it may have missed one, so the
            # rows are found again at the solution and the solve repeats (once)
            moved = contact.candidate_motion(self._nodes_at(q))
            if moved >= contact.margin_min:
                self.stats["contact_resolves"] += 1
                contact = self._contact_stage(q, poses, use_fields)
                if contact is not None:
                    contact.q0 = q.copy()
                cref[0] = contact
                q, it2 = self._newton(q, total, refresh)
                it += it2
        return q, contact, it

    def _newton(self, q: np.ndarray, total, refresh: list):
        """The damped Newton solve of one substep from q: (q or None, iterations)."""
        cfg = self.config
        free = self.free
        all_free = self._all_free
        every = cfg.elastic_hessian_every
        it = 0
        cur = None  # (E, g, H) at q when the line search's accepted trial already has them
        for it in range(1, cfg.newton_iterations + 1):
            E, g, H = total(q, True) if cur is None else cur
            cur = None
            if not np.isfinite(E):
                return None, it
            gf = g if all_free else g[free]
            dx = self._newton_step(self._H_base[2], H, gf)
            dec = -gf @ dx
            if not np.isfinite(dec) or dec < 0:
                return None, it
            if 0.5 * dec < cfg.newton_tolerance:
                break
            # trust region: no Newton step moves a (probe) surface point further than
            # max_newton_step, so the solve stays near the current minimum
            dfull = np.zeros_like(q)
            dfull[free] = dx
            # a cheap bound first (largest basis entry per dof): below the step, alpha = 1
            motion = float(self._col_max @ np.abs(dfull))
            if motion <= cfg.newton_step_tolerance:
                # converged to within the tolerance: the step is taken as it is (it is a
                # descent direction, dec > 0, and moves nothing visibly), and the solve ends
                # -- its trial energy would cost a whole iteration
                q = q.copy()
                q[free] += dx
                break
            if motion > cfg.max_newton_step:
                motion = float(np.abs(self._probe.apply(dfull) - self._probe.off).max())
            alpha = min(1.0, cfg.max_newton_step / max(motion, 1e-300))
            accepted = False
            # a trial before the last iteration is evaluated with its gradient and Hessian:
            # accepted (the usual case, alpha = 1), they are the next iteration's
            more = it < cfg.newton_iterations
            for _ in range(cfg.line_search_steps + 1):
                qn = q.copy()
                qn[free] += alpha * dx
                res = total(qn, more)
                En = res[0] if more else res
                if np.isfinite(En) and En <= E - 1e-4 * alpha * dec:
                    q = qn
                    accepted = True
                    cur = res if more else None
                    break
                alpha *= 0.5
            if not accepted:
                if not refresh[0] and every > 1:  # a stale Hessian: refresh and try again
                    refresh[0] = True
                    continue
                break
        if not np.all(np.isfinite(q)):
            return None, it
        return q, it

    def _newton_step(self, A: np.ndarray, Hc, gf: np.ndarray) -> np.ndarray:
        """dx (free dofs) solving (A + H_c) dx = -g on the free dofs: A (d, d) the base
        Hessian (held over substeps), H_c = None or (dofs U, H_UU) the contact's (zero off U).

        Block elimination on U (the dofs of the points near a contact, ~1/3 of the hand's):
        with V the other free dofs, S = A_UU - A_UV A_VV^-1 A_VU is factored once per (A,
        U) and reused across Newton iterations and substeps; each iteration factors only
        S + H_UU (|U| x |U|) -- the same solution as the dense Cholesky of A + H_c."""
        free = self.free
        if Hc is not None and len(Hc[0]):
            U, HU = Hc
            if not self._all_free:
                keep = free[U]
                U, HU = U[keep], HU[np.ix_(keep, keep)]
                U = self._free_pos[U]
        else:
            U, HU = np.zeros(0, np.int64), np.zeros((0, 0))
        try:
            key = U.tobytes()
            sc = self._schur
            if sc is None or sc[0] is not A or sc[1] != key:
                sc = self._schur = (A, key, self._schur_factor(A, U))
            cA, cV, X, S, V = sc[2]
            if len(U) == 0:
                return -_chol_solve(cA, gf)
            gU, gV = gf[U], gf[V]
            yV = _chol_solve(cV, gV) if len(V) else gV
            cS = _chol(S + HU)
            xU = _chol_solve(cS, gU - X.T @ gV if len(V) else gU)
            dx = np.empty_like(gf)
            dx[U] = xU
            if len(V):
                dx[V] = yV - X @ xU
            return -dx
        except (np.linalg.LinAlgError, ValueError):
            self._schur = None
            Hf = A if self._all_free else A[np.ix_(free, free)]
            Hf = Hf.copy()
            if len(U):
                Hf[np.ix_(U, U)] += HU
            shift = 1e-8 * np.trace(Hf) / max(len(Hf), 1) + 1e-12
            return -np.linalg.solve(Hf + shift * np.eye(len(Hf)), gf)

    def _schur_factor(self, A: np.ndarray, U: np.ndarray):
        """(chol of A_ff or None, chol of A_VV, X = A_VV^-1 A_VU, S = A_UU - A_VU^T X, V)
        on the free dofs f for the contact dofs U (positions among the free dofs)."""
        Af = A if self._all_free else A[np.ix_(self.free, self.free)]
        if len(U) == 0:
            return _chol(Af), None, None, None, None
        mask = np.ones(len(Af), bool)
        mask[U] = False
        V = np.flatnonzero(mask)
        if len(V) == 0:
            return None, None, None, Af[np.ix_(U, U)], V
        cV = _chol(Af[np.ix_(V, V)])
        AVU = Af[np.ix_(V, U)]
        X = _chol_solve(cV, AVU)
        return None, cV, X, Af[np.ix_(U, U)] - AVU.T @ X, V

    def refresh_ahead(self) -> bool:
        """Run now, between frames, the elastic Hessian refresh that the next step's first
        substep is due for (modified Newton, SimConfig.elastic_hessian_every), at the current
        state rather than at that substep's first iterate (both are lagged linearisation
        points; the line search keeps either safe). A caller with idle time between frames
        (the node, after publishing) so takes the refresh (2-3 ms on the hand) off the path
        from a pose to its mesh: the step finds the Hessian fresh. Returns whether it ran."""
        if self._He is None or self.config.elastic_hessian_every <= 1 or \
                not self._refresh_due():
            return False
        _, _, self._He = self.elastic.energy_gradient_hessian(self.q)
        self._q_He = self.q.copy()
        return True

    def _refresh_due(self) -> bool:
        """The lagged elastic Hessian's schedule: every elastic_hessian_every-th substep,
        if the state moved since the last refresh."""
        return self._n_substeps % self.config.elastic_hessian_every == 0 and \
            self.point_basis_motion(self._q_He) > 1e-5

    # ---- diagnostics ----------------------------------------------------------------------
    def kinetic_energy(self) -> float:
        return float(0.5 * self.v @ self.M @ self.v)

    def elastic_energy(self) -> float:
        return self.elastic.energy(self.q)
