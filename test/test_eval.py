"""contact-deform-eval end to end: generate -> train -> eval on the small jelly (issue 3).

Also: the held-out plan is off the training set; the scores match hand computations for
known displacements (u = 0 -> 1, u = u_gt -> 0, u = 2 u_gt -> 1)."""
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from contact_deform import datagen
from contact_deform import evaluate as ev
from contact_deform.cli import eval as cli_eval
from contact_deform.cli import generate as cli_generate
from contact_deform.cli import train as cli_train
from contact_deform.field.data import SampleSet
from contact_deform.field import sampling
from contact_deform.geometry import Pose
from contact_deform.scenes import build_scene

torch.set_num_threads(1)
SCENE, VARIANT, COLLIDER = "jelly", "small", "sphere"


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval_e2e")
    data, model, out = root / "train", root / "model.pt", root / "report"
    assert cli_generate.main(["--scene", SCENE, "--variant", VARIANT, "--collider", COLLIDER,
                              "--out", str(data), "--configurations", "2", "--locations", "2",
                              "--rotations", "2", "--depths", "2", "--no-progress"]) == 0
    assert cli_train.main(["--data", str(data), "--out", str(model), "--epochs", "25",
                           "--no-progress"]) == 0
    assert cli_eval.main(["--scene", SCENE, "--model", str(model), "--out", str(out),
                          "--quick", "--heldout-mode", "configurations", "--epochs", "15",
                          "--no-progress"]) == 0
    return data, model, out


