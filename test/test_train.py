"""Training: an analytic collider-space field is recovered; loss terms; split; baselines; CLI."""
import json
import sys
import types
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from contact_deform.errors import CheckpointError
from contact_deform.field.baselines import (FieldPredictor, ObjectSpaceConfig, SubspaceOnly,
                                            load_predictor, train_object_space)
from contact_deform.field.checkpoint import load_field, save_checkpoint
from contact_deform.field.data import write_meta, write_sample
from contact_deform.field.model import FieldConfig, FieldRuntime
from contact_deform.field.train import (TrainConfig, _Tensors, build_data, loss_terms,
                                        split_groups, train_field)
from contact_deform.geometry import axis_angle_to_matrix
from contact_deform.mesh import box_tet_mesh
from contact_deform.subspace.base import LinearSubspace

torch.set_num_threads(1)
AMP, SIG, AXIS = 0.005, 0.04, np.array([0.0, 0.0, 1.0])


def toy_subspace(H=5, shape=(8, 4, 4), seed=0):
    rng = np.random.default_rng(seed)
    mesh = box_tet_mesh([0, 0, 0], [0.2, 0.1, 0.1], shape)
    X = mesh.nodes
    c = X[rng.choice(len(X), H, replace=False)]
    w = np.exp(-((X[:, None] - c[None]) ** 2).sum(-1) / 0.005)
    w[w < np.sort(w, 1)[:, -3][:, None]] = 0
    w /= w.sum(1, keepdims=True)
    return mesh, LinearSubspace(X, np.zeros(H, np.int8), c, sp.csr_matrix(w))


def analytic_r(z):
    """(k,3) r = a exp(-|z|^2 / s^2) n: a bump along the collider axis, collider frame."""
    return AMP * np.exp(-(z ** 2).sum(1) / SIG ** 2)[:, None] * AXIS


def synthetic_samples(mesh, sub, n_configs, n_poses, seed):
    g = np.random.default_rng(seed)
    out = []
    for ci in range(n_configs):
        q = sub.rest_state() + g.normal(size=sub.n_dof) * 0.005
        xs = sub.deform(q)
        for p in range(n_poses):
            R = axis_angle_to_matrix(g.normal(size=3))
            node = int(g.choice(mesh.surface_nodes))
            t = xs[node] + g.normal(size=3) * 0.01
            out.append(dict(q=q, R=R, t=t, r=analytic_r((xs - t) @ R).astype(np.float32),
                            depth=0.01, contact_node=node, config_index=ci, rotation_index=p,
                            converged=True, iterations=1, residual=0.0, seconds=0.0))
    return out


def rel_l2(pred, samples):
    num = sum(((p - s["r"] @ s["R"].T) ** 2).sum() for p, s in zip(pred, samples))
    den = sum(((s["r"] @ s["R"].T) ** 2).sum() for s in samples)
    return float(np.sqrt(num / den))


FAST = dict(epochs=100, batch_size=1024, lr=1e-2, patience=50, progress=False)


@pytest.fixture(scope="module")
def trained():
    mesh, sub = toy_subspace()
    train = synthetic_samples(mesh, sub, 4, 50, seed=1)
    res = train_field(train, mesh, sub, FieldConfig(sub.n_handles, (32, 32)), TrainConfig(**FAST))
    return mesh, sub, train, res


def test_training_recovers_an_analytic_collider_space_field(trained):
    mesh, sub, _, res = trained
    held_out = synthetic_samples(mesh, sub, 2, 10, seed=2)  # new configurations and poses
    pred = FieldPredictor(FieldRuntime(res.model), sub)
    err = rel_l2([pred.predict(s) for s in held_out], held_out)
    assert err < 0.05, err
    # and off the mesh nodes: random collider-frame points near the contact
    rng = np.random.default_rng(7)
    s = held_out[0]
    rt = pred.rt
    rt.prepare(sub.frames(s["q"]), s["R"], s["t"])
    z = (sub.deform(s["q"]) - s["t"]) @ s["R"]
    zc = z[np.linalg.norm(z, axis=1) < 1.5 * SIG]
    zp = zc[rng.integers(0, len(zc), 200)] + rng.normal(size=(200, 3)) * 0.003
    node = np.argmin(((z[:, None] - zp[None]) ** 2).sum(-1), axis=0)
    r, _ = rt.evaluate(zp, sub.weights[node])
    ref = analytic_r(zp)
    assert np.linalg.norm(r - ref) / np.linalg.norm(ref) < 0.1
    assert SubspaceOnly(mesh.n_nodes).predict(s).shape == (mesh.n_nodes, 3)


