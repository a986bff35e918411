"""Lagged smoothed Coulomb friction (fem/contact.py FrictionalContact, SolverSettings.friction):
derivatives against finite differences, the Coulomb bound, stick positions carried with the
collider, and stick against slip in a solve."""
import numpy as np
import pytest

from contact_deform.colliders import Sphere
from contact_deform.errors import SolverError
from contact_deform.fem.contact import (FrictionalContact, PenaltyContact, friction_profile,
                                        lagged_friction, tangent_bases)
from contact_deform.fem.material import Material
from contact_deform.fem.solver import SolverSettings, solve_full
from contact_deform.geometry import Pose, axis_angle_to_matrix
from contact_deform.mesh import box_tet_mesh

MAT = Material(young=1.0e5, poisson=0.35)
EPS = 1e-3


def _case(seed=0, k=6):
    rng = np.random.default_rng(seed)
    pen = PenaltyContact(Sphere(0.3), Pose(np.eye(3), [0.0, 0.0, 0.0]), 1e4)
    y = rng.normal(size=(k, 3)) * 0.1
    lam = rng.uniform(0.5, 2.0, k)
    lam[0] = 0.0  # not touching at the lag: no friction there
    n = rng.normal(size=(k, 3))
    T = tangent_bases(n / np.linalg.norm(n, axis=1)[:, None])
    return FrictionalContact(pen, y, lam, T, 0.4, EPS), y, rng


