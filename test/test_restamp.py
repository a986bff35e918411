"""python -m contact_deform.cli.restamp: files move to the scene's current digest only from the
digest they record; the weights and everything else stay as they were."""
import json

import torch

from contact_deform.cli.restamp import main
from contact_deform.field.checkpoint import check_scene, read_checkpoint
from contact_deform.paths import models_dir
from contact_deform.scenes import build_scene

OLD = "0123456789abcdef"


def test_restamp_checkpoint_and_samples(tmp_path):
    scene = build_scene("jelly", "full")
    blob = read_checkpoint(models_dir() / "jelly_star.pt")
    blob["meta"] = {**blob["meta"], "scene_digest": OLD}
    pt = tmp_path / "old.pt"
    torch.save(blob, pt)
    data = tmp_path / "samples"
    data.mkdir()
    meta = {"scene": "jelly", "variant": "full", "scene_digest": OLD, "collider": "star"}
    (data / "meta.json").write_text(json.dumps(meta))
    plan = {"request": {**meta, "settings": {"seed": 3}}, "tasks": [1, 2]}
    (data / "plan.json").write_text(json.dumps(plan))
    before = pt.read_bytes(), (data / "meta.json").read_text()

    # a wrong --from (or a wrong scene) changes nothing, in any of the paths given
    assert main(["--scene", "jelly", "--from", "fedcba9876543210", str(data), str(pt)]) == 2
    assert main(["--scene", "duck", "--from", OLD, str(pt)]) == 2
    assert (pt.read_bytes(), (data / "meta.json").read_text()) == before

    assert main(["--scene", "jelly", "--from", OLD, str(pt), str(data)]) == 0
    new = read_checkpoint(pt)
    check_scene(new, scene, pt)  # accepted now
    hist = new["meta"]["scene_digest_history"]
    assert hist[:-1] == blob["meta"].get("scene_digest_history", [])
    assert (hist[-1]["from"], hist[-1]["to"]) == (OLD, scene.digest())
    for k, v in blob["state_dict"].items():
        assert torch.equal(new["state_dict"][k], v)
    assert {k: v for k, v in new["meta"].items() if not k.startswith("scene_digest")} == \
        {k: v for k, v in blob["meta"].items() if not k.startswith("scene_digest")}
    m = json.loads((data / "meta.json").read_text())
    p = json.loads((data / "plan.json").read_text())
    assert m["scene_digest"] == p["request"]["scene_digest"] == scene.digest()
    assert p["tasks"] == [1, 2] and p["request"]["settings"] == {"seed": 3}
    # a second run from the old digest is refused: the files record the new one
    assert main(["--scene", "jelly", "--from", OLD, str(pt)]) == 2
