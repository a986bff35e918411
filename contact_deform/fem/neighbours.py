"""Is a ground-truth contact a function of the collider pose? (a check of the targets)

The field of Sections 3.2 to 3.4 is a smooth function of the collider-frame point and the
pose; it can only learn the ground truth of Section 4.3 if that is one too. A frictionless
penalty contact on a nonlinear material need not be: the quasi-static problem can have
several equilibria at one pose, and which one a press from first touch ends in can change
between poses a fraction of a millimetre apart. Nothing in the paper's text tests this;
this module does (our addition), for one solved sample:

1. the press solved again at the sample's pose (``load``: one pose or a press path);
2. the same press at ``2 k`` neighbouring poses, the whole load translated by +- ``rho``
   along k orthonormal directions of the contact's tangent plane (k = 2);
3. each neighbour's equilibrium continued back to the sample's pose (one Newton solve from
   it): a solution far from the press's, at the same pose, is another equilibrium.

Where the target is a smooth function of the pose, the neighbours differ from the press by
O(rho) (about twice as much at 2 rho) and every continued solve lands on the press's own
equilibrium. ``summary`` turns several samples' measures into figures; ``contact-deform-fem
--data DIR --index K ... --neighbours RHO`` runs it on stored samples.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry import Pose

UP = np.array([0.0, 0.0, 1.0])
# a continued solve further than this (relative to the contact displacement) from the
# press's solution is counted as another equilibrium: converged Newton solves of one
# equilibrium agree to ~1e-6 here, a pose shift of rho moves the press's by O(rho / width)
SAME_EQUILIBRIUM = 0.02


def tangent_directions(normal) -> np.ndarray:
    """(2, 3) an orthonormal basis of the plane normal to ``normal``: e1 along normal x up
    (world z; normal x world x where the normal is vertical), e2 = normal x e1."""
    n = np.asarray(normal, np.float64).reshape(3)
    n = n / np.linalg.norm(n)
    e1 = np.cross(n, UP)
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)])


def shift_load(load, offset):
    """The load (one Pose or a press path, a list of Poses) translated by ``offset`` (3,)."""
    off = np.asarray(offset, np.float64).reshape(3)
    if isinstance(load, Pose):
        return Pose(load.R, np.asarray(load.t, np.float64) + off)
    return [shift_load(p, off) for p in load]


def final_pose(load) -> Pose:
    return load if isinstance(load, Pose) else load[-1]


@dataclass
class NeighbourCheck:
    """The measures of one sample (module docstring). Differences are relative to the
    press's contact displacement ||d - d_start|| at the simulation nodes; energies are
    the solver's total energy [J]."""

    rho: float
    converged: bool
    energy: float
    neighbour_difference: list = field(default_factory=list)  # press at pose +- rho e_j
    continued_distance: list = field(default_factory=list)  # continued solve vs the press
    continued_energy_change: list = field(default_factory=list)  # (E_cont - E) / |E|
    continued_converged: list = field(default_factory=list)

    @property
    def other_equilibria(self) -> int:
        """Converged continued solves that land on another equilibrium than the press's."""
        return sum(1 for d, c in zip(self.continued_distance, self.continued_converged)
                   if c and d > SAME_EQUILIBRIUM)

    @property
    def lower_energy_equilibria(self) -> int:
        """Other equilibria (``other_equilibria``) of lower energy than the press's."""
        return sum(1 for d, e, c in zip(self.continued_distance, self.continued_energy_change,
                                        self.continued_converged)
                   if c and d > SAME_EQUILIBRIUM and e < 0.0)

    @property
    def lowest_energy_change(self) -> float:
        """The lowest (E_cont - E) / |E| over the converged continued solves (0: none lower)."""
        v = [e for e, c in zip(self.continued_energy_change, self.continued_converged) if c]
        return min([0.0] + v)

    def to_dict(self) -> dict:
        return dict(rho=self.rho, converged=self.converged, energy=self.energy,
                    neighbour_difference=self.neighbour_difference,
                    continued_distance=self.continued_distance,
                    continued_energy_change=self.continued_energy_change,
                    continued_converged=self.continued_converged,
                    other_equilibria=self.other_equilibria,
                    lower_energy_equilibria=self.lower_energy_equilibria,
                    lowest_energy_change=self.lowest_energy_change)


def check_sample(solver, x_s: np.ndarray, collider, load, d0, normal, rho: float,
                 n_sim: int, base=None, continued: bool = True) -> NeighbourCheck:
    """The neighbour check of one sample: ``solver`` solves (x_s, collider, load, d0) as the
    sample was made (``base``: that solve's FemResult, if already done), ``normal`` the
    press direction (or the surface normal) at the contact, ``rho`` [m] the shift, ``n_sim``
    the simulation nodes (the first rows of a refined solver's d). ``continued`` False
    skips step 3: with friction a solve at the pose from a neighbour's equilibrium starts
    with the points stuck where that equilibrium left them, so it is another load history,
    no test of the press's uniqueness."""
    if not rho > 0:
        raise ValueError(f"neighbour shift rho must be > 0 m, got {rho!r}")
    if base is None:
        base = solver.solve(x_s, collider, load, d0)
    start = np.zeros((n_sim, 3)) if d0 is None else \
        np.asarray(d0, np.float64).reshape(-1, 3)[:n_sim]
    d = np.asarray(base.d)[:n_sim]
    scale = max(float(np.linalg.norm(d - start)), 1e-300)
    pose = final_pose(load)
    out = NeighbourCheck(rho=float(rho), converged=bool(base.converged), energy=float(base.energy))
    for e in tangent_directions(normal):
        for sign in (1.0, -1.0):
            nb = solver.solve(x_s, collider, shift_load(load, sign * rho * e), d0)
            out.neighbour_difference.append(
                float(np.linalg.norm(np.asarray(nb.d)[:n_sim] - d) / scale))
            if not continued:
                continue
            back = solver.solve(x_s, collider, Pose(pose.R, pose.t), nb.d)
            out.continued_distance.append(
                float(np.linalg.norm(np.asarray(back.d)[:n_sim] - d) / scale))
            out.continued_energy_change.append(
                float((back.energy - base.energy) / max(abs(base.energy), 1e-300)))
            out.continued_converged.append(bool(back.converged and nb.converged))
    return out


def summary(checks: list[NeighbourCheck]) -> dict:
    """Figures over several samples' checks."""
    if not checks:
        return {}
    nb = np.concatenate([c.neighbour_difference for c in checks])
    out = dict(samples=len(checks), rho=checks[0].rho,
               continued=any(c.continued_distance for c in checks),
               neighbour_difference_median=float(np.median(nb)),
               neighbour_difference_max=float(nb.max()))
    if not out["continued"]:  # step 3 skipped (friction)
        return out
    other = [c for c in checks if c.other_equilibria]
    dist = [max(d for d, ok in zip(c.continued_distance, c.continued_converged) if ok)
            for c in other]
    return dict(out, samples_with_other_equilibria=len(other),
                samples_with_lower_energy_equilibria=sum(
                    1 for c in checks if c.lower_energy_equilibria),
                other_equilibrium_distance_median=float(np.median(dist)) if dist else 0.0,
                lowest_energy_change_min=float(min(c.lowest_energy_change for c in checks)))
