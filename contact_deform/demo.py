"""`make demo`: the driver and the node on the default scene, recorded, rendered, summarised.

    python -m contact_deform.demo --out demo_out [--duration 10] [--scene hand --collider cube]

Both ROS nodes run in this process on one executor (DDS on localhost): the driver presses the
cube into the hand's palm while the fingers flex; the node simulates at its fixed dt and
records inputs and outputs to OUT/ (a rosbag2 MCAP directory). The driver's scripts run on the
node's simulation clock, so the motion is the same however fast the machine is. Afterwards
OUT/demo.png shows the surface at the deepest contact, and a one-screen summary is printed.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from .errors import CheckpointError, ContactDeformError


def run(out: Path, duration: float, scene: str, collider: str, variant: str, models: str,
        mesh_rate: float, marker_rate: float) -> dict:
    """Run driver + node for ``duration`` simulated seconds; returns the summary numbers."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from .ros.core import build_simulator
    from .ros.driver import make_driver
    from .ros.node import ContactDeformNode
    from .ros.params import NodeConfig

    cfg = NodeConfig.from_yaml("node.yaml", scene=scene, variant=variant, models=models,
                               colliders=[collider], record_path=str(out), mesh_rate=mesh_rate,
                               marker_rate=marker_rate, record_marker=True, diagnostics_rate=2.0,
                               max_lag=3600.0)  # a slow machine: run slower, never skip
    notes = []
    t_build = time.perf_counter()
    try:
        sim = build_simulator(cfg)
    except CheckpointError as e:  # no shipped field: say so loudly, run the subspace alone
        notes.append(f"NO LEARNED FIELD: {e}")
        cfg = cfg.replace(allow_subspace_only=True)
        sim = build_simulator(cfg)
    t_build = time.perf_counter() - t_build
    cfg = cfg.replace(max_steps=int(round(duration * cfg.sim_rate)))
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = driver = None
    try:
        node = ContactDeformNode(cfg, sim=sim, context=ctx)
        steps = node.core.stats
        driver = make_driver(ctx, time_source=lambda: steps.steps / cfg.sim_rate, scene=scene,
                             colliders=[collider])
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(driver)
        t0 = time.perf_counter()
        while not node.done and rclpy.ok(context=ctx):
            ex.spin_once(timeout_sec=0.1)
        wall = time.perf_counter() - t0
    finally:
        if node is not None:
            node.close()
        summary = node.core.summary() if node is not None else {}
        core = node.core if node is not None else None
        for n in (driver, node):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown(context=ctx)
    summary.update(wall_s=wall, build_s=t_build, notes=notes, scene=scene, collider=collider,
                   variant=variant, vertices=core.n_vertices, sim_rate=cfg.sim_rate,
                   recorder=node.recorder.status() if node.recorder else {})
    summary["rate_hz"] = summary["steps"] / wall if wall > 0 else 0.0
    st = core.stats
    if st.deepest_vertices is not None:
        d = np.linalg.norm(st.deepest_vertices - sim.rest_vertices, axis=1)
        pose = st.deepest_poses.get(collider)
        near = np.linalg.norm(sim.rest_vertices - pose.t, axis=1) < 2 * sim.scene.colliders[collider].radius
        summary["contact_vertex_displacement_m"] = float(d[near].max()) if near.any() else 0.0
        summary["_render"] = (st.deepest_vertices, sim.rest_vertices, sim.surface_faces, pose,
                              sim.scene.colliders[collider], st.deepest_step)
    return summary


