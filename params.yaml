# flexid parameters. Every stage reads its own section(s); a typo'd key, a wrong type or an out-of-range
# value stops the stage with the key path before any work is done. Units are SI and are in the key names.
# Change one value for an experiment with `dvc exp run -S simulate.joint_delay_s=[0,0.02,0.05]`.

seed: 0                        # every random choice (excitations, sensor noise, dropouts) derives from this

rig:                           # the arm as built: simulate builds its model from it, align reads it for the
                               # forward kinematics and the wave priors (a real rig puts its own here)
  shoulder_height_m: 0.5
  links:
    - name: link1
      material: stainless steel
      length_m: 0.44
      radius_m: 0.005        # seed Table 1: 0.0005 m (a 1 mm bar cannot carry the elbow motor; 5 mm meant)
      youngs_modulus_pa: 193.0e9
      shear_modulus_pa: 74.0e9
      density_kg_m3: 8000
      elements: 4
    - name: link2
      material: aluminium
      length_m: 0.44
      radius_m: 0.004        # seed Table 1: 0.004 m
      youngs_modulus_pa: 69.0e9
      shear_modulus_pa: 26.0e9
      density_kg_m3: 2700
      elements: 4

simulate:
  step_s: 0.002                # solver step; the tip's change against the step: flexid bench simulate (reports/bench/simulate.json)
  newton_tolerance: 1.0e-6     # dynamic solve; looser tolerances' speed and tip error: flexid bench simulate (newton_tolerance)
  static_newton_tolerance: 1.0e-6   # the gravity equilibrium at each episode's start (one solve)
  joint_delay_s: [0.0, 0.0, 0.0]   # pure transport delay on each joint's command, inside the rig
  # "sane" uses `rig` and the rig below. "seed_table1" puts the seed's Table 1 over them (link 1 radius 0.0005 m,
  # the seed's drive springs 23, 1.6e-4, 0.71e-4 N·m/rad): not physical, the arm collapses, and the stage says so.
  rig_preset: sane
  rig:
    gravity_m_s2: 9.81
    tip_mass_kg: 0.1           # the seed adds "a weight at the tip" without a value
    joints:
      names: [joint1, joint2, joint3]
      gear_ratio: [100, 100, 100]                            # CSF-40/17/14-100 harmonic drives
      motor_inertia_kg_m2: [0.60e-3, 0.037e-3, 0.0084e-3]    # seed Table 1 (V850, T511, V404 servo motors)
      drive_input_inertia_kg_m2: [4.50e-4, 0.079e-4, 0.033e-4]  # seed Table 1
      # seed Table 1: 23, 1.6e-4 and 0.71e-4 N·m/rad. The last two cannot hold the arm against gravity;
      # catalogue harmonic drives of these sizes are stiffer by orders of magnitude (the lag comes from the servo)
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
    strain_rate_hz: 500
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
    period_s: 5.0
    revolutions: 2
    settle_s: 1.0
    ramp_s: 0.5
  excitation:
    count: 9                   # with the circle, 10 episodes: enough for leave-one-episode-out intervals
    kind: smooth_random        # or multisine
    duration_s: 10.0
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
  segment_s: null               # cut each folder's recording into episodes of this length (<folder>_<k>), read through
                               # the log's time index: an hours-long bag in bounded memory; null: one episode per folder
  streams:                     # `flexid ingest --inspect FILE` lists what a file holds; --keys every key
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
      names: [x, y, z]         # its clock offset is unknown, as on a real rig: align estimates it and applies it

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
  consistency_windows: 4       # estimate on 4 equal parts too; parts that disagree flag the joint non-stationary
  held_out_delays: true        # per episode, the delays without it (fit's LOEO fold testing it applies those)
  lead_sweep:                  # the seed's Table 3, with a quick least-squares forward model
    range_s: [0.0, 0.6]        # a grid that does not presuppose the answer ...
    step_s: 0.01
    include_s: [0.28, 0.29, 0.30]   # ... and the seed's candidates
    poly_degree: 3
    split: [0.7, 0.15, 0.15]   # the seed's random split
    bootstrap: 1000            # paired intervals of the best lead against its neighbours

