"""contact-deform-fem: solve one ground-truth contact (paper Section 4.3) and write it out.

    contact-deform-fem --scene duck --variant small --collider sphere --contact-node 12 \
        --depth 0.004 --out contact.npz --picture contact.png

The subspace state is the rest state (x_s = rest nodes). The collider is placed either by
an explicit world pose (--pose x y z qx qy qz qw) or against a surface node along its
outward normal, penetrating by --depth (--contact-node i or --contact-point x y z, optional --rotation axis-angle).
Default: the null-space solve (d in null(U^T)); --full: the plain full-space FEM with the
scene's Dirichlet nodes (a free-floating scene instead fixes the 20% of nodes furthest from
the contact, so that the full problem is well posed).

Mesh convergence (fem/refine.py): --refine N solves the same contact again on the mesh
refined 1:8 N times and reports, at the simulation nodes, how far the simulation mesh's
solution is from the refined one (||d - d_refined|| / ||d_refined||) and the two contact
forces. Stored samples: --data DIR --index K [K ...] solves samples of a generated set again
from a cold start as the set was made (from the configuration's free relaxation; pressed
from first touch if the set was pressed), on the mesh the set was solved on (the simulation
mesh, or for a set generated with --refine-radius that mesh refined around each sample's
contact node; how far from the stored target) and, with --refine N, on the uniformly refined
mesh; --out is then a .json summary.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from ..errors import ContactDeformError, ConfigError
from ..geometry import Pose, axis_angle_to_matrix


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="contact-deform-fem", description=__doc__.split("\n")[0])
    p.add_argument("--scene", default=None, help="scene name (required unless --data)")
    p.add_argument("--variant", default="small", choices=["small", "full"])
    p.add_argument("--collider", default=None,
                   help="collider name in the scene (required unless --data)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--pose", nargs=7, type=float, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                   help="collider world pose (position [m], quaternion x y z w)")
    g.add_argument("--contact-node", type=int, help="surface node the collider presses on")
    g.add_argument("--contact-point", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="press on the surface node nearest to this rest-frame point [m]")
    g.add_argument("--data", default=None,
                   help="a generated sample directory: solve its samples --index again")
    p.add_argument("--index", type=int, nargs="+", default=None,
                   help="sample file indices of --data to solve again")
    p.add_argument("--depth", type=float, default=None, help="penetration depth [m] "
                   "(--contact-node/--contact-point; default: half the scene's max depth for the collider)")
    p.add_argument("--rotation", nargs=3, type=float, default=(0.0, 0.0, 0.0),
                   metavar=("AX", "AY", "AZ"), help="collider rotation, axis-angle [rad]")
    p.add_argument("--steps", type=int, default=1, help="load steps along the depth")
    p.add_argument("--full", action="store_true", help="plain full-space FEM (no null space)")
    p.add_argument("--refine", type=int, default=0, metavar="N",
                   help="also solve on the mesh refined 1:8 N times (mesh convergence)")
    p.add_argument("--neighbours", type=float, default=None, metavar="RHO",
                   help="--data: also press at 4 poses +-RHO [m] along the tangent plane and "
                        "continue each back to the sample's pose (is the target a function "
                        "of the pose? fem/neighbours.py)")
    p.add_argument("--out", required=True, help="output .npz (--data: output .json)")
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


def _check_args(args) -> None:
    if args.refine < 0:
        raise ConfigError(f"--refine must be >= 0 (refinement levels), got {args.refine}")
    if args.data is not None:
        if not args.index:
            raise ConfigError("--data needs --index K [K ...] (the samples to solve again)")
        if args.full or args.picture:
            raise ConfigError("--data solves stored null-space samples: --full and --picture "
                              "do not apply")
        if args.neighbours is not None and not args.neighbours > 0:
            raise ConfigError(f"--neighbours must be a shift > 0 [m], got {args.neighbours}")
        if not str(args.out).endswith(".json"):
            raise ConfigError(f"--data writes a .json summary: --out must end in .json, got "
                              f"{args.out!r}")
        return
    for flag, given in (("--index", args.index), ("--neighbours", args.neighbours is not None)):
        if given:
            raise ConfigError(f"{flag} needs --data DIR")
    for flag in ("scene", "collider"):
        if getattr(args, flag) is None:
            raise ConfigError(f"--{flag} is required (unless --data)")


def _solve(scene, col, pose, x_s, point, settings, full: bool, refine: int):
    """(result on the simulation mesh, refined result or None, RefinedProblem or None)."""
    from ..fem.refine import RefinedProblem, RefinedSolver, refined_fixed_nodes
    from ..fem.solver import NullSpaceSolver, solve_full

    mesh = scene.mesh
    if full:
        fixed = np.asarray(scene.fixed_nodes, np.int64)
        if fixed.size == 0:  # free-floating object: hold the far side
            dist = np.linalg.norm(x_s - point, axis=1)
            fixed = np.flatnonzero(dist >= np.quantile(dist, 0.8))
        res = solve_full(mesh, scene.material, col, pose, fixed, settings, x0=x_s)
        res.d = res.x - x_s
        if not refine:
            return res, None, None
        pr = RefinedProblem(mesh, scene.subspace.basis, fixed, refine)
        xf = pr.lift(x_s)
        ref = solve_full(pr.mesh, scene.material, col, pose,
                         refined_fixed_nodes(fixed, pr.P), settings, x0=xf)
        ref.d = ref.x - xf
        return res, ref, pr
    res = NullSpaceSolver(mesh, scene.material, scene.subspace.basis, scene.fixed_nodes,
                          settings).solve(x_s, col, pose)
    if not refine:
        return res, None, None
    rs = RefinedSolver(mesh, scene.material, scene.subspace.basis, scene.fixed_nodes,
                       settings, refine)
    return res, rs.solve(x_s, col, pose), rs.problem


def _convergence_text(res, ref, pr) -> tuple[str, float]:
    from ..fem.refine import relative_difference

    diff = relative_difference(pr.restrict(ref.d), res.d)
    times = "once" if pr.levels == 1 else f"{pr.levels} times"
    return (f"refined {times} ({pr.mesh.n_nodes} nodes, {len(pr.mesh.tets)} tets): "
            f"{ref.iterations} Newton iterations, {ref.seconds:.1f} s, converged="
            f"{ref.converged}; at the simulation nodes ||d - d_refined|| / ||d_refined|| = "
            f"{diff:.3f}; |force| {np.linalg.norm(res.force):.4g} N (refined "
            f"{np.linalg.norm(ref.force):.4g} N)"), diff


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        _check_args(args)
        if args.data is not None:
            return _stored(args)
        from ..fem.solver import SolverSettings
        from ..scenes import build_scene

        scene = build_scene(args.scene, args.variant)
        mesh = scene.mesh
        x_s, col, pose, point = _contact_setup(scene, args)
        settings = SolverSettings(load_steps=max(1, args.steps))
        res, ref, pr = _solve(scene, col, pose, x_s, point, settings, args.full, args.refine)
    except ContactDeformError as exc:
        print(f"contact-deform-fem: error: {exc}", file=sys.stderr)
        return 2
    extra = {}
    if ref is not None:
        text, diff = _convergence_text(res, ref, pr)
        extra = dict(refine_levels=pr.levels, refined_nodes=pr.mesh.n_nodes,
                     displacement_refined=pr.restrict(ref.d), contact_force_refined=ref.force,
                     converged_refined=ref.converged, seconds_refined=ref.seconds,
                     refine_relative_difference=diff)
    np.savez(args.out, nodes=res.x, rest=mesh.nodes, x_s=x_s, displacement=res.d,
             contact_force=res.force, iterations=res.iterations,
             cg_iterations=res.cg_iterations, residual=res.residual,
             converged=res.converged, seconds=res.seconds,
             max_penetration=res.max_penetration, pose=pose.matrix(),
             collider=args.collider, scene=scene.name, variant=scene.variant,
             scene_digest=scene.digest(), method="full" if args.full else "nullspace", **extra)
    print(f"{scene.name}/{scene.variant} {args.collider}: {'full' if args.full else 'null-space'}"
          f" solve, {res.iterations} Newton / {res.cg_iterations} CG iterations, "
          f"{res.seconds:.2f} s, converged={res.converged}, residual={res.residual:.2e}, "
          f"force={np.array2string(res.force, precision=4)} N, "
          f"max |d|={np.abs(res.d).max():.3e} m -> {args.out}")
    if ref is not None:
        print(text)
    if args.picture:
        picture(args.picture, mesh, res.x, res.d,
                f"{scene.name} / {args.collider}: |F| = {np.linalg.norm(res.force):.3g} N")
    return 0 if res.converged and (ref is None or ref.converged) else 1


def _stored(args) -> int:
    """--data DIR --index K ...: the samples solved again from a cold start (as
    ``evaluate.fem_inprocess``), on the simulation mesh and, with --refine, refined."""
    import json
    from pathlib import Path

    from ..datagen import solver_for
    from ..fem.contact import surface_normals
    from ..fem.neighbours import check_sample, summary as neighbour_summary
    from ..fem.refine import RefinedSolver, relative_difference
    from ..field.data import SampleSet
    from ..heldout import (cold_press, cold_start, heldout_press_step, load_steps,
                           refined_contact, set_solver_settings, stored_displacement,
                           task_normals)
    from ..scenes import build_scene

    ss = SampleSet(args.data)
    meta = ss.meta
    for flag, key in (("scene", "scene"), ("collider", "collider")):
        given = getattr(args, flag)
        if given is not None and given != meta.get(key):
            raise ConfigError(f"--{flag} {given!r} differs from {args.data}'s {meta.get(key)!r}")
    scene = build_scene(meta["scene"], meta.get("variant", "full"))
    if meta.get("scene_digest") != scene.digest():
        raise ConfigError(f"{args.data}: made for scene digest {meta.get('scene_digest')}, but "
                          f"{scene.name}/{scene.variant} is now {scene.digest()}")
    col = scene.colliders[meta["collider"]]
    settings = set_solver_settings(meta)
    step, normals = heldout_press_step(meta), task_normals(args.data, meta)
    radius = meta.get("sampling", {}).get("refine_radius")  # a set solved on refined meshes
    solver = solver_for(scene, radius, settings)
    refined = (RefinedSolver(scene.mesh, scene.material, scene.subspace.basis,
                             scene.fixed_nodes, settings, args.refine) if args.refine else None)
    free: dict = {}
    records, checks, ok = [], [], True
    for k in args.index:
        s = ss.load(int(k))
        R = np.asarray(s["R"], np.float64)
        load, d0 = cold_press(s, normals, step)
        x_s = scene.subspace.deform(s["q"])
        sample_solver = solver(s["contact_node"])
        d0 = cold_start(sample_solver, x_s, col, d0)  # a refined set: its own free relaxation
        res = sample_solver.solve(x_s, col, load, d0)
        d_res = res.d[:scene.mesh.n_nodes]  # at the simulation nodes
        d_free = np.zeros_like(x_s) if d0 is None else np.asarray(d0)[:scene.mesh.n_nodes]
        gt = stored_displacement(s)
        r_stored = np.asarray(s["r"], np.float64)
        rec = {"index": int(k), "depth": float(s["depth"]), "load_steps": load_steps(load),
               "converged": bool(res.converged), "seconds": res.seconds,
               "force": res.force.tolist(),
               "difference_from_stored": relative_difference(gt, d_res)}
        if refined is not None:
            d_ref, ref, t_free = refined_contact(refined, scene, col, s, normals, step, free)
            pr = refined.problem
            if t_free is not None:
                rec["seconds_refined_free_relaxation"] = t_free
            rec.update(refine_levels=pr.levels, refined_nodes=pr.mesh.n_nodes,
                       converged_refined=bool(ref.converged), seconds_refined=ref.seconds,
                       force_refined=ref.force.tolist(),
                       # the contact parts (what the field learns), at the simulation nodes
                       target_difference_from_refined=relative_difference(d_ref @ R, r_stored),
                       resolve_difference_from_refined=relative_difference(
                           d_ref @ R, (d_res - d_free) @ R))
            ok &= bool(ref.converged)
        if args.neighbours is not None:
            nrm = normals.get(int(s.get("task", -1)))
            if nrm is None:  # a set solved in one load step: the surface normal there
                nrm = surface_normals(x_s, scene.mesh.faces)[int(s["contact_node"])]
            chk = check_sample(sample_solver, x_s, col, load, d0, nrm, args.neighbours,
                               scene.mesh.n_nodes, base=res,
                               continued=not settings.friction > 0)
            checks.append(chk)
            rec["neighbours"] = chk.to_dict()
        ok &= bool(res.converged)
        records.append(rec)
        print(json.dumps(rec), flush=True)
    summary = {"data": str(args.data), "scene": scene.name, "variant": scene.variant,
               "collider": meta["collider"], "press_step": step, "refine": args.refine,
               "refine_radius": radius,
               "samples": records}
    if checks:
        summary["neighbours"] = neighbour_summary(checks)
        nb = summary["neighbours"]
        text = (f"neighbours at +-{args.neighbours * 1e3:.3g} mm: median difference "
                f"{nb['neighbour_difference_median']:.3f} (max "
                f"{nb['neighbour_difference_max']:.3f})")
        if nb["continued"]:
            text += (f"; {nb['samples_with_other_equilibria']} of {nb['samples']} samples have "
                     f"another equilibrium at their pose "
                     f"({nb['samples_with_lower_energy_equilibria']} of lower energy), median "
                     f"distance {nb['other_equilibrium_distance_median']:.3f}")
        print(text)
    if args.refine:
        summary["target_difference_from_refined_mean"] = float(np.mean(
            [r["target_difference_from_refined"] for r in records]))
    Path(args.out).write_text(json.dumps(summary, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
