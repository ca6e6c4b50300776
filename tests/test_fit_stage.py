"""The fit stage on the smoke rig (two episodes: contiguous blocks separated by the model's memory):
exported models reproduce the stage's own test scores after a reload, carry their units, delays and
dataset hash, the baselines sit beside every network, and the same params give the same weights."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.evaluation import scoring as evaluation
from pipeline.evaluation import splits as data
from pipeline.nn import export
from pipeline.nn import spec as specs
from pipeline.stages import align, fit, ingest
from tests.fit_helpers import assert_anchors_sane, channel_spreads

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, smoke_logs):
    _, params = smoke_logs
    root = tmp_path_factory.mktemp("fit")
    ingest.run(params, root / "ds", root / "i.json")
    align.run(params, root / "ds", root / "aligned", root / "a.json", root / "p")
    metrics = fit.run(params, root / "aligned", root / "ds", root / "models", root / "fit.json", root / "p")
    return root, params, metrics


def test_model_folders_carry_units_delays_and_the_dataset(fitted):
    root, params, _ = fitted
    for model in params.fit.models:
        folder = root / "models" / model.name
        assert {p.name for p in folder.iterdir()} == {
            "model.safetensors",
            "config.json",
            "metrics.json",
            ".flexid-output",  # fsutil's marker: this folder is fit's output
            ".flexid-sha256.json",  # its manifest: evaluate and export refuse an edited file
        }
        config = json.loads((folder / "config.json").read_text())
        assert config["name"] == model.name and config["architecture"]["taps"] == model.input_taps
        assert config["delays_s"]["observation.state"] and len(config["dataset"]["sha256"]) == 64
        assert config["dataset"]["sha256"] == export.dataset_hash(root / "aligned")
        assert config["trainer"]["mu_dec"] == 0.1 and config["stop_reason"]
        assert config["split"]["scheme"] == "blocks"  # two episodes: never the frame-random split
    forward = json.loads((root / "models" / "forward" / "config.json").read_text())
    assert forward["units"] == {"inputs": {"action": "rad"}, "outputs": {"observation.tip_position": "m"}}


def test_a_reloaded_model_reproduces_the_stage_test_scores(fitted):
    """The reloaded module, run on rows rebuilt from the dataset and the saved config alone, gives the test
    scores the stage recorded from the model it had in memory (not the same function twice)."""
    root, params, metrics = fitted
    for model in params.fit.models:
        net, config = export.load(root / "models" / model.name)
        spec = specs.from_config(config)
        dataset = fit.load_dataset(root / "aligned", spec.features)
        episodes = specs.episodes_for(spec, dataset.episodes)
        rows = specs.rows(spec, episodes)
        split = data.make(
            "blocks", rows, dataset.lengths, tuple(params.fit.fractions), spec.memory, params.seed
        )
        test = split.parts[2]
        again = evaluation.scores(spec, rows.y[test], evaluation.network_predictor(net)(rows.x[test]))
        recorded = metrics["models"][model.name]["test"]["network"]["one_step"]
        assert again["rows"] == recorded["rows"]
        for name, channel in recorded["channels"].items():
            assert again["channels"][name]["rmse"] == pytest.approx(channel["rmse"], rel=1e-9)


def test_baselines_and_errors_in_the_outputs_units(fitted):
    _, _, metrics = fitted
    forward = metrics["models"]["forward"]
    assert forward["spec"]["structure"] == "time-delay network"
    assert set(forward["test"]) >= {"network", "linear", "trivial", "anchors", "network_loses_to"}
    assert forward["test"]["trivial"]["rule"] == "training mean"
    tip = forward["test"]["network"]["one_step"]["euclidean_mm"]["observation.tip_position"]
    channels = forward["test"]["network"]["one_step"]["channels"]
    assert {c["unit"] for c in channels.values()} == {"m"}
    # the Euclidean RMS error is the root of the sum of the per-axis mean squares (mm against m)
    per_axis = np.sqrt(sum(c["rmse"] ** 2 for c in channels.values())) * 1e3
    assert tip["rms"] == pytest.approx(per_axis, rel=1e-9)
    assert metrics["models"]["forward"]["loeo"]["refused"].startswith("2 episode")
    paired = metrics["models"]["forward"]["paired"]
    # the smoke params switch every comparison on: each on the same rows, with its difference
    assert {"network", "unaligned", "static_map", "seed_network"} <= set(paired)
    assert {r["rows"] for r in (paired[k]["free_run"] for k in ("network", "unaligned", "static_map"))} == {
        paired["network"]["free_run"]["rows"]
    }
    assert set(paired["differences"]["free_run"]) == {
        "network_minus_unaligned",
        "network_minus_static_map",
        "network_minus_seed_network",
    }
    leaky = metrics["models"]["forward"]["random_split"]
    assert "leaks" in leaky["label"] and leaky["split"]["scheme"] == "random"
    inverse = metrics["models"]["inverse"]["test"]["network"]["one_step"]["channels"]
    assert {c["unit"] for c in inverse.values()} == {"rad"}


def test_anchors_are_sane_or_reported_as_diverged(fitted):
    """SysIdentPy and N4SID beside each network: errors finite and within ten times the output's spread on
    the aligned data, or the anchor says it diverged or failed."""
    root, params, metrics = fitted
    for model in params.fit.models:
        anchors = metrics["models"][model.name]["test"]["anchors"]
        assert set(anchors) == {"sysidentpy", "n4sid"}
        spreads = {}
        for signal in model.outputs:
            spreads.update(channel_spreads(root / "aligned", signal.feature))
        assert_anchors_sane(anchors, spreads)


def test_same_params_same_weights(fitted, tmp_path):
    root, params, metrics = fitted
    again = fit.run(
        params.model_copy(update={"fit": params.fit.model_copy(update={"compare_unaligned": False})}),
        root / "aligned",
        root / "ds",
        tmp_path / "models",
        tmp_path / "fit.json",
        tmp_path / "p",
    )
    for model in params.fit.models:
        assert again["models"][model.name]["test"] == metrics["models"][model.name]["test"]
        a = (root / "models" / model.name / "model.safetensors").read_bytes()
        b = (tmp_path / "models" / model.name / "model.safetensors").read_bytes()
        assert a == b
        # what fit.json records of the model itself is reproducible: no wall time, no run-dependent value
        for key in ("spec", "split", "network", "test", "range"):
            assert again["models"][model.name][key] == metrics["models"][model.name][key], key
        assert not any(k.endswith("_s") for k in again["models"][model.name]), "a wall time in fit.json"