fit:
  # "default": the network and trainlm settings below. "seed": the seed's ten hidden layers and its
  # the seed's trainlm settings (5000 epochs, min gradient 1e-15, 1000 validation failures, mu max 1e60)
  preset: default
  # Models by feature name (and channel: names from meta/info.json, or indices): any number of inputs and
  # outputs, units from meta/flexid.json. input_taps [0] and no output_taps: the static map; more input
  # taps: a time-delay network; output_taps (frames, >= 1): NARX. training: series_parallel (LM on
  # measured past outputs) or free_run (then also LM on the simulation error over short windows).
  models:
    - name: forward            # commanded joint angles -> tracked tip (m)
      inputs: [{feature: action}]
      outputs: [{feature: observation.tip_position}]
      input_taps: [0, 5, 10, 20, 40]   # 40 frames of command history: a servo lag is a filter, not a delay
    - name: inverse            # desired tip -> joint commands (rad)
      inputs: [{feature: observation.tip_position}]
      outputs: [{feature: action}]
      input_taps: [0, 5, 10, 20, 40]
  network:
    hidden: [10]               # one hidden layer of 10 (193 weights for 15 regressors and 3 outputs)
    activation: logsig         # sigmoid hidden layers, linear output; regressors standardised (train mean/std)
  lm:                          # MATLAB trainlm's defaults, but epochs (trainlm: 1000), to keep the pipeline within minutes
    epochs: 100                # validation-stopped folds take 20-100; the cap keeps the stage within budget
    goal: 0.0
    min_grad: 1.0e-7
    mu: 1.0e-3
    mu_dec: 0.1
    mu_inc: 10.0
    mu_max: 1.0e10
    max_fail: 6
    time_s: 3600               # a safety net only: a fit stopped by the clock is not reproducible
    chunk_rows: 4096
  free_run:                    # for models with training: free_run (NARX): LM on the free-run error of
    horizon_frames: 50         # windows of this many frames, each started from measured outputs; kept only
    epochs: 100                # where it lowers the validation free-run error
    max_fail: 10
  search:                      # every model's structure, chosen on its split's validation rows (never test);
    structures: [linear, network, linear+network]   # nested: each LOEO fold searches on its own validation episode
    hidden: []                 # hidden-layer lists to try, e.g. [[5], [10], [20]]; []: network.hidden alone
    initialisations: 3         # seeds per network structure (the spread is reported); linear is fitted once
    regularisation: [1.0e-6]   # lambda of MSE + lambda |w_N|^2 on the network term: keeps the linear trend in L
    # the regressors first, by least squares alone (stepwise, as arxstruc picks ARX orders): each feature set
    # x input-tap list x output-tap list solved on the training rows, scored on the validation rows; the
    # structures above are then searched on the winner. raw: the declared inputs; kinematic: the rig's rigid
    # FK (joint angles) / IK (tip) of them. Each set's winner is also its baseline (linear, kinematic_fir)
    feature_sets: [raw, kinematic]
    input_taps: [[0, 5, 10], [0, 5, 10, 20], [0, 5, 10, 20, 40], [0, 5, 10, 20, 40, 60], [0, 10, 20, 40, 60, 80]]
    output_taps: []            # output-tap lists to try (NARX), e.g. [[1], [1, 2]]; []: each model's own
  # auto: by episode (train/val/test episodes disjoint) with >= 3 episodes, else contiguous blocks
  # separated by the model's memory. The frame-random split leaks neighbouring frames: comparison only.
  split: auto
  fractions: [0.7, 0.15, 0.15]
  loeo: true                   # headline: leave-one-episode-out, mean and 95 % interval over folds
  loeo_max_folds: 5            # folds 0-4 (episode k tested, k+1 validates); more folds: a tighter interval, more time
  compare_unaligned: true      # paired per fold: what alignment buys
  compare_static: false        # the seed's static map (taps [0]) beside, paired per fold (costs a fit per fold)
  compare_seed_network: false  # the seed's ten-layer network, epoch-capped, paired per fold (slow)
  compare_random_split: true   # the seed's frame-random split beside, labelled as leaking (never exported)
  seed_network_epochs: 60      # the ten-layer network is slow (about 3 epochs/s here)
  anchors:                     # the field's tools on the same split: SysIdentPy NARX (FROLS) and N4SID
    sysidentpy: true
    sysidentpy_degree: 2
    sysidentpy_terms: 10       # lags: the network's taps (sysidentpy_xlag / _ylag: n fixes lags 1..n)
    n4sid: true
    n4sid_orders: [2, 4, 6, 8, 10]   # chosen on the validation rows per mode (free run, one-step: each its lowest error)
    n4sid_block_rows: 20       # 10 gives an unstable A on DaISy (an eigenvalue outside the unit circle at order 6); 20 a stable one