def test_history_logs_named_loss_terms_and_split_is_by_configuration(trained):
    mesh, sub, train, res = trained
    h = res.history[-1]
    for k in ("train_node_l2", "train_edge_l2", "train_total", "val_node_l2", "val_edge_l2",
              "val_total", "val_rel_l2"):
        assert np.isfinite(h[k]), k
    assert h["train_edge_l2"] > 0
    m = res.metrics
    assert m["n_val_samples"] == 50 and m["n_train_samples"] == 150  # 1 of 4 configurations
    assert 0 < m["reach"] < 0.2 and m["val"]["rel_l2"] < 0.05
    assert 0.5 * AMP < m["max_displacement"] <= AMP * (1 + 1e-6)
    groups = np.array([s["config_index"] for s in train])
    val = split_groups(groups, 0.2, 0)
    assert not set(groups[val]) & set(groups[~val])
    assert not split_groups(np.zeros(5, int), 0.2, 0).any()  # one group: nothing held out


def test_loss_terms_match_a_direct_computation():
    mesh, sub = toy_subspace(shape=(4, 2, 2))
    samples = synthetic_samples(mesh, sub, 2, 3, seed=3)
    cfg = TrainConfig(progress=False, relative_weighting=False)
    data = build_data(samples, mesh, sub, cfg)
    from contact_deform.field.features import Normalisation

    norm = Normalisation.fit(data.nodes.z, data.rel, data.nodes.r)
    from contact_deform.field.model import ContactField

    model = ContactField(FieldConfig(sub.n_handles, (8, 8)), norm)
    T = _Tensors(data, np.ones(len(samples), bool), norm, torch.device("cpu"))
    sel_n, sel_e = torch.arange(T.n_nodes), torch.arange(T.n_edges)
    with torch.no_grad():
        terms = loss_terms(model, T, sel_n, sel_e, edge_weight=2.0)
    rt = FieldRuntime(model)
    pred = {}
    for s, smp in enumerate(samples):
        rt.prepare(sub.frames(smp["q"]), smp["R"], smp["t"])
        pred[s] = rt.evaluate((sub.deform(smp["q"]) - smp["t"]) @ smp["R"], sub.weights)[0]
    P = data.nodes
    e = (np.stack([pred[s][i] for s, i in zip(P.sid, P.node)]) - P.r) / norm.r_std
    node = np.mean((e ** 2).sum(1))
    A, B = data.edges_a, data.edges_b
    dp = np.stack([pred[s][a] - pred[s][b] for s, a, b in zip(A.sid, A.node, B.node)])
    edge = np.mean((((dp - (A.r - B.r)) / norm.r_std) ** 2).sum(1))
    assert float(terms["node_l2"]) == pytest.approx(node, rel=1e-4)
    assert float(terms["edge_l2"]) == pytest.approx(edge, rel=1e-4)
    assert float(terms["total"]) == pytest.approx(node + 2.0 * edge, rel=1e-4)
    # relative weighting: each sample scaled by 1 / its mean |r|^2 (mean weight 1)
    dw = build_data(samples, mesh, sub, TrainConfig(progress=False))
    msq = np.array([np.mean((s["r"].astype(float) ** 2).sum(1)) for s in samples])
    np.testing.assert_allclose(dw.sample_weight, (1 / msq) / np.mean(1 / msq), rtol=1e-6)
    Tw = _Tensors(dw, np.ones(len(samples), bool), norm, torch.device("cpu"))
    with torch.no_grad():
        tw = loss_terms(model, Tw, sel_n, sel_e, edge_weight=2.0)
    wn = dw.sample_weight[P.sid]
    assert float(tw["node_l2"]) == pytest.approx(np.mean((e ** 2).sum(1) * wn), rel=1e-4)
    # the whole-split evaluation: same terms, and the per-sample relative error
    from contact_deform.field.train import evaluate_split

    ev = evaluate_split(model, Tw, 2.0, chunk=50)
    assert ev["node_l2"] == pytest.approx(float(tw["node_l2"]), rel=1e-4)
    assert ev["edge_l2"] == pytest.approx(float(tw["edge_l2"]), rel=1e-4)
    err = (e * norm.r_std) ** 2
    per = [np.sqrt(err[P.sid == s].sum() / (P.r[P.sid == s] ** 2).sum()) for s in range(len(samples))]
    assert ev["rel_mean"] == pytest.approx(np.mean(per), rel=1e-4)


