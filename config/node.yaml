# contact_deform_node parameters (a ROS 2 params file; also read by the demo and
# contact-deform-process). Types are strict: write floats with a decimal point.
# Field meanings: contact_deform/ros/params.py (NodeConfig) and the README.
contact_deform_node:
  ros__parameters:
    scene: hand                     # the hand pressing a cube (the default demo)
    variant: full
    models: default                 # shipped learned fields (contact_deform/models/)
    model_files: [""]               # "collider=path.pt" overrides; [""] = none
    allow_subspace_only: false
    sim_config: ""                  # "" = config/sim.yaml
    sim_rate: 90.0
    input_lead: 1.0                 # a fresh pose runs the next step up to 1 dt early
    input_poll_rate: 1000.0         # [Hz] inputs polled at this rate; 0 = a callback per message
    input_gather: 0.001             # [s] a fresh pose waits up to this for the other colliders' (0 = off)
    max_lag: 0.25                   # [s] behind the clock by more: skip ahead (counted)
    catch_up_tolerance: 1.0e-4      # [m] over 2 steps behind: a coarser Newton stop until caught up
    catch_up_fieldless_lag: 0.1     # [s] further behind: ... and no learned fields (0 = never)
    frame_id: world
    colliders: ["cube"]             # "name" (topic /contact_deform/<name>/pose) or "name=topic"
    joint_states_topic: /joint_states
    output_namespace: /contact_deform
    mesh_rate: 90.0
    marker_rate: 30.0
    contact_marker_rate: 30.0
    diagnostics_rate: 1.0
    record_path: ""                 # MCAP bag directory; "" = no recording
    record_marker: false            # the Marker is large (72 bytes per face per frame)
    record_compression: none
    record_queue: 2048
    torch_device: cpu
    torch_threads: 1
    stale_timeout: 0.5
    max_future: 0.5
    max_collider_speed: 2.0
    quat_tolerance: 0.05
    log_throttle: 2.0
    max_steps: 0
