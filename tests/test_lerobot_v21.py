"""A LeRobot v2.1 dataset as an ingest source: converted offline by lerobot's own converter on a copy, a
partial copy with the episodes present, the source left untouched; a dataset with no data refused."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from pipeline.errors import IngestError
from pipeline.lerobot_io import reader
from pipeline.stages import ingest
from tests.ingest_helpers import ingest_params
from tests.lerobot_v21 import FPS, JOINTS, episode_signals, write_v21


def _streams(root) -> list[dict]:
    return [
        {"feature": "action", "file": str(root), "format": "lerobot", "field": "action"},
        {
            "feature": "observation.state",
            "file": str(root),
            "format": "lerobot",
            "field": "observation.state",
        },
    ]


def _tree(root) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _ingest(default_raw, tmp_path, root, file=None):
    params = ingest_params(default_raw, _streams(file or root), fps=FPS)
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    return metrics, reader.open_dataset(tmp_path / "ds")


def test_partial_v21_copy_is_converted_with_the_episodes_present(default_raw, tmp_path):
    lengths = [60, 75, 50, 40]
    root = write_v21(tmp_path / "src" / "so101_v21", lengths, present=[1, 3])
    before = _tree(root)
    metrics, dataset = _ingest(default_raw, tmp_path, root)
    assert _tree(root) == before  # the converter works in place: it ran on a copy
    assert list(metrics["per_episode"]) == ["episode_001", "episode_003"]  # the source's episode indices
    assert dataset.num_episodes == 2 and len(dataset) == lengths[1] + lengths[3]
    assert dataset.features["observation.state"]["names"] == JOINTS
    cols = reader.columns(dataset, ["action", "observation.state"])
    for part, source in zip(reader.episode_slices(dataset), (1, 3), strict=True):
        action, state = episode_signals(source, lengths[source])
        # same rate: every frame as it was, to the float32 timestamps' rounding (~1e-7 s at ~25 units/s), far
        # below one frame's change (~0.8) or a neighbouring episode's values
        np.testing.assert_allclose(cols["action"][part], action, atol=1e-4)
        np.testing.assert_allclose(cols["observation.state"][part], state, atol=1e-4)
    notes = json.loads((tmp_path / "ds" / "meta" / "flexid.json").read_text())["notes"]
    assert any("partial copy: 2 of 4 episodes present" in n and "missing: 0, 2" in n for n in notes)
    assert any("convert_dataset_v21_to_v30" in n for n in notes)


def test_complete_v21_dataset(default_raw, tmp_path):
    lengths = [45, 30]
    root = write_v21(tmp_path / "src" / "full", lengths)
    metrics, dataset = _ingest(
        default_raw, tmp_path, root, file=root / "meta" / "info.json"
    )  # any of its files
    assert list(metrics["per_episode"]) == ["episode_000", "episode_001"]
    assert len(dataset) == sum(lengths)
    notes = json.loads((tmp_path / "ds" / "meta" / "flexid.json").read_text())["notes"]
    assert not any("partial copy" in n for n in notes)


def test_v21_without_any_data_file_is_refused(default_raw, tmp_path):
    root = write_v21(tmp_path / "src" / "empty", [20, 20], present=[])
    with pytest.raises(IngestError, match=r"LeRobot v2.1 dataset with none of its 2 episodes' data files"):
        _ingest(default_raw, tmp_path, root)
    assert not (tmp_path / "ds").exists()


def test_v21_without_episode_stats_is_refused(default_raw, tmp_path):
    root = write_v21(tmp_path / "src" / "nostats", [20, 20])
    (root / "meta" / "episodes_stats.jsonl").unlink()
    with pytest.raises(IngestError, match=r"episodes_stats.jsonl: missing"):
        _ingest(default_raw, tmp_path, root)
