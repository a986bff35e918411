"""The contact-centric displacement field (paper Sections 3.2 to 3.4, 4.1).

    r(z, T_c^-1 x, X) = MLP([ z ; W(X) rel ])        Eq. 4, W(X) = diag(U(X))
    u = R_c r                                          Eq. 2

- z (3,): the subspace-deformed point in the collider frame, normalised per entry;
- rel (H, 12): every handle frame in the collider frame (Eq. 3), normalised per entry,
  each handle's 12 numbers multiplied by the point's own subspace weight w_h(X)
  (``sparse=True``, Eq. 4), or not at all (``sparse=False``: the dense ablation, Eq. 3);
- a fully connected MLP with tanh (Sec. 4.1), output the collider-frame displacement r (3,),
  normalised by a per-axis scale.

The first layer is linear, so its handle part is sum_h w_h(X) (A_h f_h) with A_h the
(12, width) block of handle h. ``FieldRuntime`` computes P_h = A_h f_h once per frame and
then costs nnz(w(X)) x width per point for that part (our note, not in the paper).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from ..errors import ConfigError
from .features import (CONTACT_MARGIN, FRAMES, UP, Normalisation, axis_frame, contact_frame,
                       field_direction, frame_rotation, press_depth, relative_frames,
                       relative_frames_grad, surface_contact_frame, surface_inputs)
from .geometry import GEOMETRY_INPUTS
from .nullspace import PROJECTIONS

FRAME = 1  # subspace handle kind with 12 dofs (point handles: 3); see subspace/base.py


@dataclass
class FieldConfig:
    """Network settings; saved inside the checkpoint so loading needs nothing else."""

    n_handles: int = 1
    widths: tuple[int, ...] = (64, 64)  # hidden layer widths (Sec. 4.1: 2 layers)
    activation: str = "tanh"
    sparse: bool = True  # Eq. 4 (W(X) = diag(U(X))); False: dense ablation, Eq. 3
    # the press depth (features.press_depth, one value per collider and frame) as a 4th input
    # beside z: our addition, not the paper's; constant over a frame, so the run time folds
    # it into the first layer's bias and it costs nothing per point
    depth_input: bool = False
    # the contact direction in the field's frame (features.field_direction: from the collider
    # origin to the contact-weighted centroid of x_s's surface nodes, one unit 3-vector per
    # collider and frame) as 3 more inputs after the depth: ours, like the depth; it tells a
    # field in the collider or world axes which way the pressed surface faces (constant in
    # the "contact" frame, whose e3 it is). Folded into the bias like the depth.
    direction_input: bool = False
    # the point's geometry (geometry.py: the rest surface's normal at the point, in the
    # field's frame, its depth below the rest surface and the surface's curvature there) as
    # 5 more inputs after the rest: ours, like the depth. Material attributes of the point,
    # fixed like W(X): the run time takes them as columns after the H weights of W's rows
    # (FieldRuntime.point_rows) and turns the normal's weights with the frame in ``prepare``.
    geometry_input: bool = False

    @property
    def n_point_inputs(self) -> int:
        """Inputs of the first layer's point part: [z (3) ; depth (1) ; direction (3) ;
        geometry (5)], those the config has."""
        return (3 + int(self.depth_input) + 3 * int(self.direction_input)
                + GEOMETRY_INPUTS * int(self.geometry_input))

    @property
    def geometry_columns(self) -> slice:
        """The geometry inputs' columns among the point inputs (empty without them)."""
        g0 = 3 + int(self.depth_input) + 3 * int(self.direction_input)
        return slice(g0, g0 + GEOMETRY_INPUTS * int(self.geometry_input))

    def __post_init__(self) -> None:
        self.widths = tuple(int(w) for w in self.widths)
        if self.direction_input and not self.depth_input:
            raise ConfigError("FieldConfig.direction_input needs depth_input (the direction "
                              "follows the depth among the inputs)")
        if self.activation != "tanh":
            raise ConfigError(f"FieldConfig.activation: expected 'tanh', found {self.activation!r}")
        if not self.widths or min(self.widths) < 1 or self.n_handles < 1:
            raise ConfigError(f"FieldConfig: need >= 1 hidden layer of width >= 1 and >= 1 "
                              f"handle, found widths={self.widths}, n_handles={self.n_handles}")


