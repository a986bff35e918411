# Procedural scenes (contact_deform/scenes.py). Lengths in metres, moduli in Pa.
# Each scene has a `small` variant (tests) and a `full` variant (demo, training).
# Colliders: make_collider(name, spec) shapes; `max_depth` is the deepest penetration
# the data generator and driver should ask for with that collider [m].

jelly:
  kind: jelly
  material: {young: 50000.0, poisson: 0.45, density: 1000.0}
  geometry:
    size: [0.10, 0.10, 0.06]          # block [-0.05, 0.05]^2 x [0, 0.06]; bottom face z = 0 fixed
  handles:
    n_point: 8                        # point handles, furthest-point sampled away from the base
    top_frame: true                   # a frame (affine) handle at the centre of the top face
    graph_k: 4
  variants:
    small: {cells: [7, 7, 4], render_subdivide: 0}
    full: {cells: [12, 12, 7], render_subdivide: 1}
  colliders:
    sphere: {shape: sphere, radius: 0.02, max_depth: 0.02}
    star: {shape: star_prism, r_outer: 0.025, r_inner: 0.011, n_points: 5, half_height: 0.015, max_depth: 0.012}

duck:
  kind: duck
  material: {young: 100000.0, poisson: 0.45, density: 1100.0}
  geometry:
    blend: 0.008                      # smooth-union width
    ellipsoids:                       # centre, semi-axes
      body: {centre: [0.0, 0.0, 0.0], semi_axes: [0.050, 0.036, 0.030]}
      head: {centre: [0.032, 0.0, 0.040], semi_axes: [0.022, 0.020, 0.021]}
      beak: {centre: [0.056, 0.0, 0.036], semi_axes: [0.013, 0.010, 0.005]}
      tail: {centre: [-0.046, 0.0, 0.014], semi_axes: [0.014, 0.012, 0.011]}
  handles:
    n_point: 29                       # 87 dofs, as in the paper
    graph_k: 4
  variants:
    small: {spacing: 0.0105, render_spacing: 0.0045}
    full: {spacing: 0.006, render_spacing: 0.0022}
  colliders:
    sphere: {shape: sphere, radius: 0.015, max_depth: 0.012}
    fingertip: {shape: capsule, radius: 0.008, half_length: 0.02, max_depth: 0.01}

