"""The performance benchmark of issue 6 (``contact-deform-bench --out DIR``).

Everything runs in one process, side by side, so ratios hold on a noisy machine:

- per scene (one collider pressing along the driver's script, ``ros/driver.py``): the step
  with contact (median, p99; wall and thread-CPU time), the step without contact (collider
  parked out of reach), the learned field's time inside the step (``prepare`` + ``evaluate``,
  timed by a transparent wrapper around the field runtime: the Simulator does not expose
  it) and the points it evaluated (``StepResult.field_points``), the plain full-space FEM
  solve of the same contact (``fem.solver.solve_full``, on the cheapest load path shown to
  reach the press's equilibrium: ``fem_solve``) and the ratio, mesh output (Marker
  TRIANGLE_LIST + PointCloud2: pre-serialised CDR build + rclpy publish of the bytes);
- scaling: the hand at three render-surface resolutions with the same collider and the
  same tet mesh / subspace (scenes.yaml variants written to a temporary config);
- the node end to end (``ros.latency.measure``: poses from this process, the node in a
  child process, two colliders) at 90 Hz and 500 Hz input.

Fields: shipped checkpoints (contact_deform/models/<scene>_<collider>.pt) where present,
else an *untrained* ContactField of the training config's size (config/train.yaml), saved as
a checkpoint so the node can load it too; its cost is that of a trained one (same shapes),
its output is small (r_std = 1 mm) so the dynamics stay benign. bench.json says which.

rclpy is imported only inside ``Publishers`` (lazily; without it mesh output is build only),
so importing this module never loads ROS.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import kernels
from .geometry import Pose

# the collider each scene's step figures use (the first of the driver's scripts)
MAIN_COLLIDER = {"hand": "cube", "jelly": "sphere", "duck": "sphere"}
SCALING_RENDER_SPACING = {"full": (0.0042, 0.003, 0.0021), "small": (0.008, 0.006, 0.0045)}


@dataclass
class BenchOptions:
    """What to run. ``quick``: small variants, few steps, no FEM on full meshes (the tests)."""

    scenes: tuple[str, ...] = ("jelly", "duck", "hand")
    variant: str = "full"
    steps: int = 120  # timed steps with contact per scene (and per scaling resolution)
    no_contact_steps: int = 60
    mesh_reps: int = 60  # repetitions of the mesh output timing
    fem: bool = True
    scaling: bool = True
    node: bool = True
    node_duration: float = 10.0  # seconds of input per rate
    ros: bool = True  # publish with rclpy (False: build only)
    compare_kernels: bool = True  # the step window again with the compiled kernels off

    @classmethod
    def quick(cls, **kw) -> "BenchOptions":
        base = dict(variant="small", steps=8, no_contact_steps=5, mesh_reps=5, node=False,
                    node_duration=3.0)
        base.update(kw)
        return cls(**base)


# ---- timing helpers ---------------------------------------------------------------------
def _ms(a) -> dict:
    """median / p99 / mean [ms] of seconds a."""
    a = np.asarray(a, float) * 1e3
    if a.size == 0:
        return {"median": None, "p99": None, "mean": None}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean())}


class TimedField:
    """Transparent wrapper of a field runtime that accumulates the time of ``prepare`` and
    ``evaluate`` (perf_counter) and the points evaluated; everything else is delegated."""

    def __init__(self, inner):
        self.inner = inner
        if not callable(getattr(inner, "drdz_at", None)):
            self.drdz_at = None  # the runtime has no cached-activation Jacobian
        self.reset()

    def reset(self) -> None:
        self.seconds, self.cpu_seconds, self.points, self.calls = 0.0, 0.0, 0, 0

    def _add(self, t0: float, c0: float) -> None:
        self.seconds += time.perf_counter() - t0
        self.cpu_seconds += time.thread_time() - c0

    def prepare(self, *a, **kw):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = self.inner.prepare(*a, **kw)
        self._add(t0, c0)
        return out

    def evaluate(self, z, W, grad: bool = False):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = self.inner.evaluate(z, W, grad=grad)
        self._add(t0, c0)
        self.points += len(z)
        self.calls += 1
        return out

    def drdz_at(self, rows):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = self.inner.drdz_at(rows)
        self._add(t0, c0)
        return out

    def __getattr__(self, name):  # reach, max_displacement, meta, ...
        return getattr(self.inner, name)


# ---- fields -----------------------------------------------------------------------------
def untrained_checkpoint(scene, collider: str, path: Path, seed: int = 0) -> Path:
    """Write an untrained ContactField checkpoint of the training config's size for
    ``scene`` / ``collider`` (a cost stand-in when no model is shipped)."""
    import torch

    from .config import read_yaml
    from .field.checkpoint import save_checkpoint
    from .field.features import Normalisation
    from .field.model import ContactField, FieldConfig

    spec = dict(read_yaml("train.yaml").get("field", {}))
    H = scene.subspace.n_handles
    cfg = FieldConfig(n_handles=H, widths=tuple(spec.get("widths", (64, 64))),
                      sparse=bool(spec.get("sparse", True)))
    torch.manual_seed(seed)
    r = float(scene.colliders[collider].radius)
    norm = Normalisation(np.zeros(3), np.full(3, r), np.zeros((H, 12)), np.ones((H, 12)),
                         np.full(3, 1e-3))
    model = ContactField(cfg, norm)
    meta = {"scene": scene.name, "variant": scene.variant, "scene_digest": scene.digest(),
            "collider": collider, "method": "untrained (benchmark cost stand-in)"}
    return save_checkpoint(path, model, cfg, norm, meta)


def scene_fields(scene, collider: str, model_dir: Path) -> tuple[dict, str, dict]:
    """({collider: TimedField(runtime)}, label, {collider: checkpoint path}) for one scene."""
    from .dynamics.fields import load_fields
    from .paths import models_dir

    shipped = models_dir() / f"{scene.name}_{collider}.pt"
    # shipped fields are trained for the full scenes; another variant benches an untrained
    # stand-in of the same size
    if shipped.exists() and scene.variant == "full":
        paths, label = {collider: shipped}, "shipped"
    else:
        p = model_dir / f"untrained_{scene.name}_{scene.variant}_{collider}.pt"
        paths, label = {collider: untrained_checkpoint(scene, collider, p)}, "untrained"
    rt = load_fields(scene, paths)
    return {collider: TimedField(rt[collider])}, label, paths


# ---- the simulation loop ----------------------------------------------------------------
def _window(scene_name: str, collider: str, n: int, dt: float) -> tuple[np.ndarray, int]:
    """(times [s], warm): frames of the driver's press from just before first touch, the
    last n of them centred on the deepest point (w = pi); the first ``warm`` are untimed."""
    from .ros.driver import SCRIPTS

    s = SCRIPTS[scene_name][collider]
    w_touch = np.arccos(np.clip(1.0 - 2.0 * s.clearance / (s.clearance + s.depth), -1.0, 1.0))
    t_touch = w_touch / (2 * np.pi) * s.period - s.phase
    t_deep = 0.5 * s.period - s.phase
    t_first = max(t_deep - 0.5 * n * dt, t_touch - 2 * dt)
    warm = max(int(np.ceil((t_first - t_touch) / dt)) + 2, 2)
    return t_first + dt * np.arange(-warm, n), warm


def run_steps(sim, scene_name: str, collider: str, times, timed: TimedField | None,
              warm: int) -> dict:
    """Step along the collider's script at ``times``; figures over the frames after ``warm``."""
    from .ros.driver import collider_pose

    rec = {k: [] for k in ("wall", "cpu", "field", "field_cpu", "points", "contact", "ok",
                           "fallback")}
    last = None
    for i, t in enumerate(times):
        p, q = collider_pose(scene_name, collider, float(t))
        sim.set_collider_pose(collider, Pose.from_quat(p, q))
        if timed is not None:
            timed.reset()
        r = sim.step()
        if i < warm:
            continue
        rec["wall"].append(r.step_seconds)
        rec["cpu"].append(r.cpu_seconds)
        rec["field"].append(timed.seconds if timed is not None else 0.0)
        rec["field_cpu"].append(timed.cpu_seconds if timed is not None else 0.0)
        rec["points"].append(r.field_points)
        rec["contact"].append(bool(r.contacts[collider].active))
        rec["ok"].append(r.ok)
        rec["fallback"].append(r.fallback)
        last = r
    return {**{k: np.asarray(v) for k, v in rec.items()}, "last": last}