def test_baselines_train_and_round_trip(tmp_path):
    mesh, sub = toy_subspace(shape=(4, 2, 2))
    samples = synthetic_samples(mesh, sub, 3, 8, seed=4)
    cfg = TrainConfig(epochs=30, lr=3e-3, progress=False)
    obj, metrics = train_object_space(samples, sub, ObjectSpaceConfig(8, (16, 16)), cfg)
    u = obj.predict(samples[0])
    assert u.shape == (mesh.n_nodes, 3) and np.all(np.isfinite(u))
    scene = SimpleNamespace(name="toy", variant="small", digest=lambda: "d1", subspace=sub)
    meta = {"scene": "toy", "variant": "small", "scene_digest": "d1", "collider": "sphere"}
    p = obj.save(tmp_path / "obj.pt", meta)
    again = load_predictor(p, scene)
    np.testing.assert_allclose(again.predict(samples[1]), obj.predict(samples[1]), atol=1e-6)
    with pytest.raises(CheckpointError, match="d1"):
        load_predictor(p, SimpleNamespace(name="x", variant="full", digest=lambda: "d2"))
    dense = train_field(samples, mesh, sub, FieldConfig(sub.n_handles, (8, 8), sparse=False),
                        TrainConfig(epochs=3, progress=False))
    save_checkpoint(tmp_path / "dense.pt", dense.model, dense.model.config, dense.normalisation,
                    {**meta, "method": "dense"})
    pd = load_predictor(tmp_path / "dense.pt", scene)
    assert pd.name == "dense" and pd.predict(samples[0]).shape == (mesh.n_nodes, 3)


