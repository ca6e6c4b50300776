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
