"""``contact-deform-bench --out DIR``: step, field, FEM, mesh output and node latency figures.

Writes DIR/bench.json and DIR/bench.md (contact_deform/bench.py). ``--quick``: small scene
variants, a few steps, no node (the tests); ``--scenes``, ``--steps`` narrow a run.
One thread: OPENBLAS_NUM_THREADS=1 (set here, before numpy loads) and torch 1 thread.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _f(v, nd=2) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, list):
        return ", ".join(_f(x, nd) for x in v)
    if isinstance(v, bool):
        return str(v)
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def to_markdown(res: dict) -> str:
    """bench.md: the per-scene table, scaling, node latency and the target checks."""
    from ..bench import FEM_AGREEMENT_M, FEM_LOAD_STEPS, FEM_REFERENCE_LOAD_STEPS

    env = res["environment"]
    L = ["# contact-deform-bench", "",
         f"Started {env['started']}; {env['cpus']} CPUs, load average {_f(env['loadavg'][0])} "
         f"at start, {_f(env['loadavg_end'][0])} at end (a shared machine: absolute times are "
         f"noisy, ratios measured side by side). torch threads {env['torch_threads']}, "
         f"OPENBLAS_NUM_THREADS={env['OPENBLAS_NUM_THREADS']}.", "",
         "| scene | variant | field | surface vertices | step median [ms] | step p99 [ms] | "
         "step CPU median [ms] | no-contact step [ms] | field [ms] | points evaluated | "
         "FEM solve [ms] | speed-up | mesh out [ms] | mesh out 20k [ms] |",
         "|" + "---|" * 14]
    def star(s):  # a solve stopped at its iteration limit: its time is a lower bound
        return " *" if s.get("fem_converged") is False else ""

    for n, s in res["scenes"].items():
        L.append(f"| {n} | {s['variant']} | {s['field']} | {s['surface_vertices']} | "
                 f"{_f(s['step_ms_median'])} | {_f(s['step_ms_p99'])} | {_f(s['step_cpu_ms_median'])} | "
                 f"{_f(s['no_contact_step_ms_median'])} | {_f(s['field_ms_median'])} | "
                 f"{s['points_evaluated']} | {_f(s['fem_solve_ms'], 0)}{star(s)} | "
                 f"{_f(s['speedup_vs_fem'], 0)}{star(s)} | "
                 f"{_f(s['mesh_output_ms_median'])} | {_f(s['mesh_output_ms_median_20k'])} |")
    if any(star(s) for s in res["scenes"].values()):
        L += ["", "\\* the FEM solve stopped at its iteration limit without converging: its time "
              "(and the speed-up) is a lower bound."]
    L += ["", "Step times: wall (perf_counter) per Simulator.step(), frames with the collider in "
          "contact along the driver's press; CPU = thread CPU time of the same calls. Field = "
          "the field runtime's prepare + evaluate inside those steps (a timing wrapper). FEM = "
          "fem.solver.solve_full of the deepest pose of the window, from the rest shape, on the "
          f"cheapest load path ({', '.join(map(str, FEM_LOAD_STEPS))} steps) whose solution lies "
          f"within {FEM_AGREEMENT_M * 1e6:g} um of the {FEM_REFERENCE_LOAD_STEPS}-step "
          "path's (a one-step press can settle in another equilibrium; load steps per scene: "
          + ", ".join(f"{n} {s.get('fem_load_steps')}" for n, s in res["scenes"].items()) +
          "). Mesh "
          "output = TriangleListMarker + PointCloudXYZ serialise + rclpy publish of both."]
    kr = [(n, s) for n, s in res["scenes"].items() if s.get("step_ms_median_numpy") is not None]
    if kr:
        L += ["", "## Compiled kernels against the numpy path", "",
              "The same step window run twice in this process: with the compiled kernels "
              "(contact_deform.kernels, numba) and with them off (CONTACT_DEFORM_KERNELS=0). The second "
              "run starts from Simulator.reset(), where the lagged elastic Hessian's refresh "
              "schedule differs, hence the small vertex difference (stepped in lock-step, the "
              "two paths agree to rounding: test/test_kernels.py).", "",
              "| scene | kernels: step median / p99 [ms] | numpy: step median / p99 [ms] | "
              "speed-up | largest vertex difference [m] |", "|---|---|---|---|---|"]
        for n, s in kr:
            L.append(f"| {n} | {_f(s['step_ms_median'])} / {_f(s['step_ms_p99'])} | "
                     f"{_f(s['step_ms_median_numpy'])} / {_f(s['step_ms_p99_numpy'])} | "
                     f"{_f(s['kernels_speedup'])} | {s['kernels_max_vertex_difference_m']:.1e} |")
    elif not env.get("kernels", True):
        L += ["", f"Compiled kernels off ({env.get('kernels_error') or 'switched off'}): the "
              "numpy path throughout."]
    sc = res.get("scaling")
    if sc:
        L += ["", f"## Scaling (hand, {sc['collider']}; {sc['note']})", "",
              "| render spacing [m] | surface vertices | points within reach | step median [ms] | "
              "step CPU [ms] | field [ms] | field CPU [ms] |", "|---|---|---|---|---|---|---|"]
        for r in sc["rows"]:
            L.append(f"| {r['render_spacing']} | {r['surface_vertices']} | {r['points_within_reach']} "
                     f"| {_f(r['step_ms_median'])} | {_f(r['step_cpu_ms_median'])} | "
                     f"{_f(r['field_ms_median'])} | {_f(r['field_cpu_ms_median'])} |")
        L.append(f"\nField cost {_f(sc['field_cpu_ms_per_1k_points'], 3)} ms CPU per 1000 "
                 f"points (least squares through the origin; the check uses CPU time).")
    nd = res.get("node") or {}
    L += ["", "## Node (pose from another process -> mesh received)", ""]
    if nd.get("skipped"):
        L.append("Not run (--no-node / --quick).")
    else:
        L.append(f"hand full, colliders cube + sphere (fields: {nd['fields']}), "
                 f"{nd['duration_s']} s per rate: 90 Hz p50 {_f(nd['latency_ms_p50_90hz'])} ms, "
                 f"p99 {_f(nd['latency_ms_p99_90hz'])} ms; 500 Hz p50 "
                 f"{_f(nd['latency_ms_p50_500hz'])} ms, p99 {_f(nd['latency_ms_p99_500hz'])} ms. "
                 f"Steps received: {nd['steps_received_90hz']} (90 Hz run), "
                 f"{nd['steps_received_500hz']} (500 Hz run); poses used / sent: "
                 f"{nd['poses_used_90hz']} / {nd['poses_sent_90hz']}, "
                 f"{nd['poses_used_500hz']} / {nd['poses_sent_500hz']} (a pose superseded before "
                 f"any step used it is counted, not timed). The node's own steps over each run "
                 f"(its log; every step, with and without contact): median / p99 "
                 f"{_f(nd.get('node_step_ms_median_90hz'))} / {_f(nd.get('node_step_ms_p99_90hz'))} "
                 f"ms at 90 Hz, {_f(nd.get('node_step_ms_median_500hz'))} / "
                 f"{_f(nd.get('node_step_ms_p99_500hz'))} ms at 500 Hz.")
    L += ["", "## Targets", "", "Judged on wall time; the thread-CPU figure (this process "
          "only, immune to the other load) is shown beside it.", "",
          "| target | measured | CPU-time figure | limit | met |", "|---|---|---|---|---|"]
    for t in res["targets"]:
        met = "not measured" if t["met"] is None else ("yes" if t["met"] else "NO")
        L.append(f"| {t['target']} | {_f(t['measured'])} | {_f(t.get('measured_cpu'))} | "
                 f"{t['limit']} | {met} |")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[k] = "1"  # effective only if numpy is not loaded yet (a console script)
    p = argparse.ArgumentParser(prog="contact-deform-bench", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--quick", action="store_true",
                   help="small variants, few steps, no FEM on full meshes, no node")
    p.add_argument("--scenes", nargs="+", default=["jelly", "duck", "hand"],
                   choices=["jelly", "duck", "hand"])
    p.add_argument("--steps", type=int, default=None, help="timed steps with contact per scene")
    p.add_argument("--variant", choices=["small", "full"], default=None,
                   help="scene variant (default full; small with --quick)")
    p.add_argument("--no-fem", action="store_true", help="skip the full-space FEM solves")
    p.add_argument("--no-scaling", action="store_true", help="skip the three-resolution run")
    p.add_argument("--no-node", action="store_true", help="skip the node latency run")
    p.add_argument("--node", action="store_true", help="run the node latency even with --quick")
    p.add_argument("--node-duration", type=float, default=None, help="seconds per input rate")
    p.add_argument("--no-ros", action="store_true", help="mesh output: build only, no publish")
    p.add_argument("--no-kernel-compare", action="store_true",
                   help="skip the second step window with the compiled kernels off")
    a = p.parse_args(argv)
    if a.steps is not None and a.steps < 1:
        p.error(f"--steps must be >= 1, got {a.steps}")
    from ..bench import BenchOptions, run
    from ..errors import ContactDeformError

    kw = {"scenes": tuple(a.scenes)}
    if a.steps is not None:
        kw["steps"] = a.steps
    if a.variant is not None:
        kw["variant"] = a.variant
    if a.node_duration is not None:
        kw["node_duration"] = a.node_duration
    opt = BenchOptions.quick(**kw) if a.quick else BenchOptions(**kw)
    opt.fem = opt.fem and not a.no_fem
    opt.scaling = opt.scaling and not a.no_scaling
    opt.node = (opt.node or a.node) and not a.no_node
    opt.ros = not a.no_ros
    opt.compare_kernels = not a.no_kernel_compare
    try:
        res = run(opt, a.out)
    except ContactDeformError as exc:
        print(f"contact-deform-bench: error: {exc}", file=sys.stderr)
        return 2
    for t in res["targets"]:
        met = "not measured" if t["met"] is None else ("met" if t["met"] else "NOT MET")
        print(f"{t['target']}: {t['measured']} ({t['limit']}): {met}")
    (a.out / "bench.md").write_text(to_markdown(res))
    print(f"wrote {a.out / 'bench.json'} and bench.md")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