hand:
  kind: hand
  material: {young: 30000.0, poisson: 0.45, density: 1050.0}
  geometry:
    blend: 0.004
    palm: {centre: [0.0, 0.045, 0.0], half_extents: [0.043, 0.047, 0.0125], rounding: 0.01}
    fingers:                          # fingertip (end of the distal bone), radius at base and tip
      thumb: {tip: [0.1001, 0.0762, -0.0255], radius: [0.0115, 0.0092]}
      index: {tip: [0.0439, 0.1739, 0.0000], radius: [0.0086, 0.0074]}
      middle: {tip: [0.0135, 0.1889, 0.0000], radius: [0.0089, 0.0076]}
      ring: {tip: [-0.0197, 0.1795, 0.0000], radius: [0.0083, 0.0071]}
      pinky: {tip: [-0.0487, 0.1515, 0.0000], radius: [0.0074, 0.0064]}
  # Joints in parent-before-child order; a bone's frame sits at its joint. Axes are
  # object-frame rest axes; positive flexion bends toward the palm (-z side).
  skeleton:
    - {name: wrist, parent: null, position: [0.0, 0.0, 0.0], dofs: [{name: wrist_flex, axis: [-1.0, 0.0, 0.0], limits: [-1.2, 1.2]}, {name: wrist_dev, axis: [0.0, 0.0, 1.0], limits: [-0.5, 0.5]}, {name: wrist_roll, axis: [0.0, 1.0, 0.0], limits: [-1.5, 1.5]}]}
    - {name: thumb_mcp, parent: wrist, position: [0.0300, 0.0120, -0.0060], dofs: [{name: thumb_mcp_flex, axis: [-0.6757, 0.7372, 0.0], limits: [-0.3, 1.6]}, {name: thumb_mcp_abd, axis: [0.0, 0.0, 1.0], limits: [-0.35, 0.35]}]}
    - {name: thumb_pip, parent: thumb_mcp, position: [0.0589, 0.0385, -0.0140], dofs: [{name: thumb_pip_flex, axis: [-0.6757, 0.7372, 0.0], limits: [0.0, 1.9]}]}
    - {name: thumb_dip, parent: thumb_pip, position: [0.0813, 0.0590, -0.0202], dofs: [{name: thumb_dip_flex, axis: [-0.6757, 0.7372, 0.0], limits: [0.0, 1.4]}]}
    - {name: index_mcp, parent: wrist, position: [0.0300, 0.0860, 0.0000], dofs: [{name: index_mcp_flex, axis: [-0.9877, 0.1564, 0.0], limits: [-0.3, 1.6]}, {name: index_mcp_abd, axis: [0.0, 0.0, 1.0], limits: [-0.35, 0.35]}]}
    - {name: index_pip, parent: index_mcp, position: [0.0367, 0.1285, 0.0000], dofs: [{name: index_pip_flex, axis: [-0.9877, 0.1564, 0.0], limits: [0.0, 1.9]}]}
    - {name: index_dip, parent: index_pip, position: [0.0406, 0.1532, 0.0000], dofs: [{name: index_dip_flex, axis: [-0.9877, 0.1564, 0.0], limits: [0.0, 1.4]}]}
    - {name: middle_mcp, parent: wrist, position: [0.0100, 0.0900, 0.0000], dofs: [{name: middle_mcp_flex, axis: [-0.9994, 0.0349, 0.0], limits: [-0.3, 1.6]}, {name: middle_mcp_abd, axis: [0.0, 0.0, 1.0], limits: [-0.35, 0.35]}]}
    - {name: middle_pip, parent: middle_mcp, position: [0.0116, 0.1370, 0.0000], dofs: [{name: middle_pip_flex, axis: [-0.9994, 0.0349, 0.0], limits: [0.0, 1.9]}]}
    - {name: middle_dip, parent: middle_pip, position: [0.0127, 0.1660, 0.0000], dofs: [{name: middle_dip_flex, axis: [-0.9994, 0.0349, 0.0], limits: [0.0, 1.4]}]}
    - {name: ring_mcp, parent: wrist, position: [-0.0100, 0.0870, 0.0000], dofs: [{name: ring_mcp_flex, axis: [-0.9945, -0.1045, 0.0], limits: [-0.3, 1.6]}, {name: ring_mcp_abd, axis: [0.0, 0.0, 1.0], limits: [-0.35, 0.35]}]}
    - {name: ring_pip, parent: ring_mcp, position: [-0.0146, 0.1308, 0.0000], dofs: [{name: ring_pip_flex, axis: [-0.9945, -0.1045, 0.0], limits: [0.0, 1.9]}]}
    - {name: ring_dip, parent: ring_pip, position: [-0.0174, 0.1576, 0.0000], dofs: [{name: ring_dip_flex, axis: [-0.9945, -0.1045, 0.0], limits: [0.0, 1.4]}]}
    - {name: pinky_mcp, parent: wrist, position: [-0.0295, 0.0800, 0.0000], dofs: [{name: pinky_mcp_flex, axis: [-0.9659, -0.2588, 0.0], limits: [-0.3, 1.6]}, {name: pinky_mcp_abd, axis: [0.0, 0.0, 1.0], limits: [-0.35, 0.35]}]}
    - {name: pinky_pip, parent: pinky_mcp, position: [-0.0383, 0.1128, 0.0000], dofs: [{name: pinky_pip_flex, axis: [-0.9659, -0.2588, 0.0], limits: [0.0, 1.9]}]}
    - {name: pinky_dip, parent: pinky_pip, position: [-0.0437, 0.1331, 0.0000], dofs: [{name: pinky_dip_flex, axis: [-0.9659, -0.2588, 0.0], limits: [0.0, 1.4]}]}
  variants:
    small: {spacing: 0.0105, render_spacing: 0.004}
    full: {spacing: 0.0062, render_spacing: 0.0021}
  colliders:
    cube: {shape: box, half_extents: [0.02, 0.02, 0.02], max_depth: 0.012}
    sphere: {shape: sphere, radius: 0.03, max_depth: 0.012}
