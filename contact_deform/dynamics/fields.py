"""Which contact field runs for which collider: shipped checkpoints, files, or none."""
from __future__ import annotations

from ..errors import ConfigError, SceneError


def load_fields(scene, models) -> dict:
    """collider name -> field runtime (or None) for ``models``: None, "default" (shipped files
    contact_deform/models/<scene>_<collider>.pt where present), or a dict name -> path | runtime."""
    if models is None:
        return {n: None for n in scene.colliders}
    from ..paths import models_dir

    if models == "default":
        models = {n: models_dir() / f"{scene.name}_{n}.pt" for n in scene.colliders}
        models = {n: p for n, p in models.items() if p.exists()}
    if not isinstance(models, dict):
        raise ConfigError(f"models must be None, 'default' or a dict, found {type(models).__name__}")
    out = {n: None for n in scene.colliders}
    for n, m in models.items():
        if n not in scene.colliders:
            raise SceneError(f"model for unknown collider {n!r}; scene {scene.name!r} has "
                             f"{sorted(scene.colliders)}")
        if m is None or hasattr(m, "evaluate"):
            out[n] = m
            continue
        from ..field.checkpoint import load_field  # refuses another scene's checkpoint

        rt = load_field(m, scene=scene)
        trained_for = getattr(rt, "collider_name", None)
        if trained_for not in (None, n):
            raise SceneError(f"{m}: trained for collider {trained_for!r}, asked for {n!r}")
        out[n] = rt
    return out
