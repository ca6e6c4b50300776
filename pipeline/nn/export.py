"""Model folders: weights (safetensors), the architecture (its terms: linear, network or both), the scaling, the delays and the dataset hash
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


def write_folder(folder: Path, net: torch.nn.Module, config: dict, metrics: dict) -> None:
    """Write a model's files into an existing (temporary) folder; `save`, or fsutil.atomic_dirs for several."""
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")


def save(folder: Path, net: torch.nn.Module, config: dict, metrics: dict) -> None:
    with atomic_dir(folder) as tmp:
        write_folder(tmp, net, config, metrics)


def load(folder: Path) -> tuple[torch.nn.Module, dict]:
    """The model a folder holds, from its config.json and weights alone: y = y₀ + Lᵀφ + N(φ) with the terms
    `architecture.terms` names (`models.StructuredNet`), or, for a folder without `terms` (written before
    the linear term existed), the seed's [-1, 1]-scaled network (`models.ScaledNet`)."""
    from safetensors.torch import load_file

    folder = Path(folder)
    config = json.loads((folder / "config.json").read_text())
    arch = config["architecture"]
    state = load_file(str(folder / "model.safetensors"))
    if "terms" in arch:
        core = models.StructuredCore(
            arch["n_inputs"], arch["n_outputs"], arch["terms"], arch["hidden"], arch["activation"]
        )
        net = models.StructuredNet(
            core,
            models.Standardiser(state["x_scaler.mean"], state["x_scaler.std"]),
            models.Standardiser(state["y_scaler.mean"], state["y_scaler.std"]),
            state["x_low"],
            state["x_high"],
        )
    else:
        core = models.mlp(arch["n_inputs"], arch["hidden"], arch["n_outputs"], arch["activation"])
        x_scaler = models.Scaler(state["x_scaler.low"], state["x_scaler.low"] + state["x_scaler.span"])
        y_scaler = models.Scaler(state["y_scaler.low"], state["y_scaler.low"] + state["y_scaler.span"])
        net = models.ScaledNet(core, x_scaler, y_scaler)
    net.load_state_dict(state)
    return net.eval(), config


def predict(net: torch.nn.Module, x) -> torch.Tensor:
    with torch.no_grad():
        return net(torch.as_tensor(x, dtype=torch.float64))
