# Default parameters of the DeepForge nodes (ROS 2 parameter file; the nodes read their
# defaults from here, and `--ros-args --params-file` with the same layout overrides them).
# `/**/<node>` matches the node in any namespace (one namespace per press).

/**/plant:
  ros__parameters:
    mode: realtime            # realtime (sim clock at real_time_factor) | lockstep (tests)
    real_time_factor: 10.0    # sim s per wall s; keep decision latency x factor < shortest wait
    clock_rate_hz: 50.0
    command_timeout_s: 10.0   # lockstep only
    scenario: paper           # paper (case, then nominal) | disturbed-10 | disturbed-50 |
                              # production-30 (from preheated dies) | custom
    cycles: 1
    oven_temperature_c: 1200.0        # custom scenario
    nominal_oven_temperature_c: 1200.0
    transport_time_s: 10.0            # custom scenario
    forced_first_wait_s: -1.0         # custom scenario; < 0 = none
    ir_noise_k: 2.0                   # custom scenario
    upsetting_time_s: 0.1
    min_wait_s: 1.0           # the press's own bounds (Table 1)
    max_wait_s: 60.0
    default_wait_s: 10.0      # safe default: the nominal recipe
    image_encoding: 32FC1     # 32FC1 | 16UC1 | mono16
    raw_scale: 10.0           # raw frames: C = (raw - raw_offset) / raw_scale
    raw_offset: 1000.0
    publish_ground_truth: true
    expected_nodes: [soft_sensor, mpc]
    graph_wait_s: 60.0
    exit_when_done: false
    diagnostics_period_s: 1.0
    die_start: scenario       # first part's dies: scenario | production | preheated
    die_preheat_c: -1.0       # preheated dies, C; < 0 = the production run's / DieSteel.preheat_c
    press: nominal            # the press simulated: nominal | a press of the variant suite
                              # (sim_plant.variation.VARIANTS, e.g. grain-growth-2x)
    command_public_keys: ""   # controller public key file(s), comma-separated; "" = unsigned ok
    lab_every_n: 0            # simulated lab: measure every N-th finished part (0 = no lab)
    lab_delay_parts: 0        # a part's measurement is published when N more parts are done
    lab_method: "simulated metallography (FE plant, all field-A nodes)"
    lab_signing_key: ""       # simulated lab: private key file (mode 0600) its measurements are
                              # signed with; "" = unsigned

/**/soft_sensor:
  ros__parameters:
    checkpoint: ""            # "" = deepforge_ros/models/deepforge_default.pt
    num_threads: 1
    raw_scale: 10.0           # 16UC1 / mono16 input: C = (raw - raw_offset) / raw_scale
    raw_offset: 1000.0
    max_frame_age_s: 1.0      # sim time
    frame_grace_s: 0.5        # wall time
    elevation_deg: 30.0       # contour extraction (docs/ir_camera.md)
    threshold_c: 500.0
    wavelength_um: 3.9        # 0 = band-integrated
    edge_margin_px: 3.0
    lateral_half_angle_deg: 45.0
    min_workpiece_px: 200
    max_invalid_fraction: 0.0
    publish_grain_size_image: true
    diagnostics_period_s: 1.0
    stale_after_s: 120.0
    frame_timeout_s: 10.0     # wall s without a frame = WARN (a streaming camera sends 10-60/s)
    max_stamp_ahead_s: 120.0  # frames/events stamped further from the node's clock (sim time
    max_stamp_behind_s: 300.0 #   from /clock in simulation) are rejected
    contour_above_oven_c: 30.0    # implausible contours (invalid, the MPC falls back):
    contour_range_margin_c: 50.0  #   hotter than the oven set point + 30 K, beyond the model's
    contour_max_step_c: 150.0     #   training range +- 50 K, a 150 K jump between neighbours,
    contour_max_valley_c: 80.0    #   an 80 K valley, or a background (coldest 5 %) above
    background_max_c: 150.0       #   150 C; the plant's Table 1 corners: 73 K, 27 K, +3 K, 25 C

/**/mpc:
  ros__parameters:
    checkpoint: ""
    spec_file: ""             # "" = deepforge_ros/config/spec.yaml
    optimizer: grid           # grid | dual_annealing
    grid_pruning: true        # grid: branch and bound on the wait cost (same plan as exhaustive)
    min_wait_s: 5.0
    max_wait_s: 60.0
    grid_step_s: 5.0
    fallback_wait_s: 10.0
    use_margin: true
    upsetting_time_s: 0.1
    num_threads: 1
    diagnostics_period_s: 1.0
    signing_key: ""           # private key file (mode 0600) the commands are signed with; "" = none
    risk: 0.1                 # P(largest grain in field A > limit) <= risk, under the correction
                              # learned from measured parts; 0 = the spec's fixed safety margin
    press_id: ""              # the press the correction belongs to; "" = the namespace (press1)
    correction_file: ""       # "" = $ROS_HOME/deepforge/grain_correction_<press_id>.json
    measurement_public_keys: ""  # lab public key file(s), comma-separated: only measurements
                              # they signed are applied; "" = unsigned measurements are applied

/**/recorder:
  ros__parameters:
    output_dir: ""            # "" = bags/<run-id> below the working directory
    flush_period_s: 1.0       # a killed recorder loses at most this much (one chunk)
    compression: zstd         # chunk compression: zstd | lz4 | none
    extra_topics: ""          # more topics: "name:pkg/msg/Type, ..." (requested best effort)
    diagnostics_period_s: 1.0
