"""An existing LeRobot v3 dataset (someone else's recording) as an input: each of its episodes becomes one
of ours, its features mapped by name.

lerobot's own `LeRobotDataset` is tried first. It refuses a dataset whose videos were not shipped (it then
looks for the Hub, which is offline here), so on that refusal the tabular data are read through lerobot's
`LeRobotDatasetMetadata` and the parquet files it names, and the video features are left out, with a note.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.lerobot_io.writer import offline_environment
from pipeline.params import StreamSpec
from pipeline.sources.stream import Stream

V21 = "v2.1"


def dataset_root(path: Path) -> Path:
    """The LeRobot dataset a path belongs to: the folder itself, or the nearest folder above a file of it
    (`data/chunk-000/file-000.parquet`, `meta/info.json`) that holds `meta/info.json`."""
    path = Path(path)
    for candidate in [path, *path.parents] if path.is_dir() else list(path.parents):
        if (candidate / "meta" / "info.json").is_file():
            return candidate
    raise IngestError(f"{path}: not inside a LeRobot dataset (no meta/info.json in it or above it)")


def _info(root: Path) -> dict:
    try:
        return json.loads((root / "meta" / "info.json").read_text())
    except (OSError, ValueError) as error:
        raise IngestError(f"{root / 'meta' / 'info.json'}: unreadable: {error}") from None


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise IngestError(
            f"{path}: missing (a LeRobot v2.1 dataset lists its episodes, tasks and stats here)"
        )
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except ValueError as error:
        raise IngestError(f"{path}: not JSON lines: {error}") from None


def convert_v21(root: Path, work: Path) -> tuple[Path, list[int], list[str]]:
    """A LeRobot v2.1 dataset as v3.0, converted offline by lerobot's own converter
    (`lerobot.datasets.v30.convert_dataset_v21_to_v30.convert_dataset`, `root=` given and no push) on a copy
    under `work`: the source is never touched (the converter works in place and moves folders).

    The copy holds the episodes whose parquet file is present, renumbered 0..k-1 (the converter numbers the
    files it finds and refuses a partial copy, "Number of episodes is not the same"), and no video features
    (ingest does not read a LeRobot source's videos; missing videos would make the converter fail too).
    Returns (the converted folder, the original index of each episode, notes).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    offline_environment()  # the converter's module imports huggingface_hub, which reads it then
    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset

    info = _info(root)
    episodes = _jsonl(root / "meta" / "episodes.jsonl")
    stats = {e["episode_index"]: e for e in _jsonl(root / "meta" / "episodes_stats.jsonl")}
    chunk_size = int(info.get("chunks_size", 1000))
    template = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")

    def data_file(base: Path, index: int) -> Path:
        return base / template.format(episode_chunk=index // chunk_size, episode_index=index)

    listed = sorted(int(e["episode_index"]) for e in episodes)
    present = [i for i in listed if data_file(root, i).is_file()]
    notes = []
    if not present:
        raise IngestError(
            f"{root}: LeRobot v2.1 dataset with none of its {len(listed)} episodes' data files "
            f"(expected e.g. {data_file(root, listed[0]) if listed else template})"
        )
    if len(present) < len(listed):
        missing = sorted(set(listed) - set(present))
        shown = ", ".join(map(str, missing[:10])) + (", ..." if len(missing) > 10 else "")
        notes.append(
            f"partial copy: {len(present)} of {len(listed)} episodes present; converted those "
            f"({', '.join(map(str, present[:10]))}{', ...' if len(present) > 10 else ''}); missing: {shown}"
        )
    no_stats = [i for i in present if i not in stats]
    if no_stats:
        raise IngestError(
            f"{root / 'meta' / 'episodes_stats.jsonl'}: no stats for episode(s) {no_stats[:10]} "
            "(lerobot's converter needs each episode's stats)"
        )
    name = root.name
    copy = work / "local" / name
    (copy / "meta").mkdir(parents=True)
    videos = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    if videos:
        notes.append(f"video features not converted (ingest does not read them): {videos}")
    by_index = {int(e["episode_index"]): e for e in episodes}
    frames = 0
    new_episodes, new_stats = [], []
    for new, old in enumerate(present):
        table = pq.read_table(data_file(root, old))
        n = table.num_rows
        for column, values in (("episode_index", [new] * n), ("index", list(range(frames, frames + n)))):
            if column in table.column_names:
                position = table.column_names.index(column)
                table = table.set_column(
                    position, column, pa.array(values, type=table.schema.field(column).type)
                )
        target = data_file(copy, new)
        target.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, target)
        frames += n
        entry = {**by_index[old], "episode_index": new}
        entry["length"] = n
        new_episodes.append(entry)
        new_stats.append(
            {"episode_index": new, "stats": {k: v for k, v in stats[old]["stats"].items() if k not in videos}}
        )
    info = {
        **info,
        "features": {k: f for k, f in info["features"].items() if k not in videos},
        "total_episodes": len(present),
        "total_frames": frames,
        "total_videos": 0,
        "total_chunks": (len(present) - 1) // chunk_size + 1,
        "video_path": None,
        "splits": {"train": f"0:{len(present)}"},
    }
    (copy / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    for file, rows in (("episodes.jsonl", new_episodes), ("episodes_stats.jsonl", new_stats)):
        (copy / "meta" / file).write_text("".join(json.dumps(r) + "\n" for r in rows))
    _jsonl(root / "meta" / "tasks.jsonl")  # refused here, with its path, if missing or not JSON lines
    shutil.copyfile(root / "meta" / "tasks.jsonl", copy / "meta" / "tasks.jsonl")
    try:
        convert_dataset(f"local/{name}", root=work, push_to_hub=False)
    except Exception as error:
        raise IngestError(
            f"{root}: lerobot's v2.1 → v3.0 converter failed: {type(error).__name__}: "
            f"{str(error).splitlines()[0][:300] if str(error) else ''}"
        ) from None
    notes.append(
        "converted from LeRobot v2.1 to v3.0 with lerobot's convert_dataset_v21_to_v30 (offline, on a copy)"
    )
    return copy, present, notes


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
    """Episodes of a LeRobot dataset as lists of streams, one per spec; returns (names, streams, notes).
    A v2.1 dataset is converted to v3.0 first (`convert_v21`, in a temporary folder)."""
    root = dataset_root(Path(root))
    if _info(root).get("codebase_version") == V21:
        with tempfile.TemporaryDirectory(prefix="flexid-v21-") as work:
            converted, original, notes = convert_v21(root, Path(work))
            names, episodes, more = _read_v3(specs, converted, source=root)
            names = [f"episode_{original[i]:03d}" for i in range(len(names))]
            return names, episodes, notes + more
    return _read_v3(specs, root, source=root)


def source_names(names) -> list[str]:
    """A LeRobot feature's channel names in any of the shapes datasets use: a list (v3.0), a dict of one
    list (`{"motors": [...]}`, common in v2.1 datasets), or a list of one list; [] where there are none."""
    if isinstance(names, dict):
        lists = [v for v in names.values() if isinstance(v, list)]
        names = [n for part in lists for n in part] if lists else None
    if isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):
        names = names[0]
    if not isinstance(names, list) or not all(isinstance(n, str | int | float) for n in names):
        return []
    return [str(n) for n in names]


def _read_v3(
    specs: list[StreamSpec], root: Path, source: Path
) -> tuple[list[str], list[list[Stream]], list[str]]:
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
            channel_names = spec.names or source_names(meta.features[spec.field].get("names"))
            if len(channel_names) != values.shape[1]:
                channel_names = [f"{spec.field}[{i}]" for i in range(values.shape[1])]
            streams.append(
                Stream(
                    spec.feature,
                    str(source),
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


def inspect(path: Path) -> list[str]:
    """A LeRobot dataset, from its folder or any file in it; a v2.1 dataset from its info.json and
    episodes.jsonl (lerobot 0.4 opens v3.0 only), with the episodes present and how ingest converts it."""
    root = dataset_root(Path(path))
    info = _info(root)
    if info.get("codebase_version") == V21:
        episodes = _jsonl(root / "meta" / "episodes.jsonl")
        chunk = int(info.get("chunks_size", 1000))
        template = info.get("data_path", "")
        present = [
            e
            for e in episodes
            if (
                root
                / template.format(episode_chunk=e["episode_index"] // chunk, episode_index=e["episode_index"])
            ).is_file()
        ]
        lines = [
            f"{root}: LeRobot dataset v2.1, {info.get('total_episodes')} episodes ({len(present)} present here), "
            f"{info.get('total_frames')} frames at {info.get('fps')} fps, robot {info.get('robot_type')}",
            "  ingest converts it to v3.0 offline with lerobot's own converter (on a copy; the episodes present)",
        ]
        for name, feature in info.get("features", {}).items():
            lines.append(
                f"  {name:<32} {feature.get('dtype'):<8} {tuple(feature.get('shape', ()))}  {feature.get('names')}"
            )
        return lines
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
