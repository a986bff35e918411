#!/usr/bin/env bash
# The ground truth's mesh convergence (contact-deform-fem --data ... --refine 1): two
# held-out samples of each report's set (a shallow and a deep press) solved again cold on
# the simulation mesh and on its 1:8 refinement. Run from the repository root; about 20 min
# on one core. The held-out sets are the reports' (data/full/, not shipped).
set -euo pipefail
out=docs/reports/mesh_convergence
for set in heldout_duck_sphere_spread_press heldout_jelly_sphere_press \
           heldout_duck_fingertip_spread_press heldout_hand_cube_press; do
  contact-deform-fem --data "data/full/$set" --index 2 41 --refine 1 --out "$out/$set.json"
done
