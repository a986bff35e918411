"""The speed-against-error report (issue 3, section 4): every method on held-out samples.

Held-out samples (``make_heldout``) are solved by the same generator and null-space FEM as
the training data (datagen.py), from a plan that keeps them off the training set:

- object configurations: candidates from a fresh seed (subspace pushes, or joint poses),
  those that coincide with a training configuration removed, then a seeded random choice
  among the rest (training keeps the furthest-point extremes, Section 4.2; a random pick
  is a typical state of the same interactions);
- contact locations: surface nodes that are not training locations, spread over the
  contact region by geodesic furthest-point selection from a random start;
- collider rotations: fresh uniform rotations (the identity, training's first, excluded),
  spread by furthest-point selection on SO(3);
- depths: the same schedule, another noise draw.

Methods (one interface: ``fn(sample) -> (x_s (n,3), u (n,3))`` world frame, all tet nodes):
contact_centric (the checkpoint), dense (Eq. 3, no W(X)), object_space (Romero et al. 2021),
subspace_only (u = 0) and full_fem (the ground truth u_gt = R r, its recorded solve time).
Per held-out sample: relative error ||u - u_gt|| / ||u_gt|| over nodes, the largest nodal
error, and the penetration left at the surface nodes (most negative sdf of x_s + u).
Time per evaluation: x = x_s + u at every node from (q, collider pose), one thread,
median over the held-out samples, measured here for every method one after the other.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from . import datagen, render
from .config import from_dict, read_yaml
from .errors import ConfigError, DataError
from .field import configurations as cfgs
from .field import sampling
from .field.data import SampleSet
from .geometry import Pose

METHODS = ("contact_centric", "object_space", "dense", "subspace_only", "full_fem")
REQUIRED = ("relative_error_mean", "relative_error_p95", "max_error_mm", "ms_per_eval")


@dataclass
class EvalSettings:
    """What the report samples and trains (recorded in report.json)."""

    quick: bool = False
    heldout_configurations: int = 3
    heldout_locations: int = 4
    heldout_rotations: int = 2
    heldout_depths: int = 2
    seed_offset: int = 1000  # held-out plan seed = training seed + this
    epochs: int = 150  # baselines and sweeps trained here (quick settings)
    patience: int = 20
    widths: tuple[int, ...] = (16, 32, 128)  # extra contact-centric sizes (not --quick)
    configuration_counts: tuple[int, ...] = (1, 2, 4, 8)
    render_samples: int = 3
    jobs: int = 1
    seed: int = 0
    progress: bool = True

    @classmethod
    def quick_settings(cls, **over) -> "EvalSettings":
        base = dict(quick=True, heldout_configurations=2, heldout_locations=2,
                    heldout_rotations=1, heldout_depths=2, epochs=40, patience=10, widths=(),
                    render_samples=2)
        return cls(**{**base, **over})


# ---- held-out samples ----------------------------------------------------------------------
def heldout_settings(train_plan: dict, es: EvalSettings) -> datagen.GenerateSettings:
    """The training request's settings with the held-out counts and another seed."""
    s = dict(train_plan["request"]["settings"])
    base = from_dict(datagen.GenerateSettings, s, "plan.json:request.settings")
    return dataclasses.replace(
        base, configurations=es.heldout_configurations, locations=es.heldout_locations,
        rotations=es.heldout_rotations, depths=es.heldout_depths,
        seed=int(base.seed) + es.seed_offset, max_depth=float(train_plan["max_depth"]),
        jobs=es.jobs)


def _spread(row, n_cand: int, n: int, start: int) -> np.ndarray:
    """n candidates by greedy furthest-point selection from ``start``; row(j) -> (N,)."""
    if not 1 <= n <= n_cand:
        raise ConfigError(f"held-out plan: expected 1 <= {n} <= {n_cand} candidates")
    return sampling.furthest_point_indices(row, n, start)