def contact_frames(st: dict) -> np.ndarray:
    """(n,) bool: the frames of a ``run_steps`` record the figures use, those in contact
    (every frame where none was)."""
    c = st["contact"]
    return c if c.any() else np.ones(len(c), bool)


def run_idle(sim, n: int) -> dict:
    """n steps after reset: every collider parked far away (nothing in reach)."""
    sim.reset()
    wall, cpu = [], []
    for _ in range(n):
        r = sim.step()
        wall.append(r.step_seconds)
        cpu.append(r.cpu_seconds)
    return {"wall": np.asarray(wall), "cpu": np.asarray(cpu)}


# The FEM baseline's load paths (fem_solve): candidates, cheapest first, the reference path,
# and how close [m] a candidate's solution must come to the reference's to count as the same
# equilibrium.
FEM_LOAD_STEPS = (1, 2, 4)
FEM_REFERENCE_LOAD_STEPS = 8
FEM_AGREEMENT_M = 1e-5


def fem_solve(scene, collider: str, pose: Pose, load_steps=FEM_LOAD_STEPS,
              reference_steps: int = FEM_REFERENCE_LOAD_STEPS,
              agreement: float = FEM_AGREEMENT_M) -> dict:
    """The plain full-space FEM solve of the same contact from the rest shape (as
    ``contact-deform-fem --full``: a free body holds its 20 % of nodes furthest away).

    A penalty contact applied in one load step can settle in another equilibrium than the
    quasi-static press: on the full hand, the cube's pose reached in 1, 2 or 3 steps ends
    3.2-6.5 mm away from the pose reached in 4, 6 or 8 steps, with 1.1-3.6x its elastic plus
    contact energy (measured; the 4-, 6- and 8-step solutions agree to 1 um). So the solve
    the step is compared with must be shown to be the press's equilibrium: the reference
    is the ``reference_steps`` load path (``load_path``: the collider advanced along the
    contact normal), and the time reported is that of the cheapest of ``load_steps`` whose
    converged solution lies within ``agreement`` of the reference's everywhere (the
    reference's own time if none does, or if the reference did not converge)."""
    from .fem.solver import SolverSettings, solve_full

    x_s = scene.subspace.deform(scene.subspace.rest_state()).reshape(-1, 3)
    fixed = np.asarray(scene.fixed_nodes, np.int64)
    if fixed.size == 0:
        dist = np.linalg.norm(x_s - pose.t, axis=1)
        fixed = np.flatnonzero(dist >= np.quantile(dist, 0.8))

    def solve(n: int):
        t0 = time.perf_counter()
        res = solve_full(scene.mesh, scene.material, scene.colliders[collider], pose, fixed,
                         SolverSettings(load_steps=n), x0=x_s)
        return res, time.perf_counter() - t0

    ref, ref_sec = solve(reference_steps)
    chosen, trials = (reference_steps, ref, ref_sec), []
    for n in (load_steps if ref.converged else ()):
        if n >= reference_steps:
            break
        res, sec = solve(n)
        dx = float(np.abs(res.x - ref.x).max())
        trials.append({"load_steps": n, "ms": 1e3 * sec, "iterations": int(res.iterations),
                       "converged": bool(res.converged), "energy": float(res.energy),
                       "max_distance_to_reference_mm": 1e3 * dx})
        if res.converged and dx <= agreement:
            chosen = (n, res, sec)
            break
    n, res, sec = chosen
    return {"fem_solve_ms": 1e3 * sec, "fem_iterations": int(res.iterations),
            "fem_converged": bool(res.converged), "fem_load_steps": int(n),
            "fem_reference_load_steps": int(reference_steps), "fem_reference_ms": 1e3 * ref_sec,
            "fem_reference_converged": bool(ref.converged),
            "fem_reference_energy": float(ref.energy), "fem_load_path_trials": trials,
            "fem_nodes": int(scene.mesh.n_nodes), "fem_tets": int(len(scene.mesh.tets))}