def test_cli_trains_from_a_sample_directory_and_records_the_command(tmp_path, monkeypatch):
    mesh, sub = toy_subspace(shape=(4, 2, 2))
    from contact_deform.colliders import Sphere

    from contact_deform.fem.material import Material

    scene = SimpleNamespace(name="toy", variant="small", mesh=mesh, subspace=sub,
                            digest=lambda: "feed", colliders={"sphere": Sphere(0.02)},
                            material=Material(2e4, 0.4, 1000.0))
    fake = types.ModuleType("contact_deform.scenes")
    fake.build_scene = lambda name, variant="full": scene
    monkeypatch.setitem(sys.modules, "contact_deform.scenes", fake)
    import contact_deform

    monkeypatch.setattr(contact_deform, "scenes", fake, raising=False)
    data = tmp_path / "data"
    write_meta(data, {"scene": "toy", "variant": "small", "scene_digest": "feed", "collider": "sphere",
                      "subspace": {"n_handles": sub.n_handles, "n_dof": sub.n_dof}})
    for i, s in enumerate(synthetic_samples(mesh, sub, 3, 6, seed=5)):
        write_sample(data, i, **s)
    from contact_deform.cli.train import main

    out = tmp_path / "m.pt"
    argv = ["--data", str(data), "--out", str(out), "--epochs", "3", "--width", "16",
            "--no-progress", "--seed", "1", "--configurations", "2"]
    assert main(argv) == 0
    rt = load_field(out, scene)
    assert rt.config.widths == (16, 16) and rt.config.sparse and rt.collider_name == "sphere"
    assert rt.meta["command"] == "contact-deform-train " + " ".join(argv)
    assert (tmp_path / "m.pt.cmd.txt").read_text().strip() == rt.meta["command"]
    info = json.loads((tmp_path / "m.pt.json").read_text())
    assert info["data_info"]["train_configurations"] == 2 and info["data_info"]["samples_used"] == 12
    assert main(["--data", str(data), "--out", str(tmp_path / "o.pt"), "--epochs", "2",
                 "--method", "object_space", "--no-progress"]) == 0
    assert load_predictor(tmp_path / "o.pt", scene).name == "object_space"
    assert main(["--data", str(data), "--out", str(tmp_path / "d.pt"), "--epochs", "1",
                 "--method", "dense", "--no-progress"]) == 0
    assert not load_field(tmp_path / "d.pt", scene).config.sparse
    assert main(["--data", str(data), "--out", str(tmp_path / "s.pt"), "--epochs", "2",
                 "--shared-handles", "--val-by", "location", "--no-progress"]) == 0
    meta = load_field(tmp_path / "s.pt", scene).meta
    assert meta["train_config"]["shared_handles"] and meta["train_config"]["val_by"] == "location"
    # the reach: cut on the validation split, never inside the collider's radius + margin
    # (config default), or the targets' energy radius (--reach-from energy)
    assert meta["train_config"]["reach_from"] == "validation"
    assert 0.02 + meta["train_config"]["reach_floor_margin"] - 1e-12 <= meta["reach"] \
        <= meta["metrics"]["reach_energy_radius"] + 1e-12
    assert main(["--data", str(data), "--out", str(tmp_path / "e.pt"), "--epochs", "2",
                 "--reach-from", "energy", "--no-progress"]) == 0
    meta = load_field(tmp_path / "e.pt", scene).meta
    assert meta["train_config"]["reach_from"] == "energy"
    assert meta["reach"] == meta["metrics"]["reach_energy_radius"]
    # the field's frame: auto ("collider" where the meta names no sphere), or as asked
    assert meta["frame"] == "collider"
    assert main(["--data", str(data), "--out", str(tmp_path / "t.pt"), "--epochs", "1",
                 "--frame", "translation", "--no-progress"]) == 0
    assert load_field(tmp_path / "t.pt", scene).frame == "translation"
    assert main(["--data", str(data), "--out", str(tmp_path / "c.pt"), "--epochs", "1",
                 "--frame", "contact", "--no-progress"]) == 0
    rc = load_field(tmp_path / "c.pt", scene)
    assert rc.frame == "contact" and rc.meta["frame_up"] == [0.0, 0.0, 1.0]
    # auto follows the config's per scene/collider frames; a bad entry is refused
    import yaml

    from contact_deform.config import read_yaml

    base = read_yaml("train.yaml")
    for entry, code in (("translation", 0), ("sideways", 2)):
        cfg = tmp_path / f"train_{entry}.yaml"
        cfg.write_text(yaml.safe_dump({**base, "frames": {"toy/sphere": entry}}))
        out = tmp_path / f"f_{entry}.pt"
        assert main(["--data", str(data), "--out", str(out), "--epochs", "1", "--config", str(cfg),
                     "--no-progress"]) == code
        assert out.exists() == (code == 0)
    assert load_field(tmp_path / "f_translation.pt", scene).frame == "translation"
    # the projected loss with the depth input: the checkpoint says both, and its reach is the
    # fixed one (the energy radius capped by --reach-max)
    argv = ["--data", str(data), "--out", str(tmp_path / "p.pt"), "--epochs", "2", "--loss",
            "projected", "--depth-input", "--lr", "0.003", "--reach-max", "0.05", "--no-progress"]
    assert main(argv) == 0
    rp = load_field(tmp_path / "p.pt", scene)
    assert rp.projection == "nullspace" and rp.depth_input and rp.config.depth_input
    assert main(argv[:-1] + ["--projection", "nullspace_stiffness", "--no-progress"]) == 0
    rk = load_field(tmp_path / "p.pt", scene)  # the stiffness-oblique projector, recorded
    assert rk.projection == "nullspace_stiffness"
    assert rk.meta["train_config"]["projection"] == "nullspace_stiffness"
    # --layers: that many hidden layers, each --width wide; fewer than one is refused
    assert main(["--data", str(data), "--out", str(tmp_path / "l.pt"), "--epochs", "1",
                 "--layers", "3", "--width", "8", "--no-progress"]) == 0
    assert load_field(tmp_path / "l.pt", scene).config.widths == (8, 8, 8)
    assert main(["--data", str(data), "--out", str(tmp_path / "l0.pt"), "--layers", "0",
                 "--no-progress"]) == 2
    assert not (tmp_path / "l0.pt").exists()
    # --direction-input: recorded, in the translation frame; refused without --depth-input and
    # in the contact frame (where it is constant)
    assert main(argv[:-1] + ["--direction-input", "--frame", "translation", "--no-progress"]) == 0
    rd = load_field(tmp_path / "p.pt", scene)
    assert rd.direction_input and rd.config.direction_input and rd.frame == "translation"
    for extra in (["--frame", "contact"], []):
        out = tmp_path / "d_bad.pt"
        bad = ["--data", str(data), "--out", str(out), "--epochs", "1", "--direction-input",
               "--no-progress"] + (["--depth-input"] + extra if extra else [])
        assert main(bad) == 2
        assert not out.exists()
    # --projection without the projected loss would be ignored: refused
    assert main(["--data", str(data), "--out", str(tmp_path / "n.pt"), "--projection",
                 "nullspace_stiffness", "--no-progress"]) == 2
    assert not (tmp_path / "n.pt").exists()
    assert rp.meta["train_config"]["loss"] == "projected" and rp.meta["train_config"]["lr"] == 0.003
    assert rp.reach == pytest.approx(min(0.05, rp.meta["metrics"]["reach_energy_radius"]))
    with pytest.raises(SystemExit):
        main(["--data", str(data), "--out", str(tmp_path / "b.pt"), "--loss", "whole"])
    assert not (tmp_path / "b.pt").exists()
    # --reach-from would be ignored by the projected loss (its reach is fixed): refused
    assert main(["--data", str(data), "--out", str(tmp_path / "f.pt"), "--loss", "projected",
                 "--reach-from", "energy", "--no-progress"]) == 2
    assert not (tmp_path / "f.pt").exists()
    scene.digest = lambda: "beef"  # the scene changed since the samples were made
    assert main(["--data", str(data), "--out", str(tmp_path / "x.pt"), "--no-progress"]) == 2
    assert not (tmp_path / "x.pt").exists()