def heldout_plan(scene, collider_name: str, train_plan: dict,
                 settings: datagen.GenerateSettings) -> dict:
    """A generator plan (datagen.build_plan's layout) whose configurations, locations and
    rotations are all off the training plan's (see the module docstring)."""
    collider = scene.colliders[collider_name]
    max_depth = float(train_plan["max_depth"])
    rng_cand, rng_rot, rng_depth, rng_pick = (
        np.random.default_rng(s) for s in np.random.SeedSequence(settings.seed).spawn(4))
    sub, X, faces = scene.subspace, scene.mesh.nodes, scene.mesh.faces
    region = sampling.contact_region(X, faces, scene.fixed_nodes, settings.region_min_z_fraction)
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
    M, tasks = settings.depths, []
    for c, qi in enumerate(ci):  # same task layout as datagen.build_plan
        xs = sub.deform(Q[qi])
        nrm = sampling.vertex_normals(xs, faces, settings.normal_smoothing)
        for k_loc, node in enumerate(nodes):
            for k_rot, R in enumerate(Rs):
                t = len(tasks)
                depths = sampling.depth_schedule(max_depth, M, settings.depth_noise, rng_depth)
                trans = [sampling.place_collider(collider, R, xs[node], nrm[node], d).t for d in depths]
                tasks.append({"task": t, "config_index": c, "location_index": k_loc,
                              "contact_node": int(node), "rotation_index": k_rot,
                              "point": xs[node].tolist(), "normal": nrm[node].tolist(),
                              "depths": depths.tolist(), "translations": np.asarray(trans).tolist(),
                              "samples": list(range(t * M, (t + 1) * M))})
    return {"format": datagen.PLAN_FORMAT,
            "request": datagen._request(scene, collider_name, settings),  # noqa: SLF001
            "max_depth": max_depth, "configuration_candidates": int(len(Q)),
            "configuration_candidate_indices": ci.tolist(), "configuration_seconds": 0.0,
            "configurations": Q[ci].tolist(), "contact_nodes": nodes.tolist(),
            "rotations": Rs.reshape(-1, 9).tolist(), "tasks": tasks, "n_samples": len(tasks) * M,
            "heldout": {"min_configuration_distance": float(d_train[ci].min()),
                        "training_configuration_spacing": float(
                            D[:nt, :nt][~np.eye(nt, dtype=bool)].min()) if nt > 1 else None,
                        "min_location_geodesic_m": loc_gap, "min_rotation_angle_rad": rot_gap}}


def make_heldout(scene, collider_name: str, train_dir: Path, out: Path, es: EvalSettings,
                 log=print) -> SampleSet:
    """Plan (once) and solve the held-out samples into ``out``; resumes like the generator."""
    train_plan = json.loads((Path(train_dir) / "plan.json").read_text())
    if train_plan["request"]["scene_digest"] != scene.digest():
        raise DataError(f"{train_dir}: plan made for scene digest "
                        f"{train_plan['request']['scene_digest']}, scene has {scene.digest()}")
    settings = heldout_settings(train_plan, es)
    out = Path(out)
    if not (out / "plan.json").is_file():
        out.mkdir(parents=True, exist_ok=True)
        datagen._write_json(out / "plan.json",  # noqa: SLF001 - generate() resumes from it
                            heldout_plan(scene, collider_name, train_plan, settings))
    datagen.generate(scene.name, collider_name, out, scene.variant, settings,
                     progress=es.progress, log=log)
    return SampleSet(out)


# ---- methods --------------------------------------------------------------------------------
class _Field:
    """A FieldRuntime as the runtime uses it: evaluated only at the nodes within its reach
    of the collider origin (|z| <= reach, the checkpoint's meta; u = 0 beyond: "points far
    from every collider carry u = 0"), W cast once to the runtime's dtype."""

    def __init__(self, rt, subspace):
        self.rt, self.sub = rt, subspace
        self.W = sp.csr_matrix(subspace.weights.astype(rt.dtype))
        self.reach = float(rt.reach) if rt.reach else np.inf

    def __call__(self, s):
        q, R, t = s["q"], np.asarray(s["R"]), np.asarray(s["t"])
        xs = self.sub.deform(q)
        z = (xs - t) @ R  # collider frame (Eq. 2)
        live = np.flatnonzero(np.einsum("ij,ij->i", z, z) <= self.reach ** 2)
        u = np.zeros_like(xs)
        if len(live):
            self.rt.prepare(self.sub.frames(q), R, t)
            r, _ = self.rt.evaluate(z[live], self.W[live])
            u[live] = r @ R.T
        return xs, u