# ---- mesh output ------------------------------------------------------------------------
class Publishers:
    """An in-process rclpy node with a Marker and a PointCloud2 publisher (and matched raw
    subscriptions, so publish really hands the bytes to DDS). ``None`` where rclpy is absent."""

    def __init__(self):
        import rclpy
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import Marker

        self._rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("contact_deform_bench", context=self.ctx)
        qos = QoSProfile(depth=1)
        self.marker = self.node.create_publisher(Marker, "/contact_deform_bench/mesh", qos)
        self.cloud = self.node.create_publisher(PointCloud2, "/contact_deform_bench/cloud", qos)
        self._subs = [self.node.create_subscription(Marker, "/contact_deform_bench/mesh",
                                                    lambda m: None, qos, raw=True),
                      self.node.create_subscription(PointCloud2, "/contact_deform_bench/cloud",
                                                    lambda m: None, qos, raw=True)]

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.shutdown(context=self.ctx)


def mesh_output(vertices: np.ndarray, faces: np.ndarray, reps: int, pubs: Publishers | None,
                seed: int = 0) -> dict:
    """Median [ms] of Marker + PointCloud2 build (+ publish) for a (k, 3) surface."""
    from .ros.meshmsg import PointCloudXYZ, TriangleListMarker

    rng = np.random.default_rng(seed)
    marker = TriangleListMarker(faces, "world")
    cloud = PointCloudXYZ(len(vertices), "world")
    build, total, cpu = [], [], []
    for i in range(reps + 2):
        V = vertices + 1e-4 * rng.standard_normal(vertices.shape)  # fresh data every frame
        t0, c0 = time.perf_counter(), time.thread_time()
        bm = marker.serialize(V, i, 0)
        bc = cloud.serialize(V, i, 0)
        t1 = time.perf_counter()
        if pubs is not None:
            pubs.marker.publish(bm)
            pubs.cloud.publish(bc)
        t2, c2 = time.perf_counter(), time.thread_time()
        if i >= 2:
            build.append(t1 - t0)
            total.append(t2 - t0)
            cpu.append(c2 - c0)
    return {"build_ms_median": _ms(build)["median"], "ms_median": _ms(total)["median"],
            "cpu_ms_median": _ms(cpu)["median"],
            "published": pubs is not None, "vertices": int(len(vertices)),
            "faces": int(len(faces)), "marker_bytes": len(bm), "cloud_bytes": len(bc)}


