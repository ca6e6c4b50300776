"""Write a LeRobot v3 dataset with lerobot's own API: `LeRobotDataset.create`, `add_frame`,
`save_episode`, `finalize`, plus flexid's provenance in `meta/flexid.json`. The dataset is built in a
temporary folder and renamed into place only when complete."""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.fsutil import atomic_new_dir

PROVENANCE_FILE = "flexid.json"
# write()'s default for `whole_episodes` (pipeline/bench/ingest.py measures ingest with it off, as it ran before)
WHOLE_EPISODES = True


@dataclass
class Episode:
    """One episode's frames: feature name → array of (n_frames, ...) in the feature's dtype."""

    name: str
    frames: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(next(iter(self.frames.values())))


def offline_environment(network: bool = False) -> None:
    """lerobot and huggingface_hub read HF_HUB_OFFLINE when they are imported: set it (and a writable HF_HOME)
    before that. Offline is forced, not defaulted: no stage but publish (`network=True`) may reach the
    network, whatever the environment says."""
    if not network:
        os.environ["HF_HUB_OFFLINE"] = "1"
        os.environ["HF_DATASETS_OFFLINE"] = "1"
    os.environ.setdefault("HF_HOME", str(Path.home() / ".cache" / "flexid" / "hf-home"))


@contextlib.contextmanager
def _no_image_embedding(features: dict[str, dict]) -> Iterator[None]:
    """lerobot 0.4.4's save_episode embeds image bytes into the episode's table with datasets'
    `map(embed_table_storage, batched=False)`: one Python call per frame (about 1 ms here, nine tenths of
    ingest's write time, linear in the frames) even for a dataset with no image feature, where the table it
    returns holds the same arrays under the same schema. For such a dataset (flexid's: floats, flags, and
    videos, which lerobot encodes apart) the call is skipped while this writer runs; a dataset with an image
    feature goes through lerobot's own path. The written files are the same bytes (checked on the default
    dataset: `dvc repro ingest` leaves datasets/flexarm's hash as it was)."""
    if any(f["dtype"] == "image" for f in features.values()):
        yield
        return
    from lerobot.datasets import lerobot_dataset

    original = lerobot_dataset.embed_images
    lerobot_dataset.embed_images = lambda dataset: dataset
    try:
        yield
    finally:
        lerobot_dataset.embed_images = original


def _episode_buffer(dataset, episode: Episode, task: str, features: dict[str, dict]) -> dict:
    """The episode buffer `add_frame` would have built, from the episode's arrays at once.

    Profiled on the default dataset (10 episodes, 10,229 frames), `add_frame` costs 16 % of lerobot's write:
    per frame it validates each feature's dtype and shape, appends each feature's row to a list, and derives
    the frame index and timestamp, lists that `save_episode` then stacks. Stacking the whole arrays gives
    the same arrays (the same dtypes: int64 frame indices, float64 `frame_index / fps` timestamps, the
    features' own dtypes), so lerobot writes the same bytes; the dtype and shape checks are made once per
    feature here instead."""
    n = len(episode)
    buffer = dataset.create_episode_buffer()
    if set(episode.frames) != set(features):
        raise ValueError(
            f"episode {episode.name}: features {sorted(episode.frames)}, dataset {sorted(features)}"
        )
    for name, values in episode.frames.items():
        wanted = np.dtype(features[name]["dtype"]), (n, *features[name]["shape"])
        if (values.dtype, values.shape) != wanted:
            raise ValueError(
                f"episode {episode.name} {name}: {values.dtype} {values.shape}, expected {wanted}"
            )
        buffer[name] = values
    frame_index = np.arange(n)
    buffer.update(size=n, task=[task] * n, frame_index=frame_index, timestamp=frame_index / dataset.fps)
    return buffer


def _memoised_task_index(meta) -> None:
    """lerobot's `save_episode` looks its task index up once per frame, in pandas (`tasks.loc[task]`, 0.15 ms
    each: a third of its write time on the default dataset), always the same task. A task's index never
    changes once given (`save_episode_tasks` only appends), so the answer is kept per task for this
    dataset object; a task not yet given one is looked up again."""
    lookup, known = meta.get_task_index, {}

    def get_task_index(task: str) -> int | None:
        if task not in known:
            index = lookup(task)
            if index is None:
                return None
            known[task] = index
        return known[task]

    meta.get_task_index = get_task_index


def write(
    root: Path,
    repo_id: str,
    fps: float,
    features: dict[str, dict],
    episodes: Iterable[Episode],
    task: str,
    robot_type: str,
    provenance: dict,
    progress=None,
    whole_episodes: bool | None = None,
) -> dict:
    """Write every episode; returns {'frames', 'episodes', 'write_s'}.

    `whole_episodes`: hand lerobot each episode's arrays at once (`save_episode(episode_data=...)`, see
    `_episode_buffer`) rather than frame by frame through `add_frame`; a dataset with image or video
    features always goes frame by frame (lerobot writes their frames as files as they come). None: the
    module's WHOLE_EPISODES."""
    offline_environment()
    whole_episodes = WHOLE_EPISODES if whole_episodes is None else whole_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import datasets

    datasets.disable_progress_bars()
    use_videos = any(f["dtype"] == "video" for f in features.values())
    frames_written = 0
    count = 0
    start = time.perf_counter()
    # the stage that writes (provenance's "flexid <version> <stage>") names the output's marker
    stage = str(provenance.get("created_by", "")).split()[-1] if provenance.get("created_by") else None
    with atomic_new_dir(root, stage) as tmp, _no_image_embedding(features):
        dataset = LeRobotDataset.create(
            repo_id, fps, features, root=tmp, robot_type=robot_type, use_videos=use_videos
        )
        whole = (
            whole_episodes and not use_videos and not any(f["dtype"] == "image" for f in features.values())
        )
        if whole:
            _memoised_task_index(dataset.meta)
        for episode in episodes:
            n = len(episode)
            if whole:
                dataset.save_episode(episode_data=_episode_buffer(dataset, episode, task, features))
            else:
                for i in range(n):
                    frame = {name: values[i] for name, values in episode.frames.items()}
                    frame["task"] = task
                    dataset.add_frame(frame)
                dataset.save_episode()
            frames_written += n
            count += 1
            if progress is not None:
                progress(episode.name, n)
        dataset.finalize()
        (tmp / "meta" / PROVENANCE_FILE).write_text(json.dumps(provenance, indent=2) + "\n")
    return {"frames": frames_written, "episodes": count, "write_s": time.perf_counter() - start}


def float_feature(names: list[str]) -> dict:
    return {"dtype": "float32", "shape": (len(names),), "names": list(names)}


def valid_feature() -> dict:
    return {"dtype": "bool", "shape": (1,), "names": None}


def video_feature(height: int, width: int) -> dict:
    return {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channels"]}


# columns lerobot adds to every dataset itself
LEROBOT_DEFAULTS = frozenset({"timestamp", "frame_index", "episode_index", "index", "task_index"})