class _Object:
    def __init__(self, model, subspace):
        self.m, self.sub = model, subspace

    def __call__(self, s):
        return self.sub.deform(s["q"]), self.m.predict(s)


class _Zero:
    def __init__(self, subspace):
        self.sub = subspace

    def __call__(self, s):
        xs = self.sub.deform(s["q"])
        return xs, np.zeros_like(xs)


def method_fn(predictor, subspace):
    """Evaluation function of a baselines.py predictor (FieldPredictor, ObjectSpacePCA, ...)."""
    if hasattr(predictor, "rt"):
        return _Field(predictor.rt, subspace)
    if predictor.__class__.__name__ == "SubspaceOnly":
        return _Zero(subspace)
    return _Object(predictor, subspace)


def score(fn, samples: list[dict], scene, collider, timed: bool = True) -> dict:
    """Errors (and, if timed, ms per evaluation) of one method over the held-out samples."""
    surf = scene.mesh.surface_nodes
    if timed and samples:
        fn(samples[0])  # warm-up (allocations, first-call caches)
    rel, emax, pen, ms = [], [], [], []
    for s in samples:
        t0 = time.perf_counter()
        xs, u = fn(s)
        ms.append((time.perf_counter() - t0) * 1e3)
        u_gt = np.asarray(s["r"], np.float64) @ np.asarray(s["R"]).T  # d = R r (world)
        e = np.linalg.norm(u - u_gt, axis=1)
        rel.append(float(np.sqrt((e ** 2).sum()) / np.linalg.norm(u_gt)))
        emax.append(float(e.max()))
        phi, _ = collider.sdf_world(Pose(s["R"], s["t"]), (xs + u)[surf])
        pen.append(max(0.0, -float(phi.min())))
    out = {"relative_error_mean": float(np.mean(rel)),
           "relative_error_p95": float(np.percentile(rel, 95)),
           "relative_error_median": float(np.median(rel)),
           "max_error_mm": float(np.max(emax) * 1e3),
           "penetration_mm": float(np.max(pen) * 1e3),
           "penetration_mm_mean": float(np.mean(pen) * 1e3)}
    if timed:
        out["ms_per_eval"] = float(np.median(ms))
    return out


def _train_cfg(es: EvalSettings):
    from .field.train import TrainConfig

    raw = read_yaml("train.yaml")
    tc = from_dict(TrainConfig, raw.get("train", {}), "train.yaml:train")
    return dataclasses.replace(tc, epochs=es.epochs, patience=es.patience, progress=False,
                               seed=es.seed), raw


def train_contact(samples, scene, fcfg, es: EvalSettings):
    """(FieldRuntime, metrics) of a field trained here on ``samples`` (quick settings)."""
    from .field.model import FieldRuntime
    from .field.train import train_field

    tc, _ = _train_cfg(es)
    fcfg = dataclasses.replace(fcfg, n_handles=scene.subspace.n_handles)
    res = train_field(samples, scene.mesh, scene.subspace, fcfg, tc)
    meta = {"reach": res.metrics["reach"], "max_displacement": res.metrics["max_displacement"]}
    return FieldRuntime(res.model, meta=meta), res.metrics


def train_object(samples, scene, es: EvalSettings, widths=None):
    from .field.baselines import ObjectSpaceConfig, train_object_space

    tc, raw = _train_cfg(es)
    oc = from_dict(ObjectSpaceConfig, raw.get("object_space", {}), "train.yaml:object_space")
    if widths:
        oc = dataclasses.replace(oc, widths=tuple(widths))
    return train_object_space(samples, scene.subspace, oc, tc)


# ---- the report -------------------------------------------------------------------------------
@dataclass
class Inputs:
    """What one evaluation works on (paths as given; checkpoints optional)."""

    scene: object
    collider: str
    model: Path
    train: list  # training sample dicts (the model's subset)
    train_dir: Path
    heldout: list  # converged held-out sample dicts
    heldout_dir: Path
    checkpoints: dict = field(default_factory=dict)  # method -> checkpoint path
    info: dict = field(default_factory=dict)


