"""Whether a dataset holds rows a saved model trained or validated on: `flexid evaluate` refuses to call a
score there a test (or labels it `seen`).

A model folder's config names the dataset it was fitted on (path and sha256) and its split. The same
dataset (the same sha256) overlaps by the split's training and validation episodes. Another dataset made
from the same recorded runs overlaps too: the unaligned ingest of an aligned training set holds the same
episodes, shifted. Runs are recognised through ingest's provenance (each episode's name and the sha256 of
its source files; an aligned dataset carries its source's under `source_provenance`), read from the
training dataset where it still is at its recorded path.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from pipeline.errors import FlexidError
from pipeline.lerobot_io import reader
from pipeline.nn import export


def recorded_episodes(provenance: dict) -> list[tuple[str, tuple[str, ...]] | None]:
    """Each episode's identity as a recording: its name and the sha256 of the files it was read from, from
    ingest's provenance (an aligned dataset's, through its `source_provenance`): the same run whether it is
    evaluated aligned or not. None for an episode that names no source file (a dataset written by other
    means: its name alone, `episode_000`, says nothing about which run it is)."""
    while isinstance(provenance.get("source_provenance"), dict):
        provenance = provenance["source_provenance"]
    hashes = provenance.get("sources") or {}
    identities = []
    for episode in provenance.get("episodes", []):
        sources = tuple(sorted(str(hashes.get(s, s)) for s in episode.get("sources") or []))
        identities.append((str(episode.get("name")), sources) if sources else None)
    return identities


def seen_episodes(
    config: dict,
    dataset_dir: Path,
    provenance: dict,
    chosen: list[int],
    dataset_sha256: Callable[[], str] | None = None,
) -> dict | None:
    """Which of the `chosen` episodes the model trained or validated on: the dataset its config names (the
    same sha256 over its files), or, where that dataset is still at its recorded path, any dataset made from
    the same recorded runs (the same episode names and source files: the unaligned ingest of an aligned
    training set). By episode, the training and validation episodes count; a blocks or frame-random split
    trained on part of every episode, so all of them do. None where nothing overlaps. `dataset_sha256`: the
    dataset's hash where the caller has it (hashing reads every file: several models on one dataset hash it
    once)."""
    trained = config.get("dataset") or {}
    split = config.get("split") or {}
    if split.get("scheme") == "episode":
        fitted = set(split["episodes"].get("train", [])) | set(split["episodes"].get("val", []))
        why = "its training or validation episodes"
    else:
        fitted = None  # every episode
        why = f"a {split.get('scheme', 'unknown')} split trains on part of every episode"
    sha256 = dataset_sha256 or (lambda: export.dataset_hash(dataset_dir))
    if trained.get("sha256") and sha256() == trained["sha256"]:
        mapped = {e: e for e in chosen}
        how = "the dataset it was trained on (the same sha256 as its config.json's dataset)"
    else:
        trained_dir = Path(trained.get("path", ""))
        if not trained.get("path") or not (trained_dir / "meta").is_dir():
            return None
        try:
            trained_runs = recorded_episodes(reader.provenance(trained_dir))
        except FlexidError:
            return None
        runs = recorded_episodes(provenance)
        mapped = {
            e: trained_runs.index(runs[e])
            for e in chosen
            if e < len(runs) and runs[e] is not None and runs[e] in trained_runs
        }
        how = f"made from the recordings of its training dataset {trained_dir} (same episodes, same source files)"
    overlap = [e for e in chosen if e in mapped and (fitted is None or mapped[e] in fitted)]
    if not overlap:
        return None
    return {"episodes": overlap, "dataset": how, "why": why}
