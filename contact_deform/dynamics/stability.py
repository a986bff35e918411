"""The stability suite of hard cases (issue 4, section 3), run by ``contact-deform-stability``.

Eight named cases, each on every scene where it applies; each returns pass/fail and its
figures. Pass criteria (all cases): every returned vertex finite; no frame held (a failed
frame must be recovered by substeps or the subspace-only fallback, and is counted); the
learned displacement |u| <= 1.5 x the field's largest training displacement; remaining
penetration <= the deepest commanded intrusion + 1 mm. Case-specific: the long run's
kinetic + elastic energy over its last input period <= 1.5 x that over its second
(no growth); the
teleport recovers (per-frame motion < 2 mm and penetration <= 1.2 x its settled value
+ 0.5 mm, from then on) within
``TELEPORT_RECOVERY_FRAMES`` frames.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ContactDeformError
from ..fem.material import Material
from ..geometry import Pose, axis_angle_to_matrix
from .contact import RadialField
from .settings import SimConfig
from .simulator import Simulator, load_fields

CASES = ("deep_press", "fast_sweep", "star_drag", "duck_pinch", "large_dt_stiff", "long_run",
         "ood_pose", "teleport")
TELEPORT_RECOVERY_FRAMES = 30
# approach direction (into the object) and the xy point aimed at, per scene
_APPROACH = {"jelly": ((0.0, 0.0, -1.0), None), "duck": ((0.0, 0.0, -1.0), (0.0, 0.0)),
             "hand": ((0.0, 0.0, 1.0), (0.0, 0.045))}


@dataclass
class Recorder:
    """Accumulates the per-frame figures of one case."""

    frames: int = 0
    nonfinite: int = 0
    not_ok: int = 0
    recovered: int = 0
    fallback: int = 0
    contact_resolves: int = 0  # substeps whose contact rows were found again (Simulator.stats)
    max_u: float = 0.0
    max_pen: float = 0.0
    max_frame_motion: float = 0.0
    step_ms: list = field(default_factory=list)
    cpu_ms: list = field(default_factory=list)
    energy: list = field(default_factory=list)
    pen_series: list = field(default_factory=list)
    motion_series: list = field(default_factory=list)
    prev: np.ndarray | None = None

    def add(self, sim: Simulator, res) -> None:
        self.frames += 1
        fin = bool(np.all(np.isfinite(res.vertices)))
        self.nonfinite += int(not fin)
        self.not_ok += int(not res.ok)
        self.recovered += int(res.recovered)
        self.fallback += int(res.fallback)
        self.contact_resolves = int(sim.stats.get("contact_resolves", 0))  # a fresh sim per case
        self.max_u = max(self.max_u, res.max_displacement)
        pen = max([c.max_penetration for c in res.contacts.values()] + [0.0])
        self.max_pen = max(self.max_pen, pen)
        mot = 0.0 if self.prev is None else float(np.abs(res.vertices - self.prev).max())
        self.prev = res.vertices
        self.max_frame_motion = max(self.max_frame_motion, mot)
        self.step_ms.append(res.step_seconds * 1e3)
        self.cpu_ms.append(res.cpu_seconds * 1e3)
        self.energy.append(sim.kinetic_energy() + sim.elastic_energy())
        self.pen_series.append(pen)
        self.motion_series.append(mot)

    def figures(self) -> dict:
        ms = np.asarray(self.step_ms)
        cm = np.asarray(self.cpu_ms)
        return {"frames": self.frames, "nonfinite_frames": self.nonfinite,
                "held_frames": self.not_ok, "recovered_frames": self.recovered,
                "fallback_frames": self.fallback, "contact_resolves": self.contact_resolves,
                "max_contact_displacement_mm": 1e3 * self.max_u,
                "max_penetration_mm": 1e3 * self.max_pen,
                "max_frame_motion_mm": 1e3 * self.max_frame_motion,
                "step_ms_median": float(np.median(ms)) if len(ms) else 0.0,
                "step_ms_p99": float(np.percentile(ms, 99)) if len(ms) else 0.0,
                "step_cpu_ms_median": float(np.median(cm)) if len(cm) else 0.0,
                "step_cpu_ms_p99": float(np.percentile(cm, 99)) if len(cm) else 0.0}


def synthetic_fields(scene) -> dict:
    """Analytic stand-ins (RadialField) for scenes without a trained model: displacements up
    to half the collider's max depth, decaying to ~0 at the stated reach."""
    out = {}
    for n, col in scene.colliders.items():
        reach = col.radius + 0.015
        sigma = reach / 2.4  # exp(-2.4^2) ~ 3e-3 of the peak at the reach
        dmax = 0.5 * scene.max_depth.get(n, 0.01)
        amp = dmax / (sigma / np.sqrt(2.0) * np.exp(-0.5))
        out[n] = RadialField(amp, sigma, reach=reach, max_displacement=dmax)
    return out


