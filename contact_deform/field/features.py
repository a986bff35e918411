"""Inputs of the contact field: collider-space points and relative handle frames.

- z = T_c^-1 x_s = R^T (x_s - t): the deformed point in the collider frame (paper Eq. 2).
- rel_h = T_c^-1 F_h: each handle frame [A_h | t_h] expressed in the collider frame
  (Eq. 3), flattened to 12 numbers: R^T A_h row-major (9), then R^T (t_h - t) (3).
- Normalisation (stored in the checkpoint): z centred at the collider origin with one
  contact-size scale; rel per-entry means, scales pooled per block (9 A entries, 3 t).
"""
from __future__ import annotations

import dataclasses

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import Pose


FRAMES = ("collider", "translation", "contact", "axis")
# collider shapes the "axis" frame applies to: symmetric under every turn about their local z
# axis and under a half turn about any axis normal to it through their origin
AXIS_SHAPES = ("capsule",)
UP = (0.0, 0.0, 1.0)  # the scenes' up axis (world z): the "contact" frame's e1 reference
CONTACT_MARGIN = 1e-3  # [m] default softness of the "contact" frame's weights
CONTACT_CUTOFF = 8.0  # the weights reach zero at phi = CONTACT_CUTOFF x margin


def field_frame(collider) -> str:
    """The frame a collider's field is parameterised in by default: "collider" (the paper's
    T_c, Eq. 2) or, for a collider whose shape no rotation changes (a sphere), "contact".
    The sphere's own axes carry nothing then, so its field cannot depend on the collider's
    orientation: training needs one rotation and no run-time orientation is unseen (our
    choice: model only what the scene needs). The "contact" frame (``contact_frame``) turns
    with the contact instead, so that a dent on any face of the object is one pattern in
    the field's frame. For a collider symmetric about an axis (a capsule: ``AXIS_SHAPES``)
    the "axis" frame (``axis_frame``) is T_c turned about that axis to the contact: the
    presses that differ by a turn about the axis are one pattern in it. "translation" (the
    collider's origin with the world axes) is the frame of fields trained before "contact"
    existed. collider: a Collider, its ``params()`` (a sample set's meta
    "collider_params"), or None ("collider")."""
    if collider is None:
        return "collider"
    shape = collider.get("shape") if isinstance(collider, dict) else \
        collider.params().get("shape")
    if shape == "sphere":
        return "contact"
    return "axis" if shape in AXIS_SHAPES else "collider"


def frame_rotation(R: np.ndarray, frame: str) -> np.ndarray:
    """The field frame's rotation for a collider rotation R ("collider": R, "translation":
    the identity). A "contact" frame depends on the object's surface: ``contact_frame``."""
    if frame == "collider":
        return np.asarray(R, np.float64)
    if frame == "translation":
        return np.eye(3)
    if frame == "contact":
        raise ValueError("the 'contact' frame depends on the surface: use contact_frame")
    if frame == "axis":
        raise ValueError("the 'axis' frame depends on the contact: use axis_frame")
    raise ValueError(f"field frame must be one of {FRAMES}, found {frame!r}")


def contact_weights(phi: np.ndarray, margin: float = CONTACT_MARGIN) -> np.ndarray:
    """(m,) the "contact" frame's weight of surface points at signed distances phi [m]:
    margin softplus(-phi / margin), shifted to reach zero at phi = CONTACT_CUTOFF margin.
    Deep inside the collider it is the penetration -phi; just outside it decays like
    exp(-phi / margin), so the weights stay defined (and smooth) before first touch."""
    a = -np.asarray(phi, np.float64) / margin
    w = np.logaddexp(0.0, a) - np.logaddexp(0.0, -CONTACT_CUTOFF)
    return margin * np.maximum(w, 0.0)


def contact_direction(points: np.ndarray, phi: np.ndarray, t: np.ndarray,
                      margin: float = CONTACT_MARGIN) -> np.ndarray | None:
    """(3,) unit vector from the collider origin t to the ``contact_weights``-weighted centroid
    of the object's surface points (k, 3) at signed distances phi (k,), or None where no
    point is within the cutoff (or the centroid sits at t)."""
    if len(phi) == 0:
        return None
    w = contact_weights(phi, margin)
    sw = float(w.sum())
    if not sw > 0.0:
        return None
    v = (w @ np.asarray(points, np.float64)) / sw - np.asarray(t, np.float64)
    nv = float(np.linalg.norm(v))
    return v / nv if nv > 1e-12 else None