def _draw_surface(ax, V, faces, values, vmax, cmap):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    import matplotlib.pyplot as plt

    tri = V[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-18
    col = plt.get_cmap(cmap)(np.clip(values[faces].mean(axis=1) / vmax, 0, 1))
    col[:, :3] *= (0.55 + 0.45 * np.abs(n @ np.array([0.3, 0.2, -0.93])))[:, None]
    ax.add_collection3d(Poly3DCollection(tri, facecolors=col, edgecolor="none"))


def _box_axes(ax, pts):
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def _gap_cmap():
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    return ListedColormap(plt.get_cmap("magma")(np.linspace(0.0, 0.8, 256)))  # no pale end


def render(path: Path, V, rest, F, pose, collider, step: int, dt: float) -> None:
    """demo.png at the deepest contact: the whole surface (displacement from rest), the
    contact side close up (gap to the collider), and a section through the contact."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    disp = np.linalg.norm(V - rest, axis=1)  # (k,) [m] from rest
    gap = collider.sdf(pose.apply_inverse(V))[0]  # (k,) [m] to the collider surface
    tm = collider.to_trimesh()
    cv = pose.apply(np.asarray(tm.vertices))  # (c, 3) collider vertices, world
    edges = cv[np.asarray(tm.edges_unique)]
    reach = 1.5 * collider.radius
    centroid = V[F].mean(axis=1)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    facing = np.einsum("ij,ij->i", n, pose.t - centroid) > 0  # faces that look at the collider
    near_f = (np.linalg.norm(centroid - pose.t, axis=1) < reach) & facing
    fig = plt.figure(figsize=(16, 5.6), dpi=100)
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    dmax = max(float(disp.max()), 1e-6)
    _draw_surface(ax, V, F, disp, dmax, "viridis")
    for e in edges:
        ax.plot(*e.T, color=(0.8, 0.1, 0.1), lw=0.8)
    _box_axes(ax, V)
    ax.view_init(elev=-35, azim=-75)
    ax.set_title(f"whole surface, displacement from rest (max {dmax * 1e3:.1f} mm)", fontsize=10)
    ax = fig.add_subplot(1, 3, 2, projection="3d")
    gmax = 0.006
    _draw_surface(ax, V, F[near_f], np.clip(gap, 0, None), gmax, _gap_cmap())
    for e in edges:
        ax.plot(*e.T, color=(0.1, 0.6, 0.9), lw=0.8)
    _box_axes(ax, np.concatenate([V[F[near_f]].reshape(-1, 3), cv]) if near_f.any() else cv)
    ax.view_init(elev=-20, azim=-60)
    ax.set_title("contact side close up: gap to the collider (black = touching, 6 mm+ = orange)",
                 fontsize=10)
    # section through the collider centre, across its press direction (x = const)
    ax = fig.add_subplot(1, 3, 3)
    band = np.abs(V[:, 0] - pose.t[0]) < 0.0015
    band &= np.linalg.norm(V[:, 1:] - pose.t[1:], axis=1) < 2.5 * collider.radius
    ax.scatter(rest[band, 1], rest[band, 2], s=3, c="0.7", label="rest")
    ax.scatter(V[band, 1], V[band, 2], s=3, c=np.clip(gap[band], 0, gmax), cmap=_gap_cmap(),
               vmin=0, vmax=gmax, label="deformed (gap colour)")
    ys = np.linspace(pose.t[1] - 2 * collider.radius, pose.t[1] + 2 * collider.radius, 200)
    zs = np.linspace(pose.t[2] - 2 * collider.radius, pose.t[2] + 2 * collider.radius, 200)
    Y, Z = np.meshgrid(ys, zs)
    P = np.stack([np.full(Y.size, pose.t[0]), Y.ravel(), Z.ravel()], 1)
    phi = collider.sdf(pose.apply_inverse(P))[0].reshape(Y.shape)
    ax.contour(Y, Z, phi, levels=[0.0], colors=[(0.1, 0.6, 0.9)])
    ax.set_aspect("equal")
    ax.set_xlabel("y [m]")
    ax.set_ylabel("z [m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"section x = {pose.t[0] * 100:.1f} cm: collider outline (blue)", fontsize=10)
    fig.suptitle(f"contact_deform demo: deepest contact at step {step} (t = {step * dt:.2f} s)",
                 fontsize=12)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m contact_deform.demo", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="demo_out", help="output directory (replaced)")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds")
    ap.add_argument("--scene", default="hand")
    ap.add_argument("--collider", default="cube")
    ap.add_argument("--variant", default="full")
    ap.add_argument("--models", default="default", choices=["default", "none"])
    ap.add_argument("--mesh-rate", type=float, default=30.0, help="PointCloud2 rate [Hz]")
    ap.add_argument("--marker-rate", type=float, default=2.0, help="Marker rate [Hz] (large)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists():  # replace an earlier demo's output, nothing else
        ours = {"metadata.yaml", f"{out.name}_0.mcap", "demo.png"}
        other = [p.name for p in out.iterdir() if p.name not in ours]
        if other:
            print(f"demo: error: {out} exists and holds {sorted(other)[:5]}, not a demo output; "
                  f"choose another --out", file=sys.stderr)
            return 2
        shutil.rmtree(out)
    try:
        s = run(out, a.duration, a.scene, a.collider, a.variant, a.models, a.mesh_rate,
                a.marker_rate)
    except ContactDeformError as e:
        print(f"demo: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    png = out / "demo.png"
    if "_render" in s:
        V, rest, F, pose, col, step = s.pop("_render")
        render(png, V, rest, F, pose, col, step, 1.0 / s["sim_rate"])
    from .ros.bag import read_messages
    counts: dict[str, int] = {}
    for m in read_messages(out):
        counts[m.topic] = counts.get(m.topic, 0) + 1
    size = sum(p.stat().st_size for p in out.glob("*.mcap"))
    from .ros.core import INPUT_COUNTERS
    c = s["counters"]
    flagged = {k: v for k, v in c.items() if k in INPUT_COUNTERS}
    sim_counts = {k: v for k, v in c.items() if k not in INPUT_COUNTERS
                  and k not in ("poses", "joint_states")}
    lines = [
        f"contact_deform demo: scene {s['scene']}/{s['variant']} ({s['vertices']} surface vertices), "
        f"collider {s['collider']}",
        *[f"  ! {n}" for n in s["notes"]],
        f"  simulated      {s['sim_time_s']:.2f} s in {s['steps']} steps of {1e3 / s['sim_rate']:.2f} ms "
        f"(build {s['build_s']:.1f} s)",
        f"  rate achieved  {s['rate_hz']:.1f} Hz of {s['sim_rate']:g} Hz target "
        f"({s['wall_s']:.1f} s wall)" + (f"; simulation events {sim_counts}" if sim_counts else ""),
        f"  step time      median {s['step_ms_median']:.2f} ms, p99 {s['step_ms_p99']:.2f} ms, "
        f"max {s['step_ms_max']:.2f} ms",
        f"  contact        deepest penetration {s['max_penetration_m'] * 1e3:.2f} mm; largest learned "
        f"displacement |u| {s['max_displacement_m'] * 1e3:.2f} mm; largest vertex displacement "
        f"at the contact {s.get('contact_vertex_displacement_m', 0.0) * 1e3:.2f} mm",
        f"  inputs         {c.get('poses', 0)} poses, {c.get('joint_states', 0)} joint states accepted; "
        f"rejected/flagged: {flagged or 'none'}",
        f"  recorded       {sum(counts.values())} messages, {size / 1e6:.1f} MB -> {out}/ "
        f"(dropped {s['recorder'].get('record_dropped', '0')})",
        *[f"                 {n:6d}  {t}" for t, n in sorted(counts.items())],
        f"  picture        {png if png.exists() else '(no contact happened: nothing rendered)'}",
        f"  open the bag   Foxglove: File > Open local file > {out}/{out.name}_0.mcap "
        "(3D panel: /contact_deform/mesh/marker, /contact_deform/contacts)",
        f"  replay inputs  contact-deform-replay {out}   (with contact_deform_node running)",
    ]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
