"""Articulated skeleton: named joint angles -> bone frames for linear blend skinning.

The paper's second subspace (Section 3.1): an articulated skeleton driving the body by
linear blend skinning. Here the skeleton only produces *target* frames; the
`LinearSubspace` (all FRAME handles, centres = rest joints) blends them:

    x(X) = sum_b w_b(X) (R_b (X - J_b) + t_b),   F_b = [R_b | t_b]   (LBS)

with J_b the rest joint of bone b and t_b its current position. Forward kinematics:
each bone rotates about its joint by R_loc_b = exp(th_1 [a_1]) exp(th_2 [a_2]) ... over
its dofs in the order given (axes a_k in the rest / object frame, so the first dof is
the one nearest the parent), composed down the chain:

    R_b = R_p R_loc_b,   t_b = t_p + R_p (J_b - J_p)

and for the root R_0 = R_root R_loc_0, t_0 = R_root J_0 + t_root, where the optional root
Pose moves the whole rest skeleton rigidly (p_world = R p_rest + t).
Dof names are the names a sensor_msgs/JointState carries.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import ConfigError
from ..geometry import Pose
from ..mesh import TetMesh
from .base import FRAME, LinearSubspace


class JointStateError(ConfigError, ValueError):
    """Joint names / positions that cannot be mapped onto the skeleton's dofs."""


