"""Training-sample generation (paper Sections 4.2 and 4.3): plan, solve, write.

A run has two stages that meet through DIR/plan.json:

1. The plan (deterministic given the settings and the seed): object configurations
   (candidates from subspace pushes, or joint poses, then furthest-point selection),
   contact nodes (geodesic FPS on the rest surface), collider rotations (FPS on SO(3))
   and, per (configuration, location, rotation) "task", an increasing noisy depth
   sequence with the collider pose of every depth. Sample index = task * depths + m.
2. The solves: each task's depths in order with the null-space FEM, each warm-started
   from the previous depth (``NullSpaceSolver.solve`` with d0, what ``solve_sequence``
   does, but each sample is written as soon as it is solved). Tasks run on ``jobs``
   processes (spawned, one BLAS thread each, each builds the scene once).

Resuming: a sample whose .npz exists is never redone (files are written atomically);
a task interrupted part-way restarts from its last written depth (warm start d = R r).
Solves that fail, or do not converge, are recorded in DIR/failed.jsonl with the reason
(a non-converged but finite solution is still written, with converged = False);
failed samples without a file are skipped on resume unless ``retry_failed``.
"""
from __future__ import annotations

import copy
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import from_dict, read_yaml, to_dict
from .errors import ConfigError, DataError, SceneError, SolverError
from .field import configurations as cfgs
from .field import sampling
from .field.data import append_failed, sample_path, write_meta, write_sample

PLAN_FORMAT = 1
CONFIG_FILE = "generate.yaml"


@dataclass
class GenerateSettings:
    """What to sample (Section 4.2); see config/generate.yaml."""

    configurations: int = 4  # object configurations (FPS among candidates; 1: the rest state)
    locations: int = 16  # contact nodes (geodesic FPS)
    rotations: int = 4  # collider rotations (FPS on SO(3), the identity first)
    depths: int = 4  # depths per (configuration, location, rotation), evenly spaced
    max_depth: float | None = None  # [m]; None: the scene's max_depth for the collider
    depth_noise: float = 0.3  # uniform noise, fraction of the depth spacing
    rotation_candidates: int = 2000
    region_min_z_fraction: float = 0.0  # contact only above this share of the height
    region_box: list | None = None  # [[x0,y0,z0],[x1,y1,z1]] rest frame: contact only inside
    normal_smoothing: int = 2  # rounds of vertex-normal averaging (staircase surfaces)
    # Held-out sets: skip the first k furthest-point picks (those of a training set made
    # with the same seed), so the picks are the ones furthest from the training data.
    skip_configurations: int = 0
    skip_locations: int = 0
    skip_rotations: int = 0
    seed: int = 0
    jobs: int = 1  # worker processes (does not change the plan or the results)
    candidates: cfgs.CandidateSettings = field(default_factory=cfgs.CandidateSettings)
    solver: dict[str, Any] = field(default_factory=dict)  # SolverSettings overrides
    # Learn only what contact adds: a deformed configuration x_s(q) relaxes in the null
    # space even with no collider (d_free, pose-driven, not local). Each configuration is
    # solved once without contact; samples store r = R^T (d - d_free) and r_free = R^T d_free.
    # (Our choice; the paper's Sec. 4.3 text does not separate the two.)
    subtract_free: bool = True
    # Reach each depth by a quasi-static press: from the previous depth of its task (or
    # from first touch), in load steps of at most this depth [m]. None: one step per depth
    # (the shipped data sets; the solver's own load_steps then applies). A depth solved in
    # one step can settle in an equilibrium that no press reaches: on the full jelly,
    # one-step presses of 16 mm differ from the 8-step press by 55-79% of |d|; of the
    # shipped sets, 7% (jelly), 12% (duck + sphere) and 58% (hand + cube) of the samples
    # move when pressed (docs/STATUS.md, session 9).
    press_step: float | None = None
    # The ground truth resolved at the contact: each task solved on the simulation mesh
    # refined once (1:8) in the tets within this distance [m] of its contact node, the
    # others kept (hanging nodes; fem/refine.py LocalRefinedSolver), read at the simulation
    # nodes, with the null-space constraint U^T d = 0 there. None: the simulation mesh.
    # Where a collider's contact patch spans a tet or two (the duck's 8 mm fingertip on
    # its 8.5 mm surface edges) the simulation mesh's answer is far from converged
    # (docs/STATUS.md, sessions 17 and 21).
    refine_radius: float | None = None

    def __post_init__(self) -> None:
        if self.press_step is not None and not float(self.press_step) > 0:
            raise ConfigError(f"GenerateSettings.press_step: expected a depth > 0 [m] or null, "
                              f"found {self.press_step!r}")
        if self.refine_radius is not None and not float(self.refine_radius) > 0:
            raise ConfigError(f"GenerateSettings.refine_radius: expected a distance > 0 [m] or "
                              f"null, found {self.refine_radius!r}")
        try:
            friction = float(solver_settings(self).friction)
        except SolverError as e:
            raise ConfigError(f"GenerateSettings.solver: {e}") from e
        if friction > 0 and self.press_step is None:
            # a frictional target is that of a press that follows the collider in steps
            # (fem/solver.py _solve_path), not of a depth reached in one step
            raise ConfigError("GenerateSettings: solver.friction > 0 needs press_step (each "
                              "depth reached by a press in load steps)")
        lag_keys = sorted({"friction_lags", "friction_lag_slip"} & set(self.solver or {}))
        if friction == 0 and lag_keys:
            raise ConfigError(f"GenerateSettings.solver: {', '.join(lag_keys)} set without "
                              "friction (expected solver.friction > 0 with them)")


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_settings(scene: str, variant: str, overrides: dict | None = None,
                  config: str | Path = CONFIG_FILE) -> GenerateSettings:
    """defaults <- scene section <- scene.variants[variant] <- overrides (None values skipped)."""
    data = read_yaml(config)
    merged = dict(data.get("defaults", {}))
    sec = dict(data.get(scene, {}))
    variants = sec.pop("variants", {}) or {}
    merged = _merge(_merge(merged, sec), variants.get(variant, {}) or {})
    merged = _merge(merged, {k: v for k, v in (overrides or {}).items() if v is not None})
    return from_dict(GenerateSettings, merged, f"{Path(config).name}:{scene}.{variant}")


