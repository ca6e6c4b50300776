"""Model specifications by feature name: units from the dataset's metadata, channels by name, rows that
never read an invalid frame, honest splits, a NARX against a time-delay network on a known nonlinear
system, and `evaluate` on datasets the model never saw (with the range warning)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

from pipeline.errors import FlexidError
from pipeline.evaluation import baselines
from pipeline.evaluation import splits as data
from pipeline.fsutil import round_significant
from pipeline.nn import fitting, lm
from pipeline.nn import spec as specs
from pipeline.params import FitParams, ModelSpecParams, SignalParams, load_params
from pipeline.stages import evaluate, fit
from tests.fit_helpers import assert_anchors_sane, channel_spreads, nonlinear_dataset, nonlinear_system

FEATURES = {
    "action": {"dtype": "float32", "shape": [3], "names": ["joint1", "joint2", "joint3"]},
    "observation.tip_position": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
    "observation.link_angle": {"dtype": "float32", "shape": [2], "names": ["a1", "a2"]},
    "observation.tip_position_valid": {"dtype": "bool", "shape": [1], "names": None},
}
PROVENANCE = {
    "episodes": [{"streams": {"observation.link_angle": {"unit": "rad"}, "action": {"unit": "deg"}}}]
}


def _spec(inputs, outputs, input_taps=(0,), output_taps=()):
    return ModelSpecParams(
        name="m",
        inputs=[SignalParams(**s) for s in inputs],
        outputs=[SignalParams(**s) for s in outputs],
        input_taps=list(input_taps),
        output_taps=list(output_taps),
    )


def test_units_come_from_the_metadata_then_the_convention_and_channels_by_name_or_index():
    spec = specs.resolve(
        _spec(
            [{"feature": "action", "channels": ["joint3", 0]}],
            [
                {"feature": "observation.link_angle"},
                {"feature": "observation.tip_position", "channels": ["z"]},
            ],
        ),
        FEATURES,
        PROVENANCE,
        "ds",
    )
    assert [(c.name, c.unit) for c in spec.inputs] == [("joint3", "deg"), ("joint1", "deg")]
    assert spec.inputs[0].unit_source == "meta/flexid.json"
    assert [(c.name, c.unit) for c in spec.outputs] == [("a1", "rad"), ("a2", "rad"), ("z", "m")]
    assert spec.outputs[2].unit_source.startswith("flexid feature convention")
    assert spec.structure == "static map" and spec.memory == 0
    with pytest.raises(FlexidError, match="no channel named 'q'"):
        specs.resolve(
            _spec([{"feature": "action", "channels": ["q"]}], [{"feature": "action"}]), FEATURES, {}, "ds"
        )
    with pytest.raises(FlexidError, match=r"'observation\.force' is not in the dataset"):
        specs.resolve(_spec([{"feature": "observation.force"}], [{"feature": "action"}]), FEATURES, {}, "ds")


def test_rows_never_read_a_frame_marked_invalid():
    """An inverse model (tip → commands) with tip taps: a row is kept only when its target frame and every
    tapped input frame is valid."""
    spec = specs.resolve(
        _spec([{"feature": "observation.tip_position"}], [{"feature": "action"}], (0, 3, 7)),
        FEATURES,
        {},
        "ds",
    )
    rng = np.random.default_rng(0)
    valid = rng.random(300) > 0.1
    episode = {
        "action": rng.standard_normal((300, 3)),
        "observation.tip_position": rng.standard_normal((300, 3)),
        "observation.tip_position_valid": valid[:, None],
    }
    rows = specs.rows(spec, specs.episodes_for(spec, [episode]))
    assert len(rows.t) > 100
    for k in (0, 3, 7):
        assert valid[rows.t - k].all()
    # and every frame that could have been used is: the row count equals the count of clean histories
    clean = [t for t in range(7, 300) if valid[t] and valid[t - 3] and valid[t - 7]]
    assert rows.t.tolist() == clean
    np.testing.assert_array_equal(rows.x[:, 3:6], episode["observation.tip_position"][rows.t - 3])


def test_splits_by_episode_are_disjoint_and_blocks_keep_a_gap_of_the_memory():
    spec = specs.resolve(
        _spec([{"feature": "action"}], [{"feature": "observation.link_angle"}], (0, 10)), FEATURES, {}, "d"
    )
    rng = np.random.default_rng(1)
    eps = [
        {"action": rng.standard_normal((200, 3)), "observation.link_angle": rng.standard_normal((200, 2))}
        for _ in range(6)
    ]
    rows = specs.rows(spec, specs.episodes_for(spec, eps))
    split = data.make("auto", rows, [200] * 6, (0.6, 0.2, 0.2), spec.memory, 0)
    assert split.scheme == "episode"
    groups = [set(rows.episode[p].tolist()) for p in split.parts]
    assert all(g for g in groups) and not (
        groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2]
    )
    blocks = data.make("auto", rows, [200] * 2, (0.7, 0.15, 0.15), spec.memory, 0)
    one = specs.rows(spec, specs.episodes_for(spec, eps[:2]))
    blocks = data.make("auto", one, [200] * 2, (0.7, 0.15, 0.15), spec.memory, 0)
    assert blocks.scheme == "blocks"
    for e in (0, 1):
        t = [one.t[p][one.episode[p] == e] for p in blocks.parts]
        # the first row of each later block reads no frame a row of the block before reads
        assert (
            t[1].min() - spec.memory >= t[0].max() + 1 - 0 and t[2].min() - spec.memory >= t[1].max() + 1 - 0
        )
    folds = data.loeo_folds(6, 100)
    assert len(folds) == 6 and all(v != t for v, t in folds)


def _narx_rows(episodes: list[tuple[np.ndarray, np.ndarray]]) -> specs.Rows:
    """Rows [u(t-1), u(t-2), y(t-1), y(t-2)] → y(t) of each episode, as specs.rows lays them out."""
    xs, ys, es, ts = [], [], [], []
    for e, (u, y) in enumerate(episodes):
        t = np.arange(2, len(u))
        xs.append(np.column_stack([u[t - 1], u[t - 2], y[t - 1], y[t - 2]]))
        ys.append(y[t, None])
        es.append(np.full(len(t), e))
        ts.append(t)
    return specs.Rows(np.vstack(xs), np.vstack(ys), np.concatenate(es), np.concatenate(ts))


def test_nothing_fitted_on_a_fold_reads_its_test_episode():
    """Fold-level leakage: with the test episode's rows replaced by anything (here scaled by 100, shifted and
    sign-flipped), the scalers, the weights, the early-stopping choice and the linear baseline's coefficients
    are bit for bit the same; only the test scores move (so they were read there, and only there)."""
    clean = _narx_rows([nonlinear_system(200, seed) for seed in range(4)])
    split = data.by_episode(clean, [200] * 4, val=[1], test=[3])
    test = split.parts[2]
    assert set(clean.episode[test].tolist()) == {3}
    dirty = specs.Rows(clean.x.copy(), clean.y.copy(), clean.episode, clean.t)
    dirty.x[test] = dirty.x[test] * 100 + 7
    dirty.y[test] = -dirty.y[test] * 100 + 3
    config = lm.LMConfig(epochs=15, max_fail=3)
    a, b = (fitting.fit(r.x, r.y, split.parts, [4], "tansig", config, seed=0) for r in (clean, dirty))
    for (name, value), other in zip(a.net.state_dict().items(), b.net.state_dict().values(), strict=True):
        assert torch.equal(value, other), name  # x_scaler.*, y_scaler.* and the weights
    assert (a.result.best_epoch, a.result.history["val"]) == (b.result.best_epoch, b.result.history["val"])
    assert a.mse["train"] == b.mse["train"] and a.mse["test"] != b.mse["test"]
    np.testing.assert_array_equal(baselines.linear_theta(clean, split), baselines.linear_theta(dirty, split))


@pytest.fixture(scope="module")
def narx_models(tmp_path_factory):
    """A NARX (2 input and 2 output taps) and a time-delay network (20 input taps) of the same known
    nonlinear system, fitted by the stage from params alone, by episode."""
    root = tmp_path_factory.mktemp("narx")
    dataset = nonlinear_dataset(root / "train", episodes=5, frames=600, seed=0)
    base = load_params("params.smoke.yaml")
    signals = {
        "inputs": [SignalParams(feature="observation.force")],
        "outputs": [SignalParams(feature="observation.position")],
    }
    models = [
        ModelSpecParams(name="narx", input_taps=[1, 2], output_taps=[1, 2], **signals),
        ModelSpecParams(name="tdnn", input_taps=list(range(1, 21)), **signals),
        ModelSpecParams(
            name="narx_free", input_taps=[1, 2], output_taps=[1, 2], training="free_run", **signals
        ),
    ]
    params = base.model_copy(
        update={
            "fit": FitParams(
                models=models,
                network={"hidden": [8], "activation": "tansig"},
                lm={"epochs": 80, "max_fail": 10},
                search={"initialisations": 1},  # the three structures once each (test time)
                fractions=[0.6, 0.2, 0.2],
                loeo=False,
                compare_unaligned=False,
                anchors={"n4sid_orders": [2], "n4sid_block_rows": 5},
            )
        }
    )
    metrics = fit.run(params, dataset, dataset, root / "models", root / "fit.json", root / "plots")
    return root, metrics


def test_a_narx_simulates_a_known_nonlinear_system_better_than_a_time_delay_network(narx_models):
    root, metrics = narx_models
    narx, tdnn = metrics["models"]["narx"], metrics["models"]["tdnn"]
    assert narx["spec"]["structure"] == "NARX" and tdnn["spec"]["structure"] == "time-delay network"
    assert narx["split"]["scheme"] == "episode"
    assert narx["split"]["episodes"] == tdnn["split"]["episodes"]  # the same held-out episode
    free_narx = narx["test"]["network"]["free_run"]["mean_fit_percent"]
    free_tdnn = tdnn["test"]["network"]["free_run"]["mean_fit_percent"]
    # measured 99.9 % against 96.8 %: the NARX leaves at least 5× less of the output unexplained
    assert free_narx > 99.0
    assert 100 - free_narx < (100 - free_tdnn) / 5
    # the linear ARX on the same regressors cannot follow the saturation (about 70 % free-run)
    assert narx["test"]["linear"]["free_run"]["mean_fit_percent"] < free_narx - 10
    assert narx["test"]["trivial"]["rule"] == "last output y(t-1)"
    spreads = channel_spreads(root / "train", "observation.position")
    for entry in (narx, tdnn):
        assert set(entry["test"]["anchors"]) == {"sysidentpy", "n4sid"}
        assert_anchors_sane(entry["test"]["anchors"], spreads)
    config = json.loads((root / "models" / "narx" / "config.json").read_text())
    assert config["units"] == {"inputs": {"observation.force": "N"}, "outputs": {"observation.position": "m"}}
    assert config["architecture"]["output_taps"] == [1, 2] and config["architecture"]["taps"] == [1, 2]
    assert narx["test"]["network"]["free_run"]["channels"]["observation.position[carriage]"]["unit"] == "m"


def test_free_run_training_tunes_a_narx_on_its_simulation_error(narx_models):
    _, metrics = narx_models
    entry = metrics["models"]["narx_free"]
    tuning = entry["network"]["simulation_error_training"]
    assert tuning["trainer"].startswith("Levenberg–Marquardt") and tuning["windows"]["train"] > 10
    # the best-validation weights are kept: never worse on the validation windows than where LM left it
    windows = tuning["window_mse_trainer_units"]
    assert windows["after"]["val"] <= windows["before"]["val"]
    # kept only where the validation free run improves (the choice is recorded either way)
    assert isinstance(tuning["kept"], bool)
    assert entry["test"]["network"]["free_run"]["mean_fit_percent"] > 99.0


def test_evaluate_on_datasets_the_model_never_saw(narx_models, tmp_path, caplog):
    root, _ = narx_models
    inside = nonlinear_dataset(tmp_path / "inside", episodes=2, frames=600, seed=100)
    outside = nonlinear_dataset(tmp_path / "outside", episodes=2, frames=600, seed=200, amplitude=2.0)
    good = evaluate.run(None, root / "models" / "narx", inside, tmp_path / "e1.json")
    assert good["test"]["network"]["free_run"]["mean_fit_percent"] > 99.0
    assert good["range"]["test"]["fraction"] < 0.02
    assert set(good["test"]) >= {"network", "linear", "trivial"}
    with caplog.at_level(logging.WARNING, logger="flexid.evaluate"):
        far = evaluate.run(None, root / "models" / "narx", outside, tmp_path / "e2.json")
    # twice the training amplitude: most rows read an input the network never saw, and it says so
    assert far["range_warning"] and far["range"]["test"]["fraction"] > 0.3
    assert "outside the training range" in caplog.text
    # the file holds 6 significant digits (fsutil.write_json)
    assert json.loads((tmp_path / "e2.json").read_text())["range"] == round_significant(far["range"])
    assert (
        far["test"]["network"]["free_run"]["mean_fit_percent"]
        < good["test"]["network"]["free_run"]["mean_fit_percent"]
    )


def test_a_model_too_large_for_levenberg_marquardt_is_refused_before_any_work():
    from pydantic import ValidationError

    wide = ModelSpecParams(
        name="wide",
        inputs=[SignalParams(feature="action", channels=[0, 1, 2])],
        outputs=[SignalParams(feature="observation.tip_position", channels=[0, 1, 2])],
        input_taps=list(range(200)),
    )
    with pytest.raises(ValidationError, match=r"model 'wide'.*GB"):
        FitParams(models=[wide], network={"hidden": [40]})
    FitParams(models=[wide.model_copy(update={"input_taps": [0, 1]})], network={"hidden": [40]})
