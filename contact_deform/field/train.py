"""Training the contact field (paper Section 4.1).

Loss = L2 of the displacement error over volume nodes
     + edge_weight x L2 of the error in displacement differences over surface edges,
both in the normalised output units (r / r_std), returned as named terms and logged
separately. Adam on minibatches of (sample, node) points and (sample, edge) pairs;
validation held out by object configuration (``config_index``; by contact location when
there is only one configuration); early stopping on the validation loss; seeded.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import DataError
from .data import NO_CONTACT
from ..geometry import Pose
from .features import (CONTACT_CUTOFF, CONTACT_MARGIN, FRAMES, UP, Normalisation,
                       AXIS_SHAPES, axis_frame, contact_direction, contact_direction_or_nearest,
                       contact_frame, frame_rotation, relative_frames)
from .geometry import GEOMETRY_INPUTS, node_geometry
from .model import ContactField, FieldConfig
from .nullspace import PROJECTED


VAL_BY = ("auto", "configuration", "location")  # TrainConfig.val_by
LOSSES = ("points", "projected")  # TrainConfig.loss


@dataclass
class TrainConfig:
    epochs: int = 200
    batch_size: int = 4096  # points per step (nodes + 2 x edges)
    lr: float = 1e-2
    lr_final: float = 1e-4  # cosine decay to this over the epochs
    edge_weight: float = 1.0  # weight of the surface-edge difference term (Sec. 4.1)
    edge_fraction: float = 0.25  # share of each batch spent on edge pairs
    near_threshold: float = 0.01  # |r| > this x the sample's max |r|: "near contact"
    far_fraction: float = 1.0  # share of far nodes / edges kept per sample (config/train.yaml)
    relative_weighting: bool = True  # weight each sample by 1 / its mean |r|^2 (the
    # evaluation's error is relative per sample: shallow contacts count as much as deep)
    weight_floor: float = 0.25  # ... but not by more than 1 / (this x the median rms |r|)^2
    val_fraction: float = 0.2  # share of configurations held out
    patience: int = 30  # epochs without validation improvement before stopping
    max_steps_per_epoch: int = 100  # 0: full passes; caps the CPU cost on large sets
    min_steps_per_epoch: int = 20  # small data sets: several passes per "epoch"
    # Samples whose largest |r| exceeds outlier_ratio x their depth are left out: there the
    # press deflects a whole part (a finger bends in the null space), which is global
    # deformation, not the local contact detail the field models. 0 keeps every sample.
    outlier_ratio: float = 0.0
    # The field's reach (the radius about the collider origin beyond which the run time and
    # the report set u = 0): the smallest radius holding this share of every training
    # sample's sum |r|^2 (the largest over samples). 1.0: the farthest near-contact node.
    reach_energy: float = 0.99
    # Where the reach comes from: "energy" (the radius above) or "validation": the smallest
    # radius, not below the collider's bounding radius + reach_floor_margin, at which the
    # validation split's mean relative error, with u = 0 beyond it as at run time, is within
    # reach_tolerance of the smallest such error up to the energy radius
    # (``prediction_reach``). Targets that are not local (the null-space counter-displacement
    # spread over a handle's region; a pressed finger bending) put the energy radius far
    # out, where the trained field predicts little of them: cutting it there lowered the
    # validation error on every shipped field (measured). The field then runs only where it
    # measurably helps (model only what the scene needs).
    reach_from: str = "validation"
    reach_tolerance: float = 0.005
    reach_floor_margin: float = 0.01  # [m]
    # An upper bound on the reach [m] (None: none), at least the floor above: the run time's
    # cost grows with the nodes within reach, so a scene with a step budget (issue 6's node
    # latency) may trade the last validation gains for fewer points.
    reach_max: float | None = None
    # The first layer's handle blocks as one shared block plus small per-handle ones
    # (ContactField.add_shared_block); specific_decay: L2 weight on the per-handle parts
    # (sum of squares, in units of the loss). Off: independent blocks (the plain Eq. 4 fit).
    shared_handles: bool = False
    specific_decay: float = 1e-3
    # Validation groups: "auto" (object configurations, or contact locations when there is
    # one configuration), "configuration" or "location" (held-out contact locations, what
    # the evaluation's held-out samples also change).
    val_by: str = "auto"
    # The loss: "points" (the L2 terms over minibatches of (sample, node) points, the field's
    # output compared with the null-space target as it is) or "projected" (whole samples: the
    # field within the reach, zero beyond, its output taken into the null space of the
    # subspace basis, P u (nullspace.py), compared with the target at every node, each term
    # relative to the sample's own size, the report's error). "projected" trains at a reach
    # fixed before training, min(energy radius, reach_max); the checkpoint records
    # projection: nullspace, and the run time and the report project its output.
    loss: str = "points"
    # With loss "projected": the projector (nullspace.py, recorded as the checkpoint's
    # projection): "nullspace" (Euclidean, P u = u - U (U^T U)^+ U^T u) or
    # "nullspace_stiffness" (P_K, oblique in the rest stiffness: the far part as the elastic
    # response to the constraint's forces; needs the scene's material, train_field material=)
    projection: str = "nullspace"
    seed: int = 0
    device: str = "auto"  # auto: cuda if available, else cpu
    progress: bool = True


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def surface_edges(faces: np.ndarray) -> np.ndarray:
    """(e, 2) unique undirected edges of the boundary triangles (node indices)."""
    pairs = np.asarray(faces)[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    return np.unique(np.sort(pairs, axis=1), axis=0)


@dataclass
class Points:
    """Flat training points. sid (P,) sample row, node (P,) node index, z (P,3) collider
    frame [m], r (P,3) target collider frame [m]; for edges the same per endpoint a / b."""

    sid: np.ndarray
    node: np.ndarray
    z: np.ndarray
    r: np.ndarray


@dataclass
class FieldData:
    """Everything the loss needs, built once from the samples (object = world frame).

    rel (S,H,12) relative handle frames per sample; W (n,H) dense point weights;
    nodes / edges_a / edges_b: Points; groups (S,) validation group per sample.
    """

    rel: np.ndarray
    W: np.ndarray
    nodes: Points
    edges_a: Points
    edges_b: Points
    groups: np.ndarray
    reach: float  # the field's support [m] (TrainConfig.reach_energy)
    max_displacement: float = 0.0  # largest target |r| [m]
    n_samples: int = 0
    sample_weight: np.ndarray | None = None  # (S,) loss weight per sample, mean 1
    frame_meta: dict = field(default_factory=dict)  # frame, frame_up, frame_margin: checkpoint meta
    frames: np.ndarray | None = None  # (S, 3, 3) each sample's field-frame rotation (r = d R)
    depth: np.ndarray | None = None  # (S,) press depth (features.press_depth; nan: no collider)
    # (S, 3) contact direction in each sample's field frame (features.field_direction; nan:
    # no collider)
    direction: np.ndarray | None = None
    geometry: bool = False  # the points' inputs end with their 5 geometry inputs (geometry.py)


def with_depth_input(data: FieldData) -> FieldData:
    """``data`` with each point's z extended by its sample's press depth, [z ; depth] (P, 4):
    the input of a field with FieldConfig.depth_input."""
    if data.depth is None or not np.isfinite(data.depth).all():
        raise DataError("the depth input needs the collider (build_data collider=)")
    for p in (data.nodes, data.edges_a, data.edges_b):
        if p.z.shape[1] == 3:
            p.z = np.hstack([p.z, data.depth[p.sid][:, None]])
    return data


def with_direction_input(data: FieldData) -> FieldData:
    """``data`` (already ``with_depth_input``) with each point's inputs extended by its
    sample's contact direction in the field's frame, [z ; depth ; direction] (P, 7): the
    input of a field with FieldConfig.direction_input."""
    if data.direction is None or not np.isfinite(data.direction).all():
        raise DataError("the direction input needs the collider (build_data collider=)")
    for p in (data.nodes, data.edges_a, data.edges_b):
        if p.z.shape[1] == 3:
            raise DataError("the direction input follows the depth: with_depth_input first")
        if p.z.shape[1] == 4:
            p.z = np.hstack([p.z, data.direction[p.sid]])
    return data


def with_geometry_input(data: FieldData, mesh) -> FieldData:
    """``data`` with each point's inputs extended by its node's geometry inputs
    (geometry.node_geometry: the rest normal in the sample's field frame, the depth below
    the surface and the curvature), after
    the depth and direction where those are: the input of a field with
    FieldConfig.geometry_input. The points of ``build_data`` are tet nodes."""
    if data.geometry:
        raise DataError("with_geometry_input: the points carry the geometry inputs already")
    G = node_geometry(mesh)
    for p in (data.nodes, data.edges_a, data.edges_b):
        g = G[p.node]
        if data.frames is not None:  # the normal in each sample's field frame, n R_f
            g[:, :3] = np.einsum("pi,pij->pj", g[:, :3], data.frames[p.sid])
        p.z = np.hstack([p.z, g])
    data.geometry = True
    return data


def fit_normalisation(data: FieldData, mask_s: np.ndarray, kinds=None) -> Normalisation:
    """Normalisation.fit on the samples ``mask_s`` (S,) bool; with the depth's statistics
    appended where the points carry it (``with_depth_input``), and the direction's after it
    (``with_direction_input``)."""
    m = mask_s[data.nodes.sid]
    z = data.nodes.z[m]
    g = z[:, z.shape[1] - GEOMETRY_INPUTS:] if data.geometry else None
    if data.geometry:
        z = z[:, :z.shape[1] - GEOMETRY_INPUTS]
    norm = Normalisation.fit(z[:, :3], data.rel[mask_s], data.nodes.r[m], kinds)
    if z.shape[1] >= 4:
        norm = norm.with_depth(z[:, 3])
    if z.shape[1] == 7:
        norm = norm.with_direction(z[:, 4:7])
    if g is not None:
        norm = norm.with_geometry(g)
    return norm


def energy_radius(dist: np.ndarray, energy: np.ndarray, share: float) -> float:
    """The smallest radius whose ball (dist <= radius) holds ``share`` of sum(energy)."""
    o = np.argsort(dist)
    c = np.cumsum(energy[o])
    if not c[-1] > 0:
        return 0.0
    k = int(np.searchsorted(c, share * c[-1]))
    return float(dist[o][min(k, len(o) - 1)])


def build_data(samples, mesh, subspace, cfg: TrainConfig, frame: str = "collider",
               collider=None) -> FieldData:
    """Targets and inputs for every sample; far-from-contact points subsampled (kept in part
    so the field learns zero there). frame: features.field_frame of the collider (other than
    "collider", the stored collider-frame targets r = R^T d are turned into the field's frame,
    r_f = R_f^T d: "translation" R_f = I; "contact" R_f from x_s's surface nodes and the
    collider, ``collider`` required: ``features.contact_frame``; "axis" likewise:
    ``features.axis_frame``)."""
    if cfg.val_by not in VAL_BY:  # before any work
        raise DataError(f"TrainConfig.val_by must be one of {VAL_BY}, found {cfg.val_by!r}")
    if frame not in FRAMES:
        raise DataError(f"field frame must be one of {FRAMES}, found {frame!r}")
    if frame in ("contact", "axis") and collider is None:
        raise DataError(f"the '{frame}' field frame needs the collider (build_data collider=)")
    if frame == "axis" and collider.params().get("shape") not in AXIS_SHAPES:
        raise DataError(f"the 'axis' field frame needs a collider symmetric about its axis "
                        f"({', '.join(AXIS_SHAPES)}), found {collider.params().get('shape')!r}")
    sn = mesh.surface_nodes
    rng = np.random.default_rng(cfg.seed)
    edges = surface_edges(mesh.faces)
    n = mesh.n_nodes
    rels, groups, cfgs, locs, rots, depths, dirs = [], [], [], [], [], [], []
    nd, ea, eb = [], [], []
    reach_z, rmax, msq = [], 0.0, []
    for s, smp in enumerate(samples):
        r = np.asarray(smp["r"], np.float64)
        if r.shape != (n, 3):
            raise DataError(f"sample {int(smp.get('index', s))}: r is {r.shape}, mesh has {n} nodes")
        q, R, t = smp["q"], np.asarray(smp["R"], np.float64), np.asarray(smp["t"], np.float64)
        xs = subspace.deform(q)
        phi_s = None
        if collider is not None:  # the collider's SDF at x_s's surface nodes
            phi_s = collider.sdf_world(Pose(R, t), xs[sn])[0]
        depths.append(-float(phi_s.min()) if phi_s is not None else np.nan)  # press_depth
        # the contact direction (features.field_direction): the direction input, and the
        # "axis" frame's, as the run time builds them
        e = contact_direction_or_nearest(xs[sn], phi_s, t) if phi_s is not None else None
        if frame == "contact":  # from x_s's surface nodes, as the run time builds it
            surf = xs[sn]
            e3 = contact_direction(surf, phi_s, t)
            if e3 is None:
                raise DataError(f"sample {int(smp.get('index', s))}: no surface node within "
                                f"{CONTACT_CUTOFF * CONTACT_MARGIN * 1e3:.0f} mm of the "
                                "collider, no contact frame")
            Rf = contact_frame(e3, UP)
        elif frame == "axis":
            Rf = axis_frame(R, e)
        else:
            Rf = frame_rotation(R, frame)
        dirs.append(e @ Rf if e is not None else np.full(3, np.nan))  # in the field's frame
        if Rf is not R:  # targets r = R^T d -> Rf^T d
            r = (r @ R.T) @ Rf
            R = Rf
        z = (xs - t) @ R  # Eq. 2
        rots.append(R)
        rels.append(relative_frames(subspace.frames(q), R, t))  # Eq. 3
        cfgs.append(int(smp["config_index"]))
        locs.append(int(smp["contact_node"]))
        mag = np.linalg.norm(r, axis=1)
        rmax = max(rmax, float(mag.max()))
        msq.append(float(np.mean(mag ** 2)))
        near = mag > cfg.near_threshold * max(mag.max(), 1e-12)
        keep = near | (rng.random(n) < cfg.far_fraction)
        idx = np.flatnonzero(keep)
        nd.append((np.full(len(idx), s), idx, z[idx], r[idx]))
        enear = near[edges[:, 0]] | near[edges[:, 1]]
        ek = edges[enear | (rng.random(len(edges)) < cfg.far_fraction)]
        ea.append((np.full(len(ek), s), ek[:, 0], z[ek[:, 0]], r[ek[:, 0]]))
        eb.append((np.full(len(ek), s), ek[:, 1], z[ek[:, 1]], r[ek[:, 1]]))
        if near.any():
            reach_z.append(energy_radius(np.linalg.norm(z, axis=1), mag ** 2, cfg.reach_energy)
                           if cfg.reach_energy < 1.0 else np.linalg.norm(z[near], axis=1).max())
    if not rels:
        raise DataError("no training samples")

    def cat(parts):
        return Points(*(np.concatenate([p[i] for p in parts]) for i in range(4)))

    cfgs, locs = np.array(cfgs), np.array(locs)
    groups = locs if cfg.val_by == "location" or (
        cfg.val_by == "auto" and len(np.unique(cfgs)) < 2) else cfgs
    W = subspace.weights.toarray()
    msq = np.maximum(np.array(msq), 1e-12 * max(max(msq), 1e-30))
    # a floor on the weight's denominator: a grazing contact (a cube's corner between nodes)
    # moves the mesh 100x less than a typical sample; weighted by 1 / its mean |r|^2 alone,
    # five such samples carried half of all the weight on the hand (measured) and training
    # fitted nothing else
    floor = (cfg.weight_floor * float(np.median(np.sqrt(msq)))) ** 2
    sw = 1.0 / np.maximum(msq, floor) if cfg.relative_weighting else np.ones(len(msq))
    return FieldData(np.stack(rels), W, cat(nd), cat(ea), cat(eb), groups,
                     float(max(reach_z) if reach_z else 0.0), rmax, len(rels), sw / sw.mean(),
                     frame_meta={"frame": frame} if frame != "contact" else
                     {"frame": frame, "frame_up": list(UP), "frame_margin": CONTACT_MARGIN},
                     frames=np.stack(rots), depth=np.asarray(depths),
                     direction=np.asarray(dirs, np.float64).reshape(-1, 3))


def split_groups(groups: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """(S,) bool validation mask: whole groups held out (none if there is only one group)."""
    ug = np.unique(groups)
    if len(ug) < 2 or fraction <= 0:
        return np.zeros(len(groups), bool)
    k = min(len(ug) - 1, max(1, int(round(fraction * len(ug)))))
    held = np.random.default_rng(seed).choice(ug, k, replace=False)
    return np.isin(groups, held)


class _Tensors:
    """Device tensors of one split: normalised inputs, targets in normalised units."""

    def __init__(self, data: FieldData, mask_s: np.ndarray, norm: Normalisation, dev):
        f32 = dict(dtype=torch.float32, device=dev)
        self.fn = torch.as_tensor((data.rel - norm.rel_mean) / norm.rel_std, **f32)
        sw = data.sample_weight if data.sample_weight is not None else np.ones(len(data.rel))
        self.sw = torch.as_tensor(sw / max(sw[mask_s].mean(), 1e-30) if mask_s.any() else sw, **f32)
        self.W = torch.as_tensor(data.W, **f32)

        def pts(p: Points):
            m = mask_s[p.sid]
            return (torch.as_tensor(p.sid[m], dtype=torch.long, device=dev),
                    torch.as_tensor(p.node[m], dtype=torch.long, device=dev),
                    torch.as_tensor((p.z[m] - norm.z_mean) / norm.z_std, **f32),
                    torch.as_tensor(p.r[m] / norm.r_std, **f32))

        self.nodes = pts(data.nodes)
        self.ea, self.eb = pts(data.edges_a), pts(data.edges_b)
        self.n_nodes = len(self.nodes[0])
        self.n_edges = len(self.ea[0])


def _predict(model: ContactField, T: _Tensors, p, sel) -> torch.Tensor:
    sid, node, zn, _ = p
    return model.forward_normalised(zn[sel], T.fn[sid[sel]], T.W[node[sel]])


def loss_terms(model: ContactField, T: _Tensors, sel_n, sel_e, edge_weight: float) -> dict:
    """Named loss terms (normalised units): node_l2, edge_l2, total."""
    en = _predict(model, T, T.nodes, sel_n) - T.nodes[3][sel_n]
    node_l2 = ((en ** 2).sum(1) * T.sw[T.nodes[0][sel_n]]).mean()
    if sel_e is not None and len(sel_e):
        da = _predict(model, T, T.ea, sel_e) - _predict(model, T, T.eb, sel_e)
        edge_l2 = (((da - (T.ea[3][sel_e] - T.eb[3][sel_e])) ** 2).sum(1) * T.sw[T.ea[0][sel_e]]).mean()
    else:
        edge_l2 = torch.zeros((), device=en.device)
    return {"node_l2": node_l2, "edge_l2": edge_l2, "total": node_l2 + edge_weight * edge_l2}


@torch.no_grad()
def evaluate_split(model: ContactField, T: _Tensors, edge_weight: float, chunk: int = 65536) -> dict:
    """The loss terms over a whole split (weighted as in training), and the relative L2 error
    of the node points: pooled (rel_l2 = ||r - r_gt|| / ||r_gt|| over all points) and the
    mean over samples of each sample's (rel_mean, as the evaluation reports it)."""
    dev = T.nodes[0].device
    S = len(T.sw)
    se, sr = torch.zeros(S, device=dev, dtype=torch.float64), torch.zeros(S, device=dev, dtype=torch.float64)
    node = edge = 0.0
    for a in range(0, T.n_nodes, chunk):
        sel = torch.arange(a, min(a + chunk, T.n_nodes), device=dev)
        sid = T.nodes[0][sel]
        err = _predict(model, T, T.nodes, sel) - T.nodes[3][sel]
        node += float(((err ** 2).sum(1) * T.sw[sid]).sum())
        se.index_add_(0, sid, ((err * model.r_std) ** 2).sum(1).double())
        sr.index_add_(0, sid, ((T.nodes[3][sel] * model.r_std) ** 2).sum(1).double())
    for a in range(0, T.n_edges, chunk):
        sel = torch.arange(a, min(a + chunk, T.n_edges), device=dev)
        d = _predict(model, T, T.ea, sel) - _predict(model, T, T.eb, sel)
        edge += float((((d - (T.ea[3][sel] - T.eb[3][sel])) ** 2).sum(1) * T.sw[T.ea[0][sel]]).sum())
    out = {"node_l2": node / max(T.n_nodes, 1), "edge_l2": edge / max(T.n_edges, 1)}
    out["total"] = out["node_l2"] + edge_weight * out["edge_l2"]
    has = sr > 1e-12  # ||r|| > 1 um: samples where the collider touched (else no relative error)
    out["rel_l2"] = float(torch.sqrt(se.sum() / sr.sum())) if bool(has.any()) else float("nan")
    out["rel_mean"] = float(torch.sqrt(se[has] / sr[has]).mean()) if bool(has.any()) else float("nan")
    return out