def _pick_render(samples: list[dict], k: int) -> list[int]:
    """Up to k held-out samples with large ||u_gt||, distinct configurations first."""
    mag = np.array([np.linalg.norm(s["r"]) for s in samples])
    order, seen, out = np.argsort(-mag), set(), []
    for rnd in range(2):
        for i in order:
            key = (int(samples[i]["config_index"]),
                   int(samples[i].get("task", samples[i]["index"])) if rnd else -1)
            if len(out) < k and i not in out and key not in seen:
                out.append(int(i))
                seen.add(key)
    return out


def render_samples(out: Path, inp: Inputs, fns: dict, k: int) -> list[str]:
    """DIR/samples_<i>.png: ground truth coloured by |u_gt|, each method by |u - u_gt| [mm]."""
    from .mesh import boundary_surface

    scene = inp.scene
    surf = scene.surface if len(scene.surface.faces) <= 30000 else boundary_surface(scene.mesh)
    col = scene.colliders[inp.collider]
    cm = col.to_trimesh()
    files = []
    for j, i in enumerate(_pick_render(inp.heldout, k)):
        s = inp.heldout[i]
        R, t = np.asarray(s["R"]), np.asarray(s["t"])
        u_gt = np.asarray(s["r"], np.float64) @ R.T
        xs = scene.subspace.deform(s["q"])
        E = surf.embed
        panels = [render.Panel("full FEM (|u| mm)", E @ (xs + u_gt), surf.faces,
                               np.linalg.norm(E @ u_gt, axis=1) * 1e3)]
        for name in ("contact_centric", "dense", "object_space", "subspace_only"):
            if name in fns:
                _, u = fns[name](s)
                panels.append(render.Panel(f"{name} (error mm)", E @ (xs + u), surf.faces,
                                           np.linalg.norm(E @ (u - u_gt), axis=1) * 1e3))
        p = xs[int(s["contact_node"])]
        nrm = t - p
        nrm /= max(np.linalg.norm(nrm), 1e-12)
        side = np.cross(nrm, [0.0, 0.0, 1.0] if abs(nrm[2]) < 0.9 else [1.0, 0.0, 0.0])
        view = nrm + 0.8 * side / np.linalg.norm(side) + 0.3 * np.array([0, 0, 1.0])
        diag = float(np.linalg.norm(np.ptp(scene.mesh.nodes, axis=0)))
        path = out / f"samples_{j}.png"
        render.comparison_figure(
            path, panels, label="mm", collider=(np.asarray(cm.vertices) @ R.T + t, cm.faces),
            view_dir=view, focus=p, focus_radius=min(0.5 * diag, 2.0 * col.radius),
            suptitle=f"held-out sample {int(s['index'])}: config {int(s['config_index'])}, "
                     f"node {int(s['contact_node'])}, depth {float(s['depth']) * 1e3:.1f} mm")
        files.append(path.name)
    return files


