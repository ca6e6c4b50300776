"""An existing LeRobot v3 dataset (someone else's recording) as an input: each of its episodes becomes one
of ours, its features mapped by name.

lerobot's own `LeRobotDataset` is tried first. It refuses a dataset whose videos were not shipped (it then
looks for the Hub, which is offline here), so on that refusal the tabular data are read through lerobot's
`LeRobotDatasetMetadata` and the parquet files it names, and the video features are left out, with a note.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.lerobot_io.writer import offline_environment
from pipeline.params import StreamSpec
from pipeline.sources.stream import Stream


def _metadata(root: Path):
    offline_environment()  # before lerobot (and huggingface_hub) are imported: they read it then
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    if not (root / "meta" / "info.json").is_file():
        raise IngestError(f"{root}: not a LeRobot dataset (meta/info.json missing)")
    try:
        return LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    except Exception as error:
        raise IngestError(f"{root}: LeRobot metadata unreadable: {type(error).__name__}: {error}") from None


def _table(root: Path, meta) -> tuple[dict[str, np.ndarray], str]:
    """All frames as numpy columns, through lerobot when it opens the dataset, else the parquet files."""
    offline_environment()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        dataset = LeRobotDataset(f"local/{root.name}", root=root, download_videos=False)
        table = dataset.hf_dataset.with_format("numpy")
        return {name: np.asarray(table[name]) for name in table.column_names}, "LeRobotDataset"
    except Exception as error:  # missing videos: lerobot then tries the Hub and fails offline
        reason = f"{type(error).__name__}: {str(error).splitlines()[0][:160]}"
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise IngestError(f"{root}: no data/chunk-*/file-*.parquet files")
    try:
        tables = [pq.read_table(f) for f in files]
    except Exception as error:
        raise IngestError(f"{root}: parquet data unreadable (truncated or corrupt?): {error}") from None
    columns: dict[str, np.ndarray] = {}
    for name in tables[0].column_names:
        parts = [t.column(name).to_pylist() for t in tables]
        columns[name] = np.asarray([row for part in parts for row in part])
    return columns, f"parquet files via LeRobotDatasetMetadata (LeRobotDataset refused: {reason})"


def read_all(specs: list[StreamSpec], root: Path) -> tuple[list[str], list[list[Stream]], list[str]]:
    """Episodes of a LeRobot dataset as lists of streams, one per spec; returns (names, streams, notes)."""
    meta = _metadata(root)
    columns, how = _table(root, meta)
    notes = [f"read through {how}"]
    videos = [k for k, v in meta.features.items() if v.get("dtype") == "video"]
    if videos:
        notes.append(f"video features not ingested: {videos}")
    for key in ("episode_index", "timestamp"):
        if key not in columns:
            raise IngestError(f"{root}: data have no {key!r} column")
    episode_index = columns["episode_index"].astype(int).ravel()
    timestamp = columns["timestamp"].astype(float).ravel()
    names, episodes = [], []
    for episode in np.unique(episode_index):
        rows = episode_index == episode
        streams = []
        for spec in specs:
            if spec.field not in columns:
                raise IngestError(
                    f"{root}: feature {spec.field!r} not in the dataset; it has {sorted(columns)}"
                )
            values = np.asarray(columns[spec.field][rows], dtype=float)
            values = values.reshape(len(values), -1)
            channel_names = spec.names or (meta.features[spec.field].get("names") or [])
            if not isinstance(channel_names, list) or len(channel_names) != values.shape[1]:
                channel_names = [f"{spec.field}[{i}]" for i in range(values.shape[1])]
            streams.append(
                Stream(
                    spec.feature,
                    str(root),
                    f"episode {episode} {spec.field}",
                    timestamp[rows],
                    values,
                    list(channel_names),
                    spec.unit,
                )
            )
        names.append(f"episode_{int(episode):03d}")
        episodes.append(streams)
    return names, episodes, notes


def inspect(root: Path) -> list[str]:
    meta = _metadata(root)
    lines = [
        f"{root}: LeRobot dataset {meta.info.get('codebase_version')}, {meta.total_episodes} episodes, "
        f"{meta.total_frames} frames at {meta.fps} fps, robot {meta.robot_type}"
    ]
    for name, feature in meta.features.items():
        lines.append(
            f"  {name:<32} {feature.get('dtype'):<8} {tuple(feature.get('shape', ()))}  {feature.get('names')}"
        )
    return lines
