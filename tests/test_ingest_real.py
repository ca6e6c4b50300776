"""Ingest each real recording in ../shared/data/real and check what came out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import IngestError
from pipeline.lerobot_io import reader
from pipeline.stages import ingest
from tests.ingest_helpers import (
    REAL,
    TIAGO_ARM,
    TIAGO_EPISODE,
    TIAGO_WRIST,
    ingest_params,
    real,
    tiago_stream,
)

pytestmark = pytest.mark.slow


def _run(default_raw, tmp_path, streams, **section):
    params = ingest_params(default_raw, streams, **section)
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    dataset = reader.open_dataset(tmp_path / "ds")
    return metrics, dataset


def test_tiago_ros1_arm_state(default_raw, tmp_path):
    bag = TIAGO_ARM["file"]
    streams = [
        tiago_stream("action", TIAGO_ARM, "desired.positions", unit="rad"),
        tiago_stream("observation.state", TIAGO_ARM, "actual.positions", unit="rad"),
    ]
    metrics, dataset = _run(default_raw, tmp_path, streams, fps=50, **TIAGO_EPISODE)
    assert dataset.num_episodes == 1 and dataset.fps == 50
    assert dataset.features["action"]["names"] == [f"arm_right_{i}_joint" for i in range(1, 8)]
    stream = metrics["per_episode"]["ros1_tiago"]["streams"]["observation.state"]
    assert stream["samples"] == 2206
    assert stream["native_rate_hz"] == pytest.approx(50.1, abs=0.5)
    # compare with the bag itself: frame k is start_time_s + k/fps on the header clock
    from rosbags.highlevel import AnyReader

    with AnyReader([real("ros1_tiago", bag)]) as bag_reader:
        rows = [
            (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, m.actual.positions)
            for m in (bag_reader.deserialize(raw, c.msgtype) for c, _, raw in bag_reader.messages())
        ]
    t_bag = np.array([r[0] for r in rows])
    q_bag = np.array([r[1] for r in rows])
    assert abs(len(dataset) - ((t_bag[-1] - t_bag[0]) * 50 + 1)) <= 1  # the header clock's span at 50 fps
    start = reader.provenance(tmp_path / "ds")["episodes"][0]["start_time_s"]
    state = reader.columns(dataset, ["observation.state"])["observation.state"]
    t_frames = start + np.arange(len(state)) / 50
    expected = np.stack([np.interp(t_frames, t_bag, q_bag[:, j]) for j in range(7)], axis=1)
    np.testing.assert_allclose(state, expected, atol=2e-6)  # float32 of the linear interpolation


def test_tiago_ros1_force_in_newtons(default_raw, tmp_path):
    streams = [
        tiago_stream("observation.force", TIAGO_WRIST, "wrench.force", unit="N", names=["fx", "fy", "fz"]),
        tiago_stream("observation.torque", TIAGO_WRIST, "wrench.torque", unit="N·m"),
    ]
    _metrics, dataset = _run(
        default_raw, tmp_path, streams, fps=50, reference="observation.force", **TIAGO_EPISODE
    )
    assert abs(len(dataset) - 576) <= 2  # 576 messages at 50 Hz, resampled at 50 fps
    assert dataset.features["observation.torque"]["names"] == [
        "wrench.torque.x",
        "wrench.torque.y",
        "wrench.torque.z",
    ]
    force = reader.columns(dataset, ["observation.force"])["observation.force"]
    assert 1.0 < np.abs(force).max() < 100.0  # newtons from a wrist sensor, quantised to 0.1 N in the bag


def test_tiago_empty_effort_is_refused(default_raw, tmp_path):
    streams = [tiago_stream("action", TIAGO_ARM, "actual.effort")]
    with pytest.raises(IngestError, match=r"arm_jointstate.bag.*'actual.effort' is empty"):
        _run(default_raw, tmp_path, streams, **TIAGO_EPISODE)
    assert not (tmp_path / "ds").exists()


def _ros2_bag(default_raw, tmp_path, bag: str, feature: str, topic: str, field: str, **section):
    """One field of a topic of a ROS 2 bag folder in ros2_fixtures, on the log clock, as the reference."""
    stream = {"feature": feature, "file": ".", "format": "ros", "topic": topic, "field": field, "time": "log"}
    return _run(
        default_raw,
        tmp_path,
        [stream],
        episodes_dir=str(REAL / "ros2_fixtures"),
        episodes=[bag],
        reference=feature,
        **section,
    )


def test_ros2_bag_mcap_storage(default_raw, tmp_path):
    metrics, dataset = _ros2_bag(
        # /rosout logs at 2 Hz: a gap bound above its period (ingest refuses one below it, issue 27 item 9)
        default_raw,
        tmp_path,
        "talker_mcap",
        "observation.level",
        "/rosout",
        "level",
        fps=10,
        max_gap_s=1.5,
    )
    entry = metrics["per_episode"]["talker_mcap"]["streams"]["observation.level"]
    assert entry["samples"] == 10
    assert 40 <= len(dataset) <= 46  # 4.5 s at 10 fps
    assert set(np.unique(reader.columns(dataset, ["observation.level"])["observation.level"])) == {
        20.0
    }  # INFO


def test_ros2_bag_sqlite3_storage_without_definitions_is_refused_clearly(default_raw, tmp_path):
    """The SQLite3 twin carries no message definitions, and rosbags' Log definitions do not match it."""
    from pipeline.sources import registry

    listing = "\n".join(registry.inspect(REAL / "ros2_fixtures" / "talker_sqlite3"))
    assert "/rosout" in listing and "rcl_interfaces/msg/Log" in listing and "20 messages" in listing
    with pytest.raises(
        IngestError, match=r"talker_sqlite3 /rosout: cannot decode rcl_interfaces/msg/Log.*typestore"
    ):
        _ros2_bag(default_raw, tmp_path, "talker_sqlite3", "observation.level", "/rosout", "level", fps=10)
    assert not (tmp_path / "ds").exists()