def _rodrigues(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(D, 3, 3) rotations exp(th [a]x) for unit axes (D, 3) and angles (D,) (vectorised)."""
    K = np.zeros((len(axes), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = axes[:, 2], -axes[:, 1], axes[:, 0]
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


@dataclass
class Skeleton:
    """A tree of bones with revolute dofs.

    names:       B bone (joint) names, parents first
    parents:     (B,) int64 parent bone index, -1 for a root
    rest_joints: (B, 3) float64 rest joint positions J_b, object frame [m]
    dof_names:   D dof names (JointState names), in bone order then per-bone order
    dof_bone:    (D,) int64 bone each dof rotates
    dof_axes:    (D, 3) float64 unit rotation axes, rest / object frame
    limits:      (D, 2) float64 [lo, hi] joint limits [rad]
    """

    names: list[str]
    parents: np.ndarray
    rest_joints: np.ndarray
    dof_names: list[str]
    dof_bone: np.ndarray
    dof_axes: np.ndarray
    limits: np.ndarray

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, np.int64).ravel()
        self.rest_joints = np.asarray(self.rest_joints, np.float64).reshape(-1, 3)
        self.dof_bone = np.asarray(self.dof_bone, np.int64).ravel()
        self.dof_axes = np.asarray(self.dof_axes, np.float64).reshape(-1, 3)
        self.limits = np.asarray(self.limits, np.float64).reshape(-1, 2)
        B, D = len(self.names), len(self.dof_names)
        if self.parents.shape != (B,) or self.rest_joints.shape != (B, 3):
            raise ConfigError(f"skeleton with {B} bones needs parents ({B},) and rest joints "
                              f"({B}, 3), got {self.parents.shape}, {self.rest_joints.shape}")
        bad = np.flatnonzero((self.parents >= np.arange(B)) | (self.parents < -1))
        if len(bad):
            raise ConfigError(f"bones must come after their parents; bone "
                              f"'{self.names[bad[0]]}' has parent index {self.parents[bad[0]]}")
        for what, lst in (("bone", self.names), ("dof", self.dof_names)):
            if len(set(lst)) != len(lst):
                dup = sorted({x for x in lst if lst.count(x) > 1})
                raise ConfigError(f"{what} names must be unique, duplicated: {dup}")
        if (self.dof_bone.shape != (D,) or self.dof_axes.shape != (D, 3)
                or self.limits.shape != (D, 2)):
            raise ConfigError(f"{D} dofs need dof_bone ({D},), axes ({D}, 3), limits ({D}, 2)")
        if D and (np.any(np.diff(self.dof_bone) < 0) or self.dof_bone.min() < 0
                  or self.dof_bone.max() >= B):
            raise ConfigError("dofs must be grouped by bone in bone order")
        nrm = np.linalg.norm(self.dof_axes, axis=1)
        if np.any(nrm < 1e-12):
            raise ConfigError(f"dof axes must be non-zero; '{self.dof_names[int(np.argmin(nrm))]}' "
                              "is zero")
        self.dof_axes = self.dof_axes / nrm[:, None]
        if np.any(self.limits[:, 0] > self.limits[:, 1]):
            k = int(np.flatnonzero(self.limits[:, 0] > self.limits[:, 1])[0])
            raise ConfigError(f"dof '{self.dof_names[k]}' limits must be [lo <= hi], got "
                              f"{self.limits[k].tolist()}")
        self._index = {n: k for k, n in enumerate(self.dof_names)}
        # ancestor-or-self matrix: anc[b, a] = a is on the chain from the root to b
        anc = np.eye(B, dtype=bool)
        for b in range(B):
            if self.parents[b] >= 0:
                anc[b] |= anc[self.parents[b]]
        self._anc = anc

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_spec(cls, spec: list[dict]) -> "Skeleton":
        """From a list of ``{name, parent (str|None), position [x,y,z], dofs: [{name, axis,
        limits [lo, hi] rad}]}``, parents first (the scenes' YAML layout)."""
        if not isinstance(spec, (list, tuple)) or not spec:
            raise ConfigError(f"skeleton spec must be a non-empty list of joints, got "
                              f"{type(spec).__name__}")
        names, parents, pos = [], [], []
        dof_names, dof_bone, axes, limits = [], [], [], []
        index: dict[str, int] = {}
        for b, j in enumerate(spec):
            try:
                name, parent = str(j["name"]), j.get("parent")
                p = np.asarray(j["position"], float)
            except (KeyError, TypeError, ValueError) as e:
                raise ConfigError(f"joint {b}: expected name, parent, position [x, y, z]; "
                                  f"got {j!r} ({e})") from None
            if p.shape != (3,):
                raise ConfigError(f"joint '{name}': position must be [x, y, z], got {p.tolist()}")
            if parent is None:
                parents.append(-1)
            elif parent in index:
                parents.append(index[parent])
            else:
                raise ConfigError(f"joint '{name}': parent '{parent}' must be listed before it "
                                  f"(known so far: {list(index)})")
            if name in index:
                raise ConfigError(f"joint name '{name}' is used twice")
            index[name] = b
            names.append(name)
            pos.append(p)
            for d in j.get("dofs", []) or []:
                try:
                    ax = np.asarray(d["axis"], float)
                    lim = np.asarray(d.get("limits", [-np.pi, np.pi]), float)
                    dof_names.append(str(d["name"]))
                except (KeyError, TypeError, ValueError) as e:
                    raise ConfigError(f"joint '{name}': a dof needs name, axis [x, y, z], "
                                      f"limits [lo, hi]; got {d!r} ({e})") from None
                if ax.shape != (3,) or lim.shape != (2,):
                    raise ConfigError(f"dof '{dof_names[-1]}': axis must be 3 numbers and "
                                      f"limits 2, got {ax.tolist()}, {lim.tolist()}")
                dof_bone.append(b)
                axes.append(ax)
                limits.append(lim)
        return cls(names, np.array(parents), np.array(pos), dof_names,
                   np.array(dof_bone, np.int64), np.array(axes).reshape(-1, 3),
                   np.array(limits).reshape(-1, 2))

    @property
    def n_bones(self) -> int:
        return len(self.names)

    @property
    def n_dofs(self) -> int:
        return len(self.dof_names)

    def edges(self) -> np.ndarray:
        """(B - roots, 2) int64 parent-child bone pairs."""
        ch = np.flatnonzero(self.parents >= 0)
        return np.stack([self.parents[ch], ch], axis=1).astype(np.int64)

    # ---- angles ---------------------------------------------------------------------------
    def as_angles(self, angles) -> np.ndarray:
        """(D,) angle vector from a (D,) array or a {dof name: angle} dict (missing: 0)."""
        if isinstance(angles, dict):
            unknown = [k for k in angles if k not in self._index]
            if unknown:
                raise JointStateError(f"unknown dof names {unknown}; known: {self.dof_names}")
            th = np.zeros(self.n_dofs)
            for k, v in angles.items():
                th[self._index[k]] = float(v)
            return th
        th = np.asarray(angles, np.float64).ravel()
        if th.shape != (self.n_dofs,):
            raise JointStateError(f"expected {self.n_dofs} joint angles, got {th.shape}")
        return th

    def clamp(self, angles) -> np.ndarray:
        """(D,) angles clipped to the joint limits."""
        return np.clip(self.as_angles(angles), self.limits[:, 0], self.limits[:, 1])

    def angles_from(self, names: list[str], positions: list[float], previous: np.ndarray
                    ) -> tuple[np.ndarray, list[str]]:
        """Map a JointState (names, positions [rad]) onto the dof vector.

        Returns (angles (D,), unknown): dofs not named keep ``previous``; names the skeleton
        does not know are ignored and returned so the caller can warn. Raises
        JointStateError if names and positions differ in length, a position is not finite,
        or ``previous`` is not (D,)."""
        names, pos = list(names), np.asarray(positions, np.float64).ravel()
        if len(names) != len(pos):
            raise JointStateError(f"JointState has {len(names)} names but {len(pos)} positions")
        prev = np.asarray(previous, np.float64).ravel()
        if prev.shape != (self.n_dofs,):
            raise JointStateError(f"previous angles must be ({self.n_dofs},), got {prev.shape}")
        if not np.all(np.isfinite(pos)):
            bad = [n for n, p in zip(names, pos) if not np.isfinite(p)]
            raise JointStateError(f"non-finite joint positions for {bad}")
        out = prev.copy()
        unknown = []
        for n, p in zip(names, pos):
            k = self._index.get(n)
            if k is None:
                unknown.append(n)
            else:
                out[k] = p
        return out, unknown

    # ---- kinematics -----------------------------------------------------------------------
    def _local_chain(self, th: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Per-dof rotations (D, 3, 3) and each dof's prefix within its bone (D, 3, 3):
        prefix_k = product of the bone's earlier dof rotations (identity for the first)."""
        Rk = _rodrigues(self.dof_axes, th)
        prefix = np.empty_like(Rk)
        for k in range(self.n_dofs):
            first = k == 0 or self.dof_bone[k - 1] != self.dof_bone[k]
            prefix[k] = np.eye(3) if first else prefix[k - 1] @ Rk[k - 1]
        return Rk, prefix

    def fk(self, angles, root: Pose | None = None) -> np.ndarray:
        """(B, 3, 4) bone frames [R_b | t_b], object / world frame (t_b: current joint)."""
        return self._fk(self.as_angles(angles), root)[0]

    def _fk(self, th: np.ndarray, root: Pose | None):
        Rk, prefix = self._local_chain(th)
        B = self.n_bones
        Rloc = np.repeat(np.eye(3)[None], B, axis=0)
        last = np.flatnonzero(np.r_[self.dof_bone[1:] != self.dof_bone[:-1], True]) \
            if self.n_dofs else np.zeros(0, np.int64)
        Rloc[self.dof_bone[last]] = prefix[last] @ Rk[last]
        R0 = np.eye(3) if root is None else root.R
        t0 = np.zeros(3) if root is None else root.t
        F = np.zeros((B, 3, 4))
        Rpar = np.zeros((B, 3, 3))  # rotation of each bone's parent (root: R0)
        J = self.rest_joints
        for b in range(B):  # a few bones: parents come first
            p = self.parents[b]
            if p < 0:
                Rpar[b] = R0
                F[b, :, 3] = R0 @ J[b] + t0
            else:
                Rpar[b] = F[p, :, :3]
                F[b, :, 3] = F[p, :, 3] + Rpar[b] @ (J[b] - J[p])
            F[b, :, :3] = Rpar[b] @ Rloc[b]
        return F, Rpar, prefix

    def fk_jacobian(self, angles, root: Pose | None = None) -> np.ndarray:
        """(B * 12, D) d fk(angles).reshape(B * 12) / d angles (rows: bone b, entries of its
        3x4 frame row-major [R_00 R_01 R_02 t_0 R_10 ...]). Analytic: dof k rotates its
        bone's subtree about the world axis w_k = R_parent prefix_k a_k through the bone's
        current joint p_k: dR_b = [w_k]x R_b, dt_b = w_k x (t_b - p_k)."""
        th = self.as_angles(angles)
        F, Rpar, prefix = self._fk(th, root)
        kb = self.dof_bone
        w = np.einsum("kij,kj->ki", Rpar[kb] @ prefix, self.dof_axes)  # (D, 3) world axes
        piv = F[kb, :, 3]  # (D, 3)
        M = F.copy()  # (B, 3, 4): columns R_b e_c and t_b - p_k
        dF = np.zeros((self.n_bones, self.n_dofs, 3, 4))
        for c in range(3):
            dF[:, :, :, c] = np.cross(w[None, :, :], M[:, None, :, c])
        dF[:, :, :, 3] = np.cross(w[None, :, :], M[:, None, :, 3] - piv[None, :, :])
        dF *= self._anc[:, kb][:, :, None, None]  # only bones below the dof's bone move
        return dF.transpose(0, 2, 3, 1).reshape(self.n_bones * 12, self.n_dofs)


# ---- subspace glue -----------------------------------------------------------------------
def skeleton_subspace(mesh: TetMesh, skeleton: Skeleton, weights: sp.spmatrix) -> LinearSubspace:
    """LBS as a LinearSubspace: one FRAME handle per bone, centred at its rest joint."""
    B = skeleton.n_bones
    return LinearSubspace(rest=mesh.nodes, kinds=np.full(B, FRAME, np.int8),
                          centres=skeleton.rest_joints, weights=weights,
                          edges=skeleton.edges(), names=list(skeleton.names))


def target_state(subspace: LinearSubspace, skeleton: Skeleton, angles,
                 root: Pose | None = None) -> np.ndarray:
    """(n_dof,) subspace state q whose frames are the FK bone frames."""
    return subspace.state_from_frames(skeleton.fk(angles, root))


def target_jacobian(subspace: LinearSubspace, skeleton: Skeleton, angles,
                    root: Pose | None = None) -> np.ndarray:
    """(n_dof, D) d target_state / d angles (q order per bone: A row-major, then t)."""
    J = skeleton.fk_jacobian(angles, root).reshape(skeleton.n_bones, 3, 4, -1)
    blk = np.concatenate([J[:, :, :3].reshape(skeleton.n_bones, 9, -1), J[:, :, 3]], axis=1)
    out = np.zeros((subspace.n_dof, skeleton.n_dofs))
    for b in range(skeleton.n_bones):
        o = subspace.offsets[b]
        out[o:o + 12] = blk[b]
    return out