def grid_surface(k: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """A (k, 3) wavy grid sheet (100 x k/100 vertices) and its (f, 3) faces (~2k)."""
    nx = 100
    ny = k // nx
    x, y = np.meshgrid(np.linspace(0, 0.2, nx), np.linspace(0, 0.2 * ny / nx, ny), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), 0.01 * np.sin(40 * x).ravel()], axis=1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


# ---- per scene, scaling, node -----------------------------------------------------------
def bench_scene(name: str, opt: BenchOptions, model_dir: Path, pubs) -> dict:
    from .dynamics.simulator import SimConfig, Simulator
    from .scenes import build_scene

    scene = build_scene(name, opt.variant)
    col = MAIN_COLLIDER[name]
    fields, label, paths = scene_fields(scene, col, model_dir)
    sim = Simulator(scene, fields, SimConfig.load(scene=name))
    times, warm = _window(name, col, opt.steps, sim.config.dt)
    st = run_steps(sim, name, col, times, fields[col], warm)
    idle = run_idle(sim, opt.no_contact_steps)
    c = contact_frames(st)
    wall = st["wall"][c]
    out = {
        "variant": scene.variant, "collider": col, "field": label,
        "field_checkpoint": str(paths[col]),
        "surface_vertices": int(scene.surface.n_vertices), "tet_nodes": int(scene.mesh.n_nodes),
        "n_dof": int(scene.subspace.n_dof), "steps_timed": int(len(st["wall"])),
        "steps_in_contact": int(st["contact"].sum()), "steps_not_ok": int((~st["ok"]).sum()),
        "steps_fallback": int(st["fallback"].sum()),
        "step_ms_median": _ms(wall)["median"], "step_ms_p99": _ms(wall)["p99"],
        "step_cpu_ms_median": _ms(st["cpu"][c])["median"],
        "step_cpu_ms_p99": _ms(st["cpu"][c])["p99"],
        "no_contact_step_ms_median": _ms(idle["wall"])["median"],
        "no_contact_step_cpu_ms_median": _ms(idle["cpu"])["median"],
        "field_ms_median": _ms(st["field"][c])["median"],
        "field_cpu_ms_median": _ms(st["field_cpu"][c])["median"],
        "points_evaluated": int(np.median(st["points"][c])),
        "field_timing": "TimedField wrapper around the runtime's prepare + evaluate, inside step()",
    }
    out["no_contact_ratio"] = out["no_contact_step_ms_median"] / out["step_ms_median"]
    # the same window again on the numpy path (contact_deform.kernels off), side by side
    out["kernels"] = kernels.enabled()
    if out["kernels"] and opt.compare_kernels:
        sim.reset()
        with kernels.using(False):
            st0 = run_steps(sim, name, col, times, fields[col], warm)
        w0 = st0["wall"][contact_frames(st0)]
        out["step_ms_median_numpy"] = _ms(w0)["median"]
        out["step_ms_p99_numpy"] = _ms(w0)["p99"]
        out["kernels_speedup"] = out["step_ms_median_numpy"] / out["step_ms_median"]
        d = st0["last"].vertices - st["last"].vertices if st0["last"] is not None else 0.0
        out["kernels_max_vertex_difference_m"] = float(np.abs(d).max())
    mid = float(times[warm + len(times[warm:]) // 2])
    if opt.fem:
        from .ros.driver import collider_pose

        out.update(fem_solve(scene, col, Pose.from_quat(*collider_pose(name, col, mid))))
        out["speedup_vs_fem"] = out["fem_solve_ms"] / out["step_ms_median"]
    else:
        out.update(fem_solve_ms=None, speedup_vs_fem=None)
    V = st["last"].vertices if st["last"] is not None else sim.rest_vertices
    mo = mesh_output(V, sim.surface_faces, opt.mesh_reps, pubs)
    out["mesh_output_ms_median"] = mo["ms_median"]
    out["mesh_build_ms_median"] = mo["build_ms_median"]
    out["mesh_output_cpu_ms_median"] = mo["cpu_ms_median"]
    out["mesh_output_published"] = mo["published"]
    return out


def _scaling_config(variant: str, spacings) -> Path:
    """A temporary scenes.yaml whose hand has variants bench_0..2 (same tet spacing as
    ``variant``, render_spacing from ``spacings``)."""
    import yaml

    from .config import read_yaml

    data = read_yaml("scenes.yaml")
    base = dict(data["hand"]["variants"][variant])
    for i, s in enumerate(spacings):
        data["hand"]["variants"][f"bench_{i}"] = {**base, "render_spacing": float(s)}
    fd, path = tempfile.mkstemp(prefix="bench_scenes_", suffix=".yaml")
    with os.fdopen(fd, "w") as f:
        yaml.safe_dump(data, f)
    return Path(path)


def bench_scaling(opt: BenchOptions, model_dir: Path) -> dict:
    """The hand at three render resolutions, the cube pressing the palm, one untrained (or
    shipped-size) field shared by all three (its input size depends only on the handles)."""
    from .dynamics.fields import load_fields
    from .dynamics.simulator import SimConfig, Simulator
    from .scenes import build_scene

    spacings = SCALING_RENDER_SPACING["small" if opt.variant == "small" else "full"]
    cfg_path = _scaling_config(opt.variant, spacings)
    rows = []
    try:
        for i, s in enumerate(spacings):
            scene = build_scene("hand", f"bench_{i}", config=str(cfg_path), cache=False)
            ck = untrained_checkpoint(scene, "cube", model_dir / f"untrained_hand_bench_{i}_cube.pt")
            timed = TimedField(load_fields(scene, {"cube": ck})["cube"])
            sim = Simulator(scene, {"cube": timed}, SimConfig.load(scene="hand"))
            times, warm = _window("hand", "cube", opt.steps, sim.config.dt)
            st = run_steps(sim, "hand", "cube", times, timed, warm)
            c = contact_frames(st)
            rows.append({"render_spacing": float(s), "surface_vertices": int(scene.surface.n_vertices),
                         "points_within_reach": int(np.median(st["points"][c])),
                         "step_ms_median": _ms(st["wall"][c])["median"],
                         "step_cpu_ms_median": _ms(st["cpu"][c])["median"],
                         "field_ms_median": _ms(st["field"][c])["median"],
                         "field_cpu_ms_median": _ms(st["field_cpu"][c])["median"]})
    finally:
        cfg_path.unlink(missing_ok=True)
    n = np.array([r["points_within_reach"] for r in rows], float)
    # thread CPU time: robust to the other processes on a shared machine
    f = np.array([r["field_cpu_ms_median"] for r in rows], float)
    a = float(n @ f / (n @ n)) if n @ n > 0 else float("nan")  # field_ms = a * points (LSQ)
    ratio = f / (a * n) if a > 0 else np.full(len(n), np.nan)
    return {"collider": "cube", "tet_variant": opt.variant,
            "note": "same tet mesh and subspace, render surface resolution varied",
            "rows": rows, "field_cpu_ms_per_1k_points": 1e3 * a,
            "field_vs_proportional": ratio.tolist(),
            "field_within_1p5x_of_proportional": bool(np.all((ratio <= 1.5) & (ratio >= 1 / 1.5)))}


def bench_node(opt: BenchOptions, model_dir: Path) -> dict:
    """Pose -> mesh latency through the node (child process), hand full, cube + sphere."""
    from .ros.latency import measure
    from .scenes import build_scene

    scene = build_scene("hand", "full")
    paths, labels = [], {}
    for c in ("cube", "sphere"):
        _, labels[c], p = scene_fields(scene, c, model_dir)
        paths.append(f"{c}={p[c]}")
    args = ["-p", "model_files:=[" + ",".join(paths) + "]"]
    out = {"scene": "hand", "variant": "full", "colliders": ["cube", "sphere"],
           "fields": labels, "duration_s": opt.node_duration}
    for rate in (90.0, 500.0):
        r = measure(rate, opt.node_duration, "hand", "full", ("cube", "sphere"), args)
        tag = f"{int(rate)}hz"
        out[f"latency_ms_p50_{tag}"] = r["latency_ms_p50"]
        out[f"latency_ms_p99_{tag}"] = r["latency_ms_p99"]
        out[f"latency_ms_max_{tag}"] = r["latency_ms_max"]
        out[f"poses_sent_{tag}"], out[f"poses_used_{tag}"] = r["poses_sent"], r["poses_used"]
        out[f"steps_received_{tag}"] = r["steps_received"]
        out[f"node_step_ms_median_{tag}"] = r.get("node_step_ms_median")
        out[f"node_step_ms_p99_{tag}"] = r.get("node_step_ms_p99")
        out[f"node_counters_{tag}"] = r.get("node_counters", {})
    return out


# ---- targets and the whole run ----------------------------------------------------------
def targets(res: dict) -> list[dict]:
    """The issue's target checks: name, measured, limit, met (None: not measured)."""
    rows = []

    def add(name, value, limit, met, cpu=None):
        rows.append({"target": name, "measured": value, "limit": limit,
                     "met": None if value is None else bool(met), "measured_cpu": cpu})

    for n, s in res["scenes"].items():
        add(f"{n}: step with contact, median [ms]", s["step_ms_median"], "<= 4",
            s["step_ms_median"] <= 4.0, s["step_cpu_ms_median"])
        sp_ = s.get("speedup_vs_fem")
        add(f"{n}: speed-up vs full FEM", sp_, ">= 1000", sp_ is not None and sp_ >= 1000)
        add(f"{n}: no-contact / contact step", s["no_contact_ratio"], "<= 0.3",
            s["no_contact_ratio"] <= 0.3,
            s["no_contact_step_cpu_ms_median"] / max(s["step_cpu_ms_median"], 1e-12))
    m = res.get("mesh_output_20k", {})
    add("mesh output, 20k vertices [ms]", m.get("ms_median"), "<= 2",
        (m.get("ms_median") or 0) <= 2.0, m.get("cpu_ms_median"))
    nd = res.get("node") or {}
    v = nd.get("latency_ms_p99_90hz")
    add("node pose -> mesh p99 at 90 Hz [ms]", v, "<= 11", v is not None and v <= 11.0)
    sc = res.get("scaling")
    if sc:
        r = sc["field_vs_proportional"]
        add("field time / proportional to points within reach", [round(x, 3) for x in r],
            "within 1.5x", sc["field_within_1p5x_of_proportional"])
    return rows


def run(opt: BenchOptions, out_dir: Path, log=print) -> dict:
    """Run the benchmark; write out_dir/bench.json; return the results (bench.md: the CLI,
    ``contact_deform.cli.bench.to_markdown``)."""
    import torch

    torch.set_num_threads(1)
    out_dir = Path(out_dir)
    model_dir = out_dir / "models"
    model_dir.mkdir(parents=True, exist_ok=True)
    res = {"settings": {**opt.__dict__, "scenes": list(opt.scenes)},
           "environment": {"torch_threads": torch.get_num_threads(),
                           "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
                           "loadavg": list(os.getloadavg()), "cpus": os.cpu_count(),
                           "kernels": kernels.enabled(), "kernels_error": kernels.error(),
                           "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
           "scenes": {}}
    pubs = None
    if opt.ros:
        try:
            pubs = Publishers()
        except Exception as e:  # noqa: BLE001 - no ROS here: mesh build only
            log(f"rclpy unavailable ({type(e).__name__}: {e}); mesh output is build only")
    try:
        for name in opt.scenes:
            t0 = time.perf_counter()
            res["scenes"][name] = bench_scene(name, opt, model_dir, pubs)
            s = res["scenes"][name]
            log(f"{name}: {s['surface_vertices']} vertices, step {s['step_ms_median']:.2f} ms "
                f"(p99 {s['step_ms_p99']:.2f}), idle {s['no_contact_step_ms_median']:.2f} ms, "
                f"field {s['field_ms_median']:.2f} ms / {s['points_evaluated']} points "
                f"[{time.perf_counter() - t0:.0f} s]")
        V, F = grid_surface(20_000)
        res["mesh_output_20k"] = mesh_output(V, F, opt.mesh_reps, pubs)
        for s in res["scenes"].values():
            s["mesh_output_ms_median_20k"] = res["mesh_output_20k"]["ms_median"]
    finally:
        if pubs is not None:
            pubs.close()
    if opt.scaling:
        res["scaling"] = bench_scaling(opt, model_dir)
        log(f"scaling: {res['scaling']['rows']}")
    res["node"] = bench_node(opt, model_dir) if opt.node else {
        "skipped": True, "latency_ms_p50_90hz": None, "latency_ms_p99_90hz": None,
        "latency_ms_p99_500hz": None}
    res["environment"]["loadavg_end"] = list(os.getloadavg())
    res["targets"] = targets(res)
    (out_dir / "bench.json").write_text(json.dumps(res, indent=2, default=_plain))
    return res


def _plain(o):
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