def solver_settings(settings: GenerateSettings):
    from .fem.solver import SolverSettings

    return from_dict(SolverSettings, dict(settings.solver), "generate.solver")


# ---- the plan ----------------------------------------------------------------------------------
def _request(scene, collider_name: str, settings: GenerateSettings) -> dict:
    s = to_dict(settings)
    s.pop("jobs")
    for k in ("press_step", "refine_radius"):
        if s.get(k) is None:
            s.pop(k, None)  # plans made before the setting existed still resume
    return {"scene": scene.name, "variant": scene.variant, "collider": collider_name,
            "scene_digest": scene.digest(), "settings": s}


def plan_tasks(scene, collider, Q: np.ndarray, nodes: np.ndarray, Rs: np.ndarray,
               max_depth: float, settings, rng: np.random.Generator,
               candidate_index=None) -> list[dict]:
    """Tasks (the plan layout) for configurations Q (c, D), contact nodes (l,),
    rotations Rs (k, 3, 3): each an increasing noisy depth sequence with its collider poses.
    candidate_index: (c,) index of each configuration among its candidates."""
    M, tasks, faces = settings.depths, [], scene.mesh.faces
    cand = range(len(Q)) if candidate_index is None else candidate_index
    for c, (q, qi) in enumerate(zip(Q, cand)):
        xs = scene.subspace.deform(q)
        nrm = sampling.vertex_normals(xs, faces, settings.normal_smoothing)
        for k_loc, node in enumerate(nodes):
            for k_rot, R in enumerate(Rs):
                t = len(tasks)
                depths = sampling.depth_schedule(max_depth, M, settings.depth_noise, rng)
                trans = [sampling.place_collider(collider, R, xs[node], nrm[node], d).t
                         for d in depths]
                tasks.append({"task": t, "config_index": c, "candidate_index": int(qi),
                              "location_index": k_loc,
                              "contact_node": int(node), "rotation_index": k_rot,
                              "point": xs[node].tolist(), "normal": nrm[node].tolist(),
                              "depths": depths.tolist(), "translations": np.asarray(trans).tolist(),
                              "samples": list(range(t * M, (t + 1) * M))})
    return tasks


