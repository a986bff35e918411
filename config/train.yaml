# Training settings for contact-deform-train (contact_deform/field/train.py, baselines.py).
# Network (paper Sec. 4.1: fully connected, 2 hidden layers, tanh); n_handles comes from the scene.
field:
  widths: [64, 64]
  activation: tanh
  sparse: true          # Eq. 4, W(X) = diag(U(X)); false = the dense ablation (Eq. 3)
  depth_input: false    # the press depth as a 4th input (ours; --depth-input)
  direction_input: false  # the contact direction in the field's frame, inputs 5-7 (ours; --direction-input)
  geometry_input: false   # the point's rest normal, depth and curvature, 5 more inputs (ours; --geometry-input)
train:
  epochs: 200
  batch_size: 4096      # points per step (nodes + 2 x edge pairs)
  lr: 0.01
  lr_final: 0.0001      # cosine decay
  edge_weight: 1.0      # surface-edge difference term (Sec. 4.1)
  edge_fraction: 0.25
  near_threshold: 0.01  # |r| above this x the sample's max: near contact, always kept
  # share of far nodes / edges kept. 1.0: all. The null-space target is not local: the
  # constraint U^T d = 0 spreads a counter-displacement over each handle's region (measured on
  # full jelly + sphere: 12-27% of |r|^2 lies > 4 cm from the collider surface); the report
  # scores every node, so every node is trained on.
  far_fraction: 1.0
  relative_weighting: true  # each sample weighted by 1 / its mean |r|^2 (the report's error is per sample)
  weight_floor: 0.25    # ... capped at 1 / (0.25 x the median sample's rms |r|)^2 (grazing contacts)
  reach_energy: 0.99    # the field's reach: radius holding 99% of each sample's |r|^2 (max over samples)
  reach_from: validation  # ... cut to the smallest radius (>= the collider's bounding radius +
                        # reach_floor_margin) whose validation error, u = 0 beyond it, is within
                        # reach_tolerance of the least up to the energy radius ("energy": no cut).
                        # The far targets (null-space counter-displacement, bending fingers) are
                        # barely learnt: the cut lowered every shipped field's validation error
  reach_tolerance: 0.005
  reach_floor_margin: 0.01  # [m]
  reach_max: null       # [m] an upper bound on the reach (null: none): fewer points per step
  val_fraction: 0.2     # configurations held out for validation / early stopping
  patience: 30
  max_steps_per_epoch: 100  # an epoch: a random subset of <= 100 steps (~18 ms each on CPU at 4096)
  min_steps_per_epoch: 20  # small data sets: several passes per epoch
  loss: points          # points | projected (whole samples, output in the null space of U; --loss)
  projection: nullspace # with loss projected: nullspace (Euclidean P) | nullspace_stiffness (P_K; --projection)
  seed: 0
  device: auto          # cuda if available, else cpu
  progress: true
object_space:           # Romero et al. 2021 baseline
  n_components: 32
  widths: [64, 64]
# The field's frame where contact-deform-train --frame auto (features.field_frame: "contact"
# for a sphere, else "collider") measured worse, as scene/collider: frame.
frames:
  duck/sphere: translation  # held out 0.795 in world axes, 0.838 in the contact frame
