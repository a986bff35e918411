"""Baselines on the same samples, behind one interface: ``predict(sample) -> u (n,3) world``.

- ``SubspaceOnly``: u = 0 (the subspace alone, no contact displacement).
- ``FieldPredictor``: a contact-centric field (ours, or the dense ablation,
  FieldConfig(sparse=False), Eq. 3) evaluated at every node: u = R r(R^T (x_s - t)).
- ``ObjectSpacePCA``: object-space learning in the manner of Romero et al. 2021: per-node
  displacements in OBJECT space, compressed by PCA (k components), regressed by a tanh MLP
  from the rigid-free subspace state (handle frames relative to the mean handle position)
  and the collider pose in object space (relative to the same point).

``load_predictor(path, scene)`` rebuilds any of the trained ones from a checkpoint.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..errors import CheckpointError, DataError
from .checkpoint import check_scene, field_from_blob, read_checkpoint, runtime_from, save_checkpoint
from .geometry import node_geometry
from .model import FieldRuntime
from .nullspace import PROJECTED, NullSpaceOutput
from .train import TrainConfig, resolve_device, split_groups


class SubspaceOnly:
    name = "subspace_only"

    def __init__(self, n_nodes: int):
        self.n_nodes = n_nodes

    def predict(self, sample: dict) -> np.ndarray:
        return np.zeros((self.n_nodes, 3))


class FieldPredictor:
    """A contact field at all tet nodes of the scene's subspace."""

    def __init__(self, runtime: FieldRuntime, subspace, name: str | None = None,
                 collider=None, surface_nodes=None, nullspace=None, geometry=None):
        """collider, surface_nodes (the tet mesh's surface node indices): what a "contact"
        frame field's frame is built from (FieldRuntime.field_rotation); nullspace: the
        scene's NullSpaceOutput, for a field whose output is projected (``rt.projection``);
        geometry: (n, 5) the nodes' geometry inputs (geometry.node_geometry), for a field
        with the geometry input."""
        self.rt, self.subspace = runtime, subspace
        self.geometry = geometry
        if getattr(runtime, "geometry_input", False) and geometry is None:
            raise ValueError("a field with the geometry input needs the nodes' geometry "
                             "(geometry.node_geometry)")
        self._rows = None  # the nodes' rows for rt.evaluate (FieldRuntime.point_rows)
        self.name = name or ("contact_centric" if runtime.config.sparse else "dense")
        self.collider, self.surface_nodes = collider, surface_nodes
        self.nullspace = nullspace
        if runtime.needs_surface and (collider is None or surface_nodes is None):
            raise ValueError("a 'contact' frame field, or one with the depth input, needs its "
                             "collider and the surface nodes")
        if runtime.projection in PROJECTED and nullspace is None:
            raise ValueError("a null-space projected field needs the scene's NullSpaceOutput")

    def predict(self, sample: dict) -> np.ndarray:
        q, R, t = sample["q"], np.asarray(sample["R"]), np.asarray(sample["t"])
        xs = self.subspace.deform(q)
        surf = xs[self.surface_nodes] if self.rt.needs_surface else None
        if self._rows is None:
            self._rows = self.rt.point_rows(self.subspace.weights, self.geometry)
        u = self.rt.displacement(xs, self._rows, self.subspace.frames(q), R, t,
                                 surf, self.collider)
        return self.nullspace.apply(u) if self.rt.projection in PROJECTED else u


