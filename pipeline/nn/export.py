"""Model folders: weights (safetensors), the architecture, the scaling, the delays and the dataset hash
they were trained on, and their metrics. `load` rebuilds the network from the folder alone."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from pipeline.fsutil import atomic_dir, sha256_file
from pipeline.nn import models


def dataset_hash(root: Path) -> str:
    """sha256 over a dataset's data and metadata files (names and contents), in name order."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted(p for p in Path(root).rglob("*") if p.is_file() and ".cache" not in p.parts):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(sha256_file(path).encode())
    return digest.hexdigest()


def write_folder(folder: Path, net: models.ScaledNet, config: dict, metrics: dict) -> None:
    """Write a model's files into an existing (temporary) folder; `save`, or fsutil.atomic_dirs for several."""
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")


def save(folder: Path, net: models.ScaledNet, config: dict, metrics: dict) -> None:
    with atomic_dir(folder) as tmp:
        write_folder(tmp, net, config, metrics)


def load(folder: Path) -> tuple[models.ScaledNet, dict]:
    from safetensors.torch import load_file

    folder = Path(folder)
    config = json.loads((folder / "config.json").read_text())
    arch = config["architecture"]
    state = load_file(str(folder / "model.safetensors"))
    core = models.mlp(arch["n_inputs"], arch["hidden"], arch["n_outputs"], arch["activation"])
    x_scaler = models.Scaler(state["x_scaler.low"], state["x_scaler.low"] + state["x_scaler.span"])
    y_scaler = models.Scaler(state["y_scaler.low"], state["y_scaler.low"] + state["y_scaler.span"])
    net = models.ScaledNet(core, x_scaler, y_scaler)
    net.load_state_dict(state)
    return net.eval(), config


def predict(net: models.ScaledNet, x) -> torch.Tensor:
    with torch.no_grad():
        return net(torch.as_tensor(x, dtype=torch.float64))