def test_drop_outliers_keeps_samples_within_the_ratio():
    from contact_deform.field.train import drop_outliers

    samples = [{"r": np.full((4, 3), a), "depth": 0.01} for a in (0.005, 0.02, 0.05)]
    assert len(drop_outliers(samples, 0.0)) == 3
    kept = drop_outliers(samples, 3.0)
    assert [float(s["r"].max()) for s in kept] == [0.005, 0.02]
    with pytest.raises(ValueError):
        drop_outliers(samples, 0.1)


def test_shared_blocks_and_location_validation_recover_the_analytic_field():
    """The shared first-layer block (TrainConfig.shared_handles) fits the same analytic field,
    validates on held-out contact locations (val_by="location"), and saves a plain field."""
    mesh, sub = toy_subspace()
    train = synthetic_samples(mesh, sub, 4, 50, seed=1)
    cfg = TrainConfig(**{**FAST, "shared_handles": True, "val_by": "location"})
    res = train_field(train, mesh, sub, FieldConfig(sub.n_handles, (32, 32)), cfg)
    assert "handle_shared" not in res.model.state_dict()
    nodes = np.array([s["contact_node"] for s in train])
    assert res.metrics["n_val_samples"] + res.metrics["n_train_samples"] == len(train)
    d = build_data(train, mesh, sub, cfg)
    np.testing.assert_array_equal(d.groups, nodes)  # groups: the contact locations
    held_out = synthetic_samples(mesh, sub, 2, 10, seed=2)
    pred = FieldPredictor(FieldRuntime(res.model), sub)
    err = rel_l2([pred.predict(s) for s in held_out], held_out)
    assert err < 0.05, err
    with pytest.raises(Exception, match="val_by"):
        build_data(train, mesh, sub, TrainConfig(val_by="rotation"))


def test_prediction_reach_errors_match_a_direct_computation(trained):
    from contact_deform.field.train import prediction_reach

    mesh, sub, train, res = trained
    cfg = TrainConfig(**FAST)
    data = build_data(train, mesh, sub, cfg)
    T = _Tensors(data, np.ones(len(train), bool), res.normalisation, torch.device("cpu"))
    floor, tol = 0.03, 0.01
    curve = prediction_reach(res.model, T, data.reach, floor, tol)
    radii, errors = np.array(curve["radii"]), np.array(curve["errors"])
    assert radii[0] == pytest.approx(floor) and radii[-1] == pytest.approx(data.reach)
    # the same errors from the runtime's predictions, cut at each radius (u = 0 beyond)
    rt = FieldRuntime(res.model)
    direct = np.zeros((len(train), len(radii)))
    for i, s in enumerate(train):
        z = (sub.deform(s["q"]) - s["t"]) @ s["R"]
        rt.prepare(sub.frames(s["q"]), s["R"], s["t"])
        r_hat, _ = rt.evaluate(z, sub.weights)
        r = np.asarray(s["r"], np.float64)
        d = np.linalg.norm(z, axis=1)
        for j, rad in enumerate(radii):
            e = np.where(d <= rad, ((r_hat - r) ** 2).sum(1), (r ** 2).sum(1))
            direct[i, j] = np.sqrt(e.sum() / (r ** 2).sum())
    np.testing.assert_allclose(errors, direct.mean(0), rtol=1e-3, atol=1e-4)
    # the bump exp(-|z|^2 / SIG^2) holds e^-2 of its energy beyond |z| = SIG: cut well inside,
    # the error is large; the chosen radius is the first within tol of the smallest error
    assert errors[0] > 0.3 > errors[-1]
    k = int(np.argmax(errors <= errors.min() + tol))
    assert curve["radius"] == radii[k] and np.all(errors[:k] > errors.min() + tol)
    assert errors[k] < 0.1