class Harness:
    """One scene's simulator factory plus the geometry the cases aim at."""

    def __init__(self, scene, fields_mode: str = "auto", config: SimConfig | None = None):
        self.scene = scene
        self.config = config or SimConfig.load(scene=scene.name)
        fields, self.field_kind = {}, "none"
        if fields_mode in ("auto", "shipped"):
            try:
                fields = load_fields(scene, "default")
            except ContactDeformError:  # e.g. shipped full-scene models vs a small variant
                if fields_mode == "shipped":
                    raise
                fields = {}
            self.field_kind = "shipped" if any(fields.values()) else "none"
        if fields_mode == "synthetic" or (fields_mode == "auto" and self.field_kind == "none"):
            fields, self.field_kind = synthetic_fields(scene), "synthetic"
        self.fields = fields
        self.train_max = {}
        for n, f in fields.items():
            m = None if f is None else (getattr(f, "max_displacement", None)
                                        or (getattr(f, "meta", None) or {}).get("max_displacement"))
            self.train_max[n] = float(m) if m else None
        a, xy = _APPROACH.get(scene.name, ((0.0, 0.0, -1.0), None))
        self.approach = np.asarray(a, float)
        V = scene.surface.embed @ scene.mesh.nodes
        self.lo, self.hi = V.min(axis=0), V.max(axis=0)
        centre = 0.5 * (self.lo + self.hi) if xy is None else np.array([xy[0], xy[1], 0.0])
        # the surface point aimed at: most exposed against the approach near the centre
        near = np.linalg.norm((V - centre)[:, :2], axis=1) < 0.25 * np.ptp(V[:, 0])
        cand = np.flatnonzero(near) if near.any() else np.arange(len(V))
        self.target = V[cand[np.argmin(V[cand] @ self.approach)]]

    def make(self, **cfg_changes) -> Simulator:
        cfg = self.config.replace(**cfg_changes)
        return Simulator(self.scene, self.fields, cfg)

    def make_stiff(self, factor: float, **cfg_changes) -> Simulator:
        m = self.scene.material
        cfg = self.config.replace(**cfg_changes)
        return Simulator(self.scene, self.fields, cfg,
                         material=Material(m.young * factor, m.poisson, m.density))

    def press_pose(self, name: str, depth: float, at=None, direction=None, R=None) -> Pose:
        """Pose putting collider ``name``'s leading point ``depth`` past the surface point."""
        a = self.approach if direction is None else np.asarray(direction, float)
        R = np.eye(3) if R is None else R
        col = self.scene.colliders[name]
        lead = R @ col.support(R.T @ a)  # leading point, relative to the collider origin
        p = self.target if at is None else np.asarray(at, float)
        return Pose(R, p + a * depth - lead)

    def depth(self, name: str) -> float:
        return float(self.scene.max_depth.get(name, 0.01))


def _verdict(h: Harness, rec: Recorder, commanded: float, names) -> tuple[bool, dict]:
    fig = rec.figures()
    lim = [h.train_max.get(n) for n in names if h.train_max.get(n)]
    u_lim = 1.5 * max(lim) if lim else np.inf
    fig["displacement_limit_mm"] = 1e3 * u_lim if np.isfinite(u_lim) else None
    fig["penetration_bound_mm"] = 1e3 * (commanded + 1e-3)
    ok = (rec.nonfinite == 0 and rec.not_ok == 0 and rec.max_u <= u_lim
          and rec.max_pen <= commanded + 1e-3)
    return bool(ok), fig


def case_deep_press(h: Harness, small: bool):
    name = list(h.scene.colliders)[0]
    sim, rec = h.make(), Recorder()
    d = 2.0 * h.depth(name)
    n = 15 if small else 60
    for i in range(2 * n + 20):
        s = min(i / n, 1.0) if i < 2 * n else max(0.0, 1 - (i - 2 * n) / 10)
        sim.set_collider_pose(name, h.press_pose(name, s * d))
        rec.add(sim, sim.step())
    return _verdict(h, rec, d, [name])


def case_fast_sweep(h: Harness, small: bool):
    name = list(h.scene.colliders)[0]
    sim, rec = h.make(), Recorder()
    col = h.scene.colliders[name]
    d = h.depth(name)  # the largest training depth, below the target's surface height
    speed = 2.0  # m/s, inputs at the frame rate (90 Hz)
    x0, x1 = h.lo[0] - col.radius - 0.02, h.hi[0] + col.radius + 0.02
    n = int(np.ceil((x1 - x0) / (speed * sim.config.dt))) + 1
    for i in range(n + 10):
        x = min(x0 + speed * sim.config.dt * i, x1)
        at = h.target.copy()
        at[0] = x
        sim.set_collider_pose(name, h.press_pose(name, d, at=at))
        rec.add(sim, sim.step())
    ok, fig = _verdict(h, rec, d + 0.01, [name])  # the sweep meets the surface off-target
    fig["speed_m_s"] = speed
    return ok, fig