def build_plan(scene, collider_name: str, settings: GenerateSettings) -> dict:
    """The sample plan as plain data (saved as DIR/plan.json)."""
    if collider_name not in scene.colliders:
        raise SceneError(f"scene {scene.name!r} has no collider {collider_name!r}; expected one "
                         f"of {sorted(scene.colliders)}")
    collider = scene.colliders[collider_name]
    max_depth = settings.max_depth if settings.max_depth is not None else \
        scene.max_depth.get(collider_name)
    if max_depth is None or max_depth <= 0:
        raise ConfigError(f"no max_depth for collider {collider_name!r}: set it in scenes.yaml "
                          f"or generate.yaml (found {max_depth!r})")
    rng_cand, rng_rot, rng_depth = (np.random.default_rng(s) for s in
                                    np.random.SeedSequence(settings.seed).spawn(3))
    mesh, sub = scene.mesh, scene.subspace
    X, faces = mesh.nodes, mesh.faces
    region = sampling.contact_region(X, faces, scene.fixed_nodes, settings.region_min_z_fraction,
                                     settings.region_box)
    t0 = time.perf_counter()
    if scene.skeleton is not None:
        Q = cfgs.skeleton_candidates(scene, settings.candidates, rng_cand)
    elif settings.configurations + settings.skip_configurations > 1:
        Q = cfgs.pushing_candidates(scene, collider, max_depth, settings.candidates, rng_cand,
                                    region=region)
    else:
        Q = sub.rest_state()[None]
    n_c, k_c = settings.configurations, settings.skip_configurations
    if n_c + k_c > len(Q):
        raise ConfigError(f"asked for {n_c} configurations (after skipping {k_c}) but only "
                          f"{len(Q)} candidates exist (raise candidates.paths / steps)")
    ci = sampling.select_configurations(sub, Q, n_c + k_c)[k_c:] if len(Q) > 1 \
        else np.zeros(1, np.int64)
    t_conf = time.perf_counter() - t0
    k_l, k_r = settings.skip_locations, settings.skip_rotations
    nodes = sampling.select_contact_nodes(X, faces, settings.locations + k_l, region=region)[k_l:]
    Rs = sampling.select_rotations(settings.rotations + k_r, rng_rot,
                                   settings.rotation_candidates)[k_r:]
    M = settings.depths
    tasks = plan_tasks(scene, collider, Q[ci], nodes, Rs, max_depth, settings, rng_depth, ci)
    return {"format": PLAN_FORMAT, "request": _request(scene, collider_name, settings),
            "max_depth": float(max_depth), "configuration_candidates": int(len(Q)),
            "configuration_candidate_indices": ci.tolist(), "configuration_seconds": t_conf,
            "configurations": Q[ci].tolist(), "contact_nodes": nodes.tolist(),
            "rotations": Rs.reshape(-1, 9).tolist(), "tasks": tasks,
            "n_samples": len(tasks) * M}


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


def load_or_build_plan(out: Path, scene, collider_name: str, settings: GenerateSettings) -> dict:
    """DIR/plan.json if it exists and was made for the same request, else a new plan."""
    path = out / "plan.json"
    req = json.loads(json.dumps(_request(scene, collider_name, settings)))
    if path.is_file():
        plan = json.loads(path.read_text())
        if plan.get("request") != req:
            old = plan.get("request", {})
            diff = sorted(k for k in set(old) | set(req) if old.get(k) != req.get(k))
            if "settings" in diff:
                so, sn = old.get("settings", {}), req["settings"]
                diff += [f"settings.{k}" for k in sorted(set(so) | set(sn))
                         if so.get(k) != sn.get(k)]
            raise DataError(f"{path}: made for another request (differs in {diff}); expected "
                            f"{ {k: req[k] for k in diff if k in req} }, found "
                            f"{ {k: old.get(k) for k in diff if k in old} }; use a new --out")
        return plan
    plan = build_plan(scene, collider_name, settings)
    out.mkdir(parents=True, exist_ok=True)
    _write_json(path, plan)
    return plan