evaluate:                      # `flexid evaluate`: a saved model on any dataset with the same features
  model: models/forward
  dataset: datasets/flexarm-aligned
  episodes: all                # or a list of episode indices
  seen: refuse                 # rows the model trained or validated on: refuse, or label (scored as `seen`)

real:                          # stage `real`: public real recordings -> reports/metrics/real.json
  root: ../shared/data/real
  daisy_training: series_parallel   # free_run: refined on the simulation error where validation pays
  daisy_orders: [6, 8, 10]     # DaISy model: taps 1..n, n chosen on the estimation half's validation part
  daisy_hidden: [4]            # tansig units
  daisy_epochs: 500
  daisy_max_fail: 50
  search_initialisations: 1    # seeds per network structure in this stage's searches (fit.search's structures)
  search_structures: [linear, linear+network]   # the structures DaISy's and the RLC circuit's searches try
  rlc_orders: [1]              # RLC circuit: NARX taps 1..n on (V_C, I_L) (1: the circuit's state), n chosen on validation
  rlc_hidden: [16]             # tansig units of the network term
  rlc_epochs: 100
  rlc_n4sid_orders: [2, 3, 4]  # N4SID's orders, chosen on the same validation part
  max_lag_s: 0.1               # KUKA delay window: the transmission's lag is a few ms
  kuka_taps: [0, 5, 10, 20]    # reference history in frames at 250 Hz (80 ms)
  fractions: [0.6, 0.2, 0.2]   # KUKA: contiguous blocks, separated by the model's memory

teleop:                        # seed 000: the iiwa 7 R800 behind a network channel
  repo_id: flexid/teleop
  fps: 100                     # encoders at 100 Hz (physics 1 kHz, control and packets 500 Hz)
  tasks: [hold, contour, press_turn]
  regimes: [constant, variable, burst, trace]   # 50 ms; 110 ± 10 ms OU; 10/300 ms spells; real traces
  episodes_per_case: 3
  duration_s: 6.6               # the contour: an approach, a ramp, then 3 m at constant speed (pipeline/sim/teleop.py)
  loss: 0.01                   # packet loss, each way (the seed's future work)
  randomise: 0.1               # mass, inertia and friction ±10 %
  clock_offset_s: 0.03         # each end's clock: offset within ±30 ms, drift within ±50 ppm
  clock_drift_ppm: 50.0
  variable_mean_s: 0.11        # Ornstein–Uhlenbeck: the seed's band centre; σ and τ from the real traces
  variable_sigma_s: 0.01       # (pipeline/sim/network.py says how)
  variable_correlation_s: 0.7
  trace_dir: ../shared/data/real/network_rtt
  traces: ["003", "005", "006", "010", "023", "036"]   # the trace regime's episodes take these in turn