class ContactField(nn.Module):
    """Training-time module. forward(z (B,3) collider frame [m], rel (H,12) or (B,H,12)
    raw relative frames, W (B,H) dense point weights) -> r (B,3) collider frame [m]."""

    def __init__(self, config: FieldConfig, norm: Normalisation | None = None):
        super().__init__()
        self.config = config
        H, w0 = config.n_handles, config.widths[0]
        self.z_layer = nn.Linear(config.n_point_inputs, w0)  # [z ; depth ; direction ; geometry]
        # handle blocks A_h (H, 12, w0): a point's first-layer handle input is
        # sum_h w_h(X) f_h A_h; one handle at a time carries the weight when sparse
        fan = 12.0 if config.sparse else 12.0 * H
        self.handle_weight = nn.Parameter(
            torch.empty(H, 12, w0).uniform_(-1.0 / math.sqrt(fan), 1.0 / math.sqrt(fan)))
        self.hidden = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(config.widths[:-1], config.widths[1:]))
        self.out = nn.Linear(config.widths[-1], 3)
        nz = config.n_point_inputs
        norm = norm or Normalisation(np.zeros(nz), np.ones(nz), np.zeros((H, 12)),
                                     np.ones((H, 12)), np.ones(3))
        self.set_normalisation(norm)

    def set_normalisation(self, norm: Normalisation) -> None:
        H = self.config.n_handles
        if norm.rel_mean.shape != (H, 12):
            raise ConfigError(f"normalisation for {norm.rel_mean.shape[0]} handles, "
                              f"network has {H}")
        nz = self.config.n_point_inputs
        if np.asarray(norm.z_mean).shape != (nz,) or np.asarray(norm.z_std).shape != (nz,):
            raise ConfigError(f"normalisation for {np.asarray(norm.z_mean).shape} point inputs, "
                              f"network takes {nz} (depth_input={self.config.depth_input}, "
                              f"direction_input={self.config.direction_input}, "
                              f"geometry_input={self.config.geometry_input})")
        for k in ("z_mean", "z_std", "rel_mean", "rel_std", "r_std"):
            t = torch.as_tensor(np.asarray(getattr(norm, k)), dtype=torch.float32)
            if hasattr(self, k):
                getattr(self, k).copy_(t)
            else:
                self.register_buffer(k, t)

    def normalisation(self) -> Normalisation:
        return Normalisation(*(getattr(self, k).detach().cpu().double().numpy() for k in
                               ("z_mean", "z_std", "rel_mean", "rel_std", "r_std")))

    def normalise_rel(self, rel: torch.Tensor) -> torch.Tensor:
        return (rel - self.rel_mean) / self.rel_std

    def forward_normalised(self, zn: torch.Tensor, fn: torch.Tensor,
                           W: torch.Tensor | None) -> torch.Tensor:
        """The plain (dense-input) network: zn (B,3) (B,4 with the depth input), fn (B,H,12)
        or (H,12) normalised, W (B,H) -> normalised output (B,3). Input [zn, w_h fn_h for all
        h] (Eq. 4)."""
        H, w0 = self.config.n_handles, self.config.widths[0]
        if fn.dim() == 2:
            fn = fn.expand(zn.shape[0], H, 12)
        feat = fn * W[:, :, None] if self.config.sparse else fn
        A = self.handle_weight
        if getattr(self, "handle_shared", None) is not None:
            A = A + self.handle_shared  # training-time only (``add_shared_block``)
        a = self.z_layer(zn) + feat.reshape(-1, 12 * H) @ A.reshape(12 * H, w0)
        h = torch.tanh(a)
        for lin in self.hidden:
            h = torch.tanh(lin(h))
        return self.out(h)

    def add_shared_block(self) -> None:
        """Training-time reparameterisation of the first layer's handle blocks:
        A_h = S + B_h, one block S (12, w0) shared by every handle plus B_h per handle
        (held small by the trainer's ``specific_decay``). With W(X) summing to one, S sees
        the point's weight-averaged relative handle frame: what a contact looks like is
        learnt once for the whole object, and a contact location whose handles saw no
        training contact still gets it. ``fold_shared_block`` writes S into every A_h, so
        the saved network and the run time are the plain Eq. 4 field."""
        w0 = self.config.widths[0]
        self.handle_weight.data.mul_(0.0)
        self.handle_shared = nn.Parameter(
            torch.empty(12, w0, device=self.handle_weight.device).uniform_(
                -1.0 / math.sqrt(12.0), 1.0 / math.sqrt(12.0)))

    def fold_shared_block(self) -> None:
        if getattr(self, "handle_shared", None) is not None:
            with torch.no_grad():
                self.handle_weight.add_(self.handle_shared)
            del self.handle_shared
            self.handle_shared = None

    def forward(self, z: torch.Tensor, rel: torch.Tensor, W: torch.Tensor | None) -> torch.Tensor:
        zn = (z - self.z_mean) / self.z_std
        return self.forward_normalised(zn, self.normalise_rel(rel), W) * self.r_std


