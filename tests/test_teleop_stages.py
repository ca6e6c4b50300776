"""teleop-sim writes a LeRobot dataset that loads offline; fit-delay trains the GRU and compares it with
the baselines on held-back episodes, per regime."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.lerobot_io import reader
from pipeline.nn import delay_rnn
from pipeline.stages import fit_delay, teleop_sim

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def teleop_run(tmp_path_factory, smoke_params):
    root = tmp_path_factory.mktemp("teleop")
    metrics = teleop_sim.run(smoke_params, root / "teleop", root / "teleop.json")
    delay = fit_delay.run(smoke_params, root / "teleop", root / "models", root / "delay_rnn.json")
    return root, metrics, delay


def test_teleop_dataset_loads_offline(teleop_run, smoke_params):
    root, metrics, _ = teleop_run
    section = smoke_params.teleop
    dataset = reader.open_dataset(root / "teleop")
    assert dataset.fps == section.fps
    assert dataset.num_episodes == len(section.tasks) * len(section.regimes) * section.episodes_per_case
    assert dataset.features["observation.state"]["names"][0] == "iiwa_joint_1"
    cols = reader.columns(dataset, ["observation.delay", "observation.delay_observed", "observation.force"])
    levels = np.unique(cols["observation.delay"].astype(float).round(4))  # constant and burst regimes only
    assert all(np.isclose(levels[:, None], [0.01, 0.05, 0.3], atol=1e-6).any(axis=1))
    assert np.all(cols["observation.delay_observed"] > 0)
    assert np.max(np.linalg.norm(cols["observation.force"], axis=1)) > 2.0  # contact happened
    assert all(not e["unstable"] for e in metrics["episodes"].values())


def test_delay_rnn_metrics_and_model(teleop_run, smoke_params):
    root, _, _delay = teleop_run
    on_disk = json.loads((root / "delay_rnn.json").read_text())
    assert set(on_disk["mae_ms"]) == set(smoke_params.teleop.regimes)
    for by_method in on_disk["mae_ms"].values():
        assert set(by_method) == {"rnn", "last_observed", "ewma_srtt", "rls_ar"}
        assert all(np.isfinite(v) and v >= 0 for v in by_method.values())
    # a constant delay is observed exactly: the last observed delay is right to the millisecond
    assert on_disk["mae_ms"]["constant"]["last_observed"] < 1.0
    config = json.loads((root / "models" / "delay_rnn" / "config.json").read_text())
    assert config["architecture"]["window"] == smoke_params.fit_delay.window
    assert (root / "models" / "delay_rnn" / "model.safetensors").is_file()


def test_baselines_on_a_known_series():
    observed = np.concatenate([np.full(50, 0.05), np.full(50, 0.3)])
    np.testing.assert_allclose(delay_rnn.ewma(observed, 0.125)[:50], 0.05)
    smoothed = delay_rnn.ewma(observed, 0.125)
    assert 0.05 < smoothed[55] < 0.3 and smoothed[-1] == pytest.approx(0.3, abs=0.01)
    ramp = 0.01 * np.arange(200)  # an AR model learns a ramp: the forecast runs one step ahead
    forecast = delay_rnn.rls_ar(ramp, order=2, forgetting=1.0)
    np.testing.assert_allclose(forecast[100:150], ramp[101:151], atol=1e-4)
