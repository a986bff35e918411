"""contact-deform-generate on the small jelly: files, null space, resume, failures, jobs."""
import json

import numpy as np
import pytest

from contact_deform import datagen
from contact_deform.cli import generate as cli
from contact_deform.errors import ConfigError, DataError
from contact_deform.field.data import SampleSet
from contact_deform.fem import solver as fem_solver
from contact_deform.paths import config_dir
from contact_deform.scenes import build_scene

TINY = {"configurations": 2, "locations": 2, "rotations": 1, "depths": 2, "max_depth": 0.01,
        "candidates": {"paths": 1, "steps": 2}}
N_SAMPLES = 2 * 2 * 1 * 2
COLLIDER = "sphere"


def _settings(**over):
    return datagen.load_settings("jelly", "small", {**TINY, **over})


def _run(out, **kw):
    return datagen.generate("jelly", COLLIDER, out, "small", kw.pop("settings", _settings()),
                            progress=False, log=lambda *a: None, **kw)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen_full")
    summary = _run(out)
    return out, summary


def test_settings_merge_defaults_scene_variant_and_flags():
    s = datagen.load_settings("jelly", "small", {"locations": 7, "seed": None})
    assert s.locations == 7 and s.seed == 0  # flag wins, None means "not given"
    assert s.region_min_z_fraction == 0.2  # jelly section
    assert s.configurations == 2 and s.candidates.paths == 2  # jelly.variants.small
    assert s.candidates.pose_candidates == 200  # defaults, merged into the nested section
    with pytest.raises(ConfigError):
        datagen.load_settings("jelly", "small", {"locatoins": 3})


