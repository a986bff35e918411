"""Hertz contact: a rigid sphere indenting a thick elastic block, plain full-space FEM.

F = 4/3 E* R^(1/2) delta^(3/2), E* = E / (1 - nu^2), for small delta / R. A quarter model
(symmetry planes x = 0 and y = 0: u_x = 0, resp. u_y = 0), bottom fixed, a tensor lattice
graded toward the contact (uniform cells of h0 under the contact, then geometric growth:
a monotone per-axis map, so the Kuhn tets stay valid)."""
import numpy as np
import pytest
from scipy.optimize import brentq

from contact_deform.colliders import Sphere
from contact_deform.fem.material import Material
from contact_deform.fem.solver import SolverSettings, solve_full
from contact_deform.geometry import Pose
from contact_deform.mesh import TetMesh, box_tet_mesh

R = 1.0  # sphere radius [m]
E, NU = 1.0e5, 0.3
DEPTHS = (0.005, 0.01, 0.02)  # delta / R; contact radius a = sqrt(R delta) = 0.07 .. 0.14


def graded_ticks(h0: float, n_fine: int, n_coarse: int, width: float) -> np.ndarray:
    """(n_fine + n_coarse + 1,) increasing coordinates from 0 to width."""
    L1 = n_fine * h0
    r = brentq(lambda r: h0 * np.sum(r ** np.arange(1, n_coarse + 1)) - (width - L1), 1.0001, 10)
    return np.concatenate([np.arange(n_fine + 1) * h0,
                           L1 + h0 * np.cumsum(r ** np.arange(1, n_coarse + 1))])


def quarter_block(h0=0.025, n_fine=7, n_coarse=6, width=4.0):
    t = graded_ticks(h0, n_fine, n_coarse, width)
    n = len(t) - 1
    lattice = box_tet_mesh([0, 0, 0], [n, n, n], (n, n, n))
    ijk = np.rint(lattice.nodes).astype(int)
    nodes = np.stack([t[ijk[:, 0]], t[ijk[:, 1]], -t[n - ijk[:, 2]]], axis=1)  # top face z = 0
    return TetMesh(nodes, lattice.tets)


def hertz_force(delta):
    return 4.0 / 3.0 * E / (1 - NU ** 2) * np.sqrt(R) * delta ** 1.5


def test_hertz_sphere_on_block():
    mesh = quarter_block()
    X = mesh.nodes
    bottom = np.flatnonzero(np.isclose(X[:, 2], X[:, 2].min()))
    sym = np.zeros(3 * mesh.n_nodes, bool)
    sym[3 * np.flatnonzero(np.isclose(X[:, 0], 0.0)) + 0] = True
    sym[3 * np.flatnonzero(np.isclose(X[:, 1], 0.0)) + 1] = True
    mat = Material(E, NU)
    x0 = None
    rows = []
    for delta in DEPTHS:  # a depth sequence, each solve warm-started from the previous
        r = solve_full(mesh, mat, Sphere(R), Pose(np.eye(3), [0.0, 0.0, R - delta]), bottom,
                       SolverSettings(smoothing=0.0), x0=x0, fixed_dofs=sym)
        assert r.converged
        x0 = r.x
        F = -4.0 * r.force[2]  # quarter model; the collider pushes the block down (-z)
        assert r.max_penetration <= 0.05 * delta  # the penalty is stiff enough
        rows.append((delta, F, hertz_force(delta), F / hertz_force(delta), r.iterations))
    print("\n delta/R   F_fem [N]   F_hertz [N]   ratio   newton its")
    for d, f, fh, ratio, it in rows:
        print(f" {d:7.4f}  {f:10.3f}  {fh:11.3f}  {ratio:6.3f}  {it:4d}")
    ratios = np.array([row[3] for row in rows])
    assert np.all(np.abs(ratios - 1.0) <= 0.15), ratios
    # the 3/2 power law itself
    d = np.array(DEPTHS)
    F = np.array([row[1] for row in rows])
    slope = np.polyfit(np.log(d), np.log(F), 1)[0]
    assert slope == pytest.approx(1.5, abs=0.1)
