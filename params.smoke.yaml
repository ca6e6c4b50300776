# Small parameters for the end-to-end test (tests/test_pipeline_e2e.py): seconds, not minutes.
# flexid parameters. Every stage reads its own section(s); a typo'd key, a wrong type or an out-of-range
# value stops the stage with the key path before any work is done. Units are SI and are in the key names.
# Change one value for an experiment with `dvc exp run -S simulate.joint_delay_s=[0,0.02,0.05]`.

seed: 0                        # every random choice (excitations, sensor noise, dropouts) derives from this

simulate:
  step_s: 0.004                # solver step; the tip moves < 1 mm between 0.5 and 5 ms steps (flexid bench simulate)
  newton_tolerance: 1.0e-6
  joint_delay_s: [0.0, 0.0, 0.0]   # pure transport delay on each joint's command, inside the rig
  # "sane" uses the rig below. "seed_table1" puts the seed's Table 1 over it (link 1 radius 0.0005 m,
  # drive springs 23, 1.6e-4, 0.71e-4 N·m/rad): not physical, the arm collapses, and the stage says so.
  rig_preset: sane
  rig:
    shoulder_height_m: 0.5
    gravity_m_s2: 9.81
    tip_mass_kg: 0.1           # the seed adds "a weight at the tip" without a value
    links:
      - name: link1
        material: stainless steel
        length_m: 0.44
        radius_m: 0.005        # seed Table 1: 0.0005 m (a 1 mm bar cannot carry the elbow motor; 5 mm meant)
        youngs_modulus_pa: 193.0e9
        shear_modulus_pa: 74.0e9
        density_kg_m3: 8000
        elements: 2
      - name: link2
        material: aluminium
        length_m: 0.44
        radius_m: 0.004        # seed Table 1: 0.004 m
        youngs_modulus_pa: 69.0e9
        shear_modulus_pa: 26.0e9
        density_kg_m3: 2700
        elements: 2
    joints:
      names: [joint1, joint2, joint3]
      gear_ratio: [100, 100, 100]                            # CSF-40/17/14-100 harmonic drives
      motor_inertia_kg_m2: [0.60e-3, 0.037e-3, 0.0084e-3]    # seed Table 1 (V850, T511, V404 servo motors)
      drive_input_inertia_kg_m2: [4.50e-4, 0.079e-4, 0.033e-4]  # seed Table 1
      # seed Table 1: 23, 1.6e-4 and 0.71e-4 N·m/rad. The last two cannot hold the arm against gravity;
      # catalogue harmonic drives of these sizes are 1e3-2e4 N·m/rad (and the lag comes from the servo)
      drive_stiffness_nm_per_rad: [2.0e4, 8.0e3, 4.0e3]
      drive_damping_nms_per_rad: [10.0, 2.0, 0.5]
      position_gain_per_s: [3.45, 3.45, 3.45]                # P loop: tip lag ≈ 1/Kv = 0.29 s, the seed's lead
      velocity_loop_bandwidth_rad_s: [60, 60, 60]
      motor_mass_kg: [4.0, 0.95, 0.4]                        # seed Table 1
      rated_motor_torque_nm: [1.96, 0.34, 0.13]              # seed Table 1, motor side
  sensors:
    command_rate_hz: 100       # the seed's dSPACE loop, 0.01 s
    encoder_rate_hz: 100
    encoder_pulses_per_rev: 1000   # on the motor shaft, behind the 1:100 reduction
    strain_rate_hz: 250
    gauge_factor: 2.1          # KGF-2-120 foil gauges
    bridge_excitation_v: 2.0
    strain_noise: 2.0e-6
    gauge_position_from_root_m: 0.03
    tracker_rate_hz: 120
    tracker_clock_offset_s: 0.0137  # the tracker's clock runs this far ahead of the rig's
    tracker_noise_m: 1.0e-4
    tracker_dropouts_per_s: 0.1
    tracker_dropout_duration_s: [0.05, 0.25]
    start_time_unix_s: 1767268800.0
  circle:                      # seed 001: r 0.15 m, centre (Y, Z) = (0, 0.80) m
    radius_m: 0.15
    centre_yz_m: [0.0, 0.80]
    plane_x_m: 0.45
    period_s: 3.0
    revolutions: 1
    settle_s: 1.0
    ramp_s: 0.5
  excitation:
    count: 1
    kind: smooth_random        # or multisine
    duration_s: 4.0
    bandwidth_hz: 1.0
    amplitude_rad: [0.3, 0.2, 0.3]
    settle_s: 1.0