def case_star_drag(h: Harness, small: bool):
    if "star" not in h.scene.colliders:
        return None
    sim, rec = h.make(), Recorder()
    d = h.depth("star")
    n = 40 if small else 120
    for i in range(n + 20):
        s = min(i / n, 1.0)
        at = h.target.copy()
        at[0] = h.lo[0] + 0.02 + s * (h.hi[0] - h.lo[0] - 0.04)
        R = axis_angle_to_matrix([0.0, 0.0, 1.5 * s])
        sim.set_collider_pose("star", h.press_pose("star", d * min(1.0, 4 * s), at=at, R=R))
        rec.add(sim, sim.step())
    return _verdict(h, rec, d, ["star"])


def case_duck_pinch(h: Harness, small: bool):
    if h.scene.name != "duck" or len(h.scene.colliders) < 2:
        return None
    a, b = list(h.scene.colliders)[:2]
    sim, rec = h.make(), Recorder()
    c = 0.5 * (h.lo + h.hi)
    c[0], c[2] = 0.0, 0.0  # the body's centre
    ya, yb = h.lo[1], h.hi[1]
    da, db = h.depth(a), h.depth(b)
    n = 25 if small else 80
    for i in range(n + 30):
        s = min(i / n, 1.0)
        sim.set_collider_pose(a, h.press_pose(a, s * da, at=[c[0], ya, c[2]], direction=[0, 1, 0]))
        sim.set_collider_pose(b, h.press_pose(b, s * db, at=[c[0], yb, c[2]], direction=[0, -1, 0]))
        res = sim.step()
        rec.add(sim, res)
    ok, fig = _verdict(h, rec, max(da, db), [a, b])
    fa, fb = res.contacts[a], res.contacts[b]
    fig["both_in_contact"] = bool(fa.active and fb.active)
    fig["force_y_N"] = [float(fa.force[1]), float(fb.force[1])]
    return ok and fig["both_in_contact"], fig


def case_large_dt_stiff(h: Harness, small: bool):
    name = list(h.scene.colliders)[0]
    sim, rec = h.make_stiff(20.0, dt=1.0 / 30.0), Recorder()
    d = h.depth(name)
    for i in range(40):
        sim.set_collider_pose(name, h.press_pose(name, min(i / 15, 1.0) * d))
        rec.add(sim, sim.step())
    ok, fig = _verdict(h, rec, d, [name])
    fig.update(dt=1.0 / 30.0, young_factor=20.0)
    return ok, fig