def evaluate(inp: Inputs, out: str | Path, es: EvalSettings, log=print) -> dict:
    """Score every method, train what is missing, write report.json / .md and the figures."""
    from .field.baselines import load_predictor

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene, col = inp.scene, inp.scene.colliders[inp.collider]
    sub = scene.subspace
    if not inp.heldout:
        raise DataError(f"{inp.heldout_dir}: no converged held-out samples to evaluate on")
    model_pred = load_predictor(inp.model, scene)
    fcfg = model_pred.rt.config
    fns, sources, trained = {"contact_centric": method_fn(model_pred, sub)}, \
        {"contact_centric": str(inp.model)}, {}
    for name in ("dense", "object_space"):
        if inp.checkpoints.get(name):
            fns[name] = method_fn(load_predictor(inp.checkpoints[name], scene), sub)
            sources[name] = str(inp.checkpoints[name])
            continue
        log(f"evaluate: training the {name} baseline on {len(inp.train)} samples")
        if name == "dense":
            rt, m = train_contact(inp.train, scene, dataclasses.replace(fcfg, sparse=False), es)
            fns[name] = _Field(rt, sub)
        else:
            model, m = train_object(inp.train, scene, es)
            fns[name] = _Object(model, sub)
        sources[name] = "trained by evaluate.py"
        trained[name] = {"seconds": m.get("seconds"), "best_epoch": m.get("best_epoch")}
    fns["subspace_only"] = _Zero(sub)
    sources["subspace_only"] = "u = 0"
    methods = {}
    for name in ("contact_centric", "object_space", "dense", "subspace_only"):
        methods[name] = {**score(fns[name], inp.heldout, scene, col), "source": sources[name]}
        log(f"evaluate: {name}: {methods[name]['relative_error_mean']:.3f} mean relative error, "
            f"{methods[name]['ms_per_eval']:.2f} ms")
    gt = score(lambda s: (sub.deform(s["q"]), np.asarray(s["r"], np.float64) @ np.asarray(s["R"]).T),
               inp.heldout, scene, col, timed=False)
    secs = np.array([float(s["seconds"]) for s in inp.heldout])
    methods["full_fem"] = {**gt, "ms_per_eval": float(np.median(secs) * 1e3),
                           "ms_per_eval_mean": float(secs.mean() * 1e3),
                           "source": "null-space FEM solve time recorded in the held-out samples "
                                     "(warm-started along each depth sequence)"}

    # network sizes of the contact-centric field
    sizes = [{"widths": list(fcfg.widths), "source": "checkpoint",
              **{k: methods["contact_centric"][k] for k in ("relative_error_mean", "ms_per_eval")}}]
    for w in ([] if es.quick else es.widths):
        widths = (int(w),) * len(fcfg.widths)
        if list(widths) == list(fcfg.widths):
            continue
        log(f"evaluate: training contact-centric widths {widths}")
        rt, _ = train_contact(inp.train, scene, dataclasses.replace(fcfg, widths=widths), es)
        sc = score(_Field(rt, sub), inp.heldout, scene, col)
        sizes.append({"widths": list(widths), "source": "trained by evaluate.py",
                      "relative_error_mean": sc["relative_error_mean"], "ms_per_eval": sc["ms_per_eval"]})

    # error against the number of training configurations (handle scenes)
    evc = None
    cfg_ids = sorted({int(s["config_index"]) for s in inp.train})
    if scene.skeleton is None:
        counts = sorted({c for c in es.configuration_counts if c <= len(cfg_ids)} | {len(cfg_ids)})
        evc = {"counts": counts, "contact_centric": [], "object_space": []}
        for c in counts:
            keep = set(cfg_ids[:c])  # config_index is the furthest-point order
            sel = [s for s in inp.train if int(s["config_index"]) in keep]
            log(f"evaluate: {c} training configuration(s), {len(sel)} samples")
            rt, _ = train_contact(sel, scene, fcfg, es)
            evc["contact_centric"].append(score(_Field(rt, sub), inp.heldout, scene, col, False)["relative_error_mean"])
            om, _ = train_object(sel, scene, es)
            evc["object_space"].append(score(_Object(om, sub), inp.heldout, scene, col, False)["relative_error_mean"])

    figures = [render.speed_error_plot(
        out / "speed_vs_error.png",
        [{"name": n, **methods[n]} for n in METHODS], sizes,
        title=f"{scene.name}/{scene.variant} + {inp.collider}, {len(inp.heldout)} held-out samples").name]
    if evc is not None:
        figures.append(render.error_configurations_plot(
            out / "error_vs_configurations.png", evc["counts"],
            {k: evc[k] for k in ("contact_centric", "object_space")},
            title=f"{scene.name}/{scene.variant} + {inp.collider}").name)
    figures += render_samples(out, inp, fns, es.render_samples)

    cc, os_ = methods["contact_centric"]["relative_error_mean"], methods["object_space"]["relative_error_mean"]
    bound = 0.40 if scene.skeleton is not None else 0.30
    report = {
        "scene": scene.name, "variant": scene.variant, "scene_digest": scene.digest(),
        "collider": inp.collider, "model": str(inp.model), "train_data": str(inp.train_dir),
        "heldout_data": str(inp.heldout_dir),
        "train_configurations": len(cfg_ids), "train_samples": len(inp.train),
        "test_samples": len(inp.heldout),
        "test_configurations": len({int(s["config_index"]) for s in inp.heldout}),
        "n_nodes": int(scene.mesh.n_nodes), "n_handles": int(sub.n_handles),
        "methods": methods, "network_sizes": sizes, "error_vs_configurations": evc,
        "trained_here": trained,
        "acceptance": {"contact_centric_mean_bound": bound, "contact_centric_within_bound": cc <= bound,
                       "ratio_to_object_space": cc / os_ if os_ > 0 else None,
                       "at_most_half_object_space": cc <= 0.5 * os_},
        "settings": dataclasses.asdict(es), "figures": figures, **inp.info,
        "seconds": time.perf_counter() - t_start}
    (out / "report.json").write_text(json.dumps(report, indent=1, default=_plain))
    (out / "report.md").write_text(report_markdown(report))
    return report


