"""A LeRobot dataset as the model-fitting code reads it: the columns of the features a model names (and
their `_valid` flags), cut into episodes, with the dataset's feature descriptions and provenance."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import FlexidError
from pipeline.lerobot_io import reader


@dataclass
class Dataset:
    root: Path
    episodes: list[dict[str, np.ndarray]]
    features: dict
    provenance: dict

    @property
    def lengths(self) -> list[int]:
        """Frames per episode."""
        return [len(next(iter(e.values()))) for e in self.episodes]


def load_dataset(root: Path, wanted: list[str]) -> Dataset:
    """The columns of `wanted` features (and their `_valid` flags), episode by episode; a feature the
    dataset lacks is an error naming the dataset and what it does have."""
    dataset = reader.open_dataset(root)
    missing = [f for f in wanted if f not in dataset.features]
    if missing:
        available = sorted(k for k in dataset.features if not k.endswith("_valid"))
        raise FlexidError(f"{root}: feature(s) {missing} missing; the dataset has {available}")
    names = [k for k in dataset.features if k in wanted or k in {f"{w}_valid" for w in wanted}]
    cols = reader.columns(dataset, names)
    episodes = [{k: v[part] for k, v in cols.items()} for part in reader.episode_slices(dataset)]
    provenance = reader.provenance(root)
    provenance.setdefault("fps", dataset.fps)  # derived regressors (filtered derivatives) need the rate
    return Dataset(Path(root), episodes, dict(dataset.features), provenance)
