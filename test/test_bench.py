"""contact-deform-bench (issue 6): a tiny smoke run (keys, finiteness; never timings) and the
pieces it is built from, checked against references."""
import json
import math

import numpy as np
import pytest

from contact_deform import bench
from contact_deform.cli.bench import main

SCENE_KEYS = ("surface_vertices", "step_ms_median", "step_ms_p99", "no_contact_step_ms_median",
              "field_ms_median", "points_evaluated", "fem_solve_ms", "mesh_output_ms_median",
              "mesh_output_ms_median_20k", "speedup_vs_fem")
NODE_KEYS = ("latency_ms_p50_90hz", "latency_ms_p99_90hz", "latency_ms_p99_500hz")


def _finite_positive(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


def test_quick_run_writes_json_and_markdown(tmp_path):
    out = tmp_path / "b"
    assert main(["--out", str(out), "--quick", "--steps", "3"]) == 0
    res = json.loads((out / "bench.json").read_text())
    assert set(res["scenes"]) == {"jelly", "duck", "hand"}
    for name, s in res["scenes"].items():
        for k in SCENE_KEYS:
            assert _finite_positive(s[k]), (name, k, s[k])
        assert s["variant"] == "small"
        assert s["field"] in ("shipped", "untrained")
        assert s["steps_timed"] == 3 and s["steps_in_contact"] >= 1
        assert s["points_evaluated"] <= s["surface_vertices"]
        assert isinstance(s["fem_converged"], bool) and s["fem_iterations"] >= 1
        # the baseline's load path: the reference's, or a cheaper one that reached it
        assert s["fem_load_steps"] in (1, 2, 4, 8) and s["fem_reference_load_steps"] == 8
        if s["fem_load_steps"] < 8:
            last = s["fem_load_path_trials"][-1]
            assert last["load_steps"] == s["fem_load_steps"] and last["converged"]
            assert last["max_distance_to_reference_mm"] <= 1e3 * bench.FEM_AGREEMENT_M
        if s["kernels"]:  # the same window on the numpy path, side by side
            assert _finite_positive(s["step_ms_median_numpy"]) and s["kernels_speedup"] > 0
            assert s["kernels_max_vertex_difference_m"] < 1e-4
    # the scaling rows: one collider, three distinct render resolutions, growing vertex counts
    rows = res["scaling"]["rows"]
    assert len(rows) == 3
    nv = [r["surface_vertices"] for r in rows]
    assert nv == sorted(nv) and len(set(nv)) == 3
    assert all(0 < r["points_within_reach"] <= r["surface_vertices"] for r in rows)
    assert all(_finite_positive(r["field_cpu_ms_median"]) for r in rows)
    for k in NODE_KEYS:  # --quick skips the node: the keys are there, null
        assert k in res["node"] and res["node"][k] is None
    md = (out / "bench.md").read_text()
    assert "| hand | small |" in md and "## Targets" in md
    assert ("## Compiled kernels against the numpy path" in md) == res["environment"]["kernels"]
    assert {t["met"] for t in res["targets"] if "node" in t["target"]} == {None}


def test_timed_field_is_transparent():
    from contact_deform.dynamics.contact import RadialField

    rf = RadialField(0.01, 0.02, reach=0.05, max_displacement=0.004)
    tf = bench.TimedField(rf)
    F = np.zeros((2, 3, 4))
    tf.prepare(F, np.eye(3), np.zeros(3))
    rng = np.random.default_rng(0)
    z = rng.normal(scale=0.01, size=(17, 3))
    r1, J1 = tf.evaluate(z, None, grad=True)
    r2, J2 = rf.evaluate(z, None, grad=True)
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(J1, J2)
    assert (tf.points, tf.calls) == (17, 1)
    assert tf.reach == 0.05 and tf.max_displacement == 0.004  # delegated attributes
    assert tf.seconds >= 0 and tf.cpu_seconds >= 0
    tf.reset()
    assert (tf.points, tf.calls, tf.seconds) == (0, 0, 0.0)


def test_window_frames_are_in_contact():
    """Every timed frame of the window has the collider past first touch (driver travel > 0)
    and the window is centred on the deepest point when it fits."""
    from contact_deform.ros.driver import SCRIPTS

    dt = 1 / 90
    for scene, col in bench.MAIN_COLLIDER.items():
        s = SCRIPTS[scene][col]
        times, warm = bench._window(scene, col, 20, dt)
        assert len(times) == warm + 20 and warm >= 2
        w = 2 * np.pi * (times[warm:] + s.phase) / s.period
        travel = -s.clearance + (s.clearance + s.depth) * 0.5 * (1 - np.cos(w))
        assert travel.min() > 0, (scene, travel.min())
        np.testing.assert_allclose(times[warm] + 10 * dt, 0.5 * s.period - s.phase, atol=1e-12)


def test_grid_surface_counts_and_orientation():
    V, F = bench.grid_surface(20_000)
    assert V.shape == (20_000, 3)
    assert F.shape == (2 * 99 * 199, 3) and F.min() == 0 and F.max() == 19_999
    assert np.unique(F).size == 20_000  # every vertex used
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert np.all(n[:, 2] > 0)  # consistent orientation (+z)


def test_mesh_output_bytes_round_trip():
    """The bytes the benchmark publishes decode to the vertices (float32 cloud, marker corners)."""
    from contact_deform.ros.meshmsg import (PointCloudXYZ, TriangleListMarker, read_marker_points,
                                            read_pointcloud_xyz)

    V, F = bench.grid_surface(1000)
    (sec, nsec, frame), P = read_pointcloud_xyz(PointCloudXYZ(len(V), "world").serialize(V, 3, 4))
    np.testing.assert_array_equal(P, V.astype(np.float32))
    assert (sec, nsec, frame) == (3, 4, "world")
    _, M = read_marker_points(TriangleListMarker(F, "world").serialize(V, 3, 4))
    np.testing.assert_array_equal(M.reshape(-1, 3), V[F.ravel()])
    r = bench.mesh_output(V, F, reps=2, pubs=None)
    assert r["vertices"] == 1000 and r["faces"] == len(F) and r["published"] is False
    assert r["cloud_bytes"] > 12 * 1000 and r["marker_bytes"] > 24 * 3 * len(F)


def test_untrained_checkpoint_loads_for_its_scene(tmp_path):
    from contact_deform.dynamics.fields import load_fields
    from contact_deform.errors import CheckpointError
    from contact_deform.scenes import build_scene

    scene = build_scene("jelly", "small")
    path = bench.untrained_checkpoint(scene, "sphere", tmp_path / "u.pt")
    rt = load_fields(scene, {"sphere": path})["sphere"]
    assert rt.n_handles == scene.subspace.n_handles
    rt.prepare(scene.subspace.frames(scene.subspace.rest_state()), np.eye(3), np.zeros(3))
    W = scene.render_weights()[:50].astype(np.float32)
    r, _ = rt.evaluate(np.zeros((50, 3)), W)
    # output scale r_std = 1 mm times |tanh-net output| (< 1 + |bias| for this init)
    assert np.all(np.isfinite(r)) and np.abs(r).max() < 3e-3
    with pytest.raises(CheckpointError):
        load_fields(build_scene("jelly", "full"), {"sphere": path})  # another scene's digest


def test_targets_logic():
    s = {"step_ms_median": 3.0, "step_cpu_ms_median": 2.0, "speedup_vs_fem": 2000.0,
         "no_contact_ratio": 0.5, "no_contact_step_cpu_ms_median": 0.2}
    res = {"scenes": {"duck": s}, "mesh_output_20k": {"ms_median": 2.5, "cpu_ms_median": 1.0},
           "node": {"latency_ms_p99_90hz": None},
           "scaling": {"field_vs_proportional": [1.0, 1.2], "field_within_1p5x_of_proportional": True}}
    met = {t["target"]: t["met"] for t in bench.targets(res)}
    assert met["duck: step with contact, median [ms]"] is True
    assert met["duck: speed-up vs full FEM"] is True
    assert met["duck: no-contact / contact step"] is False
    assert met["mesh output, 20k vertices [ms]"] is False
    assert met["node pose -> mesh p99 at 90 Hz [ms]"] is None
    assert met["field time / proportional to points within reach"] is True


class _FakeFem:
    """solve_full stand-in: the solution of an n-step load path is x_ref + offsets[n]."""

    def __init__(self, n_nodes, offsets, converged):
        self.n, self.offsets, self.converged, self.calls = n_nodes, offsets, converged, []

    def __call__(self, mesh, material, collider, pose, fixed, settings, x0=None):
        from types import SimpleNamespace

        k = settings.load_steps
        self.calls.append(k)
        return SimpleNamespace(x=np.full((self.n, 3), 0.01) + self.offsets[k], iterations=3 * k,
                               converged=self.converged[k], energy=1.0 + self.offsets[k])


@pytest.mark.parametrize("offsets, converged, expect_steps, expect_calls", [
    # one step lands 1 mm away (another equilibrium), two steps agree to 0.1 um: two
    ({1: 1e-3, 2: 1e-7, 4: 0.0, 8: 0.0}, {1: True, 2: True, 4: True, 8: True}, 2, [8, 1, 2]),
    # two steps agree but stopped unconverged: four
    ({1: 1e-3, 2: 1e-7, 4: 0.0, 8: 0.0}, {1: True, 2: False, 4: True, 8: True}, 4, [8, 1, 2, 4]),
    # none agrees: the reference itself
    ({1: 1e-3, 2: 2e-4, 4: 2e-5, 8: 0.0}, {1: True, 2: True, 4: True, 8: True}, 8, [8, 1, 2, 4]),
    # the reference did not converge: no candidate can be checked against it
    ({1: 0.0, 2: 0.0, 4: 0.0, 8: 0.0}, {1: True, 2: True, 4: True, 8: False}, 8, [8]),
])
def test_fem_baseline_takes_the_cheapest_load_path_that_reaches_the_reference(
        monkeypatch, offsets, converged, expect_steps, expect_calls):
    from contact_deform.fem import solver
    from contact_deform.geometry import Pose
    from contact_deform.scenes import build_scene

    scene = build_scene("jelly", "small")
    fake = _FakeFem(scene.mesh.n_nodes, offsets, converged)
    monkeypatch.setattr(solver, "solve_full", fake)
    out = bench.fem_solve(scene, "sphere", Pose(np.eye(3), np.array([0.0, 0.0, 0.07])))
    assert fake.calls == expect_calls
    assert out["fem_load_steps"] == expect_steps
    assert out["fem_iterations"] == 3 * expect_steps
    assert out["fem_converged"] == converged[expect_steps]
    assert out["fem_reference_converged"] == converged[8]
    tr = out["fem_load_path_trials"]
    assert [t["load_steps"] for t in tr] == expect_calls[1:]
    for t in tr:
        assert t["max_distance_to_reference_mm"] == pytest.approx(1e3 * offsets[t["load_steps"]],
                                                                  abs=1e-12)