def _plain(o):
    if isinstance(o, (np.generic,)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def report_markdown(rep: dict) -> str:
    """report.json as a Markdown document (the same numbers)."""
    L = [f"# Evaluation: {rep['scene']}/{rep['variant']} + {rep['collider']}", "",
         f"- model: `{rep['model']}`", f"- training data: `{rep['train_data']}` "
         f"({rep['train_configurations']} configurations, {rep['train_samples']} samples)",
         f"- held-out data: `{rep['heldout_data']}` ({rep['test_samples']} samples, "
         f"{rep['test_configurations']} configurations never used in training)", "",
         "| method | rel. error mean | rel. error p95 | max error [mm] | penetration [mm] | ms / eval | source |",
         "|---|---|---|---|---|---|---|"]
    for n in METHODS:
        m = rep["methods"][n]
        L.append(f"| {n} | {m['relative_error_mean']:.3f} | {m['relative_error_p95']:.3f} | "
                 f"{m['max_error_mm']:.2f} | {m['penetration_mm']:.2f} | {m['ms_per_eval']:.2f} | "
                 f"{m['source']} |")
    L += ["", "Relative error: ||u - u_gt|| / ||u_gt|| over all tet nodes per held-out sample. "
          "Penetration: the deepest surface node of x_s + u inside the collider (worst sample). "
          "ms / eval: x_s + u at every node from q and the collider pose, one thread, median; "
          "full_fem: the recorded null-space solve time.", "", "## Network sizes (contact-centric)", "",
          "| widths | rel. error mean | ms / eval | source |", "|---|---|---|---|"]
    for s in rep["network_sizes"]:
        L.append(f"| {'x'.join(map(str, s['widths']))} | {s['relative_error_mean']:.3f} | "
                 f"{s['ms_per_eval']:.2f} | {s['source']} |")
    evc = rep.get("error_vs_configurations")
    if evc:
        L += ["", "## Error against training configurations (retrained quickly)", "",
              "| configurations | contact_centric | object_space |", "|---|---|---|"]
        for c, a, b in zip(evc["counts"], evc["contact_centric"], evc["object_space"]):
            L.append(f"| {c} | {a:.3f} | {b:.3f} |")
    acc = rep["acceptance"]
    ratio = acc["ratio_to_object_space"]
    L += ["", "## Acceptance (issue 3)", "",
          f"- contact-centric mean {rep['methods']['contact_centric']['relative_error_mean']:.3f} "
          f"<= {acc['contact_centric_mean_bound']}: {'yes' if acc['contact_centric_within_bound'] else 'NO'}",
          f"- contact-centric / object-space = {ratio:.3f} <= 0.5: "
          f"{'yes' if acc['at_most_half_object_space'] else 'NO'}" if ratio is not None else
          "- object-space error is zero: ratio undefined", "",
          "Figures: " + ", ".join(f"`{f}`" for f in rep["figures"]), "",
          f"Settings: `{json.dumps(rep['settings'])}`", ""]
    if rep.get("command"):
        L.insert(2, f"Command: `{rep['command']}`\n")
    return "\n".join(L)


def finite_report(rep: dict) -> bool:
    """Every required number of every method is finite (the report's own sanity check)."""
    return all(math.isfinite(rep["methods"][n][k]) for n in METHODS for k in REQUIRED)