# ---- the solves ------------------------------------------------------------------------------
_STATE: dict[str, Any] = {}


def _init_worker(scene_name: str, variant: str, collider_name: str, solver_dict: dict,
                 out: str, subtract_free: bool = False, press_step: float | None = None,
                 refine_radius: float | None = None) -> None:
    """Per process: build the scene and the solver once (with ``refine_radius``, the
    solver is built per task, around its contact node: ``solver_for``)."""
    from .fem.solver import SolverSettings
    from .scenes import build_scene

    scene = build_scene(scene_name, variant)
    settings = from_dict(SolverSettings, dict(solver_dict), "generate.solver")
    _STATE.update(scene=scene, collider=scene.colliders[collider_name], out=Path(out),
                  subtract_free=bool(subtract_free), free={}, press_step=press_step,
                  refine_radius=refine_radius,
                  solver=solver_for(scene, refine_radius, settings))


def solver_for(scene, refine_radius: float | None, settings):
    """The solver of a sample set's samples, as a function of a sample's contact node: one
    null-space solver on the simulation mesh for every sample (``refine_radius`` None), or
    a new one per call on that mesh refined once within ``refine_radius`` of the contact
    node's rest position (``GenerateSettings.refine_radius``)."""
    from .fem.refine import LocalRefinedSolver, tets_near
    from .fem.solver import NullSpaceSolver

    if refine_radius is None:
        solver = NullSpaceSolver(scene.mesh, scene.material, scene.subspace.basis,
                                 scene.fixed_nodes, settings)
        return lambda contact_node: solver
    return lambda contact_node: LocalRefinedSolver(
        scene.mesh, scene.material, scene.subspace.basis, scene.fixed_nodes,
        tets_near(scene.mesh, scene.mesh.nodes[[int(contact_node)]], float(refine_radius)),
        settings)


def _fresh_preconditioner(solver) -> None:
    """Forget a preconditioner kept from the previous task, so that a task's results do
    not depend on which tasks ran before it in this process (resume, --jobs)."""
    lin = getattr(solver, "linear", None)
    if hasattr(lin, "reset"):
        lin.reset()
    elif lin is not None and hasattr(lin, "M"):
        lin.M, lin.last_cg = None, np.inf


