"""Model folders: weights (safetensors), the architecture (its terms: linear, network or both), the scaling, the delays and the dataset hash
they were trained on, and their metrics. `load` rebuilds the network from the folder alone."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from pipeline import manifest
from pipeline.errors import FlexidError
from pipeline.fsutil import atomic_dir, sha256_file
from pipeline.nn import models


def dataset_hash(root: Path) -> str:
    """sha256 over a dataset's data and metadata files (names and contents), in name order; the manifest is
    left out (it only restates these hashes), so a dataset hashes as it did before manifests existed."""
    import hashlib

    digest = hashlib.sha256()
    files = (p for p in Path(root).rglob("*") if p.is_file() and ".cache" not in p.parts)
    for path in sorted(p for p in files if p.name != manifest.MANIFEST):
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


def read_model_files(folder: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """A model folder's config.json and weights, verified against its manifest first; a folder that is not a
    model, unreadable JSON or a damaged safetensors file is one line naming the file, not a traceback."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    manifest.verify(folder, "model")
    config_path, weights_path = folder / "config.json", folder / "model.safetensors"
    for path in (config_path, weights_path):
        if not path.is_file():
            raise FlexidError(f"{folder}: not a flexid model folder ({path.name} missing)")
    try:
        config = json.loads(config_path.read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise FlexidError(f"{config_path}: not valid JSON ({error})") from None
    try:
        state = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise FlexidError(f"{weights_path}: damaged or not a safetensors file ({error})") from None
    return config, state


def load(folder: Path) -> tuple[torch.nn.Module, dict]:
    """The model a folder holds, from its config.json and weights alone: y = y₀ + Lᵀφ + N(φ) with the terms
    `architecture.terms` names (`models.StructuredNet`), or, for a folder without `terms` (written before
    the linear term existed), the seed's [-1, 1]-scaled network (`models.ScaledNet`)."""
    config, state = read_model_files(folder)
    arch = config["architecture"]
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
