"""fem/neighbours.py and contact-deform-fem --neighbours: is a target a function of the pose?"""
import json

import numpy as np
import pytest

from contact_deform.fem.neighbours import (SAME_EQUILIBRIUM, check_sample, shift_load, summary,
                                           tangent_directions)
from contact_deform.geometry import Pose


def test_tangent_directions_are_orthonormal_and_normal_to_the_normal():
    rng = np.random.default_rng(0)
    for n in list(rng.normal(size=(5, 3))) + [np.array([0.0, 0.0, -2.0])]:
        E = tangent_directions(n)
        np.testing.assert_allclose(E @ E.T, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(E @ (n / np.linalg.norm(n)), 0.0, atol=1e-12)
        # right-handed with the normal: e1 x e2 = n
        np.testing.assert_allclose(np.cross(E[0], E[1]), n / np.linalg.norm(n), atol=1e-12)


def test_shift_load_moves_every_pose_of_a_path():
    R = np.eye(3)
    path = [Pose(R, [0.0, 0.0, 1.0]), Pose(R, [0.0, 0.0, 0.5])]
    moved = shift_load(path, [1.0, 2.0, 0.0])
    np.testing.assert_allclose([p.t for p in moved], [[1, 2, 1], [1, 2, 0.5]])
    np.testing.assert_allclose(shift_load(path[0], [0, 0, -1]).t, [0, 0, 0])


class _Res:
    def __init__(self, d, energy):
        self.d, self.energy, self.converged = d, energy, True


class _TwoBranches:
    """A solver with two equilibria d = +-a (one node, along x) wherever the pose's x is
    within reach: a press (a path, or a pose with no warm start) ends on the branch of
    sign(t_x); a solve from a warm start stays on the start's branch. Energy at a pose
    E(d) = 1 - t_x d / a: the press's branch is the lower one."""

    a = 1e-3

    def solve(self, x_s, collider, load, d0=None):
        pose = load if isinstance(load, Pose) else load[-1]
        if d0 is None or not isinstance(load, Pose):
            s = 1.0 if pose.t[0] >= 0 else -1.0
        else:
            s = float(np.sign(np.asarray(d0)[0, 0]))
        d = np.array([[s * self.a, 0.0, 0.0]])
        return _Res(d, 1.0 - pose.t[0] * s)


def test_check_counts_the_other_equilibrium_a_neighbour_leads_to():
    """Pose x = +0.1 mm, shifts of 0.5 mm along the tangent plane of the normal z (e1 = y,
    e2 = -x): the press at x - 0.5 mm ends on the other branch, which continued back is a
    second equilibrium at the pose, 2a away (relative 2) and of higher energy."""
    sol = _TwoBranches()
    pose = Pose(np.eye(3), [1e-4, 0.0, 0.0])
    c = check_sample(sol, None, None, [pose], None, [0.0, 0.0, 1.0], 5e-4, 1)
    assert c.other_equilibria == 1 and c.lower_energy_equilibria == 0
    np.testing.assert_allclose(c.neighbour_difference, [0.0, 0.0, 2.0, 0.0])
    np.testing.assert_allclose(c.continued_distance, [0.0, 0.0, 2.0, 0.0])
    assert c.continued_energy_change[2] > 0 and c.lowest_energy_change == 0.0
    # from x = -0.1 mm: the press ends on -a (E = 1 - 1e-4), the neighbour at x + 0.5 mm
    # on +a, which continued back is the other equilibrium (E = 1 + 1e-4)
    c2 = check_sample(sol, None, None, [Pose(np.eye(3), [-1e-4, 0, 0])], None, [0, 0, 1], 5e-4, 1)
    assert c2.other_equilibria == 1 and c2.lower_energy_equilibria == 0
    s = summary([c, c2])
    assert s["samples"] == 2 and s["samples_with_other_equilibria"] == 2
    assert s["other_equilibrium_distance_median"] == pytest.approx(2.0)
    assert s["neighbour_difference_max"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="rho"):
        check_sample(sol, None, None, pose, None, [0, 0, 1], 0.0, 1)


def test_check_flags_a_press_that_ends_above_another_equilibrium():
    """The same two branches with the energies swapped (E = 1 + t_x d / a): at x = +0.1 mm
    the press's branch +a is the higher one, and the neighbour's, continued, the lower."""

    class Metastable(_TwoBranches):
        def solve(self, x_s, collider, load, d0=None):
            r = super().solve(x_s, collider, load, d0)
            pose = load if isinstance(load, Pose) else load[-1]
            r.energy = 1.0 + pose.t[0] * float(np.sign(r.d[0, 0]))
            return r

    c = check_sample(Metastable(), None, None, [Pose(np.eye(3), [1e-4, 0, 0])], None,
                     [0, 0, 1], 5e-4, 1)
    assert c.other_equilibria == 1 and c.lower_energy_equilibria == 1
    assert c.lowest_energy_change == pytest.approx(-2e-4 / (1 + 1e-4))
    s = summary([c])
    assert s["samples_with_lower_energy_equilibria"] == 1
    assert s["lowest_energy_change_min"] == pytest.approx(c.lowest_energy_change)


def test_cli_neighbours_on_a_smooth_contact(tmp_path, capsys):
    """The small jelly pressed by the sphere (a contact whose target is a function of the
    pose): every continued solve lands back on the press's equilibrium, and the neighbours'
    differences grow linearly with the shift (about twice at 2 rho)."""
    from contact_deform.cli.fem import main
    from contact_deform.datagen import generate, load_settings

    data = tmp_path / "d"
    st = load_settings("jelly", "small", {"configurations": 2, "locations": 1, "rotations": 1,
                                          "depths": 1, "press_step": 0.003,
                                          "max_depth": 0.008})
    generate("jelly", "sphere", data, "small", st, progress=False, log=lambda *a: None)
    reps = {}
    for rho in (5e-4, 1e-3):
        out = tmp_path / f"n{rho}.json"
        assert main(["--data", str(data), "--index", "0", "1", "--neighbours", str(rho),
                     "--out", str(out)]) == 0
        reps[rho] = json.loads(out.read_text())
    assert "another equilibrium" in capsys.readouterr().out
    for rec_a, rec_b in zip(reps[5e-4]["samples"], reps[1e-3]["samples"]):
        a, b = rec_a["neighbours"], rec_b["neighbours"]
        assert a["other_equilibria"] == 0 and b["other_equilibria"] == 0
        assert max(a["continued_distance"] + b["continued_distance"]) < 1e-4
        assert max(abs(e) for e in a["continued_energy_change"]) < 1e-8
        ratio = np.asarray(b["neighbour_difference"]) / np.asarray(a["neighbour_difference"])
        assert np.all((ratio > 1.6) & (ratio < 2.6)), ratio
        assert 0.005 < min(a["neighbour_difference"]) and max(a["neighbour_difference"]) < 0.2
    nb = reps[1e-3]["neighbours"]
    assert nb["samples"] == 2 and nb["samples_with_other_equilibria"] == 0
    assert nb["rho"] == 1e-3 and nb["other_equilibrium_distance_median"] == 0.0
    assert SAME_EQUILIBRIUM > 1e-4
    # bad input: a shift <= 0, or --neighbours without --data
    assert main(["--data", str(data), "--index", "0", "--neighbours", "0",
                 "--out", str(tmp_path / "x.json")]) == 2
    assert "--neighbours must be" in capsys.readouterr().err
    assert main(["--scene", "jelly", "--collider", "sphere", "--contact-node", "0",
                 "--neighbours", "0.001", "--out", str(tmp_path / "x.npz")]) == 2
    assert "--neighbours needs --data" in capsys.readouterr().err


def test_frictional_set_generates_resolves_and_is_checked_without_continuation(tmp_path):
    """contact-deform-generate --friction: a pressed set whose targets differ from the
    frictionless ones, that contact-deform-fem --data solves again onto its stored targets,
    and whose neighbour check skips the continuation (no uniqueness test with friction)."""
    from contact_deform.cli.fem import main as fem_main
    from contact_deform.cli.generate import main as gen_main
    from contact_deform.field.data import SampleSet

    args = ["--scene", "jelly", "--variant", "small", "--collider", "sphere",
            "--configurations", "1", "--locations", "2", "--rotations", "1", "--depths", "1",
            "--max-depth", "0.008", "--press-step", "0.002", "--no-progress"]
    assert gen_main(args + ["--out", str(tmp_path / "f0")]) == 0
    assert gen_main(args + ["--friction", "1.0", "--out", str(tmp_path / "f1")]) == 0
    a, b = SampleSet(tmp_path / "f0"), SampleSet(tmp_path / "f1")
    assert b.meta["solver"]["friction"] == 1.0 and a.meta["solver"].get("friction", 0) == 0
    for i in a.indices():
        ra, rb = a.load(i)["r"], b.load(i)["r"]
        assert bool(b.load(i)["converged"])
        assert 0.01 < np.linalg.norm(rb - ra) / np.linalg.norm(ra) < 1.0
    out = tmp_path / "n.json"
    assert fem_main(["--data", str(tmp_path / "f1"), "--index", "0", "--neighbours", "0.001",
                     "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["samples"][0]["difference_from_stored"] < 1e-4
    nb = rep["neighbours"]
    assert nb["continued"] is False and "samples_with_other_equilibria" not in nb
    assert rep["samples"][0]["neighbours"]["continued_distance"] == []
    assert 0.005 < nb["neighbour_difference_median"] < 0.3
    # friction without a press, or a negative coefficient: refused before any solve
    assert gen_main(args[:-3] + ["--no-progress", "--friction", "0.5",
                                 "--out", str(tmp_path / "x")]) == 2
    assert gen_main(args + ["--friction", "-1", "--out", str(tmp_path / "y")]) == 2
    # the lag settings: recorded, and refused without friction or out of range
    assert gen_main(args + ["--friction", "1.0", "--friction-lags", "3", "--friction-lag-slip",
                            "10", "--out", str(tmp_path / "f3")]) == 0
    got = SampleSet(tmp_path / "f3").meta["solver"]
    assert (got["friction"], got["friction_lags"], got["friction_lag_slip"]) == (1.0, 3, 10.0)
    assert gen_main(args + ["--friction-lags", "3", "--out", str(tmp_path / "z")]) == 2
    assert gen_main(args + ["--friction", "1.0", "--friction-lag-slip", "0.5",
                            "--out", str(tmp_path / "w")]) == 2
    # another lag setting is another request: the set made with the defaults refuses it
    assert gen_main(args + ["--friction", "1.0", "--friction-lags", "1",
                            "--out", str(tmp_path / "f1")]) == 2
    for d in "xyzw":
        assert not (tmp_path / d).exists()


def test_refined_frictional_set_of_a_deformed_configuration_solves_again_onto_its_targets(tmp_path):
    """On a locally refined set the generator starts a deformed configuration's task from
    its free relaxation on the refined mesh; with friction the points stick where a solve
    starts them, so contact-deform-fem --data must start there too (heldout.cold_start), not
    from the stored r_free lifted from the simulation nodes."""
    from contact_deform.cli.fem import main as fem_main
    from contact_deform.cli.generate import main as gen_main
    from contact_deform.field.data import SampleSet

    out = tmp_path / "rf"
    assert gen_main(["--scene", "jelly", "--variant", "small", "--collider", "sphere",
                     "--configurations", "2", "--locations", "1", "--rotations", "1",
                     "--depths", "1", "--max-depth", "0.008", "--press-step", "0.002",
                     "--refine-radius", "0.02", "--friction", "1.0", "--no-progress",
                     "--out", str(out)]) == 0
    ss = SampleSet(out)
    deformed = [int(i) for i in ss.indices() if np.any(ss.load(int(i))["r_free"])]
    assert deformed
    js = tmp_path / "again.json"
    assert fem_main(["--data", str(out), "--index"] + [str(int(i)) for i in ss.indices()]
                    + ["--out", str(js)]) == 0
    for rec in json.loads(js.read_text())["samples"]:
        assert rec["difference_from_stored"] < 1e-4, rec
