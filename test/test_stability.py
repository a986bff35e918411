"""The stability suite (contact-deform-stability) at small sizes: every case runs on every
applicable scene, passes, and the report files say so."""
import json

import numpy as np
import pytest

from contact_deform.cli.stability import main
from contact_deform.dynamics.stability import CASES, TELEPORT_RECOVERY_FRAMES


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("stability")
    rc = main(["--out", str(out), "--small", "--long-steps", "200"])
    res = json.loads((out / "stability.json").read_text())
    return rc, res, (out / "stability.md").read_text()


def test_every_case_runs_where_it_applies(report):
    rc, res, md = report
    where = {c: sorted(res[c]) for c in CASES}
    assert where["star_drag"] == ["jelly"]
    assert where["duck_pinch"] == ["duck"]
    assert where["ood_pose"] == ["hand"]
    for c in ("deep_press", "fast_sweep", "large_dt_stiff", "long_run", "teleport"):
        assert where[c] == ["duck", "hand", "jelly"]
    assert "| teleport | jelly |" in md


def test_every_case_passes_with_finite_bounded_output(report):
    rc, res, _ = report
    failed = [(c, s) for c in CASES for s, f in res[c].items() if not f["passed"]]
    assert failed == [] and rc == 0 and res["summary"]["passed"]
    for c in CASES:
        for s, f in res[c].items():
            assert f["nonfinite_frames"] == 0 and f["held_frames"] == 0
            assert f["max_penetration_mm"] <= f["penetration_bound_mm"]
            if f["displacement_limit_mm"] is not None:
                assert f["max_contact_displacement_mm"] <= f["displacement_limit_mm"]


def test_case_specific_figures(report):
    _, res, _ = report
    for s, f in res["teleport"].items():
        assert f["recovery_frames"] <= TELEPORT_RECOVERY_FRAMES and f["jump_m"] == 0.1
    for s, f in res["long_run"].items():
        assert f["steps"] == 200 and np.isfinite(f["energy_ratio"]) and f["energy_ratio"] <= 1.5
    pinch = res["duck_pinch"]["duck"]
    assert pinch["both_in_contact"]
    assert pinch["force_y_N"][0] > 0 > pinch["force_y_N"][1]  # squeezed from both sides
    assert res["large_dt_stiff"]["jelly"]["dt"] == pytest.approx(1 / 30)


def test_report_counts_the_contact_re_solves(report):
    """Every case reports the simulator's contact re-solves (Simulator.stats, a fresh
    simulator per case), and the table has the column."""
    from types import SimpleNamespace

    from contact_deform.dynamics.stability import Recorder

    _, res, md = report
    assert all(isinstance(f["contact_resolves"], int) and f["contact_resolves"] >= 0
               for c in CASES for f in res[c].values())
    assert "| contact re-solves |" in md
    rec = Recorder()
    sim = SimpleNamespace(stats={"contact_resolves": 0}, kinetic_energy=lambda: 0.0,
                          elastic_energy=lambda: 0.0)
    frame = SimpleNamespace(vertices=np.zeros((2, 3)), ok=True, recovered=False, fallback=False,
                            max_displacement=0.0, contacts={}, step_seconds=1e-3,
                            cpu_seconds=1e-3)
    for n in (0, 2, 3):
        sim.stats["contact_resolves"] = n
        rec.add(sim, frame)
    assert rec.figures()["contact_resolves"] == 3
