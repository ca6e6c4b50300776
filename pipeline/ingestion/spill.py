"""The driver's side of ingest's two passes: each prepared episode spilled at once to a scratch folder, a
small summary kept in memory, and the write pass fed from the spill one episode at a time.

Why spill: an episode's arrays come back from a worker through Ray's object store; holding them all until
the write would make the driver's memory grow with the recordings. The spill is the driver's (on the disk
that will hold the dataset), so a cluster's workers need no shared scratch disk. Which features need a
`<feature>_valid` column is decided over all the summaries before anything is written.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.lerobot_io import writer
from pipeline.sources.episode import Prepared


@dataclass
class Summary:
    """What the write pass needs of an episode whose arrays are spilled: small (no frames)."""

    name: str
    frames: int
    names: dict[str, list[str]]
    shapes: dict[str, tuple[int, ...]]  # each feature's per-frame shape
    invalid: dict[str, bool]  # whether the feature has an invalid frame
    report: dict[str, dict]
    sources: list[str]
    start_time_s: float
    start_after_reference_s: float
    spilled: Path | None = None


def summary_of(episode: Prepared, spilled: Path | None = None) -> Summary:
    """What the write pass needs of `episode` (its arrays at `spilled`, or held by the caller)."""
    return Summary(
        episode.name,
        len(episode.frame_time_s),
        episode.names,
        {f: tuple(v.shape[1:]) for f, v in episode.values.items()},
        {f: not bool(v.all()) for f, v in episode.valid.items()},
        episode.report,
        episode.sources,
        episode.start_time_s,
        episode.start_after_reference_s,
        spilled,
    )


def _stored(values: np.ndarray) -> np.ndarray:
    """A feature's values as the dataset stores them: video frames as they are, the rest float32."""
    return values if values.ndim == 4 else values.astype(np.float32, copy=False)


def spill(episode: Prepared, folder: Path) -> Summary:
    """Write one episode's arrays (as the dataset will store them) to `folder`; return its summary."""
    folder.mkdir(parents=True)
    for j, feature in enumerate(episode.values):
        np.save(folder / f"{j}.values.npy", _stored(episode.values[feature]))
        np.save(folder / f"{j}.valid.npy", episode.valid[feature])
    return summary_of(episode, folder)


def writer_episode(
    name: str, values: dict[str, np.ndarray], valid: dict[str, np.ndarray], flagged: list[str]
) -> writer.Episode:
    """One episode's frames as the writer takes them, with a `<feature>_valid` column for each flagged one."""
    frames = {feature: _stored(v) for feature, v in values.items()}
    for feature in flagged:
        frames[f"{feature}_valid"] = valid[feature][:, None].astype(bool)
    return writer.Episode(name, frames)


def episodes_for_writer(prepared: list[Prepared], flagged: list[str]) -> Iterator[writer.Episode]:
    """Episodes held in memory (small benches) for the writer."""
    for episode in prepared:
        yield writer_episode(episode.name, episode.values, episode.valid, flagged)


def spilled_for_writer(summaries: list[Summary], flagged: list[str]) -> Iterator[writer.Episode]:
    """The spilled episodes for the writer, loaded one at a time."""
    for summary in summaries:
        features = list(summary.shapes)
        values = {f: np.load(summary.spilled / f"{j}.values.npy") for j, f in enumerate(features)}
        valid = {f: np.load(summary.spilled / f"{j}.valid.npy") for j, f in enumerate(features)}
        yield writer_episode(summary.name, values, valid, flagged)


def build_features(summaries: list[Summary]) -> tuple[dict[str, dict], list[str]]:
    """Features, described once for all episodes; a `_valid` flag for every stream that ever had a gap."""
    first = summaries[0]
    features: dict[str, dict] = {}
    flagged = []
    for feature, shape in first.shapes.items():
        for episode in summaries[1:]:
            if episode.names[feature] != first.names[feature] or episode.shapes[feature] != shape:
                raise IngestError(
                    f"feature {feature}: episode {episode.name} has channels {episode.names[feature]}, "
                    f"episode {first.name} {first.names[feature]}; every episode must carry the same"
                )
        if len(shape) == 3:
            features[feature] = writer.video_feature(shape[0], shape[1])
        else:
            features[feature] = writer.float_feature(first.names[feature])
        if any(e.invalid[feature] for e in summaries):
            features[f"{feature}_valid"] = writer.valid_feature()
            flagged.append(feature)
    return features, flagged