def test_report_files_and_keys(pipeline):
    data, _, out = pipeline
    for f in ("report.json", "report.md", "speed_vs_error.png", "error_vs_configurations.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert sorted(p.name for p in out.glob("samples_*.png"))
    rep = json.loads((out / "report.json").read_text())
    assert rep["scene"] == SCENE and rep["variant"] == VARIANT and rep["collider"] == COLLIDER
    assert rep["train_configurations"] == 2 and rep["test_samples"] > 0
    assert rep["test_samples"] == len(SampleSet(out / "heldout"))
    for name in ev.METHODS:
        m = rep["methods"][name]
        for key in (*ev.REQUIRED, "penetration_mm"):
            assert isinstance(m[key], float) and math.isfinite(m[key]), (name, key)
    md = (out / "report.md").read_text()
    for name in ev.METHODS:
        assert f"| {name} |" in md


def test_reference_methods_and_ours(pipeline):
    _, _, out = pipeline
    m = json.loads((out / "report.json").read_text())["methods"]
    # u = 0: ||0 - u_gt|| / ||u_gt|| = 1 for every sample; the ground truth against itself: 0
    assert m["subspace_only"]["relative_error_mean"] == pytest.approx(1.0, abs=1e-12)
    assert m["subspace_only"]["relative_error_p95"] == pytest.approx(1.0, abs=1e-12)
    assert m["full_fem"]["relative_error_mean"] == 0.0 and m["full_fem"]["max_error_mm"] == 0.0
    assert m["contact_centric"]["relative_error_mean"] < m["subspace_only"]["relative_error_mean"]
    # u = 0 leaves the whole depth as penetration; the FEM solution (penalty) less
    assert m["full_fem"]["penetration_mm"] < m["subspace_only"]["penetration_mm"]
    # the geometric projection puts every node that was inside onto the collider's surface
    assert m["sdf_projection"]["penetration_mm"] < 1e-6
    assert 0.0 < m["sdf_projection"]["relative_error_mean"] < 1.0


def _assert_new_configurations(scene, tp, hp):
    Qt, Qh = np.array(tp["configurations"]), np.array(hp["configurations"])
    D = sampling.configuration_distances(scene.subspace, np.vstack([Qt, Qh]))
    assert D[len(Qt):, :len(Qt)].min() > 1e-6 * D.max()  # no training configuration reused


def _rotation_gap(tp, hp):
    return sampling.rotation_distances(np.array(hp["rotations"]).reshape(-1, 3, 3),
                                       np.array(tp["rotations"]).reshape(-1, 3, 3)).min()


def test_heldout_configurations_are_new_and_resume(pipeline):
    data, _, out = pipeline
    scene = build_scene(SCENE, VARIANT)
    tp = json.loads((data / "plan.json").read_text())
    hp = json.loads((out / "heldout" / "plan.json").read_text())
    _assert_new_configurations(scene, tp, hp)
    assert set(hp["contact_nodes"]) <= set(tp["contact_nodes"])  # mode "configurations"
    held = SampleSet(out / "heldout")
    assert held.meta["scene_digest"] == scene.digest() and held.meta["collider"] == COLLIDER
    rep = json.loads((out / "report.json").read_text())
    assert rep["heldout_mode"] == "configurations"
    assert rep["heldout_gaps"]["min_configuration_distance"] > 0
    # resuming the held-out generation redoes nothing
    es = ev.EvalSettings.quick_settings(progress=False, heldout_mode="configurations")
    summary = datagen.generate(SCENE, COLLIDER, out / "heldout", VARIANT,
                               ev.heldout_settings(tp, es), progress=False, log=lambda *a: None)
    assert summary["to_solve"] == 0 and summary["already_done"] == len(held)


@pytest.mark.parametrize("mode", ["continue", "spread"])
def test_heldout_plans_are_off_the_training_set(pipeline, mode):
    data, _, _ = pipeline
    scene = build_scene(SCENE, VARIANT)
    tp = json.loads((data / "plan.json").read_text())
    es = ev.EvalSettings.quick_settings(progress=False, heldout_mode=mode)
    settings = ev.heldout_settings(tp, es)
    hp = (datagen.build_plan(scene, COLLIDER, settings) if mode == "continue"
          else ev.heldout_plan(scene, COLLIDER, tp, settings))
    assert hp["n_samples"] == 2 * 2 * 1 * 2
    _assert_new_configurations(scene, tp, hp)
    assert not set(hp["contact_nodes"]) & set(tp["contact_nodes"])
    assert _rotation_gap(tp, hp) > 1e-3
    gaps = ev.heldout_gaps(scene, tp, hp)
    assert gaps["min_location_geodesic_m"] > 0 and gaps["min_rotation_angle_rad"] > 1e-3


def test_heldout_ground_truth_is_a_press_and_a_mismatch_is_refused(pipeline, capsys):
    """The held-out depths are pressed from first touch in steps of at most 4 mm by default
    (the report says so); a stored set solved another way is refused, naming the fix, and
    the report directory is left as it was."""
    from contact_deform.errors import ConfigError, DataError
    from contact_deform.heldout import check_press_step

    data, model, out = pipeline
    held = SampleSet(out / "heldout")
    assert ev.EvalSettings().heldout_press_step == 0.004
    assert held.meta["sampling"]["press_step"] == 0.004
    rep = json.loads((out / "report.json").read_text())
    assert rep["heldout_press_step"] == 0.004
    assert "steps of at most 4 mm" in (out / "report.md").read_text()
    tp = json.loads((data / "plan.json").read_text())
    for mode in ev.HELDOUT_MODES:  # every mode carries the setting, None included
        for step in (0.002, None):
            es = ev.EvalSettings.quick_settings(heldout_mode=mode, heldout_press_step=step)
            assert ev.heldout_settings(tp, es).press_step == step
    with pytest.raises(ConfigError, match="heldout_press_step"):
        ev.EvalSettings(heldout_press_step=-0.001)
    with pytest.raises(DataError, match="--heldout-press-step 0.004"):
        check_press_step(out / "heldout", held.meta,
                         ev.EvalSettings.quick_settings(heldout_press_step=None))
    check_press_step(out / "heldout", held.meta, ev.EvalSettings.quick_settings())  # alike
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert cli_eval.main(["--scene", SCENE, "--model", str(model), "--out", str(out),
                          "--heldout", str(out / "heldout"), "--quick",
                          "--heldout-press-step", "0", "--no-progress"]) == 2
    assert "--heldout-press-step 0.004" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    assert cli_eval.main(["--scene", SCENE, "--model", str(model), "--out", str(out),
                          "--heldout-press-step", "-1", "--no-progress"]) == 2


def test_cold_fem_resolve_presses_like_the_stored_targets(pipeline):
    """The report's in-process FEM timing re-solves held-out samples from a cold start along
    the held-out set's press (from first touch in <= 4 mm steps) and lands on the stored
    targets; solved in one load step instead, it is told apart by its load_steps."""
    data, model, out = pipeline
    a = cli_eval.parse_args(["--scene", SCENE, "--model", str(model), "--out", str(out),
                             "--heldout", str(out / "heldout"), "--quick", "--no-progress"])
    es = cli_eval._settings(a)
    inp = cli_eval.build_inputs(a, es, log=lambda *x: None)
    deep = sorted(inp.heldout, key=lambda s: -float(s["depth"]))[:2]
    fem = ev.fem_inprocess(dataclasses.replace(inp, heldout=deep), 2)
    assert fem["load_steps"] == [int(np.ceil(float(s["depth"]) / 0.004 - 1e-9)) for s in deep]
    assert min(fem["load_steps"]) >= 2
    assert fem["max_relative_deviation_from_stored"] < 1e-3, fem


def test_refined_ground_truth_scores_every_method_against_a_refined_solve(pipeline, tmp_path):
    """--refine-samples: held-out samples solved again on the refined mesh, every method
    scored against the stored target and the refined solution on the same samples; the
    stored target's distance to it is the one contact-deform-fem --data reports."""
    from contact_deform.cli.fem import main as fem_main
    from contact_deform.errors import ConfigError

    data, model, out = pipeline
    a = cli_eval.parse_args(["--scene", SCENE, "--model", str(model), "--out", str(out),
                             "--heldout", str(out / "heldout"), "--quick", "--no-progress",
                             "--refine-samples", "1"])
    es = cli_eval._settings(a)
    assert es.refine_samples == 1 and es.refine_levels == 1
    with pytest.raises(ConfigError, match="refine_samples"):
        ev.EvalSettings(refine_samples=-1)
    inp = cli_eval.build_inputs(a, es, log=lambda *x: None)
    sub = inp.scene.subspace

    def truth(s):
        return sub.deform(s["q"]), np.asarray(s["r"], np.float64) @ np.asarray(s["R"]).T

    g = ev.refined_ground_truth(inp, {"subspace_only": ev._Zero(sub), "truth": truth}, es,
                                log=lambda *x: None)
    assert len(g["samples"]) == 1 and all(g["converged"])
    assert g["refined_nodes"] > inp.scene.mesh.n_nodes
    m = g["methods"]
    assert m["subspace_only"] == {"vs_stored": 1.0, "vs_refined": 1.0}
    assert m["truth"]["vs_stored"] == 0.0
    assert m["truth"]["vs_refined"] == pytest.approx(m["full_fem"]["vs_refined"], rel=1e-12)
    summary = tmp_path / "fem.json"
    assert fem_main(["--data", str(out / "heldout"), "--index", *map(str, g["samples"]),
                     "--refine", "1", "--out", str(summary)]) == 0
    ref = json.loads(summary.read_text())
    assert m["full_fem"]["vs_refined"] == pytest.approx(
        ref["target_difference_from_refined_mean"], rel=1e-6)
    assert 0.01 < m["full_fem"]["vs_refined"] < 2.0
    md = "\n".join(ev._refined_markdown(g))
    assert "## The ground truth on a refined mesh" in md and "| subspace_only | 1.000 | 1.000 |" in md


def test_score_matches_hand_computation(pipeline):
    _, _, out = pipeline
    scene = build_scene(SCENE, VARIANT)
    col = scene.colliders[COLLIDER]
    held = list(SampleSet(out / "heldout"))[:3]
    sub = scene.subspace

    def gt(s):
        return np.asarray(s["r"], np.float64) @ np.asarray(s["R"]).T

    twice = ev.score(lambda s: (sub.deform(s["q"]), 2.0 * gt(s)), held, scene, col)
    assert twice["relative_error_mean"] == pytest.approx(1.0, rel=1e-12)
    assert twice["max_error_mm"] == pytest.approx(
        max(np.linalg.norm(gt(s), axis=1).max() for s in held) * 1e3, rel=1e-12)
    # penetration of the subspace alone, by hand: the deepest surface node inside the sphere
    surf = scene.mesh.surface_nodes
    pen = max(max(0.0, -col.sdf_world(Pose(s["R"], s["t"]), sub.deform(s["q"])[surf])[0].min())
              for s in held)
    zero = ev.score(ev._Zero(sub), held, scene, col)
    # the ground truth's penetration is the one the FEM solver recorded for its solution
    fem = ev.score(lambda s: (sub.deform(s["q"]), gt(s)), held, scene, col, timed=False)
    assert fem["penetration_mm"] == pytest.approx(
        max(float(s["max_penetration"]) for s in held) * 1e3, rel=1e-5)
    assert "ms_per_eval" not in fem
    assert zero["penetration_mm"] == pytest.approx(pen * 1e3, rel=1e-12)
    assert zero["relative_error_mean"] == pytest.approx(1.0, abs=1e-12)


def test_draw_mesh_colours_faces_by_mean_vertex_value():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors

    from contact_deform import render

    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    vals = np.array([0.0, 1.0, 2.0, 3.0])
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    sm = render.draw_mesh(ax, V, F, vals, cmap="viridis", vmin=0.0, vmax=3.0, light=(0, 0, 1))
    assert (sm.norm.vmin, sm.norm.vmax) == (0.0, 3.0)
    got = ax.collections[0].get_facecolor()[:, :3]
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    lam = 0.45 + 0.55 * np.abs(n[:, 2] / np.linalg.norm(n, axis=1))  # Lambert against +z
    want = cm.ScalarMappable(colors.Normalize(0.0, 3.0), "viridis").to_rgba(vals[F].mean(1))[:, :3]
    want = want * lam[:, None]
    key = lambda c: c[np.lexsort(c.T[::-1])]  # noqa: E731 - mplot3d depth-sorts the faces
    assert np.allclose(key(got), key(want), atol=1e-6)
    plt.close(fig)


def test_seen_configurations_flags_repeats_of_training(pipeline):
    from contact_deform.heldout import seen_configurations

    data, _, _ = pipeline
    scene = build_scene(SCENE, VARIANT)
    tp = json.loads((data / "plan.json").read_text())
    Qt = np.array(tp["configurations"])
    q_new = scene.subspace.rest_state() + 0.002 * np.random.default_rng(3).standard_normal(Qt.shape[1])
    held = {"configurations": [Qt[1].tolist(), q_new.tolist(), Qt[0].tolist()]}
    assert seen_configurations(scene, tp, held).tolist() == [True, False, True]


def test_score_leaves_samples_without_contact_out_of_the_relative_error():
    from types import SimpleNamespace

    from contact_deform.colliders import Sphere
    from contact_deform.evaluate import score

    rng = np.random.default_rng(5)
    xs = rng.normal(size=(20, 3))
    gt = rng.normal(size=(20, 3)) * 1e-3
    scene = SimpleNamespace(mesh=SimpleNamespace(surface_nodes=np.arange(20)))
    far = np.array([10.0, 0.0, 0.0])  # the collider nowhere near the points
    touched = {"r": gt, "R": np.eye(3), "t": far}
    missed = {"r": np.zeros((20, 3)), "R": np.eye(3), "t": far}

    def fn(s):
        return xs, (0.5 * gt if s is touched else np.full((20, 3), 1e-4))

    out = score(fn, [touched, missed], scene, Sphere(0.01), timed=False)
    assert out["samples_without_contact"] == 1
    assert out["relative_error_mean"] == pytest.approx(0.5, rel=1e-12)
    assert out["max_error_mm"] == pytest.approx(1e3 * np.linalg.norm(0.5 * gt, axis=1).max())


def test_fields_trained_for_the_report_follow_the_models_recipe():
    """The dense ablation, the network sizes and the configuration sweep are trained with
    the evaluated checkpoint's own choices (shared block, validation groups, outliers, loss,
    learning rate, reach cap)."""
    meta = {"train_config": {"shared_handles": True, "val_by": "location", "lr": 5.0,
                             "outlier_ratio": 3.0, "loss": "projected", "reach_max": 0.07,
                             "epochs": 400, "patience": 99}}
    recipe = ev.model_recipe(meta)
    assert recipe == {"shared_handles": True, "val_by": "location", "outlier_ratio": 3.0,
                      "loss": "projected", "reach_max": 0.07, "lr": 5.0}
    tc, _ = ev._train_cfg(ev.EvalSettings(epochs=3, patience=2), recipe)
    assert tc.shared_handles and tc.val_by == "location" and tc.outlier_ratio == 3.0
    assert tc.loss == "projected" and tc.reach_max == 0.07 and tc.lr == 5.0
    assert tc.epochs == 3 and tc.patience == 2  # the length stays quick
    assert ev.model_recipe({}) == {} and ev.model_recipe(None) == {}
    # the frame travels with the recipe, not into TrainConfig
    assert ev.model_recipe({**meta, "frame": "translation"})["frame"] == "translation"
    plain, _ = ev._train_cfg(ev.EvalSettings(), {})
    assert not plain.shared_handles and plain.val_by == "auto"


def test_report_paths_are_shown_without_this_machines_prefix(tmp_path, monkeypatch):
    from contact_deform.paths import models_dir, shown

    assert shown(models_dir() / "duck_sphere.pt") == "contact_deform/models/duck_sphere.pt"
    (tmp_path / "data").mkdir()
    monkeypatch.chdir(tmp_path)
    assert shown(tmp_path / "data" / "heldout") == "data/heldout"
    assert shown("data/heldout") == "data/heldout"
    outside = tmp_path.parent / "elsewhere" / "m.pt"
    assert shown(outside) == str(outside)


def test_reach_ceiling_is_the_least_error_a_field_of_that_reach_can_have(pipeline):
    """The report's reach_ceiling against independent computations on held-out samples:
    cut = the score of u_gt cut at the reach; projected = the least ||P f - d|| / ||d|| over
    every f that is zero beyond the reach, P the null-space projector built here densely."""
    from contact_deform.fem.solver import free_dof_mask

    _, _, out = pipeline
    scene = build_scene(SCENE, VARIANT)
    sub, col = scene.subspace, scene.colliders[COLLIDER]
    held = [s for s in SampleSet(out / "heldout") if np.abs(s["r"]).max() > ev.NO_CONTACT][:3]
    assert held
    reach = 0.035

    def gt(s):
        return np.asarray(s["r"], np.float64) @ np.asarray(s["R"]).T

    def inside(s):
        return np.linalg.norm(sub.deform(s["q"]) - np.asarray(s["t"]), axis=1) <= reach

    c = ev.reach_ceiling(held, scene, reach)
    assert c["samples"] == len(held) and c["reach_m"] == reach
    cut = ev.score(lambda s: (sub.deform(s["q"]), gt(s) * inside(s)[:, None]), held, scene, col,
                   timed=False)
    assert c["cut"]["relative_error_mean"] == pytest.approx(cut["relative_error_mean"], rel=1e-12)
    assert 0.0 < c["cut"]["relative_error_mean"] < 1.0  # the reach holds part of the dent

    free = free_dof_mask(scene.mesh.n_nodes, scene.fixed_nodes)
    C = sub.basis.toarray()[free]
    P = np.eye(len(C)) - C @ np.linalg.pinv(C)  # on the free dofs
    best = []
    for s in held:
        d = gt(s).ravel()[free]
        assert np.linalg.norm(P @ d - d) < 1e-6 * np.linalg.norm(d)  # the truth: U^T d = 0
        cols = np.flatnonzero(np.repeat(inside(s), 3)[free])
        f = np.linalg.lstsq(P[:, cols], d, rcond=None)[0]  # the best f zero beyond the reach
        best.append(np.linalg.norm(P[:, cols] @ f - d) / np.linalg.norm(gt(s)))
        # no f of that support does better: random perturbations of the optimum
        rng = np.random.default_rng(7)
        for _ in range(3):
            g = f + 1e-3 * rng.standard_normal(len(f))
            assert np.linalg.norm(P[:, cols] @ g - d) / np.linalg.norm(gt(s)) >= best[-1]
    assert c["projected"]["relative_error_mean"] == pytest.approx(np.mean(best), rel=1e-6)
    assert c["projected"]["relative_error_mean"] < c["cut"]["relative_error_mean"]
    # with P_K (oblique in the rest stiffness): the same least error, P_K built densely
    from contact_deform.fem.elastic import ElasticModel

    K = ElasticModel(scene.mesh, scene.material).hessian(scene.mesh.nodes).toarray()[free][:, free]
    Y = np.linalg.solve(K, C)
    PK = np.eye(len(C)) - Y @ np.linalg.pinv(C.T @ Y) @ C.T
    bestk = []
    for s in held:
        d = gt(s).ravel()[free]
        cols = np.flatnonzero(np.repeat(inside(s), 3)[free])
        f = np.linalg.lstsq(PK[:, cols], d, rcond=None)[0]
        bestk.append(np.linalg.norm(PK[:, cols] @ f - d) / np.linalg.norm(gt(s)))
    ck = ev.reach_ceiling(held, scene, reach, stiffness=True)
    assert ck["projected"] == c["projected"] and "projected_stiffness" not in c
    assert ck["projected_stiffness"]["relative_error_mean"] == pytest.approx(np.mean(bestk), rel=1e-6)
    # no reach: nothing is cut
    none = ev.reach_ceiling(held, scene, np.inf)
    assert none["reach_m"] is None
    assert none["cut"]["relative_error_mean"] == 0.0 == none["projected"]["relative_error_mean"]
    # and the report carries it, at the model's reach
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["reach_ceiling"]) == {"reach_m", "samples", "cut", "projected"}
    assert "## What the field's reach allows" in (out / "report.md").read_text()
