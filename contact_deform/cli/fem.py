"""contact-deform-fem: solve one ground-truth contact (paper Section 4.3) and write it out.

    contact-deform-fem --scene duck --variant small --collider sphere --contact-node 12 \
        --depth 0.004 --out contact.npz --picture contact.png

The subspace state is the rest state (x_s = rest nodes). The collider is placed either by
an explicit world pose (--pose x y z qx qy qz qw) or against a surface node along its
outward normal, penetrating by --depth (--contact-node i or --contact-point x y z, optional --rotation axis-angle).
Default: the null-space solve (d in null(U^T)); --full: the plain full-space FEM with the
scene's Dirichlet nodes (a free-floating scene instead fixes the 20% of nodes furthest from
the contact, so that the full problem is well posed).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from ..errors import ContactDeformError, ConfigError
from ..geometry import Pose, axis_angle_to_matrix


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="contact-deform-fem", description=__doc__.split("\n")[0])
    p.add_argument("--scene", required=True)
    p.add_argument("--variant", default="small", choices=["small", "full"])
    p.add_argument("--collider", required=True, help="collider name in the scene")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--pose", nargs=7, type=float, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                   help="collider world pose (position [m], quaternion x y z w)")
    g.add_argument("--contact-node", type=int, help="surface node the collider presses on")
    g.add_argument("--contact-point", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="press on the surface node nearest to this rest-frame point [m]")
    p.add_argument("--depth", type=float, default=None, help="penetration depth [m] "
                   "(--contact-node/--contact-point; default: half the scene's max depth for the collider)")
    p.add_argument("--rotation", nargs=3, type=float, default=(0.0, 0.0, 0.0),
                   metavar=("AX", "AY", "AZ"), help="collider rotation, axis-angle [rad]")
    p.add_argument("--steps", type=int, default=1, help="load steps along the depth")
    p.add_argument("--full", action="store_true", help="plain full-space FEM (no null space)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--picture", default=None, help="output .png (surface coloured by |d|)")
    return p


def _contact_setup(scene, args):
    from ..fem.contact import contact_pose, surface_normals

    mesh = scene.mesh
    x_s = scene.subspace.deform(scene.subspace.rest_state())
    if args.collider not in scene.colliders:
        raise ConfigError(f"scene {scene.name!r} has no collider {args.collider!r}; "
                          f"expected one of {sorted(scene.colliders)}")
    col = scene.colliders[args.collider]
    if args.pose is not None:
        pose = Pose.from_quat(args.pose[:3], np.asarray(args.pose[3:]) / np.linalg.norm(args.pose[3:]))
        point = pose.t
    else:
        if args.contact_point is not None:
            sn = mesh.surface_nodes
            i = int(sn[np.argmin(np.linalg.norm(mesh.nodes[sn] - np.asarray(args.contact_point),
                                                axis=1))])
        else:
            i = int(args.contact_node)
        if i < 0 or i >= mesh.n_nodes or i not in set(mesh.surface_nodes.tolist()):
            raise ConfigError(f"--contact-node must be a surface node index in [0, "
                              f"{mesh.n_nodes}), got {i}")
        depth = args.depth
        if depth is None:
            depth = 0.5 * float(scene.max_depth.get(args.collider, 0.3 * col.radius))
        if not depth > 0:
            raise ConfigError(f"--depth must be > 0 m, got {depth}")
        normal = surface_normals(x_s, mesh.faces)[i]
        pose = contact_pose(col, x_s[i], normal, depth, axis_angle_to_matrix(args.rotation))
        point = x_s[i]
    return x_s, col, pose, point


def picture(path: str, mesh, x: np.ndarray, d: np.ndarray, title: str) -> None:
    """Boundary surface of the deformed mesh coloured by |d| (per face, mean of its nodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    mag = np.linalg.norm(d, axis=1)
    fval = mag[mesh.faces].mean(axis=1)
    vmax = max(float(fval.max()), 1e-12)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(111, projection="3d")
    cmap = plt.get_cmap("viridis")
    coll = Poly3DCollection(x[mesh.faces], facecolors=cmap(fval / vmax), edgecolors="none")
    ax.add_collection3d(coll)
    lo, hi = x.min(axis=0), x.max(axis=0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=ax, shrink=0.7, label="|d| [m]")
    ax.set_title(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from ..fem.solver import NullSpaceSolver, SolverSettings, solve_full
        from ..scenes import build_scene

        scene = build_scene(args.scene, args.variant)
        mesh = scene.mesh
        x_s, col, pose, point = _contact_setup(scene, args)
        settings = SolverSettings(load_steps=max(1, args.steps))
        if args.full:
            fixed = np.asarray(scene.fixed_nodes, np.int64)
            if fixed.size == 0:  # free-floating object: hold the far side
                dist = np.linalg.norm(x_s - point, axis=1)
                fixed = np.flatnonzero(dist >= np.quantile(dist, 0.8))
            res = solve_full(mesh, scene.material, col, pose, fixed, settings, x0=x_s)
            res.d = res.x - x_s
        else:
            solver = NullSpaceSolver(mesh, scene.material, scene.subspace.basis,
                                     scene.fixed_nodes, settings)
            res = solver.solve(x_s, col, pose)
    except ContactDeformError as exc:
        print(f"contact-deform-fem: error: {exc}", file=sys.stderr)
        return 2
    np.savez(args.out, nodes=res.x, rest=mesh.nodes, x_s=x_s, displacement=res.d,
             contact_force=res.force, iterations=res.iterations,
             cg_iterations=res.cg_iterations, residual=res.residual,
             converged=res.converged, seconds=res.seconds,
             max_penetration=res.max_penetration, pose=pose.matrix(),
             collider=args.collider, scene=scene.name, variant=scene.variant,
             scene_digest=scene.digest(), method="full" if args.full else "nullspace")
    print(f"{scene.name}/{scene.variant} {args.collider}: {'full' if args.full else 'null-space'}"
          f" solve, {res.iterations} Newton / {res.cg_iterations} CG iterations, "
          f"{res.seconds:.2f} s, converged={res.converged}, residual={res.residual:.2e}, "
          f"force={np.array2string(res.force, precision=4)} N, "
          f"max |d|={np.abs(res.d).max():.3e} m -> {args.out}")
    if args.picture:
        picture(args.picture, mesh, res.x, res.d,
                f"{scene.name} / {args.collider}: |F| = {np.linalg.norm(res.force):.3g} N")
    return 0 if res.converged else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
