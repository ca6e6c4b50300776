"""The lerobot write fed whole episodes (`save_episode(episode_data=...)`, the task index looked up once)
writes the same bytes as lerobot fed frame by frame through `add_frame`."""

from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import pytest

from pipeline.lerobot_io import writer


def _episodes() -> list[writer.Episode]:
    rng = np.random.default_rng(7)
    episodes = []
    for k, n in enumerate((37, 52, 41)):
        valid = rng.random((n, 1)) > 0.1
        frames = {
            "action": rng.normal(size=(n, 3)).astype(np.float32),
            "observation.state": rng.normal(size=(n, 3)).astype(np.float32) + k,
            "observation.state_valid": valid,
        }
        episodes.append(writer.Episode(f"episode_{k}", frames))
    return episodes


FEATURES = {
    "action": writer.float_feature(["j1", "j2", "j3"]),
    "observation.state": writer.float_feature(["j1", "j2", "j3"]),
    "observation.state_valid": writer.valid_feature(),
}


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def test_whole_episodes_write_the_same_bytes_as_frame_by_frame(tmp_path):
    roots = {}
    for whole in (True, False):
        root = tmp_path / f"whole_{whole}"
        written = writer.write(
            root, "flexid/test", 50.0, FEATURES, _episodes(), "move", "flexarm", {}, whole_episodes=whole
        )
        assert (written["frames"], written["episodes"]) == (130, 3)
        roots[whole] = root
    files = _files(roots[True])
    assert files == _files(roots[False]) and any(f.suffix == ".parquet" for f in files)
    differ = [str(f) for f in files if not filecmp.cmp(roots[True] / f, roots[False] / f, shallow=False)]
    assert differ == []


def test_a_wrong_dtype_is_refused_before_lerobot_sees_it(tmp_path):
    episode = _episodes()[0]
    episode.frames["action"] = episode.frames["action"].astype(np.float64)
    with pytest.raises(ValueError, match="episode_0 action: float64"):
        writer.write(tmp_path / "ds", "flexid/test", 50.0, FEATURES, [episode], "move", "flexarm", {})