def test_reach_from_validation_sets_the_checkpoint_reach():
    mesh, sub = toy_subspace()
    train = synthetic_samples(mesh, sub, 3, 20, seed=3)
    base = dict(FAST, epochs=4)
    fc = FieldConfig(sub.n_handles, (16, 16))
    e = train_field(train, mesh, sub, fc, TrainConfig(**base, reach_from="energy")).metrics
    v = train_field(train, mesh, sub, fc, TrainConfig(**base), collider_radius=0.02).metrics
    assert e["reach"] == e["reach_energy_radius"] and e["reach_from"] == "energy"
    assert v["reach"] == v["reach_curve"]["radius"] and v["reach_from"] == "validation"
    assert 0.02 + TrainConfig().reach_floor_margin <= v["reach"] + 1e-12 <= v["reach_energy_radius"] + 1e-12
    from contact_deform.errors import DataError

    with pytest.raises(DataError, match="reach_from"):
        train_field(train, mesh, sub, fc, TrainConfig(**base, reach_from="nearest"))
    # an upper bound: the same field (seeded), its reach cut to the bound, never below the floor
    cap = 0.5 * (0.03 + v["reach"])
    c = train_field(train, mesh, sub, fc, TrainConfig(**base, reach_max=cap), collider_radius=0.02)
    assert v["reach"] > 0.03 and c.metrics["reach"] == cap and c.metrics["reach_max"] == cap
    assert c.metrics["reach_curve"] == v["reach_curve"]
    big = train_field(train, mesh, sub, fc, TrainConfig(**base, reach_max=1.0), collider_radius=0.02)
    assert big.metrics["reach"] == v["reach"]
    with pytest.raises(DataError, match="reach_max .* below the reach's floor"):
        train_field(train, mesh, sub, fc, TrainConfig(**base, reach_max=0.025), collider_radius=0.02)


def _projected_targets(mesh, sub, samples):
    """The samples with targets d = P g (world), g the analytic bump: in the null space of U."""
    from contact_deform.field.nullspace import NullSpaceOutput
    from contact_deform.fem.solver import free_dof_mask

    ns = NullSpaceOutput(sub.basis, free_dof_mask(mesh.n_nodes))
    out = []
    for s in samples:
        g = s["r"].astype(np.float64) @ s["R"].T
        out.append({**s, "r": (ns.apply(g) @ s["R"]).astype(np.float32)})
    return out, ns