fit_delay:
  regimes: [constant, variable, burst]
  session_s: 60.0              # one continuous run of the station per synthetic session
  train_sessions: 4            # per synthetic regime (fresh seeds per split)
  validation_sessions: 2       # every choice is made on these
  test_sessions: 6             # scored only
  train_traces: ["005", "006", "023"]   # Wi-Fi+fibre, 4G 64 KB, Spain–Argentina
  test_traces: ["003", "010", "036"]    # 4G 1 KB, Wi-Fi repeater, moving robot on Wi-Fi: unseen networks
  trace_session_s: 120.0       # at most (036's 245 s is shared out between its sessions)
  trace_time_scales: [1.0, 0.1, 0.01]  # training traces also replayed 10x and 100x faster (networks down to 5 ms)
  train_sessions_per_trace: 4  # training and validation sessions interleave over each training trace
  validation_sessions_per_trace: 2
  test_sessions_per_trace: 16  # 1920 s of each long test trace (4 sessions could not tell a 3 % MAE difference from zero)
  short_test_trace_sessions: 4  # a test trace too short for that gets as many as fit, at least 4 equal shares (036: 245 s)
  warmup_s: 1.0                # link time before scoring starts
  block_s: 5.0                 # bootstrap blocks: contiguous seconds of a session
  hidden: 16
  epochs: 8
  lr: 1.0e-2
  batch_chunks: 128            # 1 s chunks per gradient step
  seeds: [0, 1, 2]             # the GRU is trained once per seed; the seed best on validation is the model
  srtt_alphas: [0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0]
  median_windows_s: [0.1, 2.0, 30.0, 120.0]   # seconds, not replies (120: a whole trace session)
  rls_orders: [1, 3]
  rls_forgettings: [0.99, 0.999]
  tracked_slopes: [0.1, 0.2, 0.3, 0.5]   # the tracked estimator's lines over the median (pipeline.delay.tracking)
  lag_fractions: [0.0, 0.25, 0.5, 0.75, 1.0, 1.5]   # its lagged line: samples seen these fractions of a round trip ago
  lag_rows_per_network: 6000   # rows per training network of the lagged line's least-absolute-deviation fit
  marginal_window_s: 30.0      # the log-normal mixture of the marginal: replies of the last 30 s
  bound_miss_rate: 0.05        # the upper bound: 95 % coverage, adaptive conformal (Gibbs & Candès 2021)
  aci_gammas: [0.005, 0.02]    # its step size, chosen on validation with the score scale (absolute or age)
  bound_resolution_s: 1.0e-3   # round trips are read to 1 ms (the traces' own resolution): coverage given the reading
  aci_window_s: 30.0
  bootstrap: 400               # block resamples for the 95 % intervals

export:                        # validated artifacts (ONNX + torch.export) in models/export/<model>/
  models: [forward, inverse, delay_rnn, dqn]
  opset: 20
  held_back_rows: 2048         # held-back rows (windows) for the numerical check
  example_rows: 32             # kept in examples.npz for a runtime's self-test
  tolerance:                   # largest |exported − in-memory| output on held-back inputs
    forward_m: 1.0e-6          # 1 µm (float64); the tracker's noise is 100 µm
    inverse_rad: 1.0e-6        # 1 µrad (float64); one encoder count is 63 µrad
    delay_s: 1.0e-5            # 10 µs against the 2 ms control period
    hidden: 1.0e-4             # the GRU's state and relative correction (dimensionless; a float32 graph)
  closed_loop:                 # seed Table 4: the inverse model drives the simulated arm along the circle
    enabled: true
    radius_error_max_mm: 1.0   # the seed's network: 1.0 mm (rigid IK 6.7 mm; export.json closed_loop.seed_table4)
    centre_error_max_mm: 6.9   # the seed's network: 6.9 mm in Z alone, 7.08 mm in (Y, Z) (rigid IK 25.47 mm; export.json closed_loop.seed_table4)
    rms_path_error_max_mm: 3.0
    beat_rigid_ik: true        # and a smaller RMS path error than rigid IK on the same arm
  dqn:                         # the DQN policy in its environment (one regime): exported return = in-memory
    regime: variable
    task: contour
    seeds: [0, 1, 2]           # env.reset seeds (finetune trains on other streams)
    return_abs: 1.0e-9
    q_values: 1.0e-9           # float64 graph