ingest:
  fps: 100                     # one time base: the seed rig's 0.01 s
  repo_id: flexid/flexarm
  robot_type: flexid_flexarm
  task: follow the commanded joint trajectory
  episodes_dir: datasets/raw   # one sub-folder per recorded run; a real rig's logs go here (or point elsewhere)
  reference: action            # episode time starts at the first command
  max_gap_s: 0.05              # longer gaps are flagged invalid (<feature>_valid), never interpolated across
  clock_jump_s: 0.5
  anti_alias: true
  streams:                     # `flexid ingest --inspect FILE` lists what a file holds
    - feature: action          # commanded joint angles
      file: rig.mcap
      format: mcap
      topic: /joint_commands
      field: position
      unit: rad
    - feature: observation.state   # motor-side encoder angles
      file: rig.mcap
      format: mcap
      topic: /joint_states
      field: position
      unit: rad
    - feature: observation.torque  # servo torque at the link side
      file: rig.mcap
      format: mcap
      topic: /joint_states
      field: effort
      unit: N·m
    - feature: observation.strain  # quarter bridges on the link roots
      file: rig.mcap
      format: mcap
      topic: /strain_gauges
      field: data
      time: log                # Float64MultiArray has no header
      unit: V
      bridge: {gauge_factor: 2.1, excitation_v: 2.0}
      names: [link1_torsion, link1_bending_out_of_plane, link1_bending_in_plane,
              link2_torsion, link2_bending_out_of_plane, link2_bending_in_plane]
    - feature: observation.tip_position   # motion capture, on its own clock
      file: tracker.csv
      format: motive_csv
      rigid_body: tip
      field: position
      names: [x, y, z]
      clock_offset_s: -0.0137  # the tracker's clock runs 13.7 ms ahead of the rig's (align estimates it)
align:
  repo_id: flexid/flexarm-aligned
  reference: action            # what was commanded
  joint_response: observation.state   # each joint's encoder, channel by channel
  tip_response: observation.tip_position   # the tracked tip, against the rigid FK of the commands
  max_lag_s: 1.0
  min_lag_s: -0.1              # room below zero, so a zero delay is not at the window's edge
  min_peak_corr: 0.5           # weaker peaks are 'no reliable estimate'
  max_ci_s: 0.05               # so are wider 95 % intervals
  ambiguity_ratio: 0.9         # a second peak this high (a periodic signal) is 'ambiguous'
  prewhiten: false             # true: whiten by the command's AR fit (Box–Jenkins), for coloured signals
  ar_order: 8
  bootstrap: 200
  block_s: 1.0
  clock_offset_max_s: 0.1
  lead_sweep:                  # the seed's Table 3, with a quick least-squares forward model
    offsets_s: [-0.03, -0.02, -0.01, 0.0, 0.01, 0.02, 0.03]
    include_s: [0.28, 0.29, 0.30]
    poly_degree: 3
    split: [0.7, 0.15, 0.15]   # the seed's random split
fit:
  # "default": the network and trainlm settings below. "seed": the seed's ten hidden layers and its
  # trainlm settings (5000 epochs, min gradient 1e-15, 1000 validation failures, mu max 1e60)
  preset: default
  network:
    hidden: [20]               # one hidden layer; the seed's ten-layer network is fitted beside it
    activation: logsig         # sigmoid hidden layers, linear output, scaling to [-1, 1]
    taps: [0, 5, 10, 20, 40]   # NARX input history in frames (0.4 s): a servo lag is a filter, not a delay
  lm:                          # MATLAB trainlm's defaults, but epochs (trainlm: 1000), to keep the pipeline within minutes
    epochs: 40
    goal: 0.0
    min_grad: 1.0e-7
    mu: 1.0e-3
    mu_dec: 0.1
    mu_inc: 10.0
    mu_max: 1.0e10
    max_fail: 6
    time_s: 3600               # a safety net only: a fit stopped by the clock is not reproducible
    chunk_rows: 4096
  split: random                # the seed's 70/15/15 random split for the exported models; contiguous beside it
  fractions: [0.7, 0.15, 0.15]
  dual_input_inverse: false    # the seed's proposal: desired tip and measured motor angles as inputs
  compare_unaligned: true
  compare_static: true         # the seed's static map (taps [0]) beside the NARX default
  compare_seed_network: true
  seed_network_epochs: 3       # the ten-layer network is slow (about 3 epochs/s here)
teleop:                        # seed 000: the iiwa 7 R800 behind a network channel
  repo_id: flexid/teleop
  fps: 100                     # encoders at 100 Hz (physics 1 kHz, control and packets 500 Hz)
  tasks: [hold, contour]
  regimes: [constant, burst]
  episodes_per_case: 3
  duration_s: 2.0
  loss: 0.01                   # packet loss, each way (the seed's future work)
  randomise: 0.1               # mass, inertia and friction ±10 %
  clock_offset_s: 0.03         # each end's clock: offset within ±30 ms, drift within ±50 ppm
  clock_drift_ppm: 50.0
  variable_mean_s: 0.11        # Ornstein–Uhlenbeck: 110 ms ± 10 ms, correlation time 0.7 s
  variable_sigma_s: 0.01
  variable_correlation_s: 0.7
  trace_dir: ../shared/data/real/network_rtt
  traces: []                   # the smoke project has no ../shared

fit_delay:
  regimes: [constant, burst]
  train_episodes: 4
  test_episodes: 3
  train_traces: []
  test_traces: []
  episodes_per_trace: 2
  train_episodes_per_trace: 2
  warmup_s: 0.5
  hidden: 8
  epochs: 2
  lr: 1.0e-2
  batch_episodes: 4
  seeds: [0, 1]
  srtt_alphas: [0.125, 0.5]
  median_windows: [15]
  rls_orders: [1]
  rls_forgettings: [0.999]
  bootstrap: 50
