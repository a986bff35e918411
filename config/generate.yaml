# contact-deform-generate defaults (contact_deform/datagen.py GenerateSettings; paper Sec. 4.2).
# Resolution: defaults <- <scene> <- <scene>.variants.<variant> <- command-line flags.
# Samples = configurations x locations x rotations x depths. max_depth null: the
# collider's max_depth in scenes.yaml. solver: SolverSettings overrides (fem/solver.py).
defaults:
  configurations: 4
  locations: 16
  rotations: 4
  depths: 4
  max_depth: null
  depth_noise: 0.3            # uniform, fraction of the depth spacing
  rotation_candidates: 2000   # random rotations the SO(3) FPS picks from
  region_min_z_fraction: 0.0
  region_box: null            # [[x0,y0,z0],[x1,y1,z1]] rest frame [m]: contact only inside
  normal_smoothing: 2
  press_step: null            # [m] reach each depth by a press in steps of at most this (null: one step)
  refine_radius: null         # [m] solve on the mesh refined once this close to the contact (null: not refined)
  skip_configurations: 0      # held-out sets: skip the training set's furthest-point picks
  skip_locations: 0
  skip_rotations: 0
  seed: 0
  jobs: 1
  candidates:                 # subspace quasi-static pushes -> candidate configurations
    paths: 6
    steps: 6
    push_depth: 1.0           # x max_depth
    slide: 0.15               # x object diagonal, second half of each push
    stiffness: 2.0e+7         # penalty [Pa/m] of the subspace pushes
    newton_iterations: 12
    tolerance: 1.0e-4          # Newton stops when max |dq| < this x object diagonal
    pose_candidates: 200      # hand: random joint poses within the limits
  solver: {}

jelly:
  configurations: 5           # the paper's 3D jelly: 5 training poses
  region_min_z_fraction: 0.2  # top and sides, not the fixed bottom and its rim
  variants:
    small: {configurations: 2, locations: 4, rotations: 2, depths: 3,
            candidates: {paths: 2, steps: 2}}

duck:
  configurations: 8           # the paper: 8 poses for the 29-handle duck
  variants:
    small: {configurations: 2, locations: 4, rotations: 2, depths: 3,
            candidates: {paths: 2, steps: 2}}

hand:
  configurations: 1           # the paper: one pose for the hand
  # Model only what the scene needs: its colliders press the palm (ros/driver.py). Pressing
  # a thin finger with the subspace held fixed bends the whole finger (|r| 10-35 x the depth,
  # a non-local response that belongs to the bones' dynamics, not to a contact field).
  region_box: [[-0.05, 0.0, -0.05], [0.045, 0.095, 0.05]]
  rotations: 6
  variants:
    small: {configurations: 1, locations: 4, rotations: 2, depths: 3,
            candidates: {pose_candidates: 20}}
