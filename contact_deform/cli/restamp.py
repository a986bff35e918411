"""python -m contact_deform.cli.restamp: move checkpoints and sample sets to the scene's
current digest after a change of the digest's definition (``scenes.DIGEST_FORMAT``), not of
the scene.

    python -m contact_deform.cli.restamp --scene duck --from a9c876fa6cde9455 \
        contact_deform/models/duck_sphere.pt data/full/duck_sphere

Each path is a checkpoint (.pt: its meta.scene_digest) or a sample directory (meta.json's
scene_digest and plan.json's request.scene_digest). A path is changed only if it records
exactly ``--from`` for that scene and variant; anything else is an error and nothing is
written. The old digest is kept in ``scene_digest_history``. Nothing else in the files
changes (the weights of a checkpoint are written back as they were read).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import ContactDeformError, DataError


def _history(meta: dict, old: str, new: str) -> list:
    from ..scenes import DIGEST_FORMAT

    return list(meta.get("scene_digest_history", [])) + [
        {"from": old, "to": new, "reason": f"Scene.digest format {DIGEST_FORMAT}"}]


def _check(where: str, meta: dict, scene, old: str) -> None:
    name, variant = meta.get("scene"), meta.get("variant", "full")
    if (name, variant) != (scene.name, scene.variant):
        raise DataError(f"{where}: made for scene {name!r} (variant {variant}), not "
                        f"{scene.name!r} (variant {scene.variant})")
    if meta.get("scene_digest") != old:
        raise DataError(f"{where}: records scene digest {meta.get('scene_digest')}, not --from "
                        f"{old}: left as it is")


def restamp_checkpoint(path: Path, scene, old: str, new: str) -> dict:
    """The checkpoint mapping of ``path`` with meta.scene_digest moved from ``old`` to
    ``new``, the scene's digest (not written)."""
    from ..field.checkpoint import read_checkpoint

    blob = read_checkpoint(path)
    meta = blob["meta"]
    _check(str(path), meta, scene, old)
    blob["meta"] = {**meta, "scene_digest": new, "scene_digest_history": _history(meta, old, new)}
    return blob


def restamp_samples(path: Path, scene, old: str, new: str) -> dict[str, dict]:
    """{file name: new content} of a sample directory's meta.json and plan.json."""
    out = {}
    meta = json.loads((path / "meta.json").read_text())
    _check(f"{path}/meta.json", meta, scene, old)
    out["meta.json"] = {**meta, "scene_digest": new,
                        "scene_digest_history": _history(meta, old, new)}
    if (path / "plan.json").is_file():
        plan = json.loads((path / "plan.json").read_text())
        req = plan["request"]
        _check(f"{path}/plan.json:request", req, scene, old)
        out["plan.json"] = {**plan, "request": {**req, "scene_digest": new}}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m contact_deform.cli.restamp",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", required=True)
    p.add_argument("--variant", default="full")
    p.add_argument("--from", dest="old", required=True, help="the digest the files record")
    p.add_argument("paths", nargs="+", help="checkpoints (.pt) and sample directories")
    a = p.parse_args(argv)
    try:
        from ..datagen import _write_json
        from ..field.checkpoint import write_blob
        from ..scenes import build_scene

        scene = build_scene(a.scene, a.variant)
        new = scene.digest()
        todo = []  # everything is checked before anything is written
        for s in a.paths:
            path = Path(s)
            if path.is_dir():
                todo += [(path / k, v) for k, v in restamp_samples(path, scene, a.old, new).items()]
            else:
                todo.append((path, restamp_checkpoint(path, scene, a.old, new)))
        for path, content in todo:  # each file replaced atomically
            if path.suffix == ".json":
                _write_json(path, content)  # noqa: SLF001 - the generator's own writer
            else:
                write_blob(path, content)  # the checkpoint's own atomic writer
            print(f"{path}: scene digest {a.old} -> {new}")
    except ContactDeformError as e:
        print(f"restamp: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
