"""Default paths, in one place: the CLI's defaults and dvc.yaml's outs agree through this module."""

from pathlib import Path

PARAMS = Path("params.yaml")
RAW_DIR = Path("datasets/raw")
DATASET_DIR = Path("datasets/flexarm")
ALIGNED_DIR = Path("datasets/flexarm-aligned")
METRICS_DIR = Path("reports/metrics")
PLOTS_DIR = Path("reports/plots")
MODELS_DIR = Path("models")
TELEOP_DIR = Path("datasets/teleop")
