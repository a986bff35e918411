"""Held-out samples for the evaluation report (issue 3 section 4), ``make_heldout``:
they are solved by the same generator and null-space FEM as
the training data (datagen.py), off the training set in one of three ways (``heldout_mode``):

- "continue" (default): the generator's held-out set: the training request with its
  furthest-point picks skipped (``skip_*``), so the configurations, contact locations and
  collider rotations are the next furthest from the training ones (the hardest cases);
- "configurations": only the configurations are new (the generator's skip), at the
  training set's first contact locations and rotations;
- "spread" (``heldout_plan``): configurations drawn at random (seeded) among fresh
  candidates (another seed; those equal to a training configuration removed), contact
  locations that are not training locations spread by geodesic furthest-point selection
  from a random start, fresh uniform rotations spread on SO(3), another depth-noise draw:
  typical states between the training extremes.

Whatever the mode, each held-out depth is solved as a quasi-static press from first touch
in steps of at most ``es.heldout_press_step`` (the generator's ``press_step``; None: one
load step from rest, as the training data usually is): the ground truth is the
equilibrium that a collider moving into the object reaches.

``es`` below is an ``evaluate.EvalSettings`` (its heldout_* fields, jobs, progress,
seed_offset are used).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from . import datagen
from .config import from_dict
from .errors import ConfigError, DataError
from .field import configurations as cfgs
from .field import sampling
from .field.data import SampleSet

HELDOUT_MODES = ("continue", "configurations", "spread")
HELDOUT_TEXT = {
    "continue": "configurations, contact locations and rotations all continue the training "
                "set's furthest-point picks",
    "configurations": "new configurations at the training contact locations and rotations",
    "spread": "random new configurations, new locations and rotations from another seed"}


def heldout_settings(train_plan: dict, es) -> datagen.GenerateSettings:
    """Generator settings of the held-out set for the training plan's request.

    continue: the generator's own held-out set: the same seed and candidates, the
        training counts skipped (--skip-*), so the furthest-point sequences continue:
        the configurations, locations and rotations furthest from the training ones;
    configurations: only the configurations continue (never used in training); contact
        locations and rotations are the training set's first picks (the paper's claim in
        isolation: generalising across configurations from very few of them);
    spread: another seed, planned by ``heldout_plan`` (typical states, see the module doc).
    """
    base = from_dict(datagen.GenerateSettings, dict(train_plan["request"]["settings"]),
                     "plan.json:request.settings")
    counts = dict(configurations=es.heldout_configurations, locations=es.heldout_locations,
                  rotations=es.heldout_rotations, depths=es.heldout_depths, jobs=es.jobs,
                  press_step=es.heldout_press_step)
    if es.heldout_mode == "continue":
        return dataclasses.replace(
            base, **counts,
            skip_configurations=base.skip_configurations + base.configurations,
            skip_locations=base.skip_locations + base.locations,
            skip_rotations=base.skip_rotations + base.rotations)
    if es.heldout_mode == "configurations":
        counts.update(locations=min(es.heldout_locations, base.locations),
                      rotations=min(es.heldout_rotations, base.rotations))
        return dataclasses.replace(
            base, **counts, skip_configurations=base.skip_configurations + base.configurations)
    if es.heldout_mode != "spread":
        raise ConfigError(f"held-out mode: expected one of {HELDOUT_MODES}, "
                          f"found {es.heldout_mode!r}")
    return dataclasses.replace(base, **counts, seed=int(base.seed) + es.seed_offset,
                               max_depth=float(train_plan["max_depth"]))


def heldout_press_step(meta: dict) -> float | None:
    """The press step [m] a sample set's depths were solved with (its meta.json's
    sampling.press_step; None: one load step per depth)."""
    v = (meta.get("sampling") or {}).get("press_step")
    return None if v is None else float(v)


def task_normals(sample_dir: Path, meta: dict) -> dict:
    """{task: press direction} from a pressed sample set's plan.json (empty when its
    depths were solved in one load step, or it has no plan)."""
    plan_file = Path(sample_dir) / "plan.json"
    if heldout_press_step(meta) is None or not plan_file.is_file():
        return {}
    return {int(t["task"]): t["normal"] for t in json.loads(plan_file.read_text())["tasks"]}


def set_solver_settings(meta: dict, where: str = "meta.solver"):
    """The ``SolverSettings`` a sample set was solved with (its meta.json's solver record)."""
    from .fem.solver import SolverSettings

    return from_dict(SolverSettings, dict(meta.get("solver", {})), where)


def load_steps(load) -> int:
    """Load steps of a ``cold_press`` load: its path's length, 1 for a single Pose."""
    return len(load) if isinstance(load, list) else 1


def cold_press(sample: dict, normals: dict, step: float | None):
    """(load, warm start) that solve a stored sample again from a cold start as its set was
    made: from the configuration's free relaxation (the generator's start for every task:
    d0 = R r_free, None at rest) and, for a pressed set, from first touch in load steps of
    at most ``step`` along its task's press direction (``normals``). The load is what the
    generator hands the solver: one Pose (the solver's own load_steps then apply) or the
    press path of several."""
    from .geometry import Pose

    pose = Pose(sample["R"], sample["t"])
    nrm = normals.get(int(sample.get("task", -1)))
    path = ([pose] if nrm is None or step is None else
            datagen.press_path(pose.R, pose.t, nrm, float(sample["depth"]), 0.0, step))
    d0 = (np.asarray(sample["r_free"], np.float64) @ pose.R.T
          if "r_free" in sample and np.any(sample["r_free"]) else None)
    return (path[0] if len(path) == 1 else path), d0


def cold_start(solver, x_s: np.ndarray, collider, d0):
    """The start the generator gave a sample's task, for ``cold_press``'s d0: on a locally
    refined mesh (a ``LocalRefinedSolver``, ``datagen.solver_for``) a deformed
    configuration's free relaxation solved on that mesh, as ``datagen._task_free_relaxation``
    (the stored r_free is its value at the simulation nodes only, and lifted it is another
    start: with friction the points stick where the solve starts them); else d0 itself."""
    if d0 is None or not hasattr(solver, "local"):
        return d0
    res = solver.free_relaxation(x_s, collider)
    return res.d if res.converged and np.all(np.isfinite(res.d)) else d0


def refined_contact(solver, scene, collider, sample: dict, normals: dict, step, free: dict):
    """A stored sample solved again cold (``cold_press``) by ``solver``, a
    ``fem.refine.RefinedSolver``: (its contact part (n, 3) at the simulation nodes, world,
    as the sample's R r; the refined FemResult; seconds of the refined free relaxation, or
    None when cached or at rest). A deformed configuration relaxes on the refined mesh
    first (cached in ``free`` by configuration), as the generator does on its own mesh."""
    import time

    pr = solver.problem
    x_s = scene.subspace.deform(sample["q"])
    load, d0 = cold_press(sample, normals, step)
    f_free, t_free = None, None
    if d0 is not None:
        ci = int(sample.get("config_index", -1))
        if ci not in free:
            t0 = time.perf_counter()
            rf = solver.free_relaxation(x_s, collider)
            if not (rf.converged and np.all(np.isfinite(rf.d))):
                raise DataError(f"sample {sample.get('index')}: the free relaxation on the "
                                f"refined mesh did not converge (residual {rf.residual:.3g})")
            free[ci], t_free = rf.d, time.perf_counter() - t0
        f_free = free[ci]
    res = solver.solve(x_s, collider, load, f_free)
    d = pr.restrict(res.d) - (0.0 if f_free is None else pr.restrict(f_free))
    return d, res, t_free


def stored_displacement(sample: dict) -> np.ndarray:
    """(n, 3) world d of a stored sample's solve (its contact part plus r_free, if stored)."""
    r = np.asarray(sample["r"], np.float64)
    if "r_free" in sample:
        r = r + np.asarray(sample["r_free"], np.float64)
    return r @ np.asarray(sample["R"], np.float64).T


def press_text(step: float | None) -> str:
    """How the held-out targets were solved, for the report."""
    if step is None:
        return "each depth solved in one load step from rest"
    return (f"each depth reached by a quasi-static press from first touch in steps of at "
            f"most {step * 1e3:g} mm")


def check_press_step(held_dir: Path, meta: dict, es) -> None:
    """Refuse a stored held-out set solved another way than ``es`` asks (DataError)."""
    have, want = heldout_press_step(meta), es.heldout_press_step
    if (have is None) != (want is None) or (have is not None and abs(have - want) > 1e-12):
        fix = "0" if have is None else f"{have:g}"
        raise DataError(f"{held_dir}: held-out set solved with {press_text(have)}; the "
                        f"report asks for {press_text(want)}: pass --heldout-press-step {fix} "
                        f"to score it, or another --heldout directory")


def _spread(row, n_cand: int, n: int, start: int) -> np.ndarray:
    """n candidates by greedy furthest-point selection from ``start``; row(j) -> (N,)."""
    if not 1 <= n <= n_cand:
        raise ConfigError(f"held-out plan: expected 1 <= {n} <= {n_cand} candidates")
    return sampling.furthest_point_indices(row, n, start)


plan_tasks = datagen.plan_tasks  # one task layout for training and held-out plans


def heldout_plan(scene, collider_name: str, train_plan: dict,
                 settings: datagen.GenerateSettings) -> dict:
    """A generator plan (datagen.build_plan's layout) whose configurations, locations and
    rotations are all off the training plan's (see the module docstring)."""
    collider = scene.colliders[collider_name]
    max_depth = float(train_plan["max_depth"])
    rng_cand, rng_rot, rng_depth, rng_pick = (
        np.random.default_rng(s) for s in np.random.SeedSequence(settings.seed).spawn(4))
    sub, X, faces = scene.subspace, scene.mesh.nodes, scene.mesh.faces
    region = sampling.contact_region(X, faces, scene.fixed_nodes, settings.region_min_z_fraction,
                                     settings.region_box)
    # configurations: fresh candidates, none equal to a training one, a seeded random
    # choice among them (typical states of the interactions, between the training extremes)
    Qt = np.atleast_2d(np.asarray(train_plan["configurations"], np.float64))
    if scene.skeleton is not None:
        Q = cfgs.skeleton_candidates(scene, settings.candidates, rng_cand)
    else:
        Q = cfgs.pushing_candidates(scene, collider, max_depth, settings.candidates, rng_cand,
                                    region=region)
    D = sampling.configuration_distances(sub, np.vstack([Qt, Q]))
    nt = len(Qt)
    d_train = D[nt:, :nt].min(axis=1)
    ok = np.flatnonzero(d_train > 1e-6 * max(float(D.max()), 1e-30))
    if len(ok) < settings.configurations:
        raise ConfigError(f"held-out plan: {settings.configurations} configurations wanted, "
                          f"only {len(ok)} candidates differ from the training ones")
    ci = np.sort(rng_pick.choice(ok, settings.configurations, replace=False))
    # contact locations: surface nodes that are not training locations, spread by
    # geodesic FPS from a random start (distributed like the training ones)
    train_nodes = np.asarray(train_plan["contact_nodes"], np.int64)
    cand = np.setdiff1d(np.flatnonzero(region), train_nodes)
    G = sampling.surface_graph(X, faces)
    li = _spread(lambda j: sampling.geodesic_distances(G, [cand[j]])[0, cand], len(cand),
                 settings.locations, int(rng_pick.integers(len(cand))))
    nodes = cand[li]
    loc_gap = float(sampling.geodesic_distances(G, train_nodes).min(axis=0)[nodes].min())
    # rotations: fresh uniform candidates (no identity), spread by FPS on SO(3)
    Rt = np.asarray(train_plan["rotations"], np.float64).reshape(-1, 3, 3)
    C = sampling.random_rotations(settings.rotation_candidates, rng_rot)
    ri = _spread(lambda j: sampling.rotation_distances(C[j:j + 1], C)[0], len(C),
                 settings.rotations, int(rng_pick.integers(len(C))))
    Rs = C[ri]
    rot_gap = float(sampling.rotation_distances(Rs, Rt).min())
    tasks = plan_tasks(scene, collider, Q[ci], nodes, Rs, max_depth, settings, rng_depth, ci)
    return {"format": datagen.PLAN_FORMAT,
            "request": datagen._request(scene, collider_name, settings),  # noqa: SLF001
            "max_depth": max_depth, "configuration_candidates": int(len(Q)),
            "configuration_candidate_indices": ci.tolist(), "configuration_seconds": 0.0,
            "configurations": Q[ci].tolist(), "contact_nodes": nodes.tolist(),
            "rotations": Rs.reshape(-1, 9).tolist(), "tasks": tasks,
            "n_samples": len(tasks) * settings.depths,
            "heldout": {"min_configuration_distance": float(d_train[ci].min()),
                        "training_configuration_spacing": float(
                            D[:nt, :nt][~np.eye(nt, dtype=bool)].min()) if nt > 1 else None,
                        "min_location_geodesic_m": loc_gap, "min_rotation_angle_rad": rot_gap}}


def make_heldout(scene, collider_name: str, train_dir: Path, out: Path, es,
                 log=print) -> SampleSet:
    """Plan (once) and solve the held-out samples into ``out``; resumes like the generator."""
    train_plan = json.loads((Path(train_dir) / "plan.json").read_text())
    if train_plan["request"]["scene_digest"] != scene.digest():
        raise DataError(f"{train_dir}: plan made for scene digest "
                        f"{train_plan['request']['scene_digest']}, scene has {scene.digest()}")
    settings = heldout_settings(train_plan, es)
    out = Path(out)
    if (out / "meta.json").is_file():
        check_press_step(out, json.loads((out / "meta.json").read_text()), es)
    if es.heldout_mode == "spread" and not (out / "plan.json").is_file():
        out.mkdir(parents=True, exist_ok=True)
        datagen._write_json(out / "plan.json",  # noqa: SLF001 - generate() resumes from it
                            heldout_plan(scene, collider_name, train_plan, settings))
    datagen.generate(scene.name, collider_name, out, scene.variant, settings,
                     progress=es.progress, log=log)
    return SampleSet(out)


def heldout_gaps(scene, train_plan: dict, held_plan: dict) -> dict:
    """How far the held-out plan lies from the training plan: the smallest configuration
    distance (normalised features, Section 4.2; with the training set's own smallest
    spacing for scale), geodesic location distance [m] and rotation angle [rad]."""
    Qt = np.atleast_2d(np.asarray(train_plan["configurations"], np.float64))
    Qh = np.atleast_2d(np.asarray(held_plan["configurations"], np.float64))
    out = {}
    try:
        D = sampling.configuration_distances(scene.subspace, np.vstack([Qt, Qh]))
        nt = len(Qt)
        out["min_configuration_distance"] = float(D[nt:, :nt].min())
        out["training_configuration_spacing"] = (
            float(D[:nt, :nt][~np.eye(nt, dtype=bool)].min()) if nt > 1 else None)
    except ConfigError:  # no handle graph: no configuration distance
        pass
    G = sampling.surface_graph(scene.mesh.nodes, scene.mesh.faces)
    dl = sampling.geodesic_distances(G, np.asarray(train_plan["contact_nodes"], np.int64))
    held_nodes = np.asarray(held_plan["contact_nodes"], np.int64)
    out["min_location_geodesic_m"] = float(dl.min(axis=0)[held_nodes].min())
    out["min_rotation_angle_rad"] = float(sampling.rotation_distances(
        np.asarray(held_plan["rotations"]).reshape(-1, 3, 3),
        np.asarray(train_plan["rotations"]).reshape(-1, 3, 3)).min())
    return out


def seen_configurations(scene, train_plan: dict, held_plan: dict, tol: float = 1e-6) -> np.ndarray:
    """(c,) bool per held-out configuration: equal to a training one (rigid-free distance at
    most tol x the largest distance). A candidate pool can hold duplicates (a push that
    never moved the object repeats the rest state), so a held-out pick can repeat one."""
    Qt = np.atleast_2d(np.asarray(train_plan["configurations"], np.float64))
    Qh = np.atleast_2d(np.asarray(held_plan["configurations"], np.float64))
    try:
        D = sampling.configuration_distances(scene.subspace, np.vstack([Qt, Qh]))[len(Qt):, :len(Qt)]
        scale = max(float(D.max()), 1e-300)
    except ConfigError:  # no handle graph: compare the states themselves
        D = np.linalg.norm(Qh[:, None] - Qt[None], axis=2)
        scale = max(float(np.abs(Qt).max()), 1e-300)
    return D.min(axis=1) <= tol * scale
