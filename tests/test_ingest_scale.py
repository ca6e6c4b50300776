"""Ingest at scale: the same dataset with 1 and 2 Ray workers, a long log cut into segments giving the frames
the whole log gives, bad input inside a Ray task told as serially, a truncated MCAP refused either way.

The logs are the scale bench's synthetic rig logs (pipeline/bench/scale_ingest.py), a few seconds long."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.bench import scale_ingest
from pipeline.errors import IngestError, ParamsError
from pipeline.ingestion import items as ingest_items
from pipeline.params import parse_params
from pipeline.sim import rawlog
from pipeline.stages import ingest

FPS = 100
STRAIN_RATE_HZ = scale_ingest.RATES_HZ[rawlog.TOPIC_STRAIN]


def _params(episodes_dir: Path, segment_s: float | None = None):
    raw = {"seed": 0, "ingest": {"episodes_dir": str(episodes_dir), "segment_s": segment_s}}
    raw["ingest"]["streams"] = scale_ingest.streams()
    return parse_params(raw, "test params")


def _log(root: Path, name: str, duration_s: float, **options) -> Path:
    (root / name).mkdir(parents=True)
    scale_ingest.write_long_log(root / name / "rig.mcap", duration_s=duration_s, **options)
    return root / name / "rig.mcap"


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _frames(root: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet"))])


def test_one_and_two_workers_write_the_same_bytes(tmp_path, ray_two_workers):
    raw = tmp_path / "raw"
    _log(raw, "run_a", 22.0, phase=0.0)
    _log(raw, "run_b", 22.0, phase=1.0)
    params = _params(raw, segment_s=10.0)  # two segments each: four Ray tasks
    serial = ingest.run(params, tmp_path / "serial", tmp_path / "serial.json")
    ingest.run(params, tmp_path / "ray", tmp_path / "ray.json", workers=ray_two_workers)
    assert serial["episodes"] == 4 and list(serial["per_episode"]) == [
        "run_a_0",
        "run_a_1",
        "run_b_0",
        "run_b_1",
    ]
    assert _files(tmp_path / "serial") == _files(tmp_path / "ray")
    assert (tmp_path / "serial.json").read_bytes() == (tmp_path / "ray.json").read_bytes()


def test_a_segmented_log_gives_the_whole_logs_frames(tmp_path):
    raw = tmp_path / "raw"
    _log(raw, "long", 40.0)
    whole = ingest.run(_params(raw), tmp_path / "whole", tmp_path / "whole.json")
    cut = ingest.run(_params(raw, segment_s=10.0), tmp_path / "cut", tmp_path / "cut.json")
    assert list(cut["per_episode"]) == ["long_0", "long_1", "long_2", "long_3"]
    assert [e["frames"] for e in cut["per_episode"].values()] == [1000] * 4
    assert cut["frames"] == whole["frames"] == 4000  # no frame lost or doubled at the edges
    assert cut["features"] == whole["features"]
    a, b = _frames(tmp_path / "whole"), _frames(tmp_path / "cut")
    # every stream at or below the frame rate is linearly interpolated from the same samples (each segment
    # reads SEGMENT_PAD_S of its neighbours): the same float32 bits
    for feature in ("action", "observation.state", "observation.torque", "observation.tip_position"):
        assert np.array_equal(np.stack(a[feature].to_numpy()), np.stack(b[feature].to_numpy())), feature
    # the 500 Hz strain is low-passed on a uniform grid at its own rate, which starts at each segment's first
    # sample: its nodes sit a fraction of a sample apart from the whole log's (the rate comes from float64
    # Unix times, resolved to 2.4e-7 s), and the filter's start-up transient has died within the pad. What is
    # left is the difference of two linear interpolations of the same smooth signal, twice (onto the uniform
    # grid, then onto the frames): at most 4 · dt²/8 · max|v''| for the generator's 0.29 Hz sine of strain
    # amplitude 1e-4 V · 4 / (2.1 · 2.0 V)
    amplitude = 1e-4 * 4 / (2.1 * 2.0)
    dt = 1.0 / STRAIN_RATE_HZ
    bound = 4 * dt**2 / 8 * amplitude * (2 * np.pi * 0.29) ** 2
    strain_a, strain_b = (
        np.stack(a["observation.strain"].to_numpy()),
        np.stack(b["observation.strain"].to_numpy()),
    )
    assert np.max(np.abs(strain_a - strain_b)) <= bound
    # and it is not the same as a shifted signal: one frame off would differ by the slope times 10 ms
    assert bound < 0.01 * amplitude * 2 * np.pi * 0.29 / 10


def test_segments_follow_the_logs_own_frame_grid(tmp_path):
    raw = tmp_path / "raw"
    _log(raw, "long", 40.0)
    items = ingest_items.plan(_params(raw, segment_s=15.0).ingest)
    # 40 s in 15 s segments: two of 1500 frames, the remaining 10 s in a third (last: 0.5 to 1.5 segments)
    assert [(i.name, i.first_frame, i.stop_frame) for i in items] == [
        ("long_0", 0, 1500),
        ("long_1", 1500, 3000),
        ("long_2", 3000, None),
    ]
    assert {i.origin_s for i in items} == {scale_ingest.START_TIME_UNIX_S}


@pytest.mark.parametrize(
    ("defect", "segment_s", "expected"),
    [
        ({"nan_at_s": 3.0}, None, "NaN or infinite values"),
        ({"topics": tuple(t for t in scale_ingest.RATES_HZ if t != rawlog.TOPIC_STRAIN)}, None, "not found"),
        ({"nan_at_s": 13.0}, 10.0, "NaN or infinite values"),
    ],
    ids=["nan", "missing-topic", "nan-in-a-segment"],
)
def test_bad_input_in_a_ray_task_reads_as_serially(tmp_path, ray_two_workers, defect, segment_s, expected):
    raw = tmp_path / "raw"
    _log(raw, "good", 21.0)
    bad = _log(raw, "bad", 21.0, **defect)
    params = _params(raw, segment_s)
    with pytest.raises(IngestError) as serial:
        ingest.run(params, tmp_path / "s", tmp_path / "s.json")
    with pytest.raises(IngestError) as in_ray:
        ingest.run(params, tmp_path / "r", tmp_path / "r.json", workers=ray_two_workers)
    assert str(in_ray.value) == str(serial.value)
    assert expected in str(serial.value) and str(bad) in str(serial.value)
    if segment_s is not None:  # the segment that holds it, and the time in the log
        assert str(serial.value).startswith("bad_1 (segment 1 of ")
        assert "t = 1767268813.0" in str(serial.value)
    assert not (tmp_path / "s").exists() and not (tmp_path / "r").exists()  # nothing half-written


@pytest.mark.parametrize("segment_s", [None, 10.0], ids=["whole", "segmented"])
def test_a_truncated_mcap_is_refused(tmp_path, segment_s):
    raw = tmp_path / "raw"
    path = _log(raw, "cut", 21.0)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # the recorder died: no summary, no index, no footer
    with pytest.raises(IngestError, match="truncated") as error:
        ingest.run(_params(raw, segment_s), tmp_path / "ds", tmp_path / "m.json")
    assert str(path) in str(error.value)
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("value", [5.0, -1.0, "long"])
def test_a_bad_segment_length_names_the_key(tmp_path, value):
    with pytest.raises(ParamsError, match=r"ingest\.segment_s"):
        _params(tmp_path, value)


def test_a_ros1_bag_cut_into_segments_gives_the_whole_bags_frames(tmp_path):
    """rosbags' time index on a real bag (TIAGo, 44 s at 50 Hz, header stamps beside log times): the segments'
    frames are the whole bag's, bit for bit (both streams are at the frame rate: interpolated, not filtered)."""
    from tests.ingest_helpers import REAL

    bag = "arm_jointstate.bag"
    streams = [
        {
            "feature": feature,
            "file": bag,
            "format": "ros",
            "topic": "/arm_right_controller/state",
            "field": field,
        }
        for feature, field in (("action", "desired.positions"), ("observation.state", "actual.positions"))
    ]
    section = {"fps": 50, "episodes_dir": str(REAL), "episodes": ["ros1_tiago"], "streams": streams}
    whole = ingest.run(parse_params({"ingest": section}), tmp_path / "whole", tmp_path / "w.json")
    cut = ingest.run(
        parse_params({"ingest": {**section, "segment_s": 10.0}}), tmp_path / "cut", tmp_path / "c.json"
    )
    assert list(cut["per_episode"]) == [f"ros1_tiago_{k}" for k in range(4)]
    assert cut["frames"] == whole["frames"]
    a, b = _frames(tmp_path / "whole"), _frames(tmp_path / "cut")
    for feature in ("action", "observation.state"):
        assert np.array_equal(np.stack(a[feature].to_numpy()), np.stack(b[feature].to_numpy())), feature