def _free_relaxation(config_index: int, q: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """(n, 3) null-space relaxation of x_s with no collider in reach (cached per configuration)."""
    from .fem.solver import far_pose

    cache = _STATE["free"]
    scene = _STATE["scene"]
    if np.allclose(q, scene.subspace.rest_state(), rtol=0.0, atol=1e-12):
        return np.zeros_like(xs)  # the rest state is in equilibrium (no force to relax)
    if config_index not in cache:
        collider, solver = _STATE["collider"], _STATE["solver"](None)
        res = solver.solve(xs, collider, far_pose(xs))
        if not (np.all(np.isfinite(res.d)) and res.converged):
            raise RuntimeError(f"no-contact relaxation of configuration {config_index} did not "
                               f"converge (residual {res.residual:.3g})")
        cache[config_index] = res.d
    return cache[config_index]


def _task_free_relaxation(solver, q: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """(n_all, 3) the no-contact relaxation on a task's refined mesh (its own mesh, so
    not cached per configuration)."""
    from .fem.solver import far_pose

    if np.allclose(q, _STATE["scene"].subspace.rest_state(), rtol=0.0, atol=1e-12):
        return np.zeros((solver.local.mesh.n_nodes, 3))
    res = solver.free_relaxation(xs, _STATE["collider"])
    if not (np.all(np.isfinite(res.d)) and res.converged):
        raise RuntimeError(f"no-contact relaxation on the refined mesh did not converge "
                           f"(residual {res.residual:.3g})")
    return res.d


def press_path(R: np.ndarray, t_end, normal, depth_end: float, depth_start: float,
               max_step: float | None) -> list:
    """Collider poses pressing from ``depth_start`` to ``depth_end`` along -normal in equal
    steps of at most ``max_step`` [m], ending at (R, t_end), the pose of ``depth_end``
    (``sampling.place_collider`` moves the collider by -normal per unit depth). One pose
    when ``max_step`` is None."""
    from .geometry import Pose

    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t_end = np.asarray(t_end, dtype=np.float64).reshape(3)
    if max_step is None:
        return [Pose(R, t_end)]
    if not max_step > 0:
        raise DataError(f"press_step must be > 0 [m] or null, got {max_step!r}")
    nrm = np.asarray(normal, dtype=np.float64).reshape(3)
    nrm = nrm / np.linalg.norm(nrm)
    span = max(float(depth_end) - float(depth_start), 0.0)
    n = max(1, int(np.ceil(span / max_step - 1e-9)))
    depths = float(depth_end) - span + span * np.arange(1, n + 1) / n
    return [Pose(R, t_end + (float(depth_end) - dk) * nrm) for dk in depths]


def _solve_task(job: dict, report=None) -> list[dict]:
    """Solve one task's depths m0.. in order, warm-started; write the pending ones.
    Returns one record per written or failed sample (or hands each to ``report`` as soon
    as it exists, and returns [])."""
    from .geometry import Pose

    scene, collider, out = (_STATE[k] for k in ("scene", "collider", "out"))
    radius = _STATE.get("refine_radius")
    solver = _STATE["solver"](job["contact_node"])  # refined: around this task's contact node
    _fresh_preconditioner(solver)
    q = np.asarray(job["q"])
    R = np.asarray(job["R"]).reshape(3, 3)
    xs = scene.subspace.deform(q)
    d = None if job["d0"] is None else np.asarray(job["d0"])
    if d is not None and radius is not None:
        d = solver.lift(d)  # a stored (simulation-node) warm start, on every refined node
    # the depth that the warm start d was solved at (0: first touch), and its collider pose
    # (with friction, the press from it starts stuck where that solve left the nodes)
    d_depth = 0.0 if d is None else float(job["depths"][job["m0"] - 1])
    d_pose = None if d is None else Pose(R, job["translations"][job["m0"] - 1])
    recs: list[dict] = []
    emit = recs.append if report is None else (lambda rec: report([rec]))
    d_free = np.zeros_like(xs) if radius is None else np.zeros((solver.local.mesh.n_nodes, 3))
    if _STATE.get("subtract_free"):
        _fresh_preconditioner(solver)
        try:
            d_free = (_free_relaxation(int(job["config_index"]), q, xs) if radius is None
                      else _task_free_relaxation(solver, q, xs))
        except Exception as e:  # noqa: BLE001 - every sample of the task is recorded failed
            for m in job["pending"]:
                emit({"index": job["samples"][m], "task": job["task"],
                      "depth": job["depths"][m], "status": "failed",
                      "reason": f"{type(e).__name__}: {e}"})
            return recs
        _fresh_preconditioner(solver)
        d = d_free if d is None else d + d_free  # stored warm starts are contact-only
    n_sim = scene.mesh.n_nodes  # a refined mesh's first nodes are the simulation nodes
    for m in range(job["m0"], job["m_end"]):
        idx = job["samples"][m]
        pose = Pose(R, job["translations"][m])
        path = press_path(R, pose.t, job["normal"], job["depths"][m], d_depth,
                          _STATE.get("press_step"))
        rec = {"index": idx, "task": job["task"], "depth": job["depths"][m]}
        try:
            res = solver.solve(xs, collider, path[0] if len(path) == 1 else path, d,
                               d0_pose=d_pose)
            ok = np.all(np.isfinite(res.d)) and np.isfinite(res.residual)
        except Exception as e:  # noqa: BLE001 - recorded in failed.jsonl, never dropped
            res, ok, rec["reason"] = None, False, f"{type(e).__name__}: {e}"
        if not ok:
            rec.setdefault("reason", "non-finite solution")
            rec["status"] = "failed"
            d, d_depth, d_pose = None, 0.0, None  # next depth starts cold
            if m in job["pending"]:
                emit(rec)
            continue
        d, d_depth, d_pose = res.d, float(job["depths"][m]), pose
        if m in job["pending"]:
            write_sample(out, idx, q=q, R=R, t=pose.t, depth=job["depths"][m],
                         contact_node=job["contact_node"], config_index=job["config_index"],
                         rotation_index=job["rotation_index"],
                         location_index=job["location_index"],
                         task=job["task"], candidate_index=job["candidate_index"],
                         # r_i = R^T (d_i - d_free,i), collider frame, at the simulation nodes
                         r=(res.d - d_free)[:n_sim] @ R,
                         r_free=(d_free[:n_sim] @ R).astype(np.float32),
                         converged=bool(res.converged), iterations=int(res.iterations),
                         residual=float(res.residual), seconds=float(res.seconds),
                         force=res.force, max_penetration=float(res.max_penetration),
                         cg_iterations=int(res.cg_iterations),
                         press_steps=len(path))  # load steps from the previous depth
            rec.update(status="ok" if res.converged else "not_converged",
                       seconds=float(res.seconds), iterations=int(res.iterations),
                       residual=float(res.residual))
            if not res.converged:
                rec["reason"] = (f"not converged after {res.iterations} Newton iterations "
                                 f"(residual {res.residual:.3g})")
            emit(rec)
    return recs


def _failed_indices(out: Path) -> set[int]:
    p = out / "failed.jsonl"
    if not p.is_file():
        return set()
    recs = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return {int(r["index"]) for r in recs if r.get("status", "failed") == "failed"}


def _drop_failed_records(out: Path, indices: set[int]) -> None:
    p = out / "failed.jsonl"
    if not p.is_file() or not indices:
        return
    keep = [line for line in p.read_text().splitlines()
            if line.strip() and int(json.loads(line)["index"]) not in indices]
    _write_json_lines(p, keep)


def _write_json_lines(p: Path, lines: list[str]) -> None:
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    tmp.write_text("".join(line + "\n" for line in lines))
    os.replace(tmp, p)


def plan_jobs(plan: dict, out: Path, limit: int | None = None,
              retry_failed: bool = False) -> tuple[list[dict], dict]:
    """Pending work as one job per task (what is left of it), and counts."""
    done = {int(p.stem) for p in (out / "samples").glob("*.npz") if p.stem.isdigit()} \
        if (out / "samples").is_dir() else set()
    failed = _failed_indices(out) - done
    skip = set() if retry_failed else failed
    Q = plan["configurations"]
    Rs = plan["rotations"]
    jobs, budget, left = [], (np.inf if limit is None else int(limit)), 0
    for task in plan["tasks"]:
        pend = [m for m, i in enumerate(task["samples"]) if i not in done and i not in skip]
        take = pend[:int(min(len(pend), max(budget, 0)))]
        left += len(pend) - len(take)
        if not take:
            continue
        budget -= len(take)
        m0 = take[0]
        d0 = None
        if m0 > 0 and task["samples"][m0 - 1] in done:  # warm start from the written depth
            with np.load(sample_path(out, task["samples"][m0 - 1])) as z:
                d0 = z["r"].astype(np.float64) @ np.asarray(z["R"]).T
        jobs.append({**task, "q": Q[task["config_index"]], "R": Rs[task["rotation_index"]],
                     "m0": m0, "m_end": take[-1] + 1, "pending": take, "d0": d0})
    counts = {"planned": plan["n_samples"], "already_done": len(done),
              "skipped_failed": len(skip), "to_solve": int(sum(len(j["pending"]) for j in jobs)),
              "left_after_limit": left}
    return jobs, counts


class DirectoryLock:
    """DIR/.generate.lock holding the pid: one generation per directory at a time. A lock
    left by a killed run (its pid is gone) is taken over."""

    def __init__(self, out: Path):
        self.path = Path(out) / ".generate.lock"

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid and pid != os.getpid() and _alive(pid):
                    raise DataError(f"{self.path.parent}: being generated by process {pid} "
                                    f"(lock {self.path}); expected no other run") from None
                self.path.unlink(missing_ok=True)  # stale
                continue
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return self
        raise DataError(f"{self.path}: could not take the lock")

    def __exit__(self, *exc):
        self.path.unlink(missing_ok=True)
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def generate(scene_name: str, collider_name: str, out: str | Path, variant: str = "full",
             settings: GenerateSettings | None = None, limit: int | None = None,
             retry_failed: bool = False, progress: bool = True, log=print) -> dict:
    """Plan (or reload the plan of) DIR and solve what is missing. Returns the summary:
    planned, already_done, skipped_failed, to_solve, left_after_limit, ok, not_converged,
    failed, interrupted, wall_seconds, solve_seconds_mean / _total, configuration_seconds."""
    from .scenes import build_scene

    out = Path(out)
    settings = settings or load_settings(scene_name, variant)
    t0 = time.perf_counter()
    scene = build_scene(scene_name, variant)
    with DirectoryLock(out):
        return _generate(scene, collider_name, out, settings, limit, retry_failed, progress,
                         log, t0)


def _generate(scene, collider_name, out, settings, limit, retry_failed, progress, log, t0):
    from tqdm import tqdm

    for tmp in (out / "samples").glob(".*.tmp*"):  # left by a killed run (never complete)
        tmp.unlink()
    plan = load_or_build_plan(out, scene, collider_name, settings)
    solver = solver_settings(settings)
    write_meta(out, {
        "scene": scene.name, "variant": scene.variant, "scene_digest": scene.digest(),
        "collider": collider_name, "collider_params": scene.colliders[collider_name].params(),
        "material": to_dict(scene.material),
        "subspace": {"n_handles": scene.subspace.n_handles, "n_dof": scene.subspace.n_dof},
        "sampling": {**plan["request"]["settings"], "max_depth": plan["max_depth"],
                     "n_samples": plan["n_samples"],
                     "configuration_candidates": plan["configuration_candidates"]},
        "solver": to_dict(solver), "plan": "plan.json"})
    if retry_failed:
        _drop_failed_records(out, _failed_indices(out))
    jobs, counts = plan_jobs(plan, out, limit, retry_failed)
    log(f"{scene.name}/{scene.variant} + {collider_name}: {counts['planned']} samples planned, "
        f"{counts['already_done']} done, {counts['to_solve']} to solve on {settings.jobs} job(s)")
    stats = {"ok": 0, "not_converged": 0, "failed": 0}
    secs: list[float] = []
    interrupted = False
    bar = tqdm(total=counts["to_solve"], unit="sample", disable=not progress, file=sys.stderr)

    def consume(recs):
        for r in recs:
            stats[r["status"]] += 1
            if "seconds" in r:
                secs.append(r["seconds"])
            if r["status"] != "ok":
                append_failed(out, r["index"], r["reason"], **{k: v for k, v in r.items()
                                                               if k not in ("index", "reason")})
        bar.update(len(recs))

    init = (scene.name, scene.variant, collider_name, dict(settings.solver), str(out),
            settings.subtract_free, settings.press_step, settings.refine_radius)
    try:
        if settings.jobs <= 1 or len(jobs) <= 1:
            _init_worker(*init)
            for j in jobs:
                _solve_task(j, report=consume)  # the bar moves per sample
        else:
            for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ[k] = "1"  # inherited by the spawned workers before numpy loads
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(settings.jobs, len(jobs)), _init_worker, init) as pool:
                for recs in pool.imap_unordered(_solve_task, jobs):
                    consume(recs)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    summary = {**counts, **stats, "interrupted": interrupted, "wall_seconds": wall,
               "solve_seconds_mean": float(np.mean(secs)) if secs else None,
               "solve_seconds_total": float(np.sum(secs)),
               "configuration_seconds": plan.get("configuration_seconds"), "out": str(out)}
    done_now = stats["ok"] + stats["not_converged"]
    log(f"solved {done_now} ({stats['not_converged']} not converged), {stats['failed']} failed"
        f"{' [interrupted]' if interrupted else ''}; {wall:.1f} s wall"
        + (f", {summary['solve_seconds_mean']:.2f} s per solve" if secs else "")
        + (f"; see {out / 'failed.jsonl'}" if stats["failed"] or stats["not_converged"] else ""))
    return summary