def test_projected_loss_recovers_the_null_space_projection_of_an_analytic_field():
    """loss: projected (whole samples, the output taken into the null space of U) fits targets
    d = P g of the analytic bump g, and the predictor (which projects) recovers them within 5%
    on unseen configurations and contacts; the checkpoint meta says the output is projected."""
    mesh, sub = toy_subspace()
    train, ns = _projected_targets(mesh, sub, synthetic_samples(mesh, sub, 4, 50, seed=1))
    cfg = TrainConfig(**{**FAST, "shared_handles": True, "val_by": "location",
                         "loss": "projected"})
    res = train_field(train, mesh, sub, FieldConfig(sub.n_handles, (32, 32)), cfg)
    assert res.metrics["frame_meta"]["projection"] == "nullspace"
    assert res.metrics["loss"] == "projected"
    h = res.history[-1]
    assert {"train_node_l2", "train_edge_l2", "val_node_l2", "val_edge_l2", "val_rel_mean"} <= set(h)
    held_out, _ = _projected_targets(mesh, sub, synthetic_samples(mesh, sub, 2, 10, seed=2))
    rt = FieldRuntime(res.model, meta={"projection": "nullspace", "reach": res.metrics["reach"]})
    pred = FieldPredictor(rt, sub, nullspace=ns)
    err = rel_l2([pred.predict(s) for s in held_out], held_out)
    print("projected held-out error", err)
    assert err < 0.05, err
    # a projected field's predictor needs the projector; an unknown loss is refused
    with pytest.raises(ValueError, match="NullSpaceOutput"):
        FieldPredictor(rt, sub)
    with pytest.raises(Exception, match="loss"):
        train_field(train, mesh, sub, FieldConfig(sub.n_handles, (8,)), TrainConfig(loss="nodes"))
    # an unknown projector, and the stiffness one without the material, are refused
    with pytest.raises(Exception, match="projection"):
        train_field(train, mesh, sub, FieldConfig(sub.n_handles, (8,)),
                    TrainConfig(loss="projected", projection="orthogonal"))
    with pytest.raises(Exception, match="material"):
        train_field(train, mesh, sub, FieldConfig(sub.n_handles, (8,)),
                    TrainConfig(loss="projected", projection="nullspace_stiffness"))


@pytest.mark.parametrize("projection", ["nullspace", "nullspace_stiffness"])
def test_projected_loss_terms_match_the_reports_error(projection):
    """_Projected.terms: node = ||P u - d||^2 / ||d||^2 with u the field at the nodes within the
    reach (0 beyond) and P the null-space projector (Euclidean, or P_K oblique in the rest
    stiffness), edge = the same over surface-edge differences -- computed here from the
    FieldRuntime and NullSpaceOutput directly."""
    from contact_deform.fem.elastic import ElasticModel
    from contact_deform.fem.material import Material
    from contact_deform.fem.solver import free_dof_mask
    from contact_deform.field.features import Normalisation
    from contact_deform.field.model import ContactField
    from contact_deform.field.nullspace import NullSpaceOutput
    from contact_deform.field.train import _Projected, surface_edges

    mesh, sub = toy_subspace()
    samples, ns = _projected_targets(mesh, sub, synthetic_samples(mesh, sub, 2, 3, seed=4))
    mat = Material(2e4, 0.4, 1000.0)
    if projection == "nullspace_stiffness":
        ns = NullSpaceOutput(sub.basis, free_dof_mask(mesh.n_nodes), rest=mesh.nodes,
                             stiffness=ElasticModel(mesh, mat).hessian(mesh.nodes))
    cfg = TrainConfig(**{**FAST, "loss": "projected", "projection": projection})
    data = build_data(samples, mesh, sub, cfg)
    torch.manual_seed(3)
    norm = Normalisation.fit(data.nodes.z, data.rel, data.nodes.r)
    model = ContactField(FieldConfig(sub.n_handles, (16, 16)), norm).eval()
    reach = 0.06
    T = _Projected(data, mesh, sub, reach, None, norm, torch.device("cpu"), projection, mat)
    with torch.no_grad():
        node_t, edge_t = T.terms(model, range(len(samples)), torch.as_tensor(norm.r_std, dtype=torch.float32))
    rt = FieldRuntime(model, dtype=np.float64)
    E = surface_edges(mesh.faces)
    W = sp.csr_matrix(sub.weights)
    for k, s in enumerate(samples):
        xs = sub.deform(s["q"])
        z = (xs - s["t"]) @ s["R"]
        live = np.linalg.norm(z, axis=1) <= reach
        assert 0 < live.sum() < len(z)  # some nodes are cut
        rt.prepare(sub.frames(s["q"]), s["R"], s["t"])
        u = np.zeros_like(xs)
        u[live] = rt.evaluate(z[live], W[live])[0] @ s["R"].T
        e = ns.apply(u) - s["r"].astype(np.float64) @ s["R"].T
        d = s["r"].astype(np.float64) @ s["R"].T
        assert float(node_t[k]) == pytest.approx((e ** 2).sum() / (d ** 2).sum(), rel=2e-4)
        de = d[E[:, 0]] - d[E[:, 1]]
        ee = e[E[:, 0]] - e[E[:, 1]]
        assert float(edge_t[k]) == pytest.approx((ee ** 2).sum() / (de ** 2).sum(), rel=2e-4)
