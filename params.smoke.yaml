# Small parameters for the end-to-end test (tests/test_pipeline_e2e.py) and the benches: seconds, not
# minutes. Only the values that differ from params.yaml are here; the loader puts them over it (mappings
# merge key by key, lists of mappings item by item), so the two cannot drift apart.
overlay_of: params.yaml

rig:
  links:
    - elements: 2
    - elements: 2

simulate:
  step_s: 0.004
  sensors:
    strain_rate_hz: 250
  circle:
    period_s: 3.0
    revolutions: 1
  excitation:
    count: 1
    duration_s: 4.0

fit:
  network:
    hidden: [20]
  lm:
    epochs: 40
  free_run:
    epochs: 5
  search:
    initialisations: 1
  loeo_max_folds: 100
  compare_static: true
  compare_seed_network: true
  compare_random_split: true
  seed_network_epochs: 3

teleop:
  tasks: [hold, contour]
  regimes: [constant, burst]
  duration_s: 2.0
  traces: []

fit_delay:
  regimes: [constant, burst]
  session_s: 8.0
  train_sessions: 2
  validation_sessions: 1
  test_sessions: 2
  train_traces: []
  test_traces: []
  trace_session_s: 20.0
  train_sessions_per_trace: 1
  validation_sessions_per_trace: 1
  test_sessions_per_trace: 1
  warmup_s: 0.5
  block_s: 1.0
  hidden: 8
  epochs: 2
  batch_chunks: 16
  seeds: [0, 1]
  srtt_alphas: [0.125, 0.5]
  median_windows_s: [2.0]
  rls_orders: [1]
  rls_forgettings: [0.999]
  aci_gammas: [0.005]
  aci_window_s: 5.0
  bootstrap: 50

export:
  models: [forward, inverse, delay_rnn, dqn]
  held_back_rows: 256
  example_rows: 16
  closed_loop:                 # the smoke network (40 epochs, one revolution) is far from the default's:
    radius_error_max_mm: 10.0  # 3.9 / 6.0 / 7.8 mm on the smoke rig, 6.3 / 13.1 / 11.9 mm with joint delays
    centre_error_max_mm: 20.0  # [0, 0.02, 0.05] s (the e2e test's dvc exp run); rigid IK 14-17 mm each
    rms_path_error_max_mm: 16.0
    beat_rigid_ik: true
  dqn:
    regime: burst              # one of the smoke finetune's regimes
    task: hold
    seeds: [0, 1]
finetune:                      # only what differs from the schema's defaults
  tasks: [hold]
  regimes: [constant, burst]
  trials: 2
  eval_duration_s: 1.2
  train_duration_s: 0.5
  pretrain_episodes: 2
  finetune_episodes: 2
  learning_starts: 64
  replay: 1000
  force_loop: {proportional: [0.0, 1.0], integral_per_s: [0.0]}
  passivity_ports: [slave]
  validation_trials: 1
  validate_every: 0            # no validation checks: the last weights are kept (export's gate needs a policy that acts)
  fqi_iterations: 2            # the smoke's regression: a few small steps (the last weights are kept)
  fqi_steps: 20
  fqi_batch: 32
  jump_trials: 1
  jump_duration_s: 2.5
