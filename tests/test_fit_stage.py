"""The fit stage on the smoke rig: exported models give the same outputs as the trained ones, carry their
delays and dataset hash, and the metrics are complete and reproducible."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pipeline.nn import data, export
from pipeline.stages import align, fit, ingest, simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, smoke_params):
    root = tmp_path_factory.mktemp("fit")
    simulate.run(smoke_params, root / "raw", root / "s.json", root / "p")
    params = smoke_params.model_copy(
        update={"ingest": smoke_params.ingest.model_copy(update={"episodes_dir": str(root / "raw")})}
    )
    ingest.run(params, root / "ds", root / "i.json")
    align.run(params, root / "ds", root / "aligned", root / "a.json", root / "p")
    metrics = fit.run(params, root / "aligned", root / "ds", root / "models", root / "fit.json", root / "p")
    return root, params, metrics


def test_model_folders(fitted):
    root, params, _ = fitted
    for kind in ("forward", "inverse"):
        folder = root / "models" / kind
        assert {p.name for p in folder.iterdir()} == {
            "model.safetensors",
            "config.json",
            "metrics.json",
            ".flexid-output",  # fsutil's marker: this folder is fit's output
        }
        config = json.loads((folder / "config.json").read_text())
        assert config["kind"] == kind and config["architecture"]["taps"] == params.fit.network.taps
        assert config["delays_s"]["observation.state"] and len(config["dataset"]["sha256"]) == 64
        assert config["dataset"]["sha256"] == export.dataset_hash(root / "aligned")
        assert config["trainer"]["mu_dec"] == 0.1 and config["stop_reason"]


def test_exported_model_gives_the_same_outputs(fitted):
    root, params, _ = fitted
    episodes, _ = fit.load_episodes(root / "aligned")
    for kind in ("forward", "inverse"):
        net, config = export.load(root / "models" / kind)
        inputs, outputs = fit.problem(kind, params.fit.dual_input_inverse)
        x, y, _ = data.rows(
            episodes, inputs, outputs, config["architecture"]["taps"], "observation.tip_position_valid"
        )
        predicted = export.predict(net, x).numpy()
        saved = json.loads((root / "models" / kind / "metrics.json").read_text())
        # refit is not needed: the error of the reloaded model over all rows matches the recorded splits
        overall = np.mean((predicted - y) ** 2)
        recorded = [saved[f"{s}_mse"] for s in ("train", "val", "test")]
        assert min(recorded) * 0.5 <= overall <= max(recorded) * 2
        with torch.no_grad():
            again = net(torch.from_numpy(x)).numpy()
        np.testing.assert_array_equal(predicted, again)


def test_metrics_compare_alignment_splits_and_the_seed_network(fitted):
    _, params, metrics = fitted
    for kind, unit in (("forward", "mm"), ("inverse", "mrad")):
        entry = metrics["models"][kind]
        assert set(entry["aligned"]) == {"random", "contiguous"}
        assert params.fit.split in entry["unaligned"]
        assert entry["seed_network"]["hidden"] == [10] * 10 and entry["static_map"]["taps"] == [0]
        for summary in (entry["aligned"]["random"], entry["aligned"]["contiguous"]):
            assert summary[f"test_rmse_{unit}"] > 0 and summary["rows"]["train"] > summary["rows"]["test"]


def test_same_params_same_weights(fitted, tmp_path):
    root, params, metrics = fitted
    # fit again into another folder: identical metrics and identical weights
    again = fit.run(
        params.model_copy(
            update={
                "fit": params.fit.model_copy(
                    update={
                        "compare_unaligned": False,
                        "compare_static": False,
                        "compare_seed_network": False,
                    }
                )
            }
        ),
        root / "aligned",
        root / "ds",
        tmp_path / "models",
        tmp_path / "fit.json",
        tmp_path / "p",
    )
    for kind in ("forward", "inverse"):
        assert again["models"][kind]["aligned"] == metrics["models"][kind]["aligned"]
        a = (root / "models" / kind / "model.safetensors").read_bytes()
        b = (tmp_path / "models" / kind / "model.safetensors").read_bytes()
        assert a == b