def test_generation_writes_readable_null_space_samples(full_run):
    out, summary = full_run
    assert summary["planned"] == N_SAMPLES and summary["ok"] + summary["not_converged"] == N_SAMPLES
    assert summary["failed"] == 0
    s = SampleSet(out)
    assert len(s) == N_SAMPLES and s.indices().tolist() == list(range(N_SAMPLES))
    scene = build_scene("jelly", "small")
    assert s.meta["scene_digest"] == scene.digest() and s.meta["collider"] == COLLIDER
    sub = scene.subspace
    assert s.meta["subspace"] == {"n_handles": sub.n_handles, "n_dof": sub.n_dof}
    for key in ("material", "sampling", "solver"):
        assert key in s.meta
    U = scene.subspace.basis
    col_norm = np.sqrt(np.asarray(U.multiply(U).sum(axis=0)).ravel()).max()
    plan = json.loads((out / "plan.json").read_text())
    for z in s:
        r = z["r"]
        assert r.dtype == np.float32 and r.shape == (scene.mesh.n_nodes, 3)
        d = r.astype(np.float64) @ z["R"].T  # back to world: d = R r
        assert np.abs(d).max() > 1e-4  # the collider did deform it
        # the target lies in the null space of the basis: U^T d ~ 0 (float32 rounding)
        assert np.linalg.norm(U.T @ d.ravel()) <= 1e-6 * col_norm * np.linalg.norm(d)
        assert np.allclose(d[scene.fixed_nodes], 0.0)
        assert bool(z["converged"]) and z["residual"] < 1e-5
        task = plan["tasks"][int(z["index"]) // 2]
        assert int(z["contact_node"]) == task["contact_node"]
        assert np.isclose(float(z["depth"]), task["depths"][int(z["index"]) % 2])
        # the collider's support point along -normal sits depth below the contact point
        p, n = np.asarray(task["point"]), np.asarray(task["normal"])
        col = scene.colliders[COLLIDER]
        lead = z["R"] @ col.support(z["R"].T @ -n) + z["t"]
        assert np.allclose(lead, p - float(z["depth"]) * n, atol=1e-12)
        assert np.isclose(np.linalg.norm(n), 1.0)
        assert np.allclose(p, sub.deform(z["q"])[task["contact_node"]])
    depths = [plan["tasks"][t]["depths"] for t in range(len(plan["tasks"]))]
    assert all(0 < a < b <= 0.01 for a, b in depths)


def test_plan_is_deterministic_given_the_seed():
    scene = build_scene("jelly", "small")
    a = datagen.build_plan(scene, COLLIDER, _settings())
    b = datagen.build_plan(scene, COLLIDER, _settings())
    c = datagen.build_plan(scene, COLLIDER, _settings(seed=1))
    strip = lambda p: {k: v for k, v in p.items() if k != "configuration_seconds"}  # noqa: E731
    assert json.dumps(strip(a)) == json.dumps(strip(b))
    assert json.dumps(strip(a)) != json.dumps(strip(c))
    assert a["configuration_candidate_indices"][0] == 0  # the rest state is picked first


def test_interrupted_generation_resumes_without_redoing_samples(tmp_path, full_run):
    ref, _ = full_run
    out = tmp_path / "gen"
    first = _run(out, limit=3)  # stops in the middle of task 1 (2 depths per task)
    assert first["ok"] + first["not_converged"] == 3 and first["left_after_limit"] == N_SAMPLES - 3
    files = sorted((out / "samples").glob("*.npz"))
    assert [f.name for f in files] == ["000000.npz", "000001.npz", "000002.npz"]
    mtimes = {f.name: f.stat().st_mtime_ns for f in files}
    second = _run(out)
    assert second["already_done"] == 3 and second["to_solve"] == N_SAMPLES - 3
    assert second["ok"] + second["not_converged"] == N_SAMPLES - 3
    assert {f.name: f.stat().st_mtime_ns for f in files} == mtimes  # not rewritten
    a, b = SampleSet(out), SampleSet(ref)
    assert a.indices().tolist() == b.indices().tolist()
    for i in a.indices():
        za, zb = a.load(i), b.load(i)
        assert np.array_equal(za["R"], zb["R"]) and np.array_equal(za["t"], zb["t"])
        # sample 3 was warm-started from the float32 file of sample 2: equal to solver tolerance
        assert np.abs(za["r"] - zb["r"]).max() <= 1e-3 * np.abs(zb["r"]).max()
    third = _run(out)
    assert third["to_solve"] == 0 and third["already_done"] == N_SAMPLES


def test_a_different_request_on_the_same_directory_is_refused(tmp_path, full_run):
    ref, _ = full_run
    with pytest.raises(DataError, match="seed"):
        _run(ref, settings=_settings(seed=5))


def test_failed_solves_are_recorded_skipped_and_retried(tmp_path, monkeypatch):
    out = tmp_path / "gen"
    real = fem_solver.NullSpaceSolver.solve
    calls = {"n": 0}

    def flaky(self, x_s, collider, pose, d0=None, d0_pose=None):
        if np.linalg.norm(pose.t - x_s.mean(axis=0)) > 1.0:  # the no-contact relaxation
            return real(self, x_s, collider, pose, d0, d0_pose)
        calls["n"] += 1
        if calls["n"] == 2:
            raise fem_solver.SolverError("injected failure")
        return real(self, x_s, collider, pose, d0, d0_pose)

    monkeypatch.setattr(fem_solver.NullSpaceSolver, "solve", flaky)
    one = _settings(configurations=1)  # 4 samples, no candidate pushes
    s1 = _run(out, limit=3, settings=one)
    assert s1["failed"] == 1 and s1["ok"] + s1["not_converged"] == 2
    rec = SampleSet(out).failed()
    assert len(rec) == 1 and rec[0]["index"] == 1 and "injected failure" in rec[0]["reason"]
    assert not (out / "samples" / "000001.npz").exists()
    monkeypatch.setattr(fem_solver.NullSpaceSolver, "solve", real)
    s2 = _run(out, settings=one)
    assert s2["skipped_failed"] == 1 and s2["to_solve"] == 1
    s3 = _run(out, retry_failed=True, settings=one)
    assert s3["to_solve"] == 1 and s3["ok"] + s3["not_converged"] == 1
    assert len(SampleSet(out)) == 4 and SampleSet(out).failed() == []


def test_cli_with_two_jobs_matches_the_serial_run(tmp_path, full_run, capsys):
    ref, _ = full_run
    out = tmp_path / "gen"
    args = ["--scene", "jelly", "--variant", "small", "--collider", COLLIDER, "--out", str(out),
            "--configurations", "2", "--locations", "2", "--rotations", "1", "--depths", "2",
            "--max-depth", "0.01",
            "--jobs", "2", "--no-progress", "--summary", str(tmp_path / "s.json")]
    # the small variant's candidate pushes (paths 2) differ from TINY's: use TINY's via YAML
    cfg = tmp_path / "gen.yaml"
    import yaml

    data = yaml.safe_load((config_dir() / "generate.yaml").read_text())
    data["jelly"]["variants"]["small"]["candidates"] = {"paths": 1, "steps": 2}
    cfg.write_text(yaml.safe_dump(data))
    assert cli.main(args + ["--config", str(cfg)]) == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["ok"] + summary["not_converged"] == N_SAMPLES
    assert "samples planned" in capsys.readouterr().out
    a, b = SampleSet(out), SampleSet(ref)
    assert a.meta["scene_digest"] == b.meta["scene_digest"]  # (fails if the scene code changed)
    assert a.indices().tolist() == b.indices().tolist()
    for i in a.indices():  # the same solves, in other processes: the same numbers
        assert np.allclose(a.load(i)["r"], b.load(i)["r"], rtol=0, atol=1e-7)
    bad = ["--scene", "jelly", "--variant", "small", "--collider", "cube",
           "--out", str(tmp_path / "x")]
    assert cli.main(bad + ["--config", str(cfg), "--no-progress"]) == 2
    assert "no collider 'cube'" in capsys.readouterr().err


def test_a_killed_generation_resumes_to_the_same_set(tmp_path, full_run):
    """SIGKILL a CLI run after its first samples, then finish in-process."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import yaml

    ref, _ = full_run
    out = tmp_path / "gen"
    cfg = tmp_path / "gen.yaml"
    data = yaml.safe_load((config_dir() / "generate.yaml").read_text())
    data["jelly"]["variants"]["small"].update({k: v for k, v in TINY.items()})
    cfg.write_text(yaml.safe_dump(data))
    cmd = [sys.executable, "-m", "contact_deform.cli.generate", "--scene", "jelly",
           "--variant", "small", "--collider", COLLIDER, "--out", str(out), "--config", str(cfg),
           "--no-progress"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (out / "samples" / "000001.npz").exists() and p.poll() is None:
            assert time.monotonic() < deadline, "the generator wrote nothing within 60 s"
            time.sleep(0.05)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    before = {f.name: f.stat().st_mtime_ns for f in (out / "samples").glob("*.npz")}
    assert 2 <= len(before) and (out / ".generate.lock").exists()  # left behind by the kill
    settings = datagen.load_settings("jelly", "small", config=cfg)
    s = datagen.generate("jelly", COLLIDER, out, "small", settings, progress=False,
                         log=lambda *a: None)
    assert s["already_done"] == len(before) and s["to_solve"] == N_SAMPLES - len(before)
    assert {f: (out / "samples" / f).stat().st_mtime_ns for f in before} == before
    a, b = SampleSet(out), SampleSet(ref)
    assert a.indices().tolist() == b.indices().tolist()
    for i in a.indices():
        assert np.abs(a.load(i)["r"] - b.load(i)["r"]).max() <= 1e-3 * np.abs(b.load(i)["r"]).max()
    assert not (out / ".generate.lock").exists()


def test_one_generation_per_directory(tmp_path):
    out = tmp_path / "gen"
    with datagen.DirectoryLock(out):
        other = datagen.DirectoryLock(out)
        other.path.write_text("1")  # pid 1 is always alive
        with pytest.raises(DataError, match="being generated by process 1"):
            other.__enter__()


def test_a_held_out_plan_continues_the_furthest_point_sequences():
    scene = build_scene("jelly", "small")
    train = datagen.build_plan(scene, COLLIDER, _settings(configurations=2, locations=2,
                                                          rotations=2))
    test = datagen.build_plan(scene, COLLIDER, _settings(
        configurations=1, locations=2, rotations=2, skip_configurations=2, skip_locations=2,
        skip_rotations=2))
    both = datagen.build_plan(scene, COLLIDER, _settings(configurations=3, locations=4,
                                                         rotations=4))
    assert both["configuration_candidate_indices"] == \
        train["configuration_candidate_indices"] + test["configuration_candidate_indices"]
    assert both["contact_nodes"] == train["contact_nodes"] + test["contact_nodes"]
    assert np.allclose(both["rotations"], train["rotations"] + test["rotations"])
    assert not set(test["contact_nodes"]) & set(train["contact_nodes"])
    assert test["tasks"][0]["candidate_index"] == test["configuration_candidate_indices"][0]


def test_targets_hold_only_what_contact_adds(full_run):
    """r + r_free is the full null-space solve; r_free is the no-contact relaxation of x_s(q)."""
    from contact_deform.fem.solver import NullSpaceSolver, SolverSettings
    from contact_deform.config import from_dict
    from contact_deform.geometry import Pose

    out, _ = full_run
    s = SampleSet(out)
    scene = build_scene("jelly", "small")
    solver = NullSpaceSolver(scene.mesh, scene.material, scene.subspace.basis, scene.fixed_nodes,
                             from_dict(SolverSettings, dict(s.meta["solver"])))
    deformed = [z for z in s if np.abs(z["r_free"]).max() > 0]
    assert deformed, "expected at least one configuration away from the rest state"
    z = deformed[-1]
    xs = scene.subspace.deform(z["q"])
    col = scene.colliders[COLLIDER]
    full = solver.solve(xs, col, Pose(z["R"], z["t"]))
    free = solver.solve(xs, col, Pose(np.eye(3), xs.mean(0) + [0, 0, 20.0]))
    R = z["R"]
    scale = np.abs(full.d).max()
    assert np.abs((z["r"] + z["r_free"]).astype(np.float64) @ R.T - full.d).max() <= 1e-3 * scale
    assert np.abs(z["r_free"].astype(np.float64) @ R.T - free.d).max() <= 1e-3 * scale
    rest = [z for z in s if np.allclose(z["q"], scene.subspace.rest_state())]
    for z in rest:  # the rest state is in equilibrium: nothing to subtract
        assert np.abs(z["r_free"]).max() <= 1e-9


def test_press_path_steps_to_the_planned_pose():
    """The press passes through place_collider's pose at each intermediate depth, in equal
    steps no larger than press_step, and ends at the planned pose."""
    from contact_deform.field.sampling import place_collider

    scene = build_scene("jelly", "small")
    col = scene.colliders[COLLIDER]
    R = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    point, normal = np.array([0.01, -0.02, 0.06]), np.array([0.3, 0.1, 1.0])
    end = place_collider(col, R, point, normal, 0.011).t
    path = datagen.press_path(R, end, normal, 0.011, 0.004, 0.002)
    assert len(path) == 4  # 7 mm in steps of at most 2 mm
    for k, p in enumerate(path, 1):
        want = place_collider(col, R, point, normal, 0.004 + 0.007 * k / 4)
        assert np.allclose(p.t, want.t, atol=1e-14) and np.array_equal(p.R, R)
    assert np.array_equal(path[-1].t, end)
    assert len(datagen.press_path(R, end, normal, 0.011, 0.0, None)) == 1
    assert len(datagen.press_path(R, end, normal, 0.004, 0.004, 0.002)) == 1  # no depth to go
    with pytest.raises(DataError, match="press_step"):
        datagen.press_path(R, end, normal, 0.011, 0.0, 0.0)
    with pytest.raises(ConfigError, match="press_step"):
        datagen.load_settings("jelly", "small", {"press_step": -0.001})


def test_pressed_samples_are_the_equilibrium_of_one_continuous_press(tmp_path):
    """With press_step, each stored target is what one quasi-static press from first touch
    reaches; the plan of a run without the setting stays as it was (old sets resume)."""
    from contact_deform.config import from_dict
    from contact_deform.fem.solver import NullSpaceSolver, SolverSettings

    out = tmp_path / "pressed"
    args = ["--scene", "jelly", "--variant", "small", "--collider", COLLIDER, "--out", str(out),
            "--configurations", "1", "--locations", "2", "--rotations", "1", "--depths", "2",
            "--max-depth", "0.01", "--press-step", "0.002", "--jobs", "2", "--no-progress",
            "--summary", str(tmp_path / "s.json")]
    assert cli.main(args) == 0  # two worker processes: the setting reaches them
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["ok"] == 4 and summary["failed"] == 0 and summary["not_converged"] == 0
    s = SampleSet(out)
    assert s.meta["sampling"]["press_step"] == 0.002
    scene = build_scene("jelly", "small")
    col = scene.colliders[COLLIDER]
    solver = NullSpaceSolver(scene.mesh, scene.material, scene.subspace.basis, scene.fixed_nodes,
                             from_dict(SolverSettings, dict(s.meta["solver"])))
    plan = json.loads((out / "plan.json").read_text())
    for z in s:
        task = plan["tasks"][int(z["index"]) // 2]
        xs = scene.subspace.deform(z["q"])
        d_free = z["r_free"].astype(np.float64) @ z["R"].T
        path = datagen.press_path(z["R"], z["t"], task["normal"], float(z["depth"]), 0.0, 0.001)
        ref = solver.solve(xs, col, path, d_free)  # another step size, one press from contact
        d = z["r"].astype(np.float64) @ z["R"].T
        assert np.abs(d - (ref.d - d_free)).max() <= 1e-4 * np.abs(ref.d - d_free).max()
        m = int(z["index"]) % 2  # pressed from first touch (m = 0) or from the first depth
        start = 0.0 if m == 0 else task["depths"][0]
        assert int(z["press_steps"]) == int(np.ceil((task["depths"][m] - start) / 0.002))
        assert int(z["press_steps"]) >= 2 or m == 1
    assert "press_step" not in datagen._request(scene, COLLIDER, _settings())["settings"]


def test_a_deep_one_step_press_settles_where_no_press_goes():
    """Why press_step exists: on the small jelly at rest, the sphere placed 20 mm deep in one
    load step settles in another equilibrium (lower energy, |d| off by more than |d|) than
    the quasi-static press, whose 2-mm and 1-mm steps agree."""
    from contact_deform.fem.solver import NullSpaceSolver, SolverSettings
    from contact_deform.field.sampling import place_collider

    scene = build_scene("jelly", "small")
    sub, col = scene.subspace, scene.colliders[COLLIDER]
    xs = sub.deform(sub.rest_state())
    solver = NullSpaceSolver(scene.mesh, scene.material, sub.basis, scene.fixed_nodes,
                             SolverSettings())
    R, n, depth = np.eye(3), np.array([0.0, 0.0, 1.0]), 0.02
    t = place_collider(col, R, np.array([0.006, 0.004, 0.06]), n, depth).t
    one = solver.solve(xs, col, datagen.press_path(R, t, n, depth, 0.0, None)[0])
    fine = solver.solve(xs, col, datagen.press_path(R, t, n, depth, 0.0, 0.001))
    coarse = solver.solve(xs, col, datagen.press_path(R, t, n, depth, 0.0, 0.002))
    assert one.converged and fine.converged and coarse.converged
    scale = np.linalg.norm(fine.d)
    assert np.linalg.norm(coarse.d - fine.d) <= 1e-4 * scale
    assert np.linalg.norm(one.d - fine.d) >= 0.5 * scale  # measured: 1.40
    assert one.energy < fine.energy  # energy alone cannot pick the pressed state


def test_refined_samples_are_the_local_refinement_solve_at_the_simulation_nodes(tmp_path):
    """With refine_radius, each task is solved on the mesh refined around its contact node
    (a deformed configuration relaxed on that mesh first); the stored target is that
    solution at the simulation nodes, in their null space; a resumed run redoes nothing;
    the setting is refused below zero and absent from plans made without it."""
    from contact_deform.config import from_dict
    from contact_deform.fem.refine import LocalRefinedSolver, tets_near
    from contact_deform.fem.solver import SolverSettings

    out = tmp_path / "refined"
    settings = _settings(configurations=2, locations=1, refine_radius=0.02)
    summary = _run(out, settings=settings)
    assert summary["ok"] == 4 and summary["failed"] == 0
    s = SampleSet(out)
    assert s.meta["sampling"]["refine_radius"] == 0.02
    scene = build_scene("jelly", "small")
    col = scene.colliders[COLLIDER]
    st = from_dict(SolverSettings, dict(s.meta["solver"]))
    plan = json.loads((out / "plan.json").read_text())
    U = scene.subspace.basis
    Ua = np.asarray(U.toarray() if hasattr(U, "toarray") else U)
    deformed = 0
    for task in plan["tasks"]:
        node = int(task["contact_node"])
        ls = LocalRefinedSolver(scene.mesh, scene.material, U, scene.fixed_nodes,
                                tets_near(scene.mesh, scene.mesh.nodes[[node]], 0.02), st)
        assert ls.local.mesh.n_nodes > scene.mesh.n_nodes
        q = np.asarray(plan["configurations"][task["config_index"]])
        xs = scene.subspace.deform(q)
        rest = np.allclose(q, scene.subspace.rest_state(), atol=1e-12)
        d_free = np.zeros((ls.local.mesh.n_nodes, 3)) if rest else \
            ls.free_relaxation(xs, col).d
        deformed += not rest
        d = None if rest else d_free
        for m, idx in enumerate(task["samples"]):
            R = np.asarray(plan["rotations"][task["rotation_index"]])
            pose = datagen.press_path(R, task["translations"][m], task["normal"],
                                      task["depths"][m], 0.0, None)[0]
            res = ls.solve(xs, col, pose, d)
            d = res.d
            z = s.load(idx)
            want = (res.d - d_free)[:scene.mesh.n_nodes] @ z["R"]
            np.testing.assert_allclose(z["r"], want, atol=1e-6 * np.abs(want).max())
            dz = z["r"].astype(np.float64) @ z["R"].T
            assert np.linalg.norm(Ua.T @ dz.ravel()) <= 1e-5 * np.linalg.norm(Ua) * np.linalg.norm(dz)
    assert deformed == 1
    # solved again cold as the set was made (contact-deform-fem --data): on refined meshes
    from contact_deform.cli import fem as fem_cli

    js = tmp_path / "again.json"
    assert fem_cli.main(["--data", str(out), "--index", "0", "2", "--out", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert rep["refine_radius"] == 0.02
    assert all(r["difference_from_stored"] < 1e-4 for r in rep["samples"]), rep["samples"]
    again = _run(out, settings=settings)
    assert again["to_solve"] == 0 and again["already_done"] == 4
    with pytest.raises(ConfigError, match="refine_radius"):
        datagen.load_settings("jelly", "small", {"refine_radius": 0.0})
    assert "refine_radius" not in datagen._request(scene, COLLIDER, _settings())["settings"]