@torch.no_grad()
def prediction_reach(model: ContactField, T: _Tensors, energy_reach: float, floor: float,
                     tolerance: float, n_radii: int = 24, chunk: int = 65536) -> dict:
    """The validation errors of the field cut at radii about the collider origin (u = 0 at
    points with |z| > radius, as the run time and the report evaluate it), and the smallest
    radius in [floor, energy_reach] whose mean relative error per sample is within
    ``tolerance`` of the smallest on that grid. Returns {"radius", "radii", "errors"}."""
    dev = T.nodes[0].device
    S = len(T.sw)
    sid, _, zn, rn = T.nodes
    z = (zn * model.z_std + model.z_mean)[:, :3]  # collider frame [m] (not the depth)
    dist = torch.linalg.norm(z, dim=1)
    e_in = torch.empty(len(sid), device=dev, dtype=torch.float64)
    for a in range(0, len(sid), chunk):
        sel = torch.arange(a, min(a + chunk, len(sid)), device=dev)
        e_in[sel] = (((_predict(model, T, T.nodes, sel) - rn[sel]) * model.r_std) ** 2).sum(1).double()
    e_out = ((rn * model.r_std) ** 2).sum(1).double()  # the error where u = 0
    ref = torch.zeros(S, device=dev, dtype=torch.float64).index_add_(0, sid, e_out)
    has = ref > 1e-12
    lo = min(max(floor, 0.0), energy_reach)
    radii = np.unique(np.linspace(lo, energy_reach, n_radii))  # ends at energy_reach
    errors = []
    for rad in radii:
        inside = dist <= float(rad)
        se = torch.zeros(S, device=dev, dtype=torch.float64).index_add_(
            0, sid, torch.where(inside, e_in, e_out))
        errors.append(float(torch.sqrt(se[has] / ref[has]).mean()) if bool(has.any()) else 0.0)
    errors = np.asarray(errors)
    ok = errors <= errors.min() + tolerance
    return {"radius": float(radii[np.argmax(ok)]), "radii": radii.tolist(),
            "errors": errors.tolist()}


