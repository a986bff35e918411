"""contact-deform-eval end to end: generate -> train -> eval on the small jelly (issue 3).

Also: the held-out plan is off the training set; the scores match hand computations for
known displacements (u = 0 -> 1, u = u_gt -> 0, u = 2 u_gt -> 1)."""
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
                              "--out", str(data), "--configurations", "2", "--locations", "4",
                              "--rotations", "2", "--depths", "2", "--no-progress"]) == 0
    assert cli_train.main(["--data", str(data), "--out", str(model), "--epochs", "25",
                           "--no-progress"]) == 0
    assert cli_eval.main(["--scene", SCENE, "--model", str(model), "--out", str(out),
                          "--quick", "--epochs", "15", "--no-progress"]) == 0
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
    # u = 0 leaves the whole depth as penetration; the FEM solution (penalty) very little
    assert m["full_fem"]["penetration_mm"] < 0.25 * m["subspace_only"]["penetration_mm"]


def test_heldout_is_off_the_training_set(pipeline):
    data, _, out = pipeline
    tp = json.loads((data / "plan.json").read_text())
    hp = json.loads((out / "heldout" / "plan.json").read_text())
    assert not set(hp["contact_nodes"]) & set(tp["contact_nodes"])
    scene = build_scene(SCENE, VARIANT)
    Qt, Qh = np.array(tp["configurations"]), np.array(hp["configurations"])
    D = sampling.configuration_distances(scene.subspace, np.vstack([Qt, Qh]))
    assert D[len(Qt):, :len(Qt)].min() > 1e-6 * D.max()  # no training configuration reused
    ang = sampling.rotation_distances(np.array(hp["rotations"]).reshape(-1, 3, 3),
                                      np.array(tp["rotations"]).reshape(-1, 3, 3))
    assert ang.min() > 1e-3
    assert hp["heldout"]["min_location_geodesic_m"] > 0
    held = SampleSet(out / "heldout")
    assert held.meta["scene_digest"] == scene.digest() and held.meta["collider"] == COLLIDER
    assert all(bool(s["converged"]) for s in held)
    # resuming the held-out generation redoes nothing
    settings = ev.heldout_settings(tp, ev.EvalSettings.quick_settings(progress=False))
    summary = datagen.generate(SCENE, COLLIDER, out / "heldout", VARIANT, settings,
                               progress=False, log=lambda *a: None)
    assert summary["to_solve"] == 0 and summary["already_done"] == len(held)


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
    pen = max(max(0.0, -col.sdf_world(Pose(s["R"], s["t"]), sub.deform(s["q"])[scene.mesh.surface_nodes])[0].min())
              for s in held)
    zero = ev.score(ev._Zero(sub), held, scene, col)
    assert zero["penetration_mm"] == pytest.approx(pen * 1e3, rel=1e-12)
    assert zero["relative_error_mean"] == pytest.approx(1.0, abs=1e-12)
