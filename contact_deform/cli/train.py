"""contact-deform-train: train a contact field (or a baseline) on a sample directory.

    contact-deform-train --data DIR --out MODEL.pt [--config config/train.yaml]
        [--method contact_centric|dense|object_space] [--epochs N] [--width W] [--layers L]
        [--configurations N] [--device cpu|cuda|auto] [--seed S]
        [--frame auto|collider|translation|contact|axis] [--loss points|projected]
        [--projection nullspace|nullspace_stiffness] [--depth-input] [--lr LR]
        [--reach-max M] [--shared-handles] [--val-by auto|configuration|location]

The exact command is stored in the checkpoint (meta.command) and in MODEL.pt.cmd.txt;
the metrics in MODEL.pt.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from ..config import from_dict, read_yaml
from ..errors import ConfigError, ContactDeformError, DataError
from ..field.baselines import ObjectSpaceConfig, train_object_space
from ..field.checkpoint import save_checkpoint
from ..field.data import SampleSet
from ..field.features import FRAMES
from ..field.model import FieldConfig
from ..field.nullspace import PROJECTED
from ..field.train import LOSSES, REACH_FROM, VAL_BY, TrainConfig, train_field

METHODS = ("contact_centric", "dense", "object_space")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="contact-deform-train", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="sample directory (contact-deform-generate)")
    p.add_argument("--out", required=True, help="checkpoint to write (MODEL.pt)")
    p.add_argument("--config", default="train.yaml", help="training YAML (default config/train.yaml)")
    p.add_argument("--method", choices=METHODS, default="contact_centric")
    p.add_argument("--epochs", type=int)
    p.add_argument("--width", type=int, help="width of every hidden layer")
    p.add_argument("--layers", type=int,
                   help="number of hidden layers (FieldConfig.widths; default: config, 2 as in "
                        "Sec. 4.1), each --width wide (or the config's first width)")
    p.add_argument("--configurations", type=int,
                   help="train on the first N object configurations only")
    p.add_argument("--device", help="cpu, cuda or auto (default: config, auto)")
    p.add_argument("--seed", type=int)
    p.add_argument("--outlier-ratio", type=float,
                   help="leave out samples whose max |r| exceeds this x their depth (0: none)")
    p.add_argument("--shared-handles", action="store_true",
                   help="train the first layer's handle blocks as one shared block plus small "
                        "per-handle ones (TrainConfig.shared_handles; saved as the plain field)")
    p.add_argument("--val-by", choices=VAL_BY,
                   help="validation groups (default: config, auto)")
    p.add_argument("--reach-from", choices=REACH_FROM,
                   help="where the field's reach comes from: the targets' energy radius, or "
                        "the validation error (TrainConfig.reach_from; default: config, validation)")
    p.add_argument("--reach-max", type=float,
                   help="upper bound on the field's reach [m] (TrainConfig.reach_max; default: "
                        "config, none)")
    p.add_argument("--loss", choices=LOSSES,
                   help="points (minibatches of nodes) or projected (whole samples, the output "
                        "taken into the null space of the subspace; TrainConfig.loss; default: "
                        "config)")
    p.add_argument("--projection", choices=PROJECTED,
                   help="with --loss projected: the projector into the null space of U "
                        "(TrainConfig.projection; nullspace: Euclidean, nullspace_stiffness: "
                        "oblique in the rest stiffness; default: config)")
    p.add_argument("--depth-input", action="store_true",
                   help="give the field the press depth as a 4th input (FieldConfig.depth_input)")
    p.add_argument("--direction-input", action="store_true",
                   help="also give the field the contact direction in its frame as 3 more "
                        "inputs (FieldConfig.direction_input; needs --depth-input; not with "
                        "the 'contact' frame, where it is constant)")
    p.add_argument("--geometry-input", action="store_true",
                   help="also give the field each point's geometry (field/geometry.py: the rest "
                        "surface's normal, the depth below it and its curvature) as 5 more "
                        "inputs (FieldConfig.geometry_input)")
    p.add_argument("--lr", type=float, help="peak learning rate (TrainConfig.lr; default: config)")
    p.add_argument("--frame", choices=("auto",) + FRAMES, default="auto",
                   help="the field's frame (auto: the config's frames entry for the scene/"
                        "collider, else 'contact' for a sphere, 'axis' for a capsule and "
                        "'collider' otherwise; features.field_frame)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def select_samples(samples: SampleSet, n_configurations: int | None) -> tuple[list, dict]:
    """Converged samples (optionally of the first N configurations) and counts for the log."""
    loaded = [s for s in samples]
    conv = [s for s in loaded if bool(s["converged"])]
    cfgs = sorted({int(s["config_index"]) for s in conv})
    if n_configurations:
        keep = set(cfgs[:n_configurations])
        conv = [s for s in conv if int(s["config_index"]) in keep]
        cfgs = sorted(keep)
    info = {"samples_read": len(loaded), "samples_used": len(conv),
            "not_converged_skipped": len(loaded) - sum(bool(s["converged"]) for s in loaded),
            "failed_recorded": len(samples.failed()), "train_configurations": len(cfgs)}
    if not conv:
        raise DataError(f"{samples.directory}: no converged samples to train on ({info})")
    return conv, info


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    command = shlex.join(["contact-deform-train", *argv])
    torch.set_num_threads(1)
    try:
        raw = read_yaml(args.config)
        fcfg = from_dict(FieldConfig, raw.get("field", {}), "train.yaml:field")
        tcfg = from_dict(TrainConfig, raw.get("train", {}), "train.yaml:train")
        ocfg = from_dict(ObjectSpaceConfig, raw.get("object_space", {}), "train.yaml:object_space")
        # per scene/collider field frames where --frame auto's choice measured worse
        frames_cfg = raw.get("frames") or {}
        if not isinstance(frames_cfg, dict) or any(v not in FRAMES for v in frames_cfg.values()):
            raise ConfigError(f"{args.config}: frames must map 'scene/collider' to one of "
                              f"{FRAMES}, found {frames_cfg!r}")
        over = {k: v for k, v in (("epochs", args.epochs), ("device", args.device),
                                  ("seed", args.seed), ("outlier_ratio", args.outlier_ratio),
                                  ("val_by", args.val_by), ("reach_from", args.reach_from),
                                  ("reach_max", args.reach_max), ("loss", args.loss),
                                  ("lr", args.lr), ("projection", args.projection))
                if v is not None}
        if args.shared_handles:
            over["shared_handles"] = True
        if args.no_progress:
            over["progress"] = False
        tcfg = dataclasses.replace(tcfg, **over)
        if args.reach_from is not None and tcfg.loss == "projected":
            raise ConfigError("--reach-from has no effect with the projected loss: its reach is "
                              "fixed before training (the targets' energy radius, capped by "
                              "--reach-max); leave --reach-from out")
        if args.projection is not None and tcfg.loss != "projected":
            raise ConfigError("--projection has no effect without the projected loss: add "
                              "--loss projected (or leave --projection out)")
        if args.layers is not None:
            if args.layers < 1:
                raise ConfigError(f"--layers must be >= 1, found {args.layers}")
            fcfg = dataclasses.replace(fcfg, widths=(fcfg.widths[0],) * args.layers)
        if args.width:
            fcfg = dataclasses.replace(fcfg, widths=(args.width,) * len(fcfg.widths))
            ocfg = dataclasses.replace(ocfg, widths=(args.width,) * len(ocfg.widths))
        if args.method == "dense":
            fcfg = dataclasses.replace(fcfg, sparse=False)
        if args.depth_input:
            fcfg = dataclasses.replace(fcfg, depth_input=True)
        if args.direction_input:
            if not fcfg.depth_input:
                raise ConfigError("--direction-input needs --depth-input (the direction "
                                  "follows the depth among the field's inputs)")
            fcfg = dataclasses.replace(fcfg, direction_input=True)
        if args.geometry_input:
            fcfg = dataclasses.replace(fcfg, geometry_input=True)

        samples = SampleSet(args.data)
        meta = samples.meta
        from ..field.features import field_frame
        from ..scenes import build_scene

        scene = build_scene(meta["scene"], meta.get("variant", "full"))
        if scene.digest() != meta["scene_digest"]:
            raise DataError(f"{args.data}: samples were made for scene '{meta['scene']}' digest "
                            f"{meta['scene_digest']}, the scene built now has digest {scene.digest()}")
        chosen, info = select_samples(samples, args.configurations)
        print(f"contact-deform-train: {args.method} on {info['samples_used']} samples, "
              f"{info['train_configurations']} configurations, scene {meta['scene']}", flush=True)
        ck_meta = {"scene": meta["scene"], "variant": meta.get("variant", "full"),
                   "scene_digest": meta["scene_digest"], "collider": meta["collider"],
                   "method": args.method, "command": command, "data": str(args.data),
                   "data_info": info, "train_config": dataclasses.asdict(tcfg)}
        out = Path(args.out)
        if args.method == "object_space":
            model, metrics = train_object_space(chosen, scene.subspace, ocfg, tcfg)
            ck_meta["metrics"] = metrics
            model.save(out, ck_meta)
        else:
            fcfg = dataclasses.replace(fcfg, n_handles=scene.subspace.n_handles)
            frame = args.frame
            if frame == "auto":
                frame = frames_cfg.get(f"{meta['scene']}/{meta['collider']}") or \
                    field_frame(meta.get("collider_params"))
            if fcfg.direction_input and frame == "contact":
                raise ConfigError("--direction-input has no effect in the 'contact' frame (the "
                                  "direction is its e3, the same in every sample): choose "
                                  "--frame collider or translation, or leave it out")
            res = train_field(chosen, scene.mesh, scene.subspace, fcfg, tcfg, frame=frame,
                              collider=scene.colliders[meta["collider"]],
                              fixed_nodes=getattr(scene, "fixed_nodes", None),
                              material=getattr(scene, "material", None))
            metrics = res.metrics
            ck_meta.update(metrics=metrics, reach=metrics["reach"], **metrics["frame_meta"],
                           max_displacement=metrics["max_displacement"],
                           history=[{k: v for k, v in h.items()} for h in res.history[-5:]])
            save_checkpoint(out, res.model, res.model.config, res.normalisation, ck_meta)
    except ContactDeformError as e:
        print(f"contact-deform-train: error: {e}", file=sys.stderr)
        return 2
    Path(str(out) + ".cmd.txt").write_text(command + "\n")
    Path(str(out) + ".json").write_text(json.dumps(
        {"command": command, "method": args.method, "data_info": info, "metrics": metrics},
        indent=1, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o)))
    val = metrics.get("val") or {}
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB); val rel_l2 "
          f"{val.get('rel_l2', metrics.get('val_rel_l2'))}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
