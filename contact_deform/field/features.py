"""Inputs of the contact field: collider-space points and relative handle frames.

- z = T_c^-1 x_s = R^T (x_s - t): the deformed point in the collider frame (paper Eq. 2).
- rel_h = T_c^-1 F_h: each handle frame [A_h | t_h] expressed in the collider frame
  (Eq. 3), flattened to 12 numbers: R^T A_h row-major (9), then R^T (t_h - t) (3).
- Normalisation (stored in the checkpoint): z centred at the collider origin with one
  contact-size scale; rel per-entry means, scales pooled per block (9 A entries, 3 t).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


FRAMES = ("collider", "translation")


def field_frame(collider) -> str:
    """The frame a collider's field is parameterised in: "collider" (the paper's T_c, Eq. 2),
    or "translation" (the collider's origin with the world axes) for a collider whose shape
    no rotation changes (a sphere). Its field then cannot depend on the collider's
    orientation, so training needs one rotation and no run-time orientation is unseen
    (our choice: model only what the scene needs). collider: a Collider, its ``params()``
    (a sample set's meta "collider_params"), or None ("collider")."""
    if collider is None:
        return "collider"
    shape = collider.get("shape") if isinstance(collider, dict) else \
        collider.params().get("shape")
    return "translation" if shape == "sphere" else "collider"


def frame_rotation(R: np.ndarray, frame: str) -> np.ndarray:
    """The field frame's rotation for a collider rotation R (identity in "translation")."""
    if frame == "collider":
        return np.asarray(R, np.float64)
    if frame == "translation":
        return np.eye(3)
    raise ValueError(f"field frame must be one of {FRAMES}, found {frame!r}")


def collider_points(x: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(k, 3) z = R^T (x - t): world points x (k, 3) in the collider frame (Eq. 2)."""
    return (np.asarray(x) - t) @ R


def relative_frames(F: np.ndarray, R, t: np.ndarray | None = None) -> np.ndarray:
    """(H, 12) T_c^-1 F_h for handle frames F (H, 3, 4) [A|t] world, collider pose (R, t)
    (or a ``geometry.Pose`` as the second argument).

    Columns 0..8: R^T A_h row-major; 9..11: R^T (t_h - t)  (Eq. 3, collider frame).
    """
    if t is None:
        R, t = R.R, R.t
    F = np.asarray(F, dtype=np.float64)
    A = np.einsum("ji,hjk->hik", R, F[:, :, :3])  # R^T A_h
    p = (F[:, :, 3] - t) @ R  # R^T (t_h - t)
    return np.concatenate([A.reshape(-1, 9), p], axis=1)


def relative_frames_grad(g: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(H, 3, 4) d/dF of sum(g * relative_frames(F, R, t)) for g (H, 12) (the map is linear)."""
    gA = g[:, :9].reshape(-1, 3, 3)
    out = np.empty((len(g), 3, 4))
    out[:, :, :3] = np.einsum("ij,hjk->hik", R, gA)  # d<gA, R^T A>/dA = R gA
    out[:, :, 3] = g[:, 9:] @ R.T
    return out


def _std(x: np.ndarray, axis) -> np.ndarray:
    s = x.std(axis=axis)
    # constant entries (e.g. the identity block of point handles with one rotation):
    # centred value is 0, any scale works; 1 keeps them harmless
    return np.where(s > 1e-9, s, 1.0)


def _pooled_std(c: np.ndarray, k: int) -> np.ndarray:
    """(k,) one rms over all entries of the centred array c, repeated k times."""
    s = float(np.sqrt(np.mean(c ** 2))) if c.size else 0.0
    return np.full(k, s if s > 1e-9 else 1.0)


def contact_scale(z: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(3,) isotropic input scale of z [m]: the |r|^2-weighted rms of |z| / sqrt(3).

    z is centred at the collider origin (mean 0: the field's natural centre) and scaled by
    the size of the region that actually moves, not by the object: the contact bump is a
    few centimetres wide and, scaled by the object's std, would be a small fraction of the
    tanh units' range (measured on jelly small, 189 samples at rest, 30 epochs: training
    relative error 0.78 with per-entry object-scale statistics, 0.71 with these)."""
    z, r = np.asarray(z, np.float64), np.asarray(r, np.float64)
    w = np.einsum("ij,ij->i", r, r)
    if not w.sum() > 0:
        return _pooled_std(z, 3)
    s = float(np.sqrt((w * np.einsum("ij,ij->i", z, z)).sum() / w.sum() / 3.0))
    return np.full(3, s if s > 1e-9 else 1.0)


def _block_std(rel: np.ndarray) -> np.ndarray:
    """(H, 12) scales for relative frames rel (S, H, 12): ONE rms for the 9 rotation /
    stretch entries and one for the 3 translation entries, pooled over handles and entries.

    Per-entry scaling divides entries that barely vary over the (few) training samples by
    a tiny std; they become O(1) inputs the network uses as a sample identifier, and a
    held-out configuration puts them many "std" away (measured on jelly small, 2 training
    configurations: held-out relative error 1.55 per-entry, 1.33 pooled, 1.17 with the
    contact-size z scale as well). A pooled scale keeps relative sizes physical and the map
    isotropic (a rotation of the collider rotates the inputs without stretching them)."""
    c = rel - rel.mean(axis=0)
    H = rel.shape[1]
    return np.concatenate([np.broadcast_to(_pooled_std(c[..., :9], 1), (H, 9)),
                           np.broadcast_to(_pooled_std(c[..., 9:], 1), (H, 3))], axis=1)


def shared_means(rel: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """(H, 12) per-entry means of rel (S, H, 12) over the samples and over all handles of the
    same kind. With per-handle means, w_h(X) (rel_h - mean_h) carries a per-handle offset
    that depends on where the training contacts happened to be, and a contact elsewhere
    puts it out of range; with one mean per kind, the normalised translation entries are the
    handle's position relative to the collider on one scale for every handle."""
    rel = np.asarray(rel, np.float64)
    kinds = np.asarray(kinds)
    out = np.empty(rel.shape[1:])
    for k in np.unique(kinds):
        m = kinds == k
        out[m] = rel[:, m].mean(axis=(0, 1))
    return out


@dataclass
class Normalisation:
    """Input / output scaling (saved in the checkpoint; see ``fit``).

    z_mean, z_std:     (3,) collider-frame point centre (0) and isotropic contact scale [m]
    rel_mean, rel_std: (H, 12) relative-frame means per handle and entry; scales pooled
                       per block (one for all A entries, one for all t entries)
    r_std:             (3,) output scale [m]; the output mean is fixed at 0 so that the
                       field's "no contact displacement" is the network's zero
    """

    z_mean: np.ndarray
    z_std: np.ndarray
    rel_mean: np.ndarray
    rel_std: np.ndarray
    r_std: np.ndarray

    @classmethod
    def fit(cls, z: np.ndarray, rel: np.ndarray, r: np.ndarray,
            kinds: np.ndarray | None = None) -> "Normalisation":
        """From training points z (P, 3), per-sample relative frames rel (S, H, 12), targets r (P, 3).

        kinds: (H,) handle kinds. Given, the relative-frame means are shared by all handles
        of one kind (``shared_means``), so that a handle's normalised input means the same
        thing whichever handle it is (needed by the shared first-layer block, train.py)."""
        r_rms = np.sqrt(np.mean(np.asarray(r, np.float64) ** 2, axis=0))
        r_rms = np.where(r_rms > 1e-12, r_rms, max(float(r_rms.max()), 1e-6))
        rel = np.asarray(rel, np.float64)
        mean = rel.mean(axis=0) if kinds is None else shared_means(rel, kinds)
        return cls(np.zeros(3), contact_scale(z, r), mean, _block_std(rel), r_rms)

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k), np.float64).tolist() for k in
                ("z_mean", "z_std", "rel_mean", "rel_std", "r_std")}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalisation":
        return cls(**{k: np.asarray(d[k], np.float64) for k in
                      ("z_mean", "z_std", "rel_mean", "rel_std", "r_std")})
