# The flexid stage graph. Each stage is `flexid <stage>`; `dvc repro` runs what is out of date.
stages:
  simulate:
    desc: Exudyn flexible arm → raw logs (MCAP, Motive CSV) + ground truth
    cmd: flexid simulate --params params.yaml --out datasets/raw --metrics reports/metrics/simulate.json --plots reports/plots
    deps:
      - pipeline/sim
      - pipeline/stages/simulate.py
      - pipeline/params.py
    params:
      - seed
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
      - pipeline/lerobot_io
      - pipeline/stages/ingest.py
      - pipeline/params.py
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
      - pipeline/stages/align.py
      - pipeline/lerobot_io
      - pipeline/params.py
    params:
      - seed
      - align
      - simulate.rig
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
    desc: Levenberg–Marquardt forward and inverse networks (with and without alignment) → models/
    cmd: flexid fit --params params.yaml --aligned datasets/flexarm-aligned --unaligned datasets/flexarm --models models --metrics reports/metrics/fit.json --plots reports/plots
    deps:
      - datasets/flexarm-aligned
      - datasets/flexarm
      - pipeline/nn
      - pipeline/stages/fit.py
      - pipeline/params.py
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