def test_ros2_string_topic_is_refused_as_not_numbers(default_raw, tmp_path):
    with pytest.raises(IngestError, match=r"talker_mcap /topic: field 'data' is a str, not numbers"):
        _ros2_bag(default_raw, tmp_path, "talker_mcap", "observation.text", "/topic", "data")


def test_motive_take_with_time_gaps_is_marked_invalid(default_raw, tmp_path):
    streams = [
        {
            "feature": "observation.tip_position",
            "file": "pathviewr_motive_example_data.csv",
            "format": "motive_csv",
            "rigid_body": "device02",
            "field": "position",
            "time_origin": "zero",
        }
    ]
    metrics, dataset = _run(
        default_raw,
        tmp_path,
        streams,
        fps=20,
        episodes_dir=str(REAL),
        episodes=["optitrack_motive"],
        reference="observation.tip_position",
        limits={"reach_m": 2.0},  # a flight arena's tracked device (2.6 m of travel), not the flexarm's tip
    )
    cols = reader.columns(dataset, ["observation.tip_position_valid", "timestamp"])
    valid = cols["observation.tip_position_valid"].ravel().astype(bool)
    # 934 rows cover 722.1–1051.0 s: at 20 fps that is ~6,578 frames, of which only the recorded ~9.3 s are valid
    assert len(valid) == pytest.approx((1051.0 - 722.1) * 20, abs=2)
    assert 150 <= valid.sum() <= 200
    entry = metrics["per_episode"]["optitrack_motive"]["streams"]["observation.tip_position"]
    assert len(entry["gaps"]) >= 2 and entry["invalid_frames"] == int((~valid).sum())
    assert entry["unit"] == "m"


def test_motive_occluded_frames_are_invalid(default_raw, tmp_path):
    streams = [
        {
            "feature": "observation.tip_position",
            "file": "feb-20_mixed-group_10-35_trunc.csv",
            "format": "motive_csv",
            "rigid_body": "dowel01",
            "field": "position",
        }
    ]
    metrics, dataset = _run(
        default_raw,
        tmp_path,
        streams,
        fps=100,
        episodes_dir=str(REAL),
        episodes=["optitrack_motive"],
        reference="observation.tip_position",
    )
    valid = reader.columns(dataset, ["observation.tip_position_valid"])[
        "observation.tip_position_valid"
    ].ravel()
    blank_rows = 74
    assert len(valid) + 1 >= 100 - blank_rows  # the span between the first and last visible frames
    entry = metrics["per_episode"]["optitrack_motive"]["streams"]["observation.tip_position"]
    assert entry["samples"] == 100 - blank_rows
    assert entry["invalid_frames"] == int((~valid.astype(bool)).sum()) > 0


def test_kuka_mat_degrees_to_radians(default_raw, tmp_path):
    mat = "recorded_FF_A_08ms.mat"
    common = {"file": mat, "format": "mat", "time": "rec.time_cont", "transpose": True, "unit": "deg"}
    streams = [
        {"feature": "action", "field": "rec.ref_pos_deg", **common},
        {"feature": "observation.state", "field": "rec.act_pos_mot_deg", **common},
        {"feature": "observation.link_angle", "field": "rec.act_pos_se_deg", **common},
        {"feature": "observation.torque", **{**common, "unit": "N·m"}, "field": "rec.act_torque_abs_nm"},
    ]
    metrics, dataset = _run(
        default_raw, tmp_path, streams, fps=100, episodes_dir=str(REAL), episodes=["kuka_kr300"]
    )
    assert len(dataset) == 1001  # 10 s of a 250 Hz log at 100 fps
    entry = metrics["per_episode"]["kuka_kr300"]["streams"]["observation.link_angle"]
    assert entry["native_rate_hz"] == pytest.approx(250.0)
    assert entry["method"].startswith("Butterworth low-pass")
    import scipy.io

    raw = scipy.io.loadmat(str(real("kuka_kr300", mat)), squeeze_me=True, struct_as_record=False)["rec"]
    link = reader.columns(dataset, ["observation.link_angle"])["observation.link_angle"]
    np.testing.assert_allclose(
        np.abs(link).max(axis=0), np.deg2rad(np.abs(raw.act_pos_se_deg).max(axis=1)), rtol=0.02
    )


def test_so101_lerobot_dataset_without_videos(default_raw, tmp_path):
    root = str(real("lerobot_v30_so101"))
    streams = [
        {"feature": "action", "file": root, "format": "lerobot", "field": "action"},
        {"feature": "observation.state", "file": root, "format": "lerobot", "field": "observation.state"},
    ]
    metrics, dataset = _run(default_raw, tmp_path, streams, fps=30)
    assert dataset.num_episodes == 4
    source = json.loads((real("lerobot_v30_so101") / "meta" / "info.json").read_text())
    assert len(dataset) == source["total_frames"]  # same rate: every frame kept, episode boundaries too
    lengths = [s.stop - s.start for s in reader.episode_slices(dataset)]
    import pyarrow.parquet as pq

    episodes = pq.read_table(real("lerobot_v30_so101", "meta", "episodes", "chunk-000", "file-000.parquet"))
    assert lengths == episodes.column("length").to_pylist()
    assert any("video features not ingested" in w for w in metrics["warnings"])
    assert dataset.features["observation.state"]["names"][0] == "shoulder_pan.pos"