def object_features(subspace, q: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(12H + 12,) rigid-free state and collider pose in object space: handle frames with
    their translations relative to the mean handle position c, then [R | t - c]."""
    F = subspace.frames(q).copy()
    c = F[:, :, 3].mean(axis=0)
    F[:, :, 3] -= c
    return np.concatenate([F.reshape(-1), np.asarray(R).reshape(-1), np.asarray(t) - c])


@dataclass
class ObjectSpaceConfig:
    n_components: int = 32
    widths: tuple[int, ...] = (64, 64)
    n_inputs: int = 0  # set from the data
    n_nodes: int = 0


def _mlp(n_in: int, widths, n_out: int) -> nn.Sequential:
    layers, a = [], n_in
    for w in widths:
        layers += [nn.Linear(a, w), nn.Tanh()]
        a = w
    layers.append(nn.Linear(a, n_out))
    return nn.Sequential(*layers)


class ObjectSpacePCA:
    """PCA coefficients of object-space displacements regressed by an MLP (Romero et al. 2021)."""

    name = "object_space"

    def __init__(self, config: ObjectSpaceConfig, mlp: nn.Sequential, basis: np.ndarray,
                 mean: np.ndarray, norm: dict, subspace):
        self.config, self.mlp, self.subspace = config, mlp.eval(), subspace
        self.basis = np.asarray(basis, np.float64)  # (k, 3n) orthonormal rows, object frame
        self.mean = np.asarray(mean, np.float64)  # (3n,)
        self.norm = {k: np.asarray(v, np.float64) for k, v in norm.items()}

    def predict(self, sample: dict) -> np.ndarray:
        x = object_features(self.subspace, sample["q"], sample["R"], sample["t"])
        x = (x - self.norm["in_mean"]) / self.norm["in_std"]
        with torch.no_grad():
            c = self.mlp(torch.as_tensor(x[None], dtype=torch.float32)).double().numpy()[0]
        return (self.mean + (c * self.norm["c_std"]) @ self.basis).reshape(-1, 3)

    def save(self, path, meta: dict):
        return save_checkpoint(path, self.mlp, self.config, self.norm, meta, kind="object_space",
                               arrays={"basis": self.basis, "mean": self.mean})


def train_object_space(samples, subspace, config: ObjectSpaceConfig, cfg: TrainConfig):
    """(ObjectSpacePCA, metrics): PCA of d = R r per sample, MLP on the features above.
    Loss: squared error of the coefficients = displacement L2 (the basis is orthonormal)."""
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    X, D, groups = [], [], []
    for s in samples:
        R = np.asarray(s["R"], np.float64)
        X.append(object_features(subspace, s["q"], R, s["t"]))
        D.append((np.asarray(s["r"], np.float64) @ R.T).ravel())  # d = R r, object frame
        cfgi, loc = int(s["config_index"]), int(s["contact_node"])
        groups.append((cfgi, loc))
    if not X:
        raise DataError("no training samples")
    X, D, g = np.array(X), np.array(D), np.array(groups)
    groups = g[:, 0] if len(np.unique(g[:, 0])) > 1 else g[:, 1]
    val = split_groups(groups, cfg.val_fraction, cfg.seed)
    tr = ~val
    mean = D[tr].mean(axis=0)
    k = int(min(config.n_components, tr.sum() - 1 if tr.sum() > 1 else 1, D.shape[1]))
    _, _, Vt = np.linalg.svd(D[tr] - mean, full_matrices=False)
    basis = Vt[:k]
    C = (D - mean) @ basis.T
    in_mean, in_std = X[tr].mean(0), X[tr].std(0)
    in_std = np.where(in_std > 1e-9, in_std, 1.0)
    c_std = C[tr].std(0)
    c_std = np.where(c_std > 1e-12, c_std, 1.0)
    config = ObjectSpaceConfig(k, tuple(config.widths), X.shape[1], D.shape[1] // 3)
    dev = resolve_device(cfg.device)
    mlp = _mlp(X.shape[1], config.widths, k).to(dev)
    f32 = dict(dtype=torch.float32, device=dev)
    Xt = torch.as_tensor((X - in_mean) / in_std, **f32)
    Ct = torch.as_tensor(C, **f32)
    cs = torch.as_tensor(c_std, **f32)
    Dres = torch.as_tensor(((D - mean) - C @ basis), **f32).pow(2).sum(1)  # PCA residual
    c2 = float((C[tr] ** 2).sum(1).mean()) + 1e-30  # loss scale: mean squared displacement
    # per-sample weights as for the field (TrainConfig.relative_weighting): 1 / |d|^2
    dsq = np.maximum((D ** 2).sum(1), 1e-30)
    sw = 1.0 / dsq if cfg.relative_weighting else np.ones(len(D))
    swt = torch.as_tensor(sw / sw[tr].mean(), **f32)
    opt = torch.optim.Adam(mlp.parameters(), lr=cfg.lr)
    idx_tr = np.flatnonzero(tr)
    rng = np.random.default_rng(cfg.seed)
    bs = max(1, min(256, len(idx_tr)))
    best, best_state, best_epoch = math.inf, None, -1

    def err(ix):
        with torch.no_grad():
            e = ((mlp(Xt[ix]) * cs - Ct[ix]) ** 2).sum(1) + Dres[ix]
            return float(e.sum() / (torch.as_tensor(D[ix] ** 2, **f32).sum() + 1e-30)) ** 0.5

    for epoch in range(cfg.epochs):
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * epoch / max(cfg.epochs, 1)))
        for gr in opt.param_groups:
            gr["lr"] = lr
        for b in np.array_split(rng.permutation(idx_tr), max(1, len(idx_tr) // bs)):
            ix = torch.as_tensor(b, device=dev)
            loss = (((mlp(Xt[ix]) * cs - Ct[ix]) ** 2).sum(1) * swt[ix]).mean() / c2
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        score = err(np.flatnonzero(val)) if val.any() else err(idx_tr)
        if score < best:
            best, best_epoch = score, epoch
            best_state = {kk: v.detach().clone() for kk, v in mlp.state_dict().items()}
        if epoch - best_epoch >= cfg.patience:
            break
    mlp.load_state_dict(best_state)
    mlp = mlp.cpu().eval()
    model = ObjectSpacePCA(config, mlp, basis, mean,
                           {"in_mean": in_mean, "in_std": in_std, "c_std": c_std}, subspace)
    metrics = {"best_epoch": best_epoch, "val_rel_l2": best if val.any() else None,
               "n_components": k, "n_samples": len(X), "n_val_samples": int(val.sum()),
               "seconds": time.perf_counter() - t0, "device": str(dev)}
    return model, metrics


def load_predictor(path, scene):
    """The predictor stored at ``path`` (any kind), for ``scene`` (refused if another scene's)."""
    blob = read_checkpoint(path)
    check_scene(blob, scene, path)
    if blob["kind"] == "contact_field":
        rt = runtime_from(field_from_blob(blob, path), blob["meta"], path, np.float32)
        col, surf = None, None
        if rt.needs_surface:  # its frame or depth is built from the collider and x_s's surface
            col = getattr(scene, "colliders", {}).get(blob["meta"].get("collider"))
            if col is None:
                raise CheckpointError(f"{path}: a 'contact' frame field, or one with the depth "
                                      f"input, needs its scene's collider "
                                      f"{blob['meta'].get('collider')!r}")
            surf = scene.mesh.surface_nodes
        ns = (NullSpaceOutput.for_scene(scene, rt.projection) if rt.projection in PROJECTED
              else None)
        geo = node_geometry(scene.mesh) if rt.geometry_input else None
        return FieldPredictor(rt, scene.subspace, blob["meta"].get("method"), col, surf, ns, geo)
    try:
        c = blob["config"]
        config = ObjectSpaceConfig(int(c["n_components"]), tuple(c["widths"]),
                                   int(c["n_inputs"]), int(c["n_nodes"]))
        mlp = _mlp(config.n_inputs, config.widths, config.n_components)
        mlp.load_state_dict(blob["state_dict"])
        basis = blob["arrays"]["basis"].double().numpy()
        mean = blob["arrays"]["mean"].double().numpy()
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: malformed object-space checkpoint: {type(e).__name__}: {e}") from e
    return ObjectSpacePCA(config, mlp, basis, mean, blob["normalisation"], scene.subspace)
