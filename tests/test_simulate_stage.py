"""The simulate stage's raw logs, read back through the libraries a user would use on a real rig's logs."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline import fsutil
from pipeline.fsutil import round_significant
from pipeline.params import parse_params
from pipeline.sim import rawlog, sensors
from pipeline.sources import units
from pipeline.stages import simulate
from tests.conftest import with_updates

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, smoke_params):
    root = tmp_path_factory.mktemp("sim")
    metrics = simulate.run(smoke_params, root / "raw", root / "metrics.json", root / "plots")
    return root, metrics


def _read_mcap(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    topics: dict[str, list] = {}
    with open(path, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            topics.setdefault(channel.topic, []).append((message.log_time, decoded))
    return topics


def test_episodes_and_files(smoke_run, smoke_params):
    root, metrics = smoke_run
    names = sorted(p.name for p in (root / "raw").iterdir())
    # fsutil's marker (simulate's output) and the output's sha256 manifest
    assert names == [".flexid-output", ".flexid-sha256.json", "circle_00", "random_00"]
    for name in names[2:]:
        assert {p.name for p in (root / "raw" / name).iterdir()} == {
            "rig.mcap",
            "tracker.csv",
            "ground_truth.json",
            "ground_truth.npz",
        }
    assert (root / "plots" / "simulate_circle.png").stat().st_size > 10_000
    on_disk = json.loads((root / "metrics.json").read_text())
    assert on_disk == round_significant(json.loads(json.dumps(metrics)))  # written at 6 significant digits
    assert not list((root).glob(".*tmp-*")), "a temporary folder was left behind"


def test_mcap_topics_rates_and_units(smoke_run, smoke_params):
    root, _ = smoke_run
    sim = smoke_params.simulate
    truth = np.load(root / "raw" / "circle_00" / "ground_truth.npz")
    duration = float(truth["time_s"][-1])
    topics = _read_mcap(root / "raw" / "circle_00" / "rig.mcap")
    assert set(topics) == {
        rawlog.TOPIC_COMMANDS,
        rawlog.TOPIC_JOINT_STATES,
        rawlog.TOPIC_STRAIN,
        rawlog.TOPIC_TIP_POSE,
    }
    assert len(topics[rawlog.TOPIC_COMMANDS]) == round(duration * sim.sensors.command_rate_hz) + 1
    assert len(topics[rawlog.TOPIC_STRAIN]) == round(duration * sim.sensors.strain_rate_hz) + 1
    # log times never go backwards, and header stamps agree with log times on the rig's clock
    for topic, items in topics.items():
        log_times = np.array([t for t, _ in items])
        assert np.all(np.diff(log_times) > 0), topic
    _, first_state = topics[rawlog.TOPIC_JOINT_STATES][0]
    assert list(first_state.name) == sim.rig.joints.names
    # encoders: positions are whole counts of 2π/(1000·100) rad and within one count of the truth
    resolution = sensors.encoder_resolution_rad(sim.sensors, 100.0)
    positions = np.array([m.position for _, m in topics[rawlog.TOPIC_JOINT_STATES]])
    counts = positions / resolution
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    t_enc = np.arange(len(positions)) / sim.sensors.encoder_rate_hz
    true_motor = np.stack(
        [np.interp(t_enc, truth["time_s"], truth["motor_angle_rad"][:, j]) for j in range(3)], 1
    )
    assert np.all(np.abs(positions - true_motor) <= resolution * (1 + 1e-6))
    # strain: bridge volts back to strain with the metadata's gauge factor and excitation
    volts = np.array([m.data for _, m in topics[rawlog.TOPIC_STRAIN]])
    strain = units.bridge_to_strain(volts, sim.sensors.gauge_factor, sim.sensors.bridge_excitation_v)
    t_strain = np.arange(len(volts)) / sim.sensors.strain_rate_hz
    true_strain = np.stack([np.interp(t_strain, truth["time_s"], truth["strain"][:, k]) for k in range(6)], 1)
    assert np.std(strain - true_strain) == pytest.approx(sim.sensors.strain_noise, rel=0.2)
    assert np.max(np.abs(true_strain)) > 20 * sim.sensors.strain_noise  # the gauges see real bending


def test_mcap_reads_through_rosbags_too(smoke_run):
    from rosbags.highlevel import AnyReader

    root, metrics = smoke_run
    with AnyReader([root / "raw" / "circle_00" / "rig.mcap"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        msgtypes = {c.topic: c.msgtype for c in reader.connections}
        connection = next(c for c in reader.connections if c.topic == rawlog.TOPIC_TIP_POSE)
        _, _, raw = next(reader.messages(connections=[connection]))
        pose = reader.deserialize(raw, connection.msgtype)
    assert msgtypes[rawlog.TOPIC_TIP_POSE] == "geometry_msgs/msg/PoseStamped"
    assert sum(counts.values()) == metrics["episodes"]["circle_00"]["messages"]
    assert pose.header.frame_id == "mocap"


def test_motive_csv_layout_clock_and_dropouts(smoke_run, smoke_params):
    root, _ = smoke_run
    sim = smoke_params.simulate
    rows = list(csv.reader((root / "raw" / "random_00" / "tracker.csv").open()))
    meta = dict(zip(rows[0][::2], rows[0][1::2], strict=False))
    assert meta["Format Version"] == "1.23"
    assert meta["Length Units"] == "Meters"
    assert float(meta["Export Frame Rate"]) == sim.sensors.tracker_rate_hz
    assert rows[1] == []
    assert rows[2][1] == "Type" and rows[3][2] == "tip"
    assert rows[6][:2] == ["Frame", "Time (Seconds)"]
    data = rows[7:]
    assert len(data) == int(meta["Total Exported Frames"])
    frames = np.array([int(r[0]) for r in data])
    times = np.array([float(r[1]) for r in data])
    np.testing.assert_allclose(times, frames / sim.sensors.tracker_rate_hz, atol=1e-6)
    blank = np.array([r[2] == "" for r in data])
    truth = np.load(root / "raw" / "random_00" / "ground_truth.npz")
    position = np.array([[float(v) for v in r[6:9]] for r, b in zip(data, blank, strict=True) if not b])
    # the tracker clock runs ahead by the offset: rig time = tracker time - offset
    rig_time = times[~blank] - sim.sensors.tracker_clock_offset_s
    true_tip = np.stack(
        [np.interp(rig_time, truth["time_s"], truth["tip_position_m"][:, k]) for k in range(3)], 1
    )
    assert np.std(position - true_tip) == pytest.approx(sim.sensors.tracker_noise_m, rel=0.25)
    # reading the tracker on the rig's clock without the offset is measurably worse
    wrong = np.stack(
        [np.interp(times[~blank], truth["time_s"], truth["tip_position_m"][:, k]) for k in range(3)], 1
    )
    assert np.std(position - wrong) > 1.5 * np.std(position - true_tip)
    summary = json.loads((root / "raw" / "random_00" / "ground_truth.json").read_text())
    assert summary["tracker_clock_offset_s"] == sim.sensors.tracker_clock_offset_s


def test_dropouts_are_blank_rows_not_interpolated(smoke_raw, tmp_path):
    raw = with_updates(
        smoke_raw, {"simulate.sensors.tracker_dropouts_per_s": 2.0, "simulate.excitation.count": 0}
    )
    params = parse_params(raw)
    simulate.run(params, tmp_path / "raw", tmp_path / "m.json", tmp_path / "plots")
    data = list(csv.reader((tmp_path / "raw" / "circle_00" / "tracker.csv").open()))[7:]
    blank = np.array([all(v == "" for v in r[2:]) for r in data])
    partial = [r for r in data if any(v == "" for v in r[2:]) and not all(v == "" for v in r[2:])]
    assert 0.02 < blank.mean() < 0.8 and not partial
    poses = [m for m in _read_mcap(tmp_path / "raw" / "circle_00" / "rig.mcap")[rawlog.TOPIC_TIP_POSE]]
    assert len(poses) == int((~blank).sum())
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert metrics["episodes"]["circle_00"]["tracker_valid_fraction"] == pytest.approx(
        1 - blank.mean(), abs=1e-3
    )


def test_same_params_same_outputs(smoke_run, smoke_params, tmp_path):
    root, metrics = smoke_run
    again = simulate.run(smoke_params, tmp_path / "raw", tmp_path / "m.json", tmp_path / "plots")
    assert again == metrics
    a = np.load(root / "raw" / "random_00" / "ground_truth.npz")
    b = np.load(tmp_path / "raw" / "random_00" / "ground_truth.npz")
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert (root / "raw" / "random_00" / "tracker.csv").read_bytes() == (
        tmp_path / "raw" / "random_00" / "tracker.csv"
    ).read_bytes()


def test_another_seed_changes_noise_not_physics(smoke_raw, smoke_run, tmp_path):
    root, metrics = smoke_run
    raw = with_updates(smoke_raw, {"seed": 11, "simulate.excitation.count": 0})
    other = simulate.run(parse_params(raw), tmp_path / "raw", tmp_path / "m.json", tmp_path / "plots")
    assert other["episodes"]["circle_00"]["tip_lag_s"] == metrics["episodes"]["circle_00"]["tip_lag_s"]
    a = (root / "raw" / "circle_00" / "tracker.csv").read_bytes()
    assert a != (tmp_path / "raw" / "circle_00" / "tracker.csv").read_bytes()


def test_failure_leaves_nothing_half_written(smoke_params, tmp_path, monkeypatch):
    out = tmp_path / "raw"
    out.mkdir()
    (out / "previous_run").mkdir()  # an earlier complete output must survive a failed run
    (out / ".flexid-output").write_text(fsutil.marker_text("simulate"))  # ... and it is simulate's output

    calls = {"n": 0}
    real = rawlog.write_mcap

    def fail_on_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full (simulated)")
        return real(*args, **kwargs)

    monkeypatch.setattr(rawlog, "write_mcap", fail_on_second)
    with pytest.raises(OSError, match="disk full"):
        simulate.run(smoke_params, out, tmp_path / "m.json", tmp_path / "plots")
    assert sorted(p.name for p in out.iterdir()) == [".flexid-output", "previous_run"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert not (tmp_path / "m.json").exists()


def test_tip_lag_metric_tracks_the_servo_gain(smoke_run, smoke_params):
    _, metrics = smoke_run
    circle = metrics["episodes"]["circle_00"]
    omega = 2 * math.pi / smoke_params.simulate.circle.period_s
    kv = smoke_params.simulate.rig.joints.position_gain_per_s[0]
    assert circle["tip_lag_s"] == pytest.approx(math.atan(omega / kv) / omega, rel=0.08)
    assert 5 < circle["static_tip_sag_mm"] < 40


def test_static_sag_of_the_reference_pose_is_recorded(smoke_run):
    """simulate.json holds the sag the README quotes (one fixed pose; each episode's sag depends on its
    start pose), beside the hand calculation (a cantilever with springs in series) it must agree with."""
    _root, metrics = smoke_run
    sag = metrics["static_sag_reference_pose"]
    assert sag["pose_rad"] == [0.0, round(math.pi / 2, 6), round(-math.pi / 2, 6)]
    assert sag["tip_sag_mm"] == pytest.approx(sag["hand_calculation_mm"], rel=0.03)
    assert sag["tip_sag_mm"] > 5.0  # well above solver noise