finetune:                      # seed 000's DQN (stage finetune)
  tasks: [hold, contour, press_turn]
  regimes: [constant, variable, burst, trace]   # trace: fit_delay.test_traces, evaluation only
  operator:                    # the benchmark operator (pipeline.sim.teleop.operator_gain derives its gain)
    bandwidth_hz: 2.0          # Brooks 1990: 1-2 Hz for unexpected signals
    phase_margin_deg: 60.0     # of the zero-delay force loop
  force_loop:                  # robot-side force loop gains tried on the tuning seeds (lowest E_f wins)
    proportional: [0.0, 2.0, 8.0, 32.0]
    integral_per_s: [0.0, 30.0, 100.0]
  passivity_ports: [master, slave, both]   # TDPA's controlled ends tried on the tuning seeds (lowest E_f wins)
  residual_base: smith         # the incumbent base (the seed's baseline): a challenger replaces it per regime ...
  selection_margin_n: 0.02     # ... only with a paired validation difference below -0.02 N, interval below 0
  tune_trials: 1               # per task and training regime
  validation_trials: 3         # per task and training regime: 9 paired trials per regime decide the base
  check_trials: 1              # of those, per cell, for the training's validation checks
  validate_every: 15           # training episodes between validation checks (the kept checkpoint is the best)
  converged_checks: 3
  converged_tolerance: 0.02
  jump_trials: 2               # per task: a 10 -> 300 ms one-way delay jump (the stability column)
  jump_duration_s: 6.0
  trials: 4                    # per controller, task and regime, on randomised robots never trained on
  eval_duration_s: 2.0
  train_duration_s: 2.0
  pretrain_episodes: 24        # nominal robot (the seed: 100 k episodes)
  finetune_episodes: 36        # randomised ±10 % (mass, inertia, friction), gate on
  randomise: 0.1
  loss: 0.01
  action_every: 5              # a decision every 10 ms, the delay estimator's 100 Hz
  levels_nm: [-0.5, -0.25, 0.0, 0.25, 0.5]   # increments of the correction (the seed's Δτ)
  gate_nm: 2.0                 # the seed's safety gate on the accumulated correction
  hidden: [64, 64]
  lr: 1.0e-3
  gamma: 0.8                   # 5 decisions (50 ms) of horizon; 40 regressions leave 0.8^40 of the start
  replay: 12000                # filled: 60 episodes × 200 decisions (the seed's replay would take 500)
  batch: 64
  learning_starts: 500
  train_every: 2               # decisions per gradient update
  target_every: 250
  epsilon_pretrain: [0.5, 0.05]
  epsilon_finetune: [0.2, 0.05]
  epsilon_decay_fraction: 0.5
  residual_variants:           # the DQN's choices, each trained with this budget; the lowest validation check wins
    - name: section            # the values above
    - name: fine_short         # increments of 0.05 / 0.1 N·m (the gate takes 20 decisions to reach, not 4), a
                               # 5-decision (50 ms) horizon and less exploration noise in the replay
      levels_nm: [-0.1, -0.05, 0.0, 0.05, 0.1]
      gamma: 0.8
      epsilon_pretrain: [0.2, 0.02]   # less exploration (the increments random-walk the correction to the gate)
      epsilon_finetune: [0.1, 0.02]
      lr: 3.0e-4               # a slower step ...
      n_step: 3                # ... over 30 ms returns
  reward_scale: 1.0
  reward: improvement          # flexid's reward minus its base's on the same seed and decision (zero earns 0)
  n_step: 5                    # decisions per return (50 ms)
  holdout_every: 11            # every 11th transition goes to the fixed held-out batch ...
  holdout_size: 1024           # ... until it holds 1024 (spanning all 60 training episodes): convergence
  trainer: fqi                 # offline fitted-Q iteration (Ernst et al. 2005) on a fixed dataset; dqn: online
  fqi_perturb: 0.05            # behaviour: per joint and decision a random increment with this probability ...
  fqi_revert: 0.2              # ... or the increment back towards zero correction; else hold
  fqi_target: behaviour        # r + γ Q(s', a' the data took), then one greedy step; greedy: Ernst's max
  fqi_iterations: 40           # regressions to the fixed point
  fqi_steps: 200               # minibatch updates per regression (at most) ...
  fqi_batch: 256               # ... of 256 transitions
  fqi_stop_every: 20           # each regression stops on the held-out fit loss, evaluated every 20 updates ...
  fqi_stop_patience: 2         # ... ended after 2 evaluations without a new lowest (the lowest kept)
  fqi_check_every: 10          # iterations between the greedy policy's validation checks
  fqi_plateau_iterations: 10   # converged: the last 10 held-out Bellman residuals ...
  fqi_plateau_tolerance: 0.05  # ... within 5 % of their lowest
