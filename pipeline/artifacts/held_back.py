"""The held-back rows of a fitted network, rebuilt from its config.json exactly as the fit stage split them,
so that the export gate checks the artifact on rows the model never saw (and refuses when the dataset or
the split recorded with the model would give other rows).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import FlexidError
from pipeline.evaluation import splits
from pipeline.lerobot_io.dataset import load_dataset
from pipeline.nn import export as nn_export
from pipeline.nn import spec as specs


def check_dataset(dataset_dir: Path, config: dict, folder: Path) -> None:
    """The dataset is the one the model was fitted on (its sha256 in config.json), or its held-back rows
    could not be rebuilt."""
    expected = config.get("dataset", {}).get("sha256")
    actual = nn_export.dataset_hash(dataset_dir)
    if expected != actual:
        raise FlexidError(
            f"{folder}/config.json: dataset.sha256 {str(expected)[:12]}… is not the hash of {dataset_dir} "
            f"({actual[:12]}…): the held-back rows would not be the ones the model never saw; re-run fit"
        )


def held_back_rows(dataset_dir: Path, config: dict, folder: Path) -> tuple[specs.Rows, str]:
    """The test rows of the model's own split, rebuilt from its config.json as the fit stage built them.

    Rows: `pipeline.nn.spec.rows` of the model's specification (`spec.from_config`: features, channels,
    input and output taps; a row is kept only where its target and every tapped frame are valid). Test rows:
    for a split by episode, every row of `split.episodes.test`; for contiguous blocks, `splits.blocks` with
    the recorded fractions and the model's memory as the gap; for the frame-random split, `splits.random_frames`
    with the recorded seed. The count must equal `split.rows.test`, or the rows are not the ones fit held back."""
    check_dataset(dataset_dir, config, folder)
    split = config.get("split")
    if not split or "scheme" not in split:
        raise FlexidError(f"{folder}/config.json: no split recorded; cannot tell which rows were held back")
    try:
        spec = specs.from_config(config)
    except KeyError as error:
        raise FlexidError(
            f"{folder}/config.json: architecture.{error.args[0]} missing: not a model of the fit stage "
            "(features by name); re-run fit"
        ) from None
    dataset = load_dataset(dataset_dir, spec.features)
    episodes = specs.episodes_for(spec, dataset.episodes)
    rows = specs.rows(spec, episodes)
    scheme, fractions = split["scheme"], tuple(split["fractions"])
    if scheme == "episode":
        held = split.get("episodes", {}).get("test")
        if not held:
            raise FlexidError(f"{folder}/config.json: split.episodes.test missing or empty")
        if max(held) >= len(episodes):
            raise FlexidError(
                f"{folder}/config.json: split.episodes.test names episode {max(held)} but {dataset_dir} has "
                f"{len(episodes)} episodes"
            )
        test = np.flatnonzero(np.isin(rows.episode, held))
        source = f"rows of the test episodes {held} of {dataset_dir} (split by episode)"
    elif scheme == "blocks":
        test = splits.blocks(rows, [len(e.y) for e in episodes], fractions, spec.memory).parts[2]
        source = (
            f"last blocks of the episodes of {dataset_dir} (contiguous split {list(fractions)}, "
            f"gap {spec.memory} frames)"
        )
    elif scheme == "random":
        test = splits.random_frames(rows, fractions, split["seed"]).parts[2]
        source = f"test rows of {dataset_dir} (frame-random split, seed {split['seed']}: {splits.LEAK_LABEL})"
    else:
        raise FlexidError(f"{folder}/config.json: split.scheme {scheme!r} is not one the fit stage writes")
    recorded = split.get("rows", {}).get("test")
    if recorded is not None and recorded != len(test):
        raise FlexidError(
            f"{folder}/config.json: split.rows.test is {recorded} but the {scheme} split of {dataset_dir} "
            f"rebuilt from it gives {len(test)} rows: not the rows the model was tested on; re-run fit"
        )
    if len(test) == 0:
        raise FlexidError(f"{folder}: the recorded split holds back no rows")
    return specs.Rows(rows.x[test], rows.y[test], rows.episode[test], rows.t[test]), source
