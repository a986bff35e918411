"""Inputs of the contact field: collider-space points and relative handle frames.

- z = T_c^-1 x_s = R^T (x_s - t): the deformed point in the collider frame (paper Eq. 2).
- rel_h = T_c^-1 F_h: each handle frame [A_h | t_h] expressed in the collider frame
  (Eq. 3), flattened to 12 numbers: R^T A_h row-major (9), then R^T (t_h - t) (3).
- Per-entry normalisation (mean / std over the training set), stored in the checkpoint.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


@dataclass
class Normalisation:
    """Per-entry input / output scaling (saved in the checkpoint).

    z_mean, z_std:     (3,) collider-frame point statistics [m]
    rel_mean, rel_std: (H, 12) relative-frame statistics, per handle and entry
    r_std:             (3,) output scale [m]; the output mean is fixed at 0 so that the
                       field's "no contact displacement" is the network's zero
    """

    z_mean: np.ndarray
    z_std: np.ndarray
    rel_mean: np.ndarray
    rel_std: np.ndarray
    r_std: np.ndarray

    @classmethod
    def fit(cls, z: np.ndarray, rel: np.ndarray, r: np.ndarray) -> "Normalisation":
        """From training points z (P, 3), per-sample relative frames rel (S, H, 12), targets r (P, 3)."""
        r_rms = np.sqrt(np.mean(np.asarray(r, np.float64) ** 2, axis=0))
        r_rms = np.where(r_rms > 1e-12, r_rms, max(float(r_rms.max()), 1e-6))
        return cls(z.mean(axis=0), _std(z, 0), rel.mean(axis=0), _std(rel, 0), r_rms)

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k), np.float64).tolist() for k in
                ("z_mean", "z_std", "rel_mean", "rel_std", "r_std")}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalisation":
        return cls(**{k: np.asarray(d[k], np.float64) for k in
                      ("z_mean", "z_std", "rel_mean", "rel_std", "r_std")})