def _dof_layout(kinds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(D,) handle of each dof and (D,) its slot in the 12-vector [A row-major | t]."""
    kinds = np.asarray(kinds)
    sizes = np.where(kinds == FRAME, 12, 3)
    dof_h = np.repeat(np.arange(len(kinds)), sizes)
    slot_frame, slot_point = np.arange(12), np.arange(9, 12)
    dof_l = np.concatenate([slot_frame if k == FRAME else slot_point for k in kinds])
    return dof_h, dof_l


try:  # scipy's csr kernel y += A x (private; a plain gather loop is the fallback)
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover
    _csr_matvecs = None


def _padded_matmul_add(Wi: np.ndarray, Wv: np.ndarray, P: np.ndarray, out: np.ndarray) -> None:
    """out (k, w) += W P for W given as padded rows: indices Wi (k, L) into P (m, w)
    (padding: a zero row of P), values Wv (k, L); out, Wv, P of one dtype, C-contiguous."""
    k, L = Wi.shape
    if (_csr_matvecs is not None and Wv.dtype == P.dtype == out.dtype and Wi.dtype == np.int64
            and out.flags.c_contiguous and P.flags.c_contiguous):
        ip = np.arange(0, k * L + 1, L, dtype=np.int64)
        _csr_matvecs(k, P.shape[0], P.shape[1], ip, np.ascontiguousarray(Wi).ravel(),
                     np.ascontiguousarray(Wv).ravel(), P.ravel(), out.ravel())
        return
    for col in range(L):
        out += Wv[:, col, None] * P[Wi[:, col]]


def _as_csr(W, n_handles: int):
    """W as given, or a csr (k, H) of padded rows (idx (k, L), val (k, L))."""
    if not isinstance(W, tuple):
        return W
    Wi, Wv = W
    k, L = Wi.shape
    return sp.csr_matrix((Wv.ravel(), Wi.ravel(), np.arange(0, k * L + 1, L)),
                         shape=(k, n_handles + 1))[:, :n_handles]


@dataclass
class _Cache:
    W: object = None  # (k, H) csr / dense point weights of the last evaluate
    h: list = field(default_factory=list)  # tanh activations per hidden layer, (k, w_l)


class FieldRuntime:
    """Inference object for one collider's field: numpy, no autograd, one thread.

    rt.prepare(F (H,3,4) world handle frames, R (3,3), t (3,))    once per frame
    r, drdz = rt.evaluate(z (k,3) collider frame, W (k,H) csr rows, grad=True)
        (a field with the geometry input: W (k, H + 5), the rows of ``point_rows``)
        r (k,3) collider-frame displacement [m] (u = r @ R.T in world),
        drdz (k,3,3) dr/dz (analytic through the tanh layers)
    g = rt.grad_q(v (k,3), B (3k,D) csr, subspace)   d(sum v.r)/dq incl. the handle features
    J = rt.jacobian_q(B, subspace)                   (k,3,D) dr/dq (z part + feature part)
    gz, gF = rt.vjp(v)                               d(sum v.r)/dz (k,3), /dF (H,3,4)

    B = d x_s / d q at the evaluated points (``subspace.basis_at(W, X)`` rows x0 y0 z0 ...).
    grad_q / jacobian_q / vjp use the activations cached by the last ``evaluate``.
    dtype: float32 (default, ~2x faster) or float64 (exact checks); pass W as a csr of the
    same dtype (e.g. ``W.astype(np.float32)`` once at set-up) or it is cast on every call.
    Attributes from the checkpoint: scene_name, scene_variant, scene_digest, collider_name,
    reach (largest |z| of a near-contact training node [m]), max_displacement, meta.
    """

    # evaluate also takes W as padded rows (idx (k, L) int, val (k, L) in ``dtype``; padding
    # idx = n_handles, val 0): no scipy row slicing in the simulator's step
    accepts_padded_weights = True

    def __init__(self, model: ContactField, dtype=np.float32, meta: dict | None = None):
        torch.set_num_threads(1)
        meta = meta or {}
        self.config: FieldConfig = model.config
        self.meta = meta
        self.scene_name = meta.get("scene")
        self.scene_variant = meta.get("variant")
        self.scene_digest = meta.get("scene_digest")
        self.collider_name = meta.get("collider")
        self.reach = meta.get("reach")  # |z| beyond which training targets were ~0 [m]
        self.max_displacement = meta.get("max_displacement")  # largest training |r| [m]
        self.frame = meta.get("frame", "collider")  # features.field_frame: its rotation
        if self.frame not in FRAMES:
            raise ValueError(f"field frame must be one of {FRAMES}, found {self.frame!r}")
        # "contact": the up axis and weight margin of its frames (features.contact_frame)
        self.frame_up = np.asarray(meta.get("frame_up", UP), np.float64).reshape(-1)
        self.frame_margin = float(meta.get("frame_margin") or CONTACT_MARGIN)
        if self.frame_up.shape != (3,) or not abs(float(np.linalg.norm(self.frame_up)) - 1.0) < 1e-6:
            raise ValueError(f"frame_up must be a unit vector (3,), found {meta.get('frame_up')!r}")
        if not self.frame_margin > 0:
            raise ValueError(f"frame_margin must be > 0 [m], found {meta.get('frame_margin')!r}")
        # "nullspace" / "nullspace_stiffness": the output is taken into the null space of the
        # subspace basis by the caller, over every node, with the Euclidean P or the
        # stiffness-oblique P_K (nullspace.py; the trainer's loss "projected")
        self.projection = meta.get("projection")
        if self.projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, found {self.projection!r}")
        self.dtype = dtype
        nrm = model.normalisation()
        g = {k: v.detach().cpu().double().numpy() for k, v in model.state_dict().items()}
        Wz, b1 = g["z_layer.weight"], g["z_layer.bias"]
        # fold the input / output normalisation into the first and last layers
        Wzn = (Wz / nrm.z_std).T  # (3 | 4 | 7, w0) acts on raw [z ; depth ; direction]
        self._Wz = Wzn[:3].astype(dtype)  # (3, w0) acts on raw z
        self._wd = Wzn[3].astype(dtype) if self.config.depth_input else None  # on the depth
        self._we = Wzn[4:7] if self.config.direction_input else None  # (3, w0) on the direction
        # (5, w0) on the geometry inputs [n ; phi ; kappa] (geometry.py), float64: ``prepare``
        # turns the normal's rows with the frame; W's rows carry the inputs after the weights
        self._Wg = Wzn[self.config.geometry_columns] if self.geometry_input else None
        self._Pg = None  # this frame's geometry rows (``prepare``)
        self._n_cols = self.config.n_handles + (GEOMETRY_INPUTS if self.geometry_input else 0)
        self.direction = None  # the direction of the last ``prepare`` (field frame)
        self._b1 = (b1 - (Wz / nrm.z_std) @ nrm.z_mean).astype(dtype)
        self._b1f = self._b1  # this frame's bias (+ the depth's part: ``prepare``)
        self.depth = None  # the depth of the last ``prepare`` [m]
        self._A = g["handle_weight"]  # (H, 12, w0), on normalised features
        self._rel_mean, self._rel_std = nrm.rel_mean, nrm.rel_std
        self._hidden = [(g[f"hidden.{i}.weight"].T.astype(dtype), g[f"hidden.{i}.bias"].astype(dtype))
                        for i in range(len(model.hidden))]
        self._Wo = (g["out.weight"].T * nrm.r_std).astype(dtype)  # (w_last, 3)
        self._bo = (g["out.bias"] * nrm.r_std).astype(dtype)
        self._P = None
        self._stack = None  # (P, [Wz; P; b1]) for the dense-weights GEMM (``_stacked``)
        self._cache = _Cache()
        self._layout = {}
        self.chunk = 2048  # points per block in the gradient pass

    @property
    def n_handles(self) -> int:
        return self.config.n_handles

    @property
    def frame_from_surface(self) -> bool:
        """Whether ``field_rotation`` needs the object's surface (the "contact" and "axis"
        frames)."""
        return self.frame in ("contact", "axis")

    @property
    def depth_input(self) -> bool:
        """Whether ``prepare`` needs the press depth (``field_depth``)."""
        return bool(self.config.depth_input)

    @property
    def direction_input(self) -> bool:
        """Whether ``prepare`` needs the contact direction (``surface_inputs``)."""
        return bool(self.config.direction_input)

    @property
    def geometry_input(self) -> bool:
        """Whether W's rows carry the points' geometry inputs (``point_rows``)."""
        return bool(getattr(self.config, "geometry_input", False))

    def point_rows(self, W, geometry=None):
        """The rows ``evaluate`` takes for points of subspace weights W (k, H), csr or
        dense: W itself, or for a field with the geometry input [W | geometry], geometry
        (k, 5) the points' inputs (geometry.PointGeometry.inputs; required then), in W's
        kind and this runtime's dtype."""
        if not self.geometry_input:
            return W
        if geometry is None:
            raise ValueError("this field takes the points' geometry as input (geometry.py): "
                             "point_rows needs it")
        G = np.asarray(geometry, np.float64)
        if G.shape != (W.shape[0], GEOMETRY_INPUTS) or W.shape[1] != self.n_handles:
            raise ValueError(f"point_rows: W {W.shape} and geometry {G.shape} must be (k, "
                             f"{self.n_handles}) and (k, {GEOMETRY_INPUTS})")
        if sp.issparse(W):
            return sp.hstack([sp.csr_matrix(W), sp.csr_matrix(G)], format="csr").astype(self.dtype)
        return np.ascontiguousarray(np.hstack([np.asarray(W), G]), self.dtype)

    @property
    def needs_surface(self) -> bool:
        """Whether the field's frame or its depth input is built from x_s's surface nodes."""
        return self.frame_from_surface or self.depth_input

    def field_depth(self, R: np.ndarray, t, surface=None, collider=None) -> float | None:
        """The press depth input (features.press_depth) of ``collider`` at (R, t) against the
        surface nodes ``surface`` (k, 3) of x_s near it; None for a field without it. Held
        for the substep like the frame (the field's derivatives take it as given)."""
        if not self.depth_input:
            return None
        if collider is None:
            raise ValueError("a field with the depth input needs its collider")
        return press_depth(collider, R, t, surface)

    def field_rotation(self, R: np.ndarray, t=None, surface=None, collider=None) -> np.ndarray:
        """The rotation R_f of the frame this field is parameterised in, for collider pose
        (R, t): R itself ("collider", Eq. 2), the identity ("translation"), or the "contact"
        frame (``features.surface_contact_frame``) of ``collider`` against ``surface``, the
        (k, 3) world surface nodes of x_s near it (none: the frame of a press from above). Callers
        build z and u with it (z = (x - t) R_f, u = r R_f^T) and hold it for the substep:
        the field's derivatives (drdz, grad_q, vjp) take R_f as given (a lagged frame, like
        a lagged contact normal). "axis": ``features.axis_frame`` of R and the contact
        direction of ``collider`` against ``surface`` (features.field_direction; none: R)."""
        if self.frame == "axis":
            if surface is None or collider is None or t is None:
                return np.asarray(R, np.float64)
            return axis_frame(R, field_direction(collider, R, t, surface)[1])
        if self.frame != "contact":
            return frame_rotation(R, self.frame)
        if surface is None or collider is None or t is None:
            return contact_frame(None, self.frame_up)
        return surface_contact_frame(collider, R, t, surface, self.frame_up, self.frame_margin)

    def surface_inputs(self, R: np.ndarray, t, surface=None, collider=None):
        """(R_f, depth, direction): ``field_rotation``, ``field_depth`` and, for a field with
        the direction input, the contact direction in the field's frame
        (features.field_direction; else None). A "contact" frame field with the depth input
        gets the frame and the depth from one SDF evaluation of ``surface``
        (features.surface_inputs), a direction field its depth and direction."""
        if self.direction_input:
            if collider is None:
                raise ValueError("a field with the direction input needs its collider")
            depth, e = field_direction(collider, R, t, surface)
            Rf = axis_frame(R, e) if self.frame == "axis" else \
                self.field_rotation(R, t, surface, collider)
            return Rf, depth, e @ np.asarray(Rf, np.float64)
        if (self.frame == "contact" and self.depth_input and surface is not None
                and collider is not None):
            return (*surface_inputs(collider, R, t, surface, self.frame_up, self.frame_margin),
                    None)
        return (self.field_rotation(R, t, surface, collider),
                self.field_depth(R, t, surface, collider), None)

    # ---- per frame ---------------------------------------------------------------------
    def prepare(self, F: np.ndarray, R: np.ndarray, t: np.ndarray, depth=None,
                direction=None) -> None:
        """Per-frame handle projections P_h = A_h f_h (H, w0); f_h normalised T_c^-1 F_h;
        depth [m] and direction (3,) in the field's frame (``surface_inputs``): required by a
        field with those inputs, folded into this frame's first-layer bias."""
        R = np.asarray(R, np.float64)
        t = np.asarray(t, np.float64)
        if self.depth_input:
            if depth is None or not math.isfinite(float(depth)):
                raise ValueError(f"this field takes the press depth as input; prepare got {depth!r}")
            self.depth = float(depth)
            b = self._b1 + self.depth * self._wd
            if self.direction_input:
                e = None if direction is None else np.asarray(direction, np.float64)
                if e is None or e.shape != (3,) or not np.isfinite(e).all():
                    raise ValueError("this field takes the contact direction as input; prepare "
                                     f"got {direction!r}")
                self.direction = e
                b = b + e @ self._we
            self._b1f = b.astype(self.dtype)
        fn = (relative_frames(F, R, t) - self._rel_mean) / self._rel_std
        P = np.einsum("hf,hfw->hw", fn, self._A)
        if not self.config.sparse:  # dense ablation: the same sum for every point
            P = P.sum(axis=0, keepdims=True)
        if self.geometry_input:
            # the normal enters in the field's frame, n R_f: n R_f Wg_n = n (R_f Wg_n)
            self._Pg = np.vstack([R @ self._Wg[:3], self._Wg[3:]]).astype(self.dtype)
            if self.config.sparse:  # rows H.. of P meet the geometry columns of W's rows
                P = np.vstack([P, self._Pg])
        self._P = P.astype(self.dtype)
        self._Pz = np.vstack([self._P, np.zeros((1, P.shape[1]), self.dtype)])  # + padding row
        self._R, self._t = R, t

    # ---- per point ---------------------------------------------------------------------
    def evaluate(self, z: np.ndarray, W, grad: bool = False):
        """r (k,3) collider frame [m] and, if grad, drdz (k,3,3) (else None)."""
        if self._P is None:
            raise RuntimeError("FieldRuntime.evaluate before prepare()")
        z = np.asarray(z, self.dtype)
        if self.config.sparse and isinstance(W, tuple):  # padded rows (see padded_weights)
            a = z @ self._Wz + self._b1f
            _padded_matmul_add(W[0], W[1], self._Pz, a)  # sum_h w_h(X) A_h f_h
        elif self.config.sparse and isinstance(W, np.ndarray) and W.dtype == self.dtype:
            # dense weight rows: z Wz + W P + b1 as one GEMM, [z | W | 1] [Wz; P; b1] (a K = 3
            # GEMM alone runs far below the machine's rate)
            X = np.empty((len(z), 4 + W.shape[1]), self.dtype)
            X[:, :3] = z
            X[:, 3:-1] = W
            X[:, -1] = 1.0
            a = X @ self._stacked()
        elif self.config.sparse:
            a = z @ self._Wz + self._b1f
            if W.dtype != self.dtype:  # pass W in the runtime's dtype to skip this cast
                W = W.astype(self.dtype)
            a += W @ self._P  # sum_h w_h(X) A_h f_h: nnz(w(X)) x width per point
        else:
            a = z @ self._Wz + self._b1f + self._P
            if self.geometry_input:  # the dense ablation: only W's geometry columns count
                G = _as_csr(W, self._n_cols)[:, self.n_handles:]
                a += (G.toarray() if sp.issparse(G) else np.asarray(G)).astype(self.dtype) @ self._Pg
        h = np.tanh(a, out=a)
        hs = [h]
        for Wl, bl in self._hidden:
            h = h @ Wl
            h += bl
            np.tanh(h, out=h)
            hs.append(h)
        r = h @ self._Wo + self._bo
        self._cache = _Cache(W, hs)
        if not grad:
            return r, None
        # chunks keep the (3, chunk, width) intermediates in cache (memory bound otherwise)
        k = len(r)
        drdz = np.empty((k, 3, 3), self.dtype)
        for i0 in range(0, k, self.chunk):
            sl = slice(i0, min(i0 + self.chunk, k))
            drdz[sl] = self._drdz(self._back_to_first(sl))
        return r, drdz

    def _stacked(self) -> np.ndarray:
        """(3 + H + 1, w0) [Wz; P; b1] for this frame's P (built once per ``prepare``)."""
        st = self._stack
        if st is None or st[0] is not self._P:
            st = self._stack = (self._P, np.vstack([self._Wz, self._P, self._b1f[None]]))
        return st[1]

    def drdz_at(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), 3, 3) dr/dz at positions ``rows`` of the last ``evaluate``'s points,
        from its cached activations (no second forward pass)."""
        rows = np.asarray(rows, np.int64)
        out = np.empty((len(rows), 3, 3), self.dtype)
        for i0 in range(0, len(rows), self.chunk):
            sl = slice(i0, min(i0 + self.chunk, len(rows)))
            out[sl] = self._drdz(self._back_to_first(rows[sl]))
        return out

    def _drdz(self, J1: np.ndarray) -> np.ndarray:
        """(k,3,3) dr/dz from J1 (3,k,w0) = dr/da1 (one GEMM, no einsum)."""
        c, k, w = J1.shape
        return (J1.reshape(c * k, w) @ self._Wz.T).reshape(c, k, 3).transpose(1, 0, 2)

    def _back_to_first(self, sl=slice(None)) -> np.ndarray:
        """(3, k, w0): d r_c / d a1 for each output c at the points ``sl`` (a slice or
        positions) of the last
        evaluate (reverse mode over the 3 outputs: one (3k x w) GEMM per layer)."""
        hs = [h[sl] for h in self._cache.h]
        d = 1.0 - hs[-1] * hs[-1]
        g = self._Wo.T[:, None, :] * d[None]  # (3, k, w_last)
        for (Wl, _), hp in zip(reversed(self._hidden), reversed(hs[:-1])):
            c, k, w = g.shape
            g = (g.reshape(c * k, w) @ Wl.T).reshape(c, k, -1)
            g *= (1.0 - hp * hp)[None]
        return g

    def vjp(self, v: np.ndarray):
        """For an adjoint v (k,3) of r: d(sum v.r)/dz (k,3) and d(sum v.r)/dF (H,3,4)."""
        hs = self._cache.h
        g = (np.asarray(v, self.dtype) @ self._Wo.T) * (1.0 - hs[-1] ** 2)
        for (Wl, _), hp in zip(reversed(self._hidden), reversed(hs[:-1])):
            g = (g @ Wl.T) * (1.0 - hp ** 2)
        gz = g @ self._Wz.T
        if self.config.sparse:
            # (H, w0); the geometry columns (rows H.. of W^T g) do not depend on F
            gP = np.asarray(_as_csr(self._cache.W, self._n_cols).T @ g)[:self.n_handles]
        else:
            gP = np.broadcast_to(g.sum(axis=0), (self.n_handles, g.shape[1]))
        gfn = np.einsum("hfw,hw->hf", self._A, gP)
        gF = relative_frames_grad(gfn / self._rel_std, self._R)
        return gz, gF

    def grad_q(self, v: np.ndarray, B: sp.spmatrix, subspace) -> np.ndarray:
        """(D,) d(sum_i v_i . r_i)/dq: through z = R^T (B q + o - t) and through the
        relative handle frames (a LinearSubspace's q holds the frame entries directly)."""
        gz, gF = self.vjp(v)
        return B.T @ (gz @ self._R.T).ravel() + subspace.state_from_frames(gF)

    def jacobian_q(self, B: sp.spmatrix, subspace) -> np.ndarray:
        """(k,3,D) dr/dq at the points of the last evaluate (collider frame)."""
        kinds = np.asarray(subspace.kinds)
        key = kinds.tobytes()
        if key not in self._layout:
            self._layout[key] = _dof_layout(kinds)
        dof_h, dof_l = self._layout[key]
        J1 = self._back_to_first()  # (3, k, w0)
        k = J1.shape[1]
        drdz = self._drdz(J1)
        Bd = np.asarray(B.todense()).reshape(k, 3, -1)
        Jz = np.einsum("kcj,kjd->kcd", drdz @ self._R.T, Bd)
        # d P_h / d(q of handle h): rel = [R^T A | R^T (t_h - t)], f = (rel - m)/s
        K = self._A / self._rel_std[:, :, None]  # (H, 12, w0)
        R = self._R
        dA = np.einsum("ai,hibw->habw", R, K[:, :9].reshape(-1, 3, 3, K.shape[2]))
        dt = np.einsum("ai,hiw->haw", R, K[:, 9:])
        full = np.concatenate([dA.reshape(len(K), 9, -1), dt], axis=1)  # (H, 12, w0)
        Kq = full[dof_h, dof_l]  # (D, w0)
        JF = (J1 @ Kq.T).transpose(1, 0, 2)  # (k, 3, D)
        if self.config.sparse:
            W = _as_csr(self._cache.W, self._n_cols)
            Wd = W.toarray() if sp.issparse(W) else np.asarray(W)
            JF *= Wd[:, dof_h][:, None, :]
        return Jz + JF

    # ---- convenience -------------------------------------------------------------------
    def displacement(self, x_s: np.ndarray, W, F: np.ndarray, R: np.ndarray,
                     t: np.ndarray, surface=None, collider=None) -> np.ndarray:
        """(k,3) world displacement u = R_f r(R_f^T (x_s - t)) for world points x_s (k,3)
        (R_f: the field's frame, ``field_rotation(R, t, surface, collider)``)."""
        R, depth, direction = self.surface_inputs(R, t, surface, collider)
        self.prepare(F, R, t, depth, direction)
        r, _ = self.evaluate((x_s - t) @ R, W)
        return r @ np.asarray(R).T
