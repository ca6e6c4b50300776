# The flexid stage graph. Each stage is `flexid <stage>`; `dvc repro` runs what is out of date.
stages:
  simulate:
    desc: Exudyn flexible arm → raw logs (MCAP, Motive CSV) + ground truth
    cmd: flexid simulate --params params.yaml --out datasets/raw --metrics reports/metrics/simulate.json --plots reports/plots
    deps:
      - pipeline/sim
      - pipeline/stages/simulate.py
      - pipeline/parallel.py
      - pipeline/report/plots.py        # its circle plot
      - pipeline/params
    params:
      - seed
      - rig
      - simulate
    outs:
      - datasets/raw
      - reports/plots/simulate_circle.png:
          cache: false
    metrics:
      - reports/metrics/simulate.json:
          cache: false
  ingest:
    desc: raw logs → one LeRobot v3 dataset on one time base (datasets/flexarm)
    cmd: flexid ingest --params params.yaml --out datasets/flexarm --metrics reports/metrics/ingest.json
    deps:
      - ${ingest.episodes_dir}        # the raw logs: the simulate stage's, or a real rig's (params.yaml)
      - pipeline/sources
      - pipeline/ingestion
      - pipeline/lerobot_io
      - pipeline/stages/ingest.py
      - pipeline/parallel.py
      - pipeline/params
    params:
      - ingest
    outs:
      - datasets/flexarm
    metrics:
      - reports/metrics/ingest.json:
          cache: false
  align:
    desc: per-joint delays (wave prior + cross-correlation), tracker clock offset, lead sweep → aligned dataset
    cmd: flexid align --params params.yaml --dataset datasets/flexarm --out datasets/flexarm-aligned --metrics reports/metrics/align.json --plots reports/plots
    deps:
      - datasets/flexarm
      - pipeline/align
      - pipeline/sim/kinematics.py      # the rigid forward kinematics of the tip and clock estimates
      - pipeline/stages/align.py
      - pipeline/lerobot_io
      - pipeline/parallel.py
      - pipeline/report/plots.py        # its cross-correlation and lead-sweep plots
      - pipeline/params
    params:
      - seed
      - align
      - rig                            # the arm's geometry (forward kinematics, wave priors), not the simulation
      - ingest.streams                 # the clock offsets ingest assumed
    outs:
      - datasets/flexarm-aligned
      - reports/plots/align_xcorr.png:
          cache: false
      - reports/plots/align_lead_sweep.png:
          cache: false
    metrics:
      - reports/metrics/align.json:
          cache: false
  fit:
    desc: networks by feature name (forward, inverse; by episode, LOEO interval, baselines beside) → models/
    cmd: flexid fit --params params.yaml --aligned datasets/flexarm-aligned --unaligned datasets/flexarm --models models --metrics reports/metrics/fit.json --plots reports/plots
    deps:
      - datasets/flexarm-aligned
      - datasets/flexarm
      - pipeline/nn
      - pipeline/evaluation
      - pipeline/lerobot_io
      - pipeline/stages/fit.py
      - pipeline/parallel.py
      - pipeline/report/plots.py
      - pipeline/report/fit_plots.py
      - pipeline/params
    params:
      - seed
      - fit
    outs:
      - models/forward
      - models/inverse
      - reports/plots/fit_training.png:
          cache: false
      - reports/plots/fit_predictions.png:
          cache: false
    metrics:
      - reports/metrics/fit.json:
          cache: false
  real:
    desc: public real recordings (DaISy, KUKA KR300, TIAGo, SO-101) through ingest, align, fit → real.json
    cmd: flexid real --params params.yaml --metrics reports/metrics/real.json
    deps:
      - ${real.root}
      - pipeline/nn
      - pipeline/evaluation
      - pipeline/lerobot_io
      - pipeline/stages/real.py
      - pipeline/parallel.py
      - pipeline/stages/ingest.py
      - pipeline/stages/align.py
      - pipeline/sources
      - pipeline/ingestion
      - pipeline/align
      - pipeline/params
    params:
      - seed
      - real
      - fit
    metrics:
      - reports/metrics/real.json:
          cache: false
  teleop-sim:
    desc: the simulated iiwa 7 R800 under network delay (synthetic regimes and real round-trip traces) → teleop logs (datasets/teleop, LeRobot v3)
    cmd: flexid teleop-sim --params params.yaml --out datasets/teleop --metrics reports/metrics/teleop.json
    deps:
      - pipeline/sim/iiwa.py
      - pipeline/delay/network.py
      - pipeline/delay/rtt_traces.py
      - pipeline/sim/teleop.py
      - pipeline/sim/teleop_record.py
      - pipeline/delay
      - pipeline/stages/teleop_sim.py
      - pipeline/parallel.py
      - pipeline/assets
      - pipeline/params
    params:
      - seed
      - teleop
    outs:
      - datasets/teleop
    metrics:
      - reports/metrics/teleop.json:
          cache: false
  fit-delay:
    # the real traces (teleop.trace_dir, outside the repository) are not a DVC dependency; their sha256 is in the metrics
    desc: the delay estimator and its 95 % conformal upper bound, every choice on validation sessions, against tuned baselines, the OU bound and the burst reference predictor → models/delay_rnn
    cmd: flexid fit-delay --params params.yaml --models models --metrics reports/metrics/delay_rnn.json
    deps:
      - pipeline/delay
      - pipeline/nn/delay_rnn.py
      - pipeline/nn/delay_correction.py
      - pipeline/delay/network.py
      - pipeline/delay/rtt_traces.py
      - pipeline/stages/fit_delay.py
      - pipeline/params
    params:
      - seed
      - teleop
      - fit_delay
    outs:
      - models/delay_rnn
    metrics:
      - reports/metrics/delay_rnn.json:
          cache: false
  export:
    desc: validated artifacts (ONNX + torch.export, metadata, checksums) after the gate (held-back agreement, seed Table 4 closed loop, DQN returns in its environment)
    cmd: flexid export --params params.yaml --models models --aligned datasets/flexarm-aligned --out models/export --metrics reports/metrics/export.json
    deps:
      - models/forward
      - models/inverse
      - models/delay_rnn
      - models/dqn
      - datasets/flexarm-aligned
      - pipeline/artifacts
      - pipeline/rl
      - pipeline/delay
      - pipeline/stages/export.py
      - pipeline/stages/fit_delay.py
      - pipeline/sim
      - pipeline/nn
      - pipeline/params
    params:
      - seed
      - export
      - rig                            # the arm the closed loop simulates (with simulate's loads and drives)
      - simulate
      - fit
      - teleop
      - fit_delay
      - finetune
    outs:
      - models/export
    metrics:
      - reports/metrics/export.json:
          cache: false
  finetune:
    desc: residual branching dueling double DQN in the simulated teleop loop, against no compensation, Smith predictor, shifted feedforward and the zero-delay floor → models/dqn
    cmd: flexid finetune --params params.yaml --models models --metrics reports/metrics/finetune.json --plots reports/plots --delay-model models/delay_rnn
    deps:
      - models/delay_rnn
      - pipeline/rl
      - pipeline/sim/iiwa.py
      - pipeline/delay/network.py
      - pipeline/sim/teleop.py
      - pipeline/nn/delay_rnn.py
      - pipeline/delay
      - pipeline/delay/rtt_traces.py
      - pipeline/stages/finetune.py
      - pipeline/parallel.py
      - pipeline/report/plots.py
      - pipeline/assets
      - pipeline/params
    params:
      - seed
      - finetune
      - fit_delay.test_traces   # the trace regime replays these (from teleop.trace_dir, outside the repository)
      - fit_delay.train_traces  # ... and its base is chosen on these (validation, disjoint from the test's)
      - teleop.trace_dir
    outs:
      - models/dqn
      - reports/plots/finetune_learning.png:
          cache: false
      - reports/plots/finetune_force_error.png:
          cache: false
    metrics:
      - reports/metrics/finetune.json:
          cache: false
  report:
    desc: model cards, dataset cards and the run report (Markdown + self-contained HTML) from the run's files
    # it also reads dvc.lock for the stage graph as run (not a dep: dvc writes it as the stages finish)
    cmd: flexid report --metrics-dir reports/metrics --models models --datasets datasets/flexarm datasets/flexarm-aligned datasets/teleop --bench reports/bench --cards reports/cards --out reports/report.md --html reports/report.html
    deps:
      - pipeline/report
      - pipeline/stages/report.py
      - reports/metrics/simulate.json
      - reports/metrics/ingest.json
      - reports/metrics/align.json
      - reports/metrics/fit.json
      - reports/metrics/real.json
      - reports/metrics/teleop.json
      - reports/metrics/delay_rnn.json
      - reports/metrics/finetune.json
      - reports/metrics/export.json
      - reports/bench
      - models/export
      - models/forward
      - models/inverse
      - models/delay_rnn
      - models/dqn
      - datasets/flexarm
      - datasets/flexarm-aligned
      - datasets/teleop
    outs:
      - reports/cards:
          cache: false
      - reports/report.md:
          cache: false
      - reports/report.html:
          cache: false
