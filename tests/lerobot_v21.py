"""A small LeRobot v2.1 dataset written by hand from the v2.1 layout (meta/info.json with codebase_version
v2.1, meta/episodes.jsonl, meta/tasks.jsonl, meta/episodes_stats.jsonl, one parquet file per episode under
data/chunk-000/), so the conversion test needs no committed binary and no Hub."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

JOINTS = ["shoulder.pos", "elbow.pos"]
FPS = 30


def episode_signals(index: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The leader's command and the follower's state: the follower trails by 3 frames (0.1 s at 30 fps)."""
    k = np.arange(frames + 3)
    leader = np.stack(
        [np.sin(2 * np.pi * (0.3 + 0.05 * index) * k / FPS + j) * (10 + j) for j in range(len(JOINTS))],
        axis=1,
    )
    return leader[3:].astype(np.float32), leader[:-3].astype(np.float32)


def _stats(values: np.ndarray) -> dict:
    return {
        "min": values.min(axis=0).tolist(),
        "max": values.max(axis=0).tolist(),
        "mean": values.mean(axis=0).tolist(),
        "std": values.std(axis=0).tolist(),
        "count": [len(values)],
    }


def write_v21(root: Path, lengths: list[int], present: list[int] | None = None, names: object = None) -> Path:
    """A v2.1 dataset of len(lengths) episodes; only the episodes in `present` get their parquet file (a
    partial copy), all are listed in the metadata. `names`: the vectors' channel names as info.json holds
    them (default the list JOINTS; many v2.1 datasets write `{"motors": [...]}`)."""
    present = list(range(len(lengths))) if present is None else present
    (root / "meta").mkdir(parents=True)
    vector = {"dtype": "float32", "shape": [len(JOINTS)], "names": JOINTS if names is None else names}
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    info = {
        "codebase_version": "v2.1",
        "robot_type": "so101_follower",
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": 1,
        "total_videos": 0,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None,
        "features": {
            "action": vector,
            "observation.state": vector,
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": scalar,
            "episode_index": scalar,
            "index": scalar,
            "task_index": scalar,
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "tasks.jsonl").write_text(
        json.dumps({"task_index": 0, "task": "follow the leader"}) + "\n"
    )
    episodes, stats = [], []
    start = 0
    for index, frames in enumerate(lengths):
        action, state = episode_signals(index, frames)
        timestamp = (np.arange(frames) / FPS).astype(np.float32)
        episodes.append({"episode_index": index, "tasks": ["follow the leader"], "length": frames})
        columns = {"action": action, "observation.state": state}
        ints = {
            "frame_index": np.arange(frames),
            "episode_index": np.full(frames, index),
            "index": np.arange(start, start + frames),
            "task_index": np.zeros(frames, dtype=int),
        }
        stats.append(
            {
                "episode_index": index,
                "stats": {
                    **{k: _stats(v) for k, v in columns.items()},
                    "timestamp": _stats(timestamp[:, None]),
                    **{k: _stats(v[:, None].astype(float)) for k, v in ints.items()},
                },
            }
        )
        if index in present:
            table = pa.table(
                {
                    **{k: pa.array(list(v), type=pa.list_(pa.float32())) for k, v in columns.items()},
                    "timestamp": pa.array(timestamp, type=pa.float32()),
                    **{k: pa.array(v, type=pa.int64()) for k, v in ints.items()},
                }
            )
            path = root / "data" / "chunk-000" / f"episode_{index:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
        start += frames
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats))
    return root