def case_long_run(h: Harness, small: bool, steps: int):
    name = list(h.scene.colliders)[0]
    sim, rec = h.make(), Recorder()
    d = h.depth(name)
    period = 90  # frames: press and release once a second
    joints = sim.joint_names[:: max(1, len(sim.joint_names) // 4)]
    for i in range(steps):
        ph = 2 * np.pi * i / period
        sim.set_collider_pose(name, h.press_pose(name, d * (0.5 - 0.5 * np.cos(ph)) - 0.002))
        if joints:
            sim.set_joint_targets({j: 0.3 * np.sin(ph / 3) for j in joints})
        res = sim.step()
        rec.add(sim, res)
    ok, fig = _verdict(h, rec, d, [name])
    e = np.asarray(rec.energy)
    per = 3 * period if joints else period  # one period of every input (press and joints)
    first_w = e[per:2 * per] if len(e) >= 3 * per else e[:per]  # after the first press
    first, last = float(first_w.max()), float(e[-per:].max())
    fig.update(steps=steps, energy_second_period_max_J=first, energy_last_period_max_J=last,
               energy_ratio=last / max(first, 1e-300))
    return ok and last <= 1.5 * first + 1e-12, fig


def case_ood_pose(h: Harness, small: bool):
    if h.scene.skeleton is None:
        return None
    sk = h.scene.skeleton
    name = list(h.scene.colliders)[0]
    sim, rec = h.make(), Recorder()
    lim = np.asarray(sk.limits, float)
    beyond = lim[:, 1] + 0.5 * (lim[:, 1] - lim[:, 0])  # half a range past the upper limit
    d = h.depth(name)
    n = 30 if small else 90
    for i in range(n + 20):
        s = min(i / n, 1.0)
        sim.set_joint_targets(dict(zip(sim.joint_names, s * beyond)))
        sim.set_collider_pose(name, h.press_pose(name, d * s))
        rec.add(sim, sim.step())
    ok, fig = _verdict(h, rec, d + 0.01, [name])
    fig["beyond_upper_limit_rad"] = float(np.max(beyond - lim[:, 1]))
    return ok, fig


def case_teleport(h: Harness, small: bool):
    name = list(h.scene.colliders)[0]
    sim, rec = h.make(), Recorder()
    d = h.depth(name)
    for i in range(20):  # hovering 10 cm away (out of contact) ...
        sim.set_collider_pose(name, h.press_pose(name, d - 0.10))
        rec.add(sim, sim.step())
    jump = rec.frames
    for i in range(45 if small else 60):  # ... then in one frame 10 cm into the pressed pose
        sim.set_collider_pose(name, h.press_pose(name, d))
        rec.add(sim, sim.step())
    ok, fig = _verdict(h, rec, d, [name])
    pen = np.asarray(rec.pen_series[jump:])
    mot = np.asarray(rec.motion_series[jump:])
    settled = pen[-1]
    good = (pen <= 1.2 * settled + 5e-4) & (mot < 2e-3)
    # first frame from which every later frame is settled
    bad = np.flatnonzero(~good)
    rec_frames = int(bad[-1] + 1) if len(bad) else 0
    fig.update(jump_m=0.10, recovery_frames=rec_frames, recovery_bound=TELEPORT_RECOVERY_FRAMES,
               settled_penetration_mm=1e3 * float(settled))
    return ok and rec_frames <= TELEPORT_RECOVERY_FRAMES, fig


def run_suite(scene_names, variant: str = "full", small: bool = False, long_steps: int = 100_000,
              fields_mode: str = "auto", cases=CASES, log=print) -> dict:
    """{case: {scene: {pass, figures...}}, plus "summary"} for the given scenes."""
    from ..scenes import build_scene

    out: dict = {c: {} for c in cases}
    for sname in scene_names:
        t0 = time.perf_counter()
        h = Harness(build_scene(sname, variant), fields_mode)
        log(f"[{sname}/{variant}] fields: {h.field_kind}, built in {time.perf_counter() - t0:.1f} s")
        for c in cases:
            t1 = time.perf_counter()
            fn = globals()[f"case_{c}"]
            r = fn(h, small, long_steps) if c == "long_run" else fn(h, small)
            if r is None:
                continue
            ok, fig = r
            fig.update(passed=ok, fields=h.field_kind, seconds=time.perf_counter() - t1)
            out[c][sname] = fig
            log(f"  {c:15s} {'PASS' if ok else 'FAIL'}  {fig['frames']} frames, "
                f"max pen {fig['max_penetration_mm']:.2f} mm, max |u| "
                f"{fig['max_contact_displacement_mm']:.2f} mm, recovered {fig['recovered_frames']}, "
                f"fallback {fig['fallback_frames']}, contact re-solves {fig['contact_resolves']}, "
                f"{fig['step_ms_median']:.2f} ms/step wall, "
                f"{fig['step_cpu_ms_median']:.2f} CPU")
    passed = all(f["passed"] for c in out.values() for f in c.values())
    out["summary"] = {"passed": passed, "variant": variant, "small": small,
                      "long_steps": long_steps, "scenes": list(scene_names)}
    return out


def to_markdown(res: dict) -> str:
    s = res["summary"]
    lines = [f"# Stability suite ({s['variant']} scenes{', small sizes' if s['small'] else ''})", "",
             f"Overall: **{'PASS' if s['passed'] else 'FAIL'}**. Long run: {s['long_steps']} steps. "
             "Criteria: module docstring of contact_deform/dynamics/stability.py.", "",
             "| case | scene | pass | frames | max pen. [mm] | max abs(u) [mm] | recovered | fallback "
             "| held | contact re-solves | step ms wall (median / p99) | step ms CPU (median / p99) "
             "| notes |",
             "|" + "---|" * 13]
    for c in CASES:
        for sc, f in res.get(c, {}).items():
            notes = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in f.items()
                              if k in ("energy_ratio", "recovery_frames", "both_in_contact",
                                       "speed_m_s", "dt", "beyond_upper_limit_rad", "fields"))
            lines.append(f"| {c} | {sc} | {'yes' if f['passed'] else 'NO'} | {f['frames']} | "
                         f"{f['max_penetration_mm']:.2f} | {f['max_contact_displacement_mm']:.2f} | "
                         f"{f['recovered_frames']} | {f['fallback_frames']} | {f['held_frames']} | "
                         f"{f.get('contact_resolves', 0)} | "
                         f"{f['step_ms_median']:.2f} / {f['step_ms_p99']:.2f} | "
                         f"{f['step_cpu_ms_median']:.2f} / {f['step_cpu_ms_p99']:.2f} | {notes} |")
    return "\n".join(lines) + "\n"