@dataclass
class TrainResult:
    model: ContactField
    normalisation: Normalisation
    history: list = field(default_factory=list)  # one dict per epoch: train / val terms
    metrics: dict = field(default_factory=dict)  # best epoch, final val terms, seconds, ...


def drop_outliers(samples, ratio: float, log=None):
    """The samples whose max |r| <= ratio x depth (all of them when ratio <= 0)."""
    if ratio <= 0:
        return samples
    kept = [s for s in samples
            if float(np.abs(s["r"]).max()) <= ratio * max(float(s["depth"]), 1e-12)]
    if not kept:
        raise ValueError(f"outlier_ratio {ratio} leaves no sample of {len(samples)}")
    if log is not None:
        log(f"left out {len(samples) - len(kept)} of {len(samples)} samples whose max |r| "
            f"exceeds {ratio} x depth")
    return kept


class _Epochs:
    """The epoch loop's bookkeeping shared by both losses: the cosine learning rate, the
    history, the best state (early stopping on each epoch's score), the progress bar, the log."""

    def __init__(self, cfg: TrainConfig, log, desc: str):
        self.cfg, self.log = cfg, log
        self.best, self.best_state, self.best_epoch, self.history = math.inf, None, -1, []
        self.bar = range(cfg.epochs)
        if cfg.progress:
            from tqdm import tqdm

            self.bar = tqdm(self.bar, desc=desc, unit="epoch")

    def __iter__(self):
        return iter(self.bar)

    def set_lr(self, opt, epoch: int) -> float:
        cfg = self.cfg
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * epoch / max(cfg.epochs, 1)))
        for g in opt.param_groups:
            g["lr"] = lr
        return lr

    def end(self, model, epoch: int, rec: dict, score: float, sums: dict, val_key: str) -> bool:
        """Record the epoch; True when early stopping ends the loop."""
        self.history.append(rec)
        if score < self.best:
            self.best, self.best_epoch = score, epoch
            self.best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if self.cfg.progress:
            self.bar.set_postfix(node=f"{sums['node_l2']:.3g}", edge=f"{sums['edge_l2']:.3g}",
                                 val=f"{rec.get(val_key, float('nan')):.3g}")
        if self.log is not None:
            self.log(rec)
        return epoch - self.best_epoch >= self.cfg.patience

    def restore(self, model) -> None:
        """The best state, the shared block folded (the saved field is the plain Eq. 4 one)."""
        model.load_state_dict(self.best_state)
        model.fold_shared_block()
        model.eval()