def test_tangent_bases_orthonormal():
    n = np.random.default_rng(1).normal(size=(20, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    T = tangent_bases(n)
    np.testing.assert_allclose(np.einsum("kia,kib->kab", T, T), np.broadcast_to(np.eye(2), (20, 2, 2)),
                               atol=1e-12)
    np.testing.assert_allclose(np.einsum("kia,ki->ka", T, n), 0.0, atol=1e-12)


def test_friction_profile_is_c1_and_matches_abs_beyond_eps():
    s = np.array([0.0, 0.5 * EPS, EPS - 1e-12, EPS, 3 * EPS])
    f0, f1, f1_s = friction_profile(s, EPS)
    np.testing.assert_allclose(f0[3:], s[3:])
    np.testing.assert_allclose(f1[3:], 1.0)
    np.testing.assert_allclose(f0[2], EPS, rtol=1e-9)  # continuous at eps
    np.testing.assert_allclose(f1[2], 1.0, rtol=1e-9)  # and its slope
    assert f1[0] == 0.0 and f1_s[0] == pytest.approx(2 / EPS)
    h = 1e-9
    fp = friction_profile(s[1:2] + h, EPS)[0]
    fm = friction_profile(s[1:2] - h, EPS)[0]
    np.testing.assert_allclose((fp - fm) / (2 * h), f1[1], rtol=1e-6)


@pytest.mark.parametrize("scale", [0.3 * EPS, 5 * EPS])
def test_friction_gradient_and_hessian_match_finite_differences(scale):
    """Slips below eps (the smoothed, spring-like part) and above it (|s|): the gradient and
    the Hessian against central differences, the Hessian PSD."""
    fc, y, rng = _case()
    x = y + rng.normal(size=y.shape) * scale
    D, g, H = fc.friction_terms(x)

    def energy(v):
        return fc.friction_terms(v.reshape(-1, 3))[0]

    h = 1e-3 * scale
    g_fd = np.zeros(x.size)
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        g_fd[i] = (energy(x.ravel() + e) - energy(x.ravel() - e)) / (2 * h)
    np.testing.assert_allclose(g.ravel(), g_fd, rtol=1e-5, atol=1e-8 * np.abs(g).max())
    assert np.all(g[0] == 0) and np.all(H[0] == 0)  # lam = 0
    for i in range(len(x)):
        assert np.linalg.eigvalsh(H[i]).min() >= -1e-9 * max(1.0, np.abs(H[i]).max())
    for i in range(1, len(x)):  # exact in both regimes (the lagged potential's Hessian)
        Hfd = np.zeros((3, 3))
        for c in range(3):
            e = np.zeros_like(x)
            e[i, c] = h
            Hfd[:, c] = (fc.friction_terms(x + e)[1][i] - fc.friction_terms(x - e)[1][i]) / (2 * h)
        np.testing.assert_allclose(H[i], Hfd, rtol=1e-4, atol=1e-6 * np.abs(H[i]).max())


def test_friction_force_obeys_coulomb_and_vanishes_at_stick():
    fc, y, rng = _case(3)
    x = y + rng.normal(size=y.shape) * 10 * EPS
    _, g, _ = fc.friction_terms(x)
    f = np.linalg.norm(g, axis=1)
    bound = fc.mu * fc.lam
    assert np.all(f <= bound * (1 + 1e-12))
    # sliding (slip >> eps): the force is mu lam, tangential, against the slip
    s = np.linalg.norm(np.einsum("kia,ki->ka", fc.T, x - y), axis=1)
    big = s > EPS
    np.testing.assert_allclose(f[big], bound[big], rtol=1e-12)
    n = np.cross(fc.T[:, :, 0], fc.T[:, :, 1])
    np.testing.assert_allclose((g * n).sum(1), 0.0, atol=1e-12)  # no normal part
    assert np.all((g * (x - y)).sum(1)[1:] > 0)  # dissipative: D grows with the slip
    D0, g0, _ = fc.friction_terms(y)
    assert np.all(g0 == 0)
    with pytest.raises(ValueError, match="mu"):
        FrictionalContact(fc.penalty, y, fc.lam, fc.T, -1.0, EPS)


def test_lagged_friction_carries_stick_points_with_the_collider():
    """A point stuck to the collider moves with it: after the pose changes from (R0, t0) to
    (R1, t1), its stick position is R1 R0^T (x - t0) + t1; normal forces are the penalty's."""
    R0, R1 = axis_angle_to_matrix([0.1, -0.2, 0.3]), axis_angle_to_matrix([-0.3, 0.1, 0.2])
    p0, p1 = Pose(R0, [0.1, 0.0, 0.2]), Pose(R1, [0.0, 0.3, -0.1])
    pen1 = PenaltyContact(Sphere(0.3), p1, 1e4)
    rng = np.random.default_rng(5)
    x = p1.t + rng.normal(size=(5, 3)) * 0.2  # some inside the sphere at p1
    fc = lagged_friction(pen1, x, p0, x, 0.5, EPS)
    np.testing.assert_allclose(fc.y, (x - p0.t) @ R0 @ R1.T + p1.t, atol=1e-14)
    np.testing.assert_allclose(fc.lam, np.linalg.norm(pen1.gradient(x), axis=1))
    assert set(fc.on) == set(np.flatnonzero(np.linalg.norm(x - p1.t, axis=1) < 0.3))
    # the same point's local coordinates in both poses
    np.testing.assert_allclose((fc.y - p1.t) @ R1, (x - p0.t) @ R0, atol=1e-14)


def test_settings_refuse_bad_friction():
    for bad in (dict(friction=-0.1), dict(friction_slip=0.0), dict(friction_lags=0),
                dict(friction_lag_slip=0.5)):
        with pytest.raises(SolverError, match="friction"):
            SolverSettings(**bad)


def test_sphere_sliding_on_a_block_sticks_with_friction_and_slips_without():
    """A block (fixed at the bottom) pressed 6 cm by a sphere, then the sphere slid 10 cm
    along x in 4 steps: frictionless, the nodes under it stay put along x; with mu = 5 they
    are carried along (stick: most of the 10 cm); mu = 0.3 in between."""
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (6, 6, 3))
    fixed = np.flatnonzero(mesh.nodes[:, 2] < 1e-9)
    press = [Pose(np.eye(3), [0.5, 0.5, 0.8 - dd]) for dd in (0.02, 0.04, 0.06)]
    slide = [Pose(np.eye(3), [0.5 + s, 0.5, 0.74]) for s in (0.025, 0.05, 0.075, 0.1)]
    ux = {}
    for mu in (0.0, 0.3, 5.0):
        r = solve_full(mesh, MAT, Sphere(0.3), press + slide, fixed,
                       SolverSettings(newton_rtol=1e-9, friction=mu, friction_slip=1e-4))
        assert r.converged and len(r.contact_nodes) >= 1
        ux[mu] = float(r.d[r.contact_nodes, 0].mean())
    assert abs(ux[0.0]) < 0.01
    assert ux[5.0] > 0.08
    assert 0.01 < ux[0.3] < ux[5.0]
    # one pose, one step: the points stick where they start (no collider motion to carry
    # them), so friction acts in the first step too; a vanishing mu changes nothing
    one = {mu: solve_full(mesh, MAT, Sphere(0.3), press[-1], fixed,
                          SolverSettings(newton_rtol=1e-9, friction=mu, friction_slip=1e-4))
           for mu in (0.0, 1e-12, 5.0)}
    assert all(r.converged for r in one.values())
    np.testing.assert_allclose(one[1e-12].d, one[0.0].d, atol=1e-9)
    assert np.linalg.norm(one[5.0].d - one[0.0].d) > 0.01 * np.linalg.norm(one[0.0].d)


def test_a_wider_first_lag_lands_on_the_same_solution():
    """friction_lag_slip: the first of two lags solved with a 10x wider smoothing slip only
    sets the second's normal forces, so the press and slide of the block end where the plain
    two lags do (within 1e-3 of the displacement); with one lag it is not used at all."""
    mesh = box_tet_mesh([0, 0, 0], [1.0, 1.0, 0.5], (6, 6, 3))
    fixed = np.flatnonzero(mesh.nodes[:, 2] < 1e-9)
    path = ([Pose(np.eye(3), [0.5, 0.5, 0.8 - dd]) for dd in (0.02, 0.04, 0.06)]
            + [Pose(np.eye(3), [0.5 + s, 0.5, 0.74]) for s in (0.025, 0.05, 0.075, 0.1)])

    def run(lags, factor):
        return solve_full(mesh, MAT, Sphere(0.3), path, fixed,
                          SolverSettings(newton_rtol=1e-9, friction=5.0, friction_slip=1e-4,
                                         friction_lags=lags, friction_lag_slip=factor))
    plain, wide = run(2, 1.0), run(2, 10.0)
    assert plain.converged and wide.converged
    rel = np.linalg.norm(wide.d - plain.d) / np.linalg.norm(plain.d)
    assert 0 < rel < 1e-3
    one, one_wide = run(1, 1.0), run(1, 10.0)
    np.testing.assert_array_equal(one.d, one_wide.d)
    # and the wide first lag did act: the one-lag answer is further away than that
    assert np.linalg.norm(one.d - plain.d) / np.linalg.norm(plain.d) > 10 * rel
