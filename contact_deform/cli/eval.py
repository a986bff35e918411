"""contact-deform-eval: every method on held-out samples, the speed-against-error report.

    contact-deform-eval --scene S [--variant full|small] [--collider C] [--model MODEL.pt]
        [--data TRAIN_DIR] [--heldout HELDOUT_DIR] --out DIR [--quick]
        [--object-space MODEL.pt] [--dense MODEL.pt] [--jobs J] [--epochs N]
        [--refine-samples K [--refine-levels N]]

--model defaults to the shipped model models/<scene>_<collider>.pt; --data to the sample
directory the model was trained on (its meta.data); held-out samples are generated into
DIR/heldout unless --heldout names a directory that already holds them. Baselines not given
as checkpoints are trained here on the same samples. Writes DIR/report.json, report.md,
speed_vs_error.png, error_vs_configurations.png (handle scenes), samples_*.png
(evaluate.py; issue 3 section 4).
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, ContactDeformError, DataError, SceneError


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="contact-deform-eval", description=__doc__.split("\n")[0])
    p.add_argument("--scene", required=True, help="jelly | duck | hand")
    p.add_argument("--variant", choices=["small", "full"],
                   help="scene variant (default: the model's, else full)")
    p.add_argument("--collider", help="collider (default: the model's, else the scene's first)")
    p.add_argument("--model", help="contact-field checkpoint (default: the shipped model)")
    p.add_argument("--data", help="training sample directory (default: the model's meta.data)")
    p.add_argument("--heldout", help="held-out sample directory (default: OUT/heldout)")
    p.add_argument("--out", required=True, help="report directory")
    p.add_argument("--quick", action="store_true",
                   help="few held-out samples, short baseline training, no width sweep")
    p.add_argument("--object-space", help="object-space baseline checkpoint (else trained here)")
    p.add_argument("--dense", help="dense-ablation checkpoint (else trained here)")
    p.add_argument("--heldout-mode", choices=["continue", "configurations", "spread"],
                   help="continue (default): configurations, locations and rotations all "
                        "continue the training set's furthest-point picks; configurations: only "
                        "new configurations; spread: typical states from another seed")
    p.add_argument("--heldout-configurations", type=int)
    p.add_argument("--heldout-locations", type=int)
    p.add_argument("--heldout-rotations", type=int)
    p.add_argument("--heldout-depths", type=int)
    p.add_argument("--heldout-press-step", type=float, metavar="M",
                   help="held-out ground truth: each depth pressed from first touch in steps "
                        "of at most M metres (default 0.004); 0: one load step per depth")
    p.add_argument("--refine-samples", type=int, metavar="K",
                   help="also solve K held-out samples on the mesh refined 1:8 and score every "
                        "method against that (the ground truth's own discretisation error; "
                        "minutes a sample on the full scenes; default 0)")
    p.add_argument("--refine-levels", type=int, metavar="N",
                   help="refinements for --refine-samples (default 1)")
    p.add_argument("--epochs", type=int, help="epochs of everything trained here")
    p.add_argument("--widths", type=int, nargs="*", help="extra contact-centric widths to train")
    p.add_argument("--render", type=int, help="held-out samples to render")
    p.add_argument("--jobs", type=int, help="processes for the held-out FEM solves")
    p.add_argument("--seed", type=int)
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def _settings(a):
    from ..evaluate import EvalSettings

    over = {k: v for k, v in {
        "heldout_mode": a.heldout_mode, "heldout_configurations": a.heldout_configurations,
        "heldout_locations": a.heldout_locations,
        "heldout_rotations": a.heldout_rotations, "heldout_depths": a.heldout_depths,
        "epochs": a.epochs, "render_samples": a.render, "jobs": a.jobs, "seed": a.seed,
        "refine_samples": a.refine_samples, "refine_levels": a.refine_levels,
        "widths": tuple(a.widths) if a.widths is not None else None}.items() if v is not None}
    over["progress"] = not a.no_progress
    if a.heldout_press_step is not None:
        if a.heldout_press_step < 0 or not np.isfinite(a.heldout_press_step):
            raise ConfigError(f"--heldout-press-step: expected a depth >= 0 [m], found "
                              f"{a.heldout_press_step}")
        over["heldout_press_step"] = a.heldout_press_step or None
    return EvalSettings.quick_settings(**over) if a.quick else EvalSettings(**over)


def build_inputs(a, es, log=print):
    """Scene, model, training subset and held-out samples from the arguments."""
    from ..evaluate import Inputs, model_recipe
    from ..heldout import check_press_step, heldout_gaps, make_heldout, seen_configurations
    from ..field.checkpoint import read_checkpoint
    from ..field.data import SampleSet
    from ..paths import models_dir
    from ..scenes import build_scene, load_specs
    from .train import select_samples

    specs = load_specs()
    if a.scene not in specs:
        raise SceneError(f"unknown scene {a.scene!r}; known scenes: {sorted(specs)}")
    collider = a.collider or next(iter(specs[a.scene].colliders))
    model = Path(a.model) if a.model else models_dir() / f"{a.scene}_{collider}.pt"
    meta = read_checkpoint(model)["meta"]
    collider = a.collider or meta.get("collider", collider)
    variant = a.variant or meta.get("variant", "full")
    scene = build_scene(a.scene, variant)
    if meta.get("collider") not in (None, collider):
        raise DataError(f"{model}: trained for collider {meta.get('collider')!r}, "
                        f"asked for {collider!r}")
    data = a.data or meta.get("data")
    if not data:
        raise DataError(f"{model}: no --data given and the checkpoint records no training data")
    train_set = SampleSet(data)
    if train_set.meta["scene_digest"] != scene.digest() or train_set.meta["collider"] != collider:
        raise DataError(f"{data}: samples for scene digest {train_set.meta['scene_digest']} + "
                        f"{train_set.meta['collider']}, expected {scene.digest()} + {collider}")
    n_cfg = (meta.get("data_info") or {}).get("train_configurations")
    train, info = select_samples(train_set, n_cfg)
    held_dir = Path(a.heldout) if a.heldout else Path(a.out) / "heldout"
    if a.heldout and (held_dir / "meta.json").is_file() and len(SampleSet(held_dir)):
        held = SampleSet(held_dir)  # given with samples: used as it is, if solved alike
        check_press_step(held_dir, held.meta, es)
    else:
        held = make_heldout(scene, collider, Path(data), held_dir, es, log)
    heldout = [s for s in held if bool(s["converged"])]
    n_conv, gaps, seen = len(heldout), None, []
    if (held_dir / "plan.json").is_file() and (Path(data) / "plan.json").is_file():
        tp = json.loads((Path(data) / "plan.json").read_text())
        hp = json.loads((held_dir / "plan.json").read_text())
        seen = np.flatnonzero(seen_configurations(scene, tp, hp)).tolist()
        if seen:  # never evaluate on a configuration the model was trained on
            log(f"contact-deform-eval: held-out configurations {seen} repeat training ones: "
                f"their samples are left out")
            heldout = [s for s in heldout if int(s["config_index"]) not in seen]
            hp = {**hp, "configurations": [q for c, q in enumerate(hp["configurations"])
                                           if c not in seen]}
        gaps = heldout_gaps(scene, tp, hp) if hp["configurations"] else None
    recipe = model_recipe(meta)  # what the fields trained for the report copy
    info = {"heldout_gaps": gaps, "train_data_info": info,
            "heldout_excluded_training_configurations": seen,
            "heldout_excluded_samples": n_conv - len(heldout),
            "heldout_not_converged": len(held) - n_conv,
            "heldout_failed_recorded": len(held.failed()),
            "trained_here_recipe": recipe}
    return Inputs(scene, collider, model, train, Path(data), heldout, held_dir,
                  {"dense": a.dense, "object_space": a.object_space}, info, recipe)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    a = parse_args(argv)
    torch.set_num_threads(1)
    from ..evaluate import evaluate, finite_report

    try:
        es = _settings(a)
        inp = build_inputs(a, es)
        inp.info["command"] = shlex.join(["contact-deform-eval", *argv])
        rep = evaluate(inp, a.out, es)
    except ContactDeformError as e:
        print(f"contact-deform-eval: error: {e}", file=sys.stderr)
        return 2
    m = rep["methods"]
    print(f"wrote {Path(a.out) / 'report.json'}: contact_centric "
          f"{m['contact_centric']['relative_error_mean']:.3f}, object_space "
          f"{m['object_space']['relative_error_mean']:.3f}, dense "
          f"{m['dense']['relative_error_mean']:.3f} "
          f"(mean relative error, {rep['test_samples']} held-out samples)", flush=True)
    return 0 if finite_report(rep) else 1


if __name__ == "__main__":
    sys.exit(main())