REACH_FROM = ("energy", "validation")  # TrainConfig.reach_from


def train_field(samples, mesh, subspace, field_config: FieldConfig, cfg: TrainConfig,
                log=None, frame: str = "collider", collider_radius: float = 0.0,
                collider=None, fixed_nodes=None, material=None) -> TrainResult:
    """Train a contact field on ``samples`` (a SampleSet or any sequence of sample dicts).
    collider_radius: the collider's bounding radius about its origin [m], the least reach
    ``reach_from: validation`` may choose (with ``reach_floor_margin``); collider: the
    Collider (its radius is taken from it when given), needed by the "contact" frame.
    metrics["frame_meta"] holds the frame's checkpoint meta (frame, frame_up, frame_margin, and
    projection for ``loss: projected``). fixed_nodes: the scene's Dirichlet nodes (``loss:
    projected``: P is zero there, as the ground truth is)."""
    if collider is not None:
        collider_radius = max(collider_radius, float(collider.radius))
    floor = collider_radius + cfg.reach_floor_margin
    if cfg.reach_max is not None and not cfg.reach_max >= floor:
        raise DataError(f"TrainConfig.reach_max {cfg.reach_max!r} m is below the reach's floor, "
                        f"the collider's radius + reach_floor_margin = {floor:.4f} m")
    if cfg.reach_from not in REACH_FROM:
        raise DataError(f"TrainConfig.reach_from must be one of {REACH_FROM}, found {cfg.reach_from!r}")
    if cfg.loss not in LOSSES:
        raise DataError(f"TrainConfig.loss must be one of {LOSSES}, found {cfg.loss!r}")
    if cfg.projection not in PROJECTED:
        raise DataError(f"TrainConfig.projection must be one of {PROJECTED}, found "
                        f"{cfg.projection!r}")
    if cfg.loss == "projected" and cfg.projection == "nullspace_stiffness" and material is None:
        raise DataError("projection 'nullspace_stiffness' needs the scene's material "
                        "(train_field material=)")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    dev = resolve_device(cfg.device)
    samples = drop_outliers(samples, cfg.outlier_ratio, log)
    if field_config.n_handles != subspace.n_handles:
        field_config = dataclasses.replace(field_config, n_handles=subspace.n_handles)
    projected = cfg.loss == "projected"  # whole samples: every node of every sample
    data = build_data(samples, mesh, subspace,
                      dataclasses.replace(cfg, far_fraction=1.0) if projected else cfg,
                      frame, collider)
    if field_config.depth_input:
        with_depth_input(data)
    if field_config.direction_input:
        with_direction_input(data)
    if field_config.geometry_input:
        with_geometry_input(data, mesh)
    val_s = split_groups(data.groups, cfg.val_fraction, cfg.seed)
    tr_s = ~val_s
    norm = fit_normalisation(data, tr_s, subspace.kinds if cfg.shared_handles else None)
    model = ContactField(field_config, norm).to(dev)
    if cfg.shared_handles:
        model.add_shared_block()
    if projected:
        return train_projected(data, mesh, subspace, model, norm, val_s, cfg, log, frame, floor,
                               fixed_nodes, rng, t0, dev, material)
    Ttr = _Tensors(data, tr_s, norm, dev)
    Tva = _Tensors(data, val_s, norm, dev) if val_s.any() else None
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    be = int(cfg.batch_size * cfg.edge_fraction / 2) if Ttr.n_edges else 0
    bn = max(1, cfg.batch_size - 2 * be)
    passes = max(1, math.ceil(cfg.min_steps_per_epoch * bn / max(Ttr.n_nodes, 1)))
    steps = max(1, math.ceil(passes * Ttr.n_nodes / bn))
    if cfg.max_steps_per_epoch:
        steps = min(steps, cfg.max_steps_per_epoch)
    ep = _Epochs(cfg, log, "train")
    for epoch in ep:
        lr = ep.set_lr(opt, epoch)
        model.train()
        perm_n = torch.as_tensor(np.concatenate([rng.permutation(Ttr.n_nodes) for _ in range(passes)]),
                                 device=dev)
        sums = {"node_l2": 0.0, "edge_l2": 0.0, "total": 0.0}
        for k in range(steps):
            sel_n = perm_n[k * bn:(k + 1) * bn]
            sel_e = (torch.as_tensor(rng.integers(0, Ttr.n_edges, be), device=dev)
                     if be else None)
            terms = loss_terms(model, Ttr, sel_n, sel_e, cfg.edge_weight)
            loss = terms["total"]
            if cfg.shared_handles and cfg.specific_decay > 0:
                loss = loss + cfg.specific_decay * (model.handle_weight ** 2).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for key in sums:
                sums[key] += float(terms[key].detach()) / steps
        model.eval()
        rec = {"epoch": epoch, "lr": lr, **{f"train_{k}": v for k, v in sums.items()}}
        if Tva is not None:
            rec.update({f"val_{k}": v for k, v in evaluate_split(model, Tva, cfg.edge_weight).items()})
        if ep.end(model, epoch, rec, rec.get("val_total", rec["train_total"]), sums, "val_total"):
            break
    ep.restore(model)
    reach = data.reach
    curve = prediction_reach(model, Tva if Tva is not None else Ttr, data.reach, floor,
                             cfg.reach_tolerance)
    if cfg.reach_from == "validation":
        reach = curve["radius"]
    if cfg.reach_max is not None:
        reach = min(reach, float(cfg.reach_max))
    metrics = {"best_epoch": ep.best_epoch, "epochs_run": len(ep.history),
               "train": evaluate_split(model, Ttr, cfg.edge_weight),
               "val": evaluate_split(model, Tva, cfg.edge_weight) if Tva is not None else None,
               "n_samples": data.n_samples, "n_train_samples": int(tr_s.sum()),
               "n_val_samples": int(val_s.sum()), "n_points": int(Ttr.n_nodes),
               "n_edges": int(Ttr.n_edges), "reach": reach, "reach_energy_radius": data.reach,
               "reach_from": cfg.reach_from, "reach_max": cfg.reach_max, "reach_curve": curve,
               "max_displacement": data.max_displacement, "device": str(dev), "frame": frame,
               "frame_meta": data.frame_meta,
               "seconds": time.perf_counter() - t0}
    return TrainResult(model.cpu(), norm, ep.history, metrics)