def _smoothstep(x: float, zero: float, one: float) -> float:
    u = min(max((x - zero) / (one - zero), 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def contact_frame(e3: np.ndarray | None, up=UP) -> np.ndarray:
    """(3,3) the "contact" frame's rotation R_f, columns e1 e2 e3: e3 the contact direction
    (``contact_direction``; None: -up, a press from above), e1 the object's ``up`` axis
    projected onto the plane normal to e3, so that "up" is one direction of the field's
    frame on every side of the object, e2 = e3 x e1. Where e3 nears +-up (a press on the
    top), up's projection vanishes: e1 blends (smoothly, over |e3.up| from 0.8 to 0.95)
    into the projection of the world axis most normal to up. The frame is smooth in e3
    except at isolated directions inside those bands, where the two projections cancel
    (every tangent frame on the sphere of directions has such points).

    Not in the paper, which parameterises the field in the collider frame T_c (Eq. 2): for a
    sphere T_c's axes are arbitrary, and this frame is ours (measured on the jelly: held-out
    error 0.771 in world axes, 0.731 in this frame; docs/STATUS.md)."""
    # scalar arithmetic on 3-vectors: once per collider and substep at run time, where a
    # dozen small numpy calls cost ~40 us
    ux, uy, uz = (float(v) for v in up)
    nu = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / nu, uy / nu, uz / nu
    if e3 is None:
        cx, cy, cz = -ux, -uy, -uz
    else:
        cx, cy, cz = (float(v) for v in e3)
        nc = math.sqrt(cx * cx + cy * cy + cz * cz)
        cx, cy, cz = cx / nc, cy / nc, cz / nc
    k = min(range(3), key=lambda i: abs((ux, uy, uz)[i]))  # the world axis most normal to up
    hx, hy, hz = (1.0 if k == 0 else 0.0), (1.0 if k == 1 else 0.0), (1.0 if k == 2 else 0.0)
    hu = hx * ux + hy * uy + hz * uz
    hx, hy, hz = hx - hu * ux, hy - hu * uy, hz - hu * uz
    nh = math.sqrt(hx * hx + hy * hy + hz * hz)
    hx, hy, hz = hx / nh, hy / nh, hz / nh
    cu = cx * ux + cy * uy + cz * uz
    ch = cx * hx + cy * hy + cz * hz
    g = _smoothstep(abs(cu), 0.95, 0.8)
    rx = g * (ux - cu * cx) + (1.0 - g) * (hx - ch * cx)
    ry = g * (uy - cu * cy) + (1.0 - g) * (hy - ch * cy)
    rz = g * (uz - cu * cz) + (1.0 - g) * (hz - ch * cz)
    n = math.sqrt(rx * rx + ry * ry + rz * rz)
    if n < 1e-9:  # where the projections cancel: any normal to e3
        ax, ay, az = (hx, hy, hz) if abs(ch) < 0.9 else (ux, uy, uz)
        rx, ry, rz = cy * az - cz * ay, cz * ax - cx * az, cx * ay - cy * ax
        n = math.sqrt(rx * rx + ry * ry + rz * rz)
    ex, ey, ez = rx / n, ry / n, rz / n
    # e2 = e3 x e1
    fx, fy, fz = cy * ez - cz * ey, cz * ex - cx * ez, cx * ey - cy * ex
    return np.array([[ex, fx, cx], [ey, fy, cy], [ez, fz, cz]])


def axis_frame(R: np.ndarray, e) -> np.ndarray:
    """(3,3) the "axis" frame's rotation R_f = R G of a collider at rotation R that is
    symmetric about its local z axis (``AXIS_SHAPES``), for the contact direction e (3,)
    world (``contact_direction_or_nearest``; zeros: none). G = F Rz(alpha) is a symmetry of
    the collider, so (R_f, t) is the same collider as (R, t): F the half turn about local x
    where e's axial component R^T e . z is negative, Rz(alpha) the turn about z that brings
    e's part normal to the axis onto +x. In the frame, e = (sin b, 0, cos b) with b in
    [0, pi/2]: b is the angle between the axis and the contact direction, and the turn of
    the contact about the axis (which the collider cannot tell) is gone from the field's
    inputs and targets. Where e lies along the axis (its normal part below 1e-9) alpha is 0;
    alpha turns fast near there, and F flips where the contact crosses the collider's
    equator (a side press): the frame is piecewise smooth, like ``contact_frame``.

    Not in the paper, which parameterises the field in T_c (Eq. 2); ours. Measured on the
    duck + fingertip (docs/STATUS.md, session 26), the same samples and recipe: held-out
    error 0.742 / 0.775 in T_c, 0.723 / 0.684 in this frame (seeds 2 / 0)."""
    R = np.asarray(R, np.float64)
    dx, dy, dz = (float(v) for v in (R.T @ np.asarray(e, np.float64).reshape(3)))
    flip = dz < 0.0
    if flip:  # F = diag(1, -1, -1): the half turn about local x
        dy, dz = -dy, -dz
    h = math.hypot(dx, dy)
    c, s = (dx / h, dy / h) if h > 1e-9 else (1.0, 0.0)
    G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if flip:
        G[1:] *= -1.0  # F Rz: rows y and z negated
    return R @ G


def surface_contact_direction(collider, R: np.ndarray, t: np.ndarray, points: np.ndarray,
                              margin: float = CONTACT_MARGIN) -> np.ndarray | None:
    """``contact_direction`` of ``collider`` at pose (R, t) against the object's surface nodes
    ``points`` (k, 3) world (x_s's surface: the frame sees the subspace state only, as the
    field's inputs do, Eq. 2-3), or None. Only the points within the collider's bounding
    radius plus the weights' cutoff of t can carry weight (phi >= |x - t| - radius); the SDF
    is evaluated at those alone."""
    pts = np.asarray(points, np.float64)
    t = np.asarray(t, np.float64)
    d = pts - t
    rc = float(collider.radius) + CONTACT_CUTOFF * margin
    pts = pts[np.einsum("ij,ij->i", d, d) < rc * rc]
    if not len(pts):
        return None
    phi = collider.sdf_world(Pose(np.asarray(R, np.float64), t), pts)[0]
    return contact_direction(pts, phi, t, margin)


def surface_contact_frame(collider, R: np.ndarray, t: np.ndarray, points: np.ndarray,
                          up=UP, margin: float = CONTACT_MARGIN) -> np.ndarray:
    """The "contact" frame R_f (``contact_frame``) of ``collider`` at pose (R, t) against the
    object's surface nodes ``points`` (``surface_contact_direction``)."""
    return contact_frame(surface_contact_direction(collider, R, t, points, margin), up)


def surface_inputs(collider, R: np.ndarray, t: np.ndarray, points: np.ndarray, up=UP,
                   margin: float = CONTACT_MARGIN) -> tuple[np.ndarray, float]:
    """(the "contact" frame R_f, the press depth) of ``collider`` at pose (R, t) against the
    object's surface nodes ``points`` (k, 3), from one SDF evaluation for both. The frame's
    weights are exactly zero beyond the cutoff, so the unfiltered points give the frame of
    ``surface_contact_frame`` (and of the trainer's ``build_data``, which weighs them all)."""
    pts = np.asarray(points, np.float64)
    if not len(pts):
        return contact_frame(None, up), 0.0
    t = np.asarray(t, np.float64)
    phi = collider.sdf_world(Pose(np.asarray(R, np.float64), t), pts)[0]
    return contact_frame(contact_direction(pts, phi, t, margin), up), -float(phi.min())


def press_depth(collider, R: np.ndarray, t: np.ndarray, points) -> float:
    """The press depth [m]: -min phi of ``collider`` at pose (R, t) over the object's surface
    nodes ``points`` (k, 3) world (of x_s, the subspace state, as every other input of the
    field): the sample's depth as the generator measures it (sampling.place_collider),
    negative before touch (the clearance). 0 when no point is given (nothing in reach).
    Our input, not the paper's (FieldConfig.depth_input): with few handles, a node's z alone
    does not tell how deep the surface above it was pressed."""
    if points is None or len(points) == 0:
        return 0.0
    phi, _ = collider.sdf_world(Pose(np.asarray(R, np.float64), np.asarray(t, np.float64)),
                                np.asarray(points, np.float64))
    return -float(np.min(phi))


def contact_direction_or_nearest(points: np.ndarray, phi: np.ndarray, t) -> np.ndarray:
    """(3,) world unit vector: ``contact_direction`` of the surface points (k, 3) at signed
    distances phi (k,) where a point is within the weights' cutoff, else the direction from
    t to the nearest point (least phi); zeros with no point (nothing in reach). The input of
    a field with FieldConfig.direction_input, alike in training (``train.build_data``, all
    surface nodes) and at run time (``field_direction``, those near the collider)."""
    if len(phi) == 0:
        return np.zeros(3)
    e = contact_direction(points, phi, t)
    if e is None:
        v = np.asarray(points, np.float64)[int(np.argmin(phi))] - np.asarray(t, np.float64)
        nv = float(np.linalg.norm(v))
        e = v / nv if nv > 1e-12 else np.zeros(3)
    return np.asarray(e, np.float64)


def field_direction(collider, R: np.ndarray, t: np.ndarray, points) -> tuple[float, np.ndarray]:
    """(press depth, contact direction (3,) world) of ``collider`` at pose (R, t) against the
    object's surface nodes ``points`` (k, 3) world (of x_s), from one SDF evaluation: the
    depth of ``press_depth`` and the direction of ``contact_direction_or_nearest``. Our
    input, not the paper's (FieldConfig.direction_input): a field in the collider or world
    axes sees which way the pressed surface faces (on the duck: held-out error 0.577 and
    0.568 against 0.596 and 0.601 without, two seeds each; docs/STATUS.md, session 15)."""
    if points is None or len(points) == 0:
        return 0.0, np.zeros(3)
    pts = np.asarray(points, np.float64)
    t = np.asarray(t, np.float64)
    phi = collider.sdf_world(Pose(np.asarray(R, np.float64), t), pts)[0]
    return -float(np.min(phi)), contact_direction_or_nearest(pts, phi, t)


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

    z_mean, z_std:     (3,) collider-frame point centre (0) and isotropic contact scale [m];
                       (4,) for a field with the press depth as input (its mean and std
                       appended: ``with_depth``)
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

    def with_depth(self, depth: np.ndarray) -> "Normalisation":
        """This normalisation with the press depth's mean and std (over ``depth``, one value
        per training point) appended to z's (a 4th input, FieldConfig.depth_input)."""
        d = np.asarray(depth, np.float64).reshape(-1)
        sd = float(d.std()) if len(d) else 0.0
        return dataclasses.replace(
            self, z_mean=np.append(np.asarray(self.z_mean)[:3], float(d.mean()) if len(d) else 0.0),
            z_std=np.append(np.asarray(self.z_std)[:3], sd if sd > 1e-9 else 1e-3))

    def with_direction(self, direction: np.ndarray) -> "Normalisation":
        """This normalisation (with the depth's already appended) with the contact
        direction's per-component mean and std (over ``direction`` (P, 3), one row per
        training point; std at least 0.05) appended: inputs 5 to 7 (FieldConfig.direction_input)."""
        if np.asarray(self.z_mean).shape != (4,):
            raise ValueError("with_direction: append the depth's statistics first (with_depth)")
        return self._with_columns(np.asarray(direction, np.float64).reshape(-1, 3))

    def with_geometry(self, geometry: np.ndarray) -> "Normalisation":
        """This normalisation with the geometry inputs' per-column mean and std (over
        ``geometry`` (P, 5), one row per training point; std at least 0.05, as the
        direction's) appended after the inputs it has: FieldConfig.geometry_input."""
        return self._with_columns(np.asarray(geometry, np.float64).reshape(len(geometry), -1))

    def _with_columns(self, c: np.ndarray) -> "Normalisation":
        """The per-column mean and std (at least 0.05) of c (P, k) appended to z's."""
        m = c.mean(axis=0) if len(c) else np.zeros(c.shape[1])
        sd = np.maximum(c.std(axis=0), 0.05) if len(c) else np.ones(c.shape[1])
        return dataclasses.replace(self, z_mean=np.concatenate([self.z_mean, m]),
                                   z_std=np.concatenate([self.z_std, sd]))

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k), np.float64).tolist() for k in
                ("z_mean", "z_std", "rel_mean", "rel_std", "r_std")}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalisation":
        return cls(**{k: np.asarray(d[k], np.float64) for k in
                      ("z_mean", "z_std", "rel_mean", "rel_std", "r_std")})
