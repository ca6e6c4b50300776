"""The simulated rig's raw logs through ingest: a LeRobot v3 dataset that loads offline and matches its
sources within the resampling error, with provenance and metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.fsutil import round_significant, sha256_file
from pipeline.lerobot_io import reader
from pipeline.stages import ingest, simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory, smoke_params):
    root = tmp_path_factory.mktemp("ingest_sim")
    simulate.run(smoke_params, root / "raw", root / "simulate.json", root / "plots")
    # params.yaml gives ingest no tracker offset (align estimates it); this test hands ingest the true
    # offset (a test may read the truth) to check that ingest applies a declared one
    true_offset = -smoke_params.simulate.sensors.tracker_clock_offset_s
    streams = [
        s.model_copy(update={"clock_offset_s": true_offset}) if s.feature == "observation.tip_position" else s
        for s in smoke_params.ingest.streams
    ]
    params = smoke_params.model_copy(
        update={
            "ingest": smoke_params.ingest.model_copy(
                update={"episodes_dir": str(root / "raw"), "streams": streams}
            )
        }
    )
    metrics = ingest.run(params, root / "flexarm", root / "ingest.json")
    return root, params, metrics


def test_dataset_loads_offline_with_the_declared_features(sim_dataset):
    root, params, metrics = sim_dataset
    dataset = reader.open_dataset(root / "flexarm")
    assert dataset.fps == params.ingest.fps == 100
    assert dataset.num_episodes == 2
    assert dataset.features["observation.state"]["names"] == ["joint1", "joint2", "joint3"]
    assert dataset.features["observation.strain"]["names"][2] == "link1_bending_in_plane"
    assert dataset.features["observation.tip_position"]["dtype"] == "float32"
    frame = dataset[0]
    assert frame["task"] == params.ingest.task
    assert metrics["frames"] == len(dataset)
    assert json.loads((root / "ingest.json").read_text()) == round_significant(
        json.loads(json.dumps(metrics))
    )


def test_values_match_the_sources_within_the_resampling_error(sim_dataset, smoke_params):
    root, _params, _ = sim_dataset
    dataset = reader.open_dataset(root / "flexarm")
    provenance = reader.provenance(root / "flexarm")
    names = [
        "action",
        "observation.state",
        "observation.tip_position",
        "observation.tip_position_valid",
        "observation.strain",
        "observation.torque",
        "timestamp",
    ]
    cols = reader.columns(dataset, names)
    sensors = smoke_params.simulate.sensors
    count = 2 * np.pi / (sensors.encoder_pulses_per_rev * 100)
    for index, part in enumerate(reader.episode_slices(dataset)):
        episode = provenance["episodes"][index]
        truth = np.load(root / "raw" / episode["name"] / "ground_truth.npz")
        t = cols["timestamp"][part].ravel() + episode["start_after_reference_s"]

        def at(key, t=t, truth=truth):
            return np.stack([np.interp(t, truth["time_s"], c) for c in truth[key].T], axis=1)

        assert np.abs(cols["action"][part] - at("command_rad")).max() < 1e-5
        assert np.abs(cols["observation.state"][part] - at("motor_angle_rad")).max() <= 1.01 * count
        valid = cols["observation.tip_position_valid"][part].ravel().astype(bool)
        tip_error = cols["observation.tip_position"][part][valid] - at("tip_position_m")[valid]
        assert np.abs(tip_error).max() < 6 * sensors.tracker_noise_m
        assert np.abs(cols["observation.strain"][part] - at("strain")).max() < 3 * sensors.strain_noise
        assert np.abs(cols["observation.torque"][part] - at("motor_torque_nm")).max() < 0.02


def test_tracker_clock_offset_matters(sim_dataset, smoke_raw, tmp_path):
    """With the tracker's offset left out, the tracked tip disagrees measurably more with the truth."""
    root, params, _ = sim_dataset
    streams = [
        s.model_copy(update={"clock_offset_s": 0.0}) if s.feature == "observation.tip_position" else s
        for s in params.ingest.streams
    ]
    wrong = params.model_copy(update={"ingest": params.ingest.model_copy(update={"streams": streams})})
    ingest.run(wrong, tmp_path / "ds", tmp_path / "m.json")

    def tip_error(path):
        dataset = reader.open_dataset(path)
        prov = reader.provenance(path)
        cols = reader.columns(
            dataset, ["observation.tip_position", "observation.tip_position_valid", "timestamp"]
        )
        part = reader.episode_slices(dataset)[0]
        truth = np.load(root / "raw" / prov["episodes"][0]["name"] / "ground_truth.npz")
        t = cols["timestamp"][part].ravel() + prov["episodes"][0]["start_after_reference_s"]
        valid = cols["observation.tip_position_valid"][part].ravel().astype(bool)
        expected = np.stack([np.interp(t, truth["time_s"], c) for c in truth["tip_position_m"].T], axis=1)
        return float(np.sqrt(np.mean((cols["observation.tip_position"][part][valid] - expected[valid]) ** 2)))

    assert tip_error(tmp_path / "ds") > 2 * tip_error(root / "flexarm")


def test_provenance_and_metrics(sim_dataset):
    root, _params, metrics = sim_dataset
    provenance = reader.provenance(root / "flexarm")
    for source, digest in provenance["sources"].items():
        assert sha256_file(source) == digest
    stream = provenance["episodes"][0]["streams"]["observation.strain"]
    assert stream["native_rate_hz"] == pytest.approx(250.0, rel=1e-3)  # the smoke rig's strain rate
    assert stream["method"].startswith("Butterworth low-pass") and stream["unit"] == "strain"
    tip = metrics["per_episode"]["circle_00"]["streams"]["observation.tip_position"]
    assert tip["clock_offset_s"] == -0.0137 and tip["native_rate_hz"] == pytest.approx(120.0, rel=1e-3)
    assert tip["unit"] == "m"
    assert provenance["params"]["fps"] == 100