class _Projected:
    """Whole-sample tensors of ``loss: projected``: per sample, the nodes within the reach
    (their normalised z, weight rows), the target d (n, 3) world, the frame R_f; and the
    projector's factors (nullspace.py: P u = u - Y M U^T u) over the free dofs."""

    def __init__(self, data: FieldData, mesh, subspace, reach: float, fixed_nodes, norm, dev,
                 projection: str = "nullspace", material=None):
        from .nullspace import NullSpaceOutput

        n = mesh.n_nodes
        ns = NullSpaceOutput.build(subspace.basis, mesh, fixed_nodes, projection, material)
        f64 = dict(dtype=torch.float64, device=dev)
        self.n = n
        self.C = torch.as_tensor(ns.C.toarray(), **f64)  # (3n, D), zero rows on fixed dofs
        euclidean = ns.kind == "nullspace"
        # (D, D'): a = M U^T u as rows (Ginv itself for P, the op of the fields shipped before)
        self.MT = torch.as_tensor(ns.Ginv if euclidean else ns.M.T, **f64)
        self.Y = self.C if euclidean else torch.as_tensor(ns.Y, **f64)
        self.free = torch.as_tensor(1.0 - ns.fixed.reshape(-1), **f64)  # (3n,)
        self.edges = torch.as_tensor(surface_edges(mesh.faces), dtype=torch.long, device=dev)
        p = data.nodes  # every node of every sample (far_fraction 1), grouped by sample
        order = np.lexsort((p.node, p.sid))
        sid, node, z, r = p.sid[order], p.node[order], p.z[order], p.r[order]
        S = data.n_samples
        if len(sid) != S * n or not (node.reshape(S, n) == np.arange(n)).all():
            raise DataError("loss 'projected' needs every node of every sample (far_fraction 1)")
        z, r = z.reshape(S, n, -1), r.reshape(S, n, 3)  # z: [z ; depth] with the depth input
        d = np.einsum("snj,sij->sni", r, data.frames)  # world: d = r R_f^T
        self.d = torch.as_tensor(d, dtype=torch.float32, device=dev)
        self.live = [np.flatnonzero(np.einsum("ij,ij->i", z[k, :, :3], z[k, :, :3]) <= reach * reach)
                     for k in range(S)]
        f32 = dict(dtype=torch.float32, device=dev)
        self.zn = [torch.as_tensor((z[k, lv] - norm.z_mean) / norm.z_std, **f32)
                   for k, lv in enumerate(self.live)]
        self.fn = torch.as_tensor((data.rel - norm.rel_mean) / norm.rel_std, **f32)
        self.W = torch.as_tensor(data.W, **f32)
        self.Rf = torch.as_tensor(data.frames, **f32)
        self.live_t = [torch.as_tensor(lv, dtype=torch.long, device=dev) for lv in self.live]
        dd = self.d.double()
        ea, eb = self.edges[:, 0], self.edges[:, 1]
        self.dn2 = (dd ** 2).sum(dim=(1, 2))  # (S,) ||d||^2
        self.de2 = ((dd[:, ea] - dd[:, eb]) ** 2).sum(dim=(1, 2))  # over the surface edges
        # the samples the collider touched (as the report counts them: data.NO_CONTACT)
        self.has = (self.d.abs().amax(dim=(1, 2)) > NO_CONTACT).cpu().numpy()

    def terms(self, model: ContactField, ids, r_std) -> tuple[torch.Tensor, torch.Tensor]:
        """(node (B,), edge (B,)) relative squared errors of P u for the samples ``ids``."""
        ids = list(ids)
        zn = torch.cat([self.zn[k] for k in ids])
        sid = torch.cat([torch.full((len(self.live[k]),), j, dtype=torch.long)
                         for j, k in enumerate(ids)]).to(zn.device)
        idx = torch.as_tensor(np.asarray(ids), dtype=torch.long, device=zn.device)
        node = torch.cat([self.live_t[k] for k in ids])
        r = model.forward_normalised(zn, self.fn[idx][sid], self.W[node]) * r_std  # field frame
        u_pts = torch.einsum("pj,pij->pi", r, self.Rf[idx][sid])  # world, u = r R_f^T
        B = len(ids)
        u = torch.zeros(B * self.n, 3, dtype=torch.float64, device=zn.device)
        u = u.index_put((sid * self.n + node,), u_pts.double()).reshape(B, 3 * self.n)
        a = (u @ self.C) @ self.MT  # (B, D') = rows of M U^T u (M: (U^T U)^+ or (U^T Y)^+)
        pu = ((u - a @ self.Y.T) * self.free).reshape(B, self.n, 3)  # P u
        d = self.d[idx].double()
        e = pu - d
        ea, eb = self.edges[:, 0], self.edges[:, 1]
        node_t = (e ** 2).sum(dim=(1, 2)) / self.dn2[idx].clamp_min(1e-30)
        edge_t = ((e[:, ea] - e[:, eb]) ** 2).sum(dim=(1, 2)) / self.de2[idx].clamp_min(1e-30)
        return node_t, edge_t


