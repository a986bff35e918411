"""Model files: everything needed to rebuild a trained model, and the scene it belongs to.

A checkpoint is a ``torch.save`` mapping read back with ``weights_only=True``::

    format      1
    kind        "contact_field" (also the dense ablation) | "object_space"
    config      network settings (FieldConfig fields, or the baseline's settings)
    state_dict  tensors (float32)
    normalisation  per-entry input / output statistics (lists)
    arrays      extra tensors (object-space baseline: PCA basis, mean)
    meta        scene, variant, scene_digest, collider, method, command, metrics, reach, ...

Loading against a scene whose digest differs raises CheckpointError naming both.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import torch

from ..errors import CheckpointError
from .features import Normalisation
from .model import ContactField, FieldConfig, FieldRuntime

FORMAT = 1
KINDS = ("contact_field", "object_space")
_REQUIRED = ("format", "kind", "config", "state_dict", "normalisation", "meta")


def save_checkpoint(path: str | Path, model: torch.nn.Module, config, normalisation,
                    meta: dict, kind: str = "contact_field", arrays: dict | None = None) -> Path:
    """Write a checkpoint atomically. ``config``: a dataclass or mapping; ``normalisation``:
    a Normalisation or mapping of arrays; ``meta`` must name scene, scene_digest, collider."""
    if kind not in KINDS:
        raise CheckpointError(f"checkpoint kind must be one of {KINDS}, got {kind!r}")
    for k in ("scene", "scene_digest", "collider"):
        if k not in meta:
            raise CheckpointError(f"checkpoint meta must contain '{k}'; got keys {sorted(meta)}")
    cfg = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    cfg = {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()}
    nrm = normalisation.to_dict() if isinstance(normalisation, Normalisation) else {
        k: np.asarray(v, np.float64).tolist() for k, v in dict(normalisation).items()}
    blob = {
        "format": FORMAT, "kind": kind, "config": cfg,
        "state_dict": {k: v.detach().cpu().float().clone() for k, v in model.state_dict().items()},
        "normalisation": nrm,
        "arrays": {k: torch.as_tensor(np.asarray(v), dtype=torch.float32)
                   for k, v in (arrays or {}).items()},
        "meta": _plain(meta),
    }
    return write_blob(path, blob)


def write_blob(path: str | Path, blob: dict) -> Path:
    """torch.save ``blob`` to ``path`` atomically (a temporary file, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return path


def _plain(o):
    """JSON-like plain data (weights_only loading accepts nothing else)."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if o is None or isinstance(o, (bool, int, float, str)):
        return o
    return str(o)


def read_checkpoint(path: str | Path) -> dict:
    """The validated checkpoint mapping; CheckpointError naming the file and the reason."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - zip / pickle / EOF errors all mean "unreadable"
        raise CheckpointError(f"{path}: unreadable checkpoint (truncated or not a "
                              f"contact_deform model file): {type(e).__name__}: {e}") from e
    if not isinstance(blob, dict):
        raise CheckpointError(f"{path}: expected a mapping, found {type(blob).__name__}")
    missing = [k for k in _REQUIRED if k not in blob]
    if missing:
        raise CheckpointError(f"{path}: malformed checkpoint, missing {missing}")
    if blob["format"] != FORMAT:
        raise CheckpointError(f"{path}: expected format {FORMAT}, found {blob['format']!r}")
    if blob["kind"] not in KINDS:
        raise CheckpointError(f"{path}: unknown kind {blob['kind']!r}; expected one of {KINDS}")
    blob.setdefault("arrays", {})
    return blob


def check_scene(blob: dict, scene, path) -> None:
    """Refuse a checkpoint trained for another scene (names and digests of both)."""
    if scene is None:
        return
    m = blob["meta"]
    digest = scene.digest() if callable(getattr(scene, "digest", None)) else str(scene)
    if m.get("scene_digest") != digest:
        name = getattr(scene, "name", "?")
        variant = getattr(scene, "variant", "?")
        raise CheckpointError(
            f"{path}: trained for scene '{m.get('scene')}' (variant {m.get('variant')}, digest "
            f"{m.get('scene_digest')}), but the scene given is '{name}' (variant {variant}, "
            f"digest {digest})")


def field_from_blob(blob: dict, path) -> ContactField:
    try:
        cfg = FieldConfig(**blob["config"])
        model = ContactField(cfg, Normalisation.from_dict(blob["normalisation"]))
        model.load_state_dict(blob["state_dict"])
    except Exception as e:  # noqa: BLE001 - any mismatch is a malformed file
        raise CheckpointError(f"{path}: malformed contact-field checkpoint: "
                              f"{type(e).__name__}: {e}") from e
    model.eval()
    return model


def load_model(path: str | Path, scene=None) -> tuple[ContactField, dict]:
    """(ContactField in eval mode, meta) for a contact_field checkpoint."""
    blob = read_checkpoint(path)
    if blob["kind"] != "contact_field":
        raise CheckpointError(f"{path}: expected a contact_field checkpoint, found {blob['kind']!r}")
    check_scene(blob, scene, path)
    return field_from_blob(blob, path), blob["meta"]


def load_field(path: str | Path, scene=None, dtype=np.float32) -> FieldRuntime:
    """A FieldRuntime for the checkpoint at ``path``; refuses another scene's checkpoint."""
    model, meta = load_model(path, scene)
    return runtime_from(model, meta, path, dtype)


def runtime_from(model: ContactField, meta: dict, path, dtype=np.float32) -> FieldRuntime:
    """FieldRuntime(model, dtype, meta); a meta it cannot use (its frame) is a CheckpointError
    naming the file."""
    try:
        return FieldRuntime(model, dtype=dtype, meta=meta)
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from None
