"""Read a flexid dataset back through `LeRobotDataset(repo_id, root=...)`, offline."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from pipeline import manifest
from pipeline.errors import FlexidError
from pipeline.lerobot_io.writer import PROVENANCE_FILE, offline_environment


def provenance(root: Path) -> dict:
    manifest.verify(Path(root), "dataset")
    path = Path(root) / "meta" / PROVENANCE_FILE
    if not path.is_file():
        raise FlexidError(f"{root}: not a flexid dataset (meta/{PROVENANCE_FILE} missing)")
    return json.loads(path.read_text())


def open_dataset(root: Path, repo_id: str | None = None, video_backend: str = "pyav", network: bool = False):
    """The dataset through LeRobotDataset; offline unless `network` (publish alone asks for it)."""
    offline_environment(network)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    manifest.verify(root, "dataset")  # an edited parquet or info.json is refused before lerobot parses it
    if repo_id is None:
        repo_id = provenance(root).get("repo_id", f"local/{root.name}")
    try:
        return LeRobotDataset(repo_id, root=root, video_backend=video_backend)
    except Exception as error:
        raise FlexidError(
            f"{root}: LeRobot cannot open the dataset: {type(error).__name__}: {error}"
        ) from None


def columns(dataset, names: list[str] | None = None) -> dict[str, np.ndarray]:
    """Whole columns as numpy arrays; video features are not columns. One slice of the selected columns
    (`[:]`), not `table[name]` per column, which formats the column row by row (seconds per column)."""
    wanted = names or list(dataset.hf_dataset.column_names)
    block = dataset.hf_dataset.select_columns(wanted).with_format("numpy")[:]
    return {name: np.asarray(block[name]) for name in wanted}


def episode_slices(dataset) -> list[slice]:
    index = np.asarray(dataset.hf_dataset.with_format("numpy")["episode_index"]).ravel()
    edges = np.flatnonzero(np.diff(index)) + 1
    bounds = np.concatenate([[0], edges, [len(index)]])
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
