# Runtime subspace dynamics (contact_deform.dynamics.SimConfig). `default` applies to every
# scene; `scenes.<name>` overrides single keys for one scene. Units: SI.
default:
  dt: 0.0111111111          # frame time step [s] (90 Hz)
  substeps: 1               # backward-Euler substeps per frame
  newton_iterations: 4      # Newton iterations per substep (at most)
  newton_tolerance: 1.0e-10 # stop when the Newton decrement is below this [J]
  newton_step_tolerance: 2.0e-5  # a Newton step moving no surface point further than this
                            # [m] (upper bound) is taken without a line search and ends the
                            # solve: the next would move ~20x less (0 = off)
  line_search_steps: 8      # backtracking halvings (Armijo)
  max_newton_step: 0.02     # trust region: largest surface motion of one Newton step [m]
  elastic_hessian_every: 8  # modified Newton: refresh the elastic Hessian every N substeps
                            # (and whenever the line search fails with a stale one)
  contact_stiffness: 2.0e+7  # penalty per unit area k [N/m^3]: E = k/2 sum_i a_i min(0, phi)^2
  damping_mass: 0.5         # Rayleigh alpha [1/s]
  damping_stiffness: 0.002  # Rayleigh beta [s] (on the rest reduced stiffness)
  gravity: [0.0, 0.0, -9.81]
  kinematic_bones: false    # skeleton: bones set to the FK target (true) or pulled by springs
  bone_spring_frequency: 60.0  # [Hz] spring bone -> FK target (mass-weighted, 12 dof per bone)
  tether_frequency: 0.0     # [Hz] soft spring of every free handle to its rest (0 = off)
  field_linearised: true    # evaluate each field once per substep (with its Jacobian) and
                            # linearise it for the Newton iterations (false: every iterate)
  use_fields: true          # evaluate the learned fields (false: subspace dynamics and contact
                            # only; the node drops them while far behind the clock)
  field_points: nodes       # where the field runs: the tet nodes within reach, carried to the
                            # render surface by its embedding (what it was trained on; 6x
                            # fewer points on the hand), or "surface": every render vertex
  field_fade: 0.004          # [m] a field fades in as its collider comes within this of the
                            # object's (subspace) surface; further away it is off and not
                            # evaluated: without contact its training targets are zero (0 = off)
  contact_hessian_rows: 256 # Gauss-Newton contact Hessian from at most this many contact
                            # rows (evenly strided, rescaled; the gradient stays exact; 0: all)
  culling: true             # skip colliders / points out of reach (false: evaluate everything)
  reach: 0.02               # field reach beyond the collider surface [m] (a field's own wins)
  reach_margin: 0.01        # extra margin for the per-step candidate points [m]
  contact_spacing: 0.0      # [m] the contact energy on about one render vertex per this
                            # spacing (each carrying its bin's area); the field and the output
                            # keep every vertex. 0 = every vertex. Measured on the hand, two
                            # colliders: 4.2 mm gives -18% step time with both pressing, the
                            # same penetration, the output within 0.5 mm; left off by default
  catch_up_spacing: 0.0     # [m] the contact_spacing while the node catches up with its clock
                            # (ros NodeConfig.catch_up_tolerance); 0 = its own spacing. It
                            # depends on the render density: on the coarse jelly (5-mm edges)
                            # and the free duck 6 mm moves the output by up to 7 mm, so only
                            # the hand (2.1-mm edges, 13k vertices) sets it, below
  contact_margin: 0.003     # [m] the contact rows: points within this of a collider plus how
                            # far the collider moved since the last substep, at most
                            # reach_margin; a solve moving a candidate that far finds the rows
                            # again (0 = reach_margin)
  taper_width: 0.006        # the field fades to zero over the last taper_width of reach [m]
  cubature_elements: 240    # elastic cubature tets (0 = every tet)
  cubature_poses: 8
  cubature_seed: 0
  max_contact_displacement: 0.05  # |u| limit when a field states no training maximum [m]
  displacement_limit_factor: 1.25 # |u| <= factor x the field's largest training displacement
  max_vertex_step: 0.05     # a frame moving any vertex further than this is implausible [m]
  max_kinetic_energy: 50.0  # implausible above this [J]
  recovery_substeps: 4      # a failed frame is retried with substeps x this, then subspace only
scenes:
  duck:                     # a free body, held near its rest place by a soft tether
    gravity: [0.0, 0.0, 0.0]
    tether_frequency: 6.0
    damping_mass: 4.0
  hand:
    gravity: [0.0, 0.0, 0.0]
    catch_up_spacing: 0.006 # two colliders pressing: 25% faster steps while catching up,
                            # the output within 0.84 mm of every row's
