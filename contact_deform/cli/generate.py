"""contact-deform-generate: sample and solve training data for one scene and collider.

    contact-deform-generate --scene S [--variant small|full] --collider C --out DIR
        [--configurations N] [--locations L] [--rotations K] [--depths M]
        [--max-depth D] [--jobs J] [--seed SEED] [--limit N] [--retry-failed]
        [--skip-configurations N --skip-locations L --skip-rotations K]   (held-out set)

Defaults per scene come from config/generate.yaml. DIR gets meta.json, plan.json,
samples/NNNNNN.npz and failed.jsonl (field/data.py). Running it again on the same DIR
resumes: finished samples are not redone (paper Sections 4.2, 4.3; datagen.py).
A held-out set: the same seed and counts, plus --skip-* set to the training set's
counts: its picks continue the furthest-point sequences, so they are the configurations,
locations and rotations furthest from the training ones.
"""
from __future__ import annotations

import argparse
import json
import sys

from ..datagen import CONFIG_FILE, generate, load_settings
from ..errors import ContactDeformError


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="contact-deform-generate", description=__doc__.split("\n")[0])
    p.add_argument("--scene", required=True, help="jelly | duck | hand (config/scenes.yaml)")
    p.add_argument("--variant", default="full", choices=["small", "full"])
    p.add_argument("--collider", required=True, help="a collider of the scene (e.g. sphere)")
    p.add_argument("--out", required=True, help="sample directory (created; resumed if it exists)")
    p.add_argument("--configurations", type=int, help="object configurations (FPS)")
    p.add_argument("--locations", type=int, help="contact locations (geodesic FPS)")
    p.add_argument("--rotations", type=int, help="collider rotations (FPS on SO(3))")
    p.add_argument("--depths", type=int, help="depths per location and rotation")
    p.add_argument("--max-depth", type=float, help="deepest penetration [m]")
    p.add_argument("--press-step", type=float,
                   help="reach each depth by a press in load steps of at most this depth [m] "
                        "(default: one step per depth)")
    p.add_argument("--refine-radius", type=float,
                   help="solve each task on the mesh refined once within this distance [m] of "
                        "its contact node (the ground truth resolved at the contact; default: "
                        "the simulation mesh)")
    p.add_argument("--friction", type=float, metavar="MU",
                   help="Coulomb friction of the contact (the solver's friction; lagged as in "
                        "IPC, fem/contact.py; needs --press-step; default: frictionless)")
    p.add_argument("--friction-lags", type=int, metavar="K",
                   help="with --friction: solves per load step, the normal forces re-lagged "
                        "between them (SolverSettings.friction_lags; default: config, 2)")
    p.add_argument("--friction-lag-slip", type=float, metavar="F",
                   help="with --friction: a step's first lag (of two or more) solved with the "
                        "smoothing slip times F >= 1 (SolverSettings.friction_lag_slip; 10: 26 to "
                        "46%% fewer Newton iterations on fingertip presses; default: config, "
                        "1)")
    p.add_argument("--jobs", type=int, help="worker processes")
    p.add_argument("--seed", type=int, help="seed of the plan")
    p.add_argument("--skip-configurations", type=int,
                   help="held-out set: skip the first N configuration picks (a training set's)")
    p.add_argument("--skip-locations", type=int, help="held-out set: skip the first N locations")
    p.add_argument("--skip-rotations", type=int, help="held-out set: skip the first N rotations")
    p.add_argument("--limit", type=int, help="solve at most this many samples in this run")
    p.add_argument("--retry-failed", action="store_true", help="solve failed samples again")
    p.add_argument("--config", default=CONFIG_FILE,
                   help="settings YAML (default config/generate.yaml)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--summary", help="also write the summary as JSON to this file")
    return p.parse_args(argv)


def _solver_overrides(a) -> dict | None:
    """The solver settings named on the command line (None: the config's)."""
    over = {k: v for k, v in (("friction", a.friction), ("friction_lags", a.friction_lags),
                              ("friction_lag_slip", a.friction_lag_slip)) if v is not None}
    return over or None


def main(argv=None) -> int:
    a = parse_args(argv)
    try:
        settings = load_settings(a.scene, a.variant, {
            "configurations": a.configurations, "locations": a.locations,
            "rotations": a.rotations, "depths": a.depths, "max_depth": a.max_depth,
            "press_step": a.press_step, "refine_radius": a.refine_radius,
            "jobs": a.jobs, "seed": a.seed, "skip_configurations": a.skip_configurations,
            "skip_locations": a.skip_locations, "skip_rotations": a.skip_rotations,
            "solver": _solver_overrides(a)},
            config=a.config)
        summary = generate(a.scene, a.collider, a.out, a.variant, settings, limit=a.limit,
                           retry_failed=a.retry_failed, progress=not a.no_progress)
    except ContactDeformError as e:
        print(f"contact-deform-generate: error: {e}", file=sys.stderr)
        return 2
    if a.summary:
        with open(a.summary, "w") as f:
            json.dump(summary, f, indent=1)
    return 130 if summary["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