def train_projected(data: FieldData, mesh, subspace, model: ContactField, norm: Normalisation,
                    val_s: np.ndarray, cfg: TrainConfig, log, frame: str, floor: float,
                    fixed_nodes, rng, t0: float, dev, material=None) -> TrainResult:
    """``loss: projected`` (TrainConfig.loss): whole samples, the field's output taken into
    the null space of U (nullspace.py, Sec. 4.3), each sample's node and surface-edge terms
    relative to its own size (node: ||P u - d||^2 / ||d||^2, the report's error squared; edge:
    the same over the surface edges' differences, Sec. 4.1), both logged. The reach is fixed
    before training (the energy radius, capped by reach_max); validation and early stopping
    on the validation samples' mean relative error, as the report measures it. Called by
    ``train_field`` with its data (every node kept), new model, its normalisation, the
    validation mask, the seeded generator, the start time and the device."""
    reach = data.reach if cfg.reach_max is None else min(data.reach, float(cfg.reach_max))
    reach = max(reach, floor)
    tr_mask = ~val_s
    T = _Projected(data, mesh, subspace, reach, fixed_nodes, norm, dev, cfg.projection, material)
    r_std = torch.as_tensor(norm.r_std, dtype=torch.float32, device=dev)
    tr_ids = np.flatnonzero(tr_mask & T.has)
    va_ids = np.flatnonzero(val_s & T.has)
    if not len(tr_ids):
        raise DataError("loss 'projected': no training sample with contact")
    mean_live = max(1.0, float(np.mean([len(T.live[k]) for k in tr_ids])))
    per_step = max(1, int(round(cfg.batch_size / mean_live)))  # samples per step
    steps = max(1, math.ceil(len(tr_ids) / per_step))
    if cfg.max_steps_per_epoch:
        steps = min(steps, cfg.max_steps_per_epoch)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    def split_error(ids) -> dict:
        if not len(ids):
            return None
        nt, et = [], []
        with torch.no_grad():
            for i0 in range(0, len(ids), per_step):
                a, b = T.terms(model, ids[i0:i0 + per_step], r_std)
                nt.append(a)
                et.append(b)
        nt, et = torch.cat(nt), torch.cat(et)
        node, edge = float(nt.mean()), float(et.mean())
        return {"node_l2": node, "edge_l2": edge, "total": node + cfg.edge_weight * edge,
                "rel_mean": float(torch.sqrt(nt).mean()),
                "rel_l2": float(torch.sqrt((nt * T.dn2[ids]).sum() / T.dn2[ids].sum()))}

    ep = _Epochs(cfg, log, "train (projected)")
    for epoch in ep:
        lr = ep.set_lr(opt, epoch)
        model.train()
        perm = rng.permutation(tr_ids)
        sums = {"node_l2": 0.0, "edge_l2": 0.0, "total": 0.0}
        for k in range(steps):
            ids = perm[(k * per_step) % len(perm):][:per_step]
            nt, et = T.terms(model, ids, r_std)
            node_l2, edge_l2 = nt.mean(), et.mean()
            loss = node_l2 + cfg.edge_weight * edge_l2
            if cfg.shared_handles and cfg.specific_decay > 0:
                loss = loss + cfg.specific_decay * (model.handle_weight ** 2).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for key, v in (("node_l2", node_l2), ("edge_l2", edge_l2),
                           ("total", node_l2 + cfg.edge_weight * edge_l2)):
                sums[key] += float(v.detach()) / steps
        model.eval()
        rec = {"epoch": epoch, "lr": lr, **{f"train_{k}": v for k, v in sums.items()}}
        ve = split_error(va_ids)
        if ve is not None:
            rec.update({f"val_{k}": v for k, v in ve.items()})
        score = rec["val_rel_mean"] if ve is not None else rec["train_total"]
        if ep.end(model, epoch, rec, score, sums, "val_rel_mean"):
            break
    ep.restore(model)
    meta = {**data.frame_meta, "projection": cfg.projection}
    metrics = {"best_epoch": ep.best_epoch, "epochs_run": len(ep.history), "loss": "projected",
               "train": split_error(tr_ids), "val": split_error(va_ids),
               "n_samples": data.n_samples, "n_train_samples": int(tr_mask.sum()),
               "n_val_samples": int(val_s.sum()), "samples_per_step": per_step,
               "mean_points_per_sample": mean_live, "reach": float(reach),
               "reach_energy_radius": data.reach, "reach_from": "fixed (loss projected)",
               "reach_max": cfg.reach_max, "max_displacement": data.max_displacement,
               "device": str(dev), "frame": frame, "frame_meta": meta,
               "seconds": time.perf_counter() - t0}
    return TrainResult(model.cpu(), norm, ep.history, metrics)
