"""Fit's leave-one-episode-out folds as Ray tasks, one per fold: the same fit.json, byte for byte, on two
workers as serially."""

from __future__ import annotations

import json

from pipeline.params import FitParams, ModelSpecParams, SignalParams, load_params
from pipeline.stages import fit
from tests.fit_helpers import nonlinear_dataset


def test_loeo_folds_give_the_same_fit_json_on_two_workers(tmp_path, ray_two_workers):
    dataset = nonlinear_dataset(tmp_path / "ds", episodes=4, frames=300, seed=1)
    signals = {
        "inputs": [SignalParams(feature="observation.force")],
        "outputs": [SignalParams(feature="observation.position")],
    }
    params = load_params("params.smoke.yaml").model_copy(
        update={
            "fit": FitParams(
                models=[ModelSpecParams(name="narx", input_taps=[1, 2], output_taps=[1, 2], **signals)],
                network={"hidden": [4], "activation": "tansig"},
                lm={"epochs": 8, "max_fail": 3},
                search={"initialisations": 1},  # each structure once (test time)
                loeo=True,
                loeo_max_folds=4,
                compare_unaligned=False,
                compare_static=True,  # a second variant per fold: the paired differences too
                anchors={"sysidentpy": False, "n4sid": False},
            )
        }
    )
    written = {}
    for label, workers in (("serial", fit.SERIAL), ("ray", ray_two_workers)):
        fit.run(
            params, dataset, dataset, tmp_path / "models", tmp_path / "fit.json", tmp_path / "plots", workers
        )
        written[label] = (tmp_path / "fit.json").read_bytes()
    loeo = json.loads(written["serial"])["models"]["narx"]["loeo"]
    # four folds, each trained and scored (a fold that did nothing would make equal bytes trivially)
    assert loeo["folds"] == 4 and [f["test"] for f in loeo["per_fold"]] == [[0], [1], [2], [3]]
    assert all(f["network"]["epochs"] >= 1 and f["network"]["network"]["free_run"] for f in loeo["per_fold"])
    assert "static_map" in loeo["per_fold"][0]
    assert written["serial"] == written["ray"]
