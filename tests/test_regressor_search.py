"""The regressor search (`pipeline.evaluation.regressor_search`): feature set (raw inputs or the rig's rigid
kinematics of them) and taps chosen by least squares on validation rows, and the kinematic FIR baseline
beside the chosen model on the same leave-one-episode-out folds; N4SID's one-step prediction under two
BLAS settings.

The synthetic rig: three joint angles (rad, a held random walk) and a tip (m) that is the rigid forward
kinematics of the command five frames earlier plus tracker noise (σ = 0.5 mm). A FIR on raw angles cannot
represent FK (its error is centimetres); a FIR on FK(command) with tap 5 is the truth (its error the noise)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from pipeline.evaluation import baselines, experiment, intervals, protocol, regressor_search, scoring, splits
from pipeline.lerobot_io.dataset import load_dataset
from pipeline.nn import spec as specs
from pipeline.params import (
    AnchorParams,
    FitParams,
    LMParams,
    ModelSpecParams,
    RigKinematicsParams,
    SearchParams,
    SignalParams,
)
from pipeline.sim import kinematics
from tests.fit_helpers import write_dataset

RIG = RigKinematicsParams(link_lengths_m=[0.4, 0.3], shoulder_height_m=0.2)
NAMES = {"action": ["q1", "q2", "q3"], "observation.tip_position": ["x", "y", "z"]}
UNITS = {"action": "rad", "observation.tip_position": "m"}
LAG, SIGMA_M, EPISODES, FRAMES = 5, 5e-4, 4, 300


@pytest.fixture(scope="module")
def rig_dataset(tmp_path_factory):
    rng = np.random.default_rng(3)
    episodes = []
    for _ in range(EPISODES):
        steps = np.repeat(rng.normal(0, 0.08, (FRAMES // 10 + 1, 3)), 10, axis=0)[:FRAMES]
        q = np.cumsum(steps, axis=0) * 0.1 + np.array([0.0, 0.6, 0.8])
        tip = np.empty_like(q)
        tip[LAG:] = kinematics.forward(q[:-LAG], (0.4, 0.3), 0.2)
        tip[:LAG] = tip[LAG]
        episodes.append(
            {"action": q, "observation.tip_position": tip + SIGMA_M * rng.standard_normal(q.shape)}
        )
    root = write_dataset(tmp_path_factory.mktemp("rig") / "ds", episodes, NAMES, UNITS)
    return load_dataset(root, list(NAMES))


def _model() -> ModelSpecParams:
    return ModelSpecParams(
        name="forward",
        inputs=[SignalParams(feature="action")],
        outputs=[SignalParams(feature="observation.tip_position")],
        input_taps=[0, 1],
    )


def _fit(**search) -> FitParams:
    return FitParams(
        models=[_model()],
        lm=LMParams(epochs=5),
        search=SearchParams(structures=["linear"], input_taps=[[0], [0, 5], [0, 5, 10]], **search),
        compare_unaligned=False,
        compare_random_split=False,
        anchors=AnchorParams(sysidentpy=False, n4sid=False),
    )


def _main_variant(dataset, fit: FitParams) -> protocol.Variant:
    spec = specs.resolve(_model(), dataset.features, dataset.provenance, dataset.root)
    own = protocol.Variant("network", spec, specs.episodes_for(spec, dataset.episodes), None, None, None)
    candidates, notes = regressor_search.candidate_variants(_model(), spec, dataset, fit.search, RIG, own)
    shared = regressor_search.shared_rows([own, *candidates], max(c.spec.memory for c in candidates))
    return dataclasses.replace(shared[0], regressor_sets=shared[1:], regressor_notes=notes)


def test_the_kinematic_set_and_the_true_tap_are_chosen_on_validation(rig_dataset):
    """The validation winner is FK(command) at taps holding the true lag 5, scored at the noise level
    (Euclidean RMS of 3-D noise: √3 σ); the best raw FIR, the `linear` baseline, is far worse. A search
    that ignored the kinematic set, or a grid without the declared taps' order, fails here."""
    variant = _main_variant(rig_dataset, _fit())
    split = splits.by_episode(variant.rows, rig_dataset.lengths, [2], [3])
    choice = regressor_search.choose(variant, split)
    assert choice.chosen.feature_set == "kinematic" and LAG in choice.chosen.spec.input_taps
    scores = {row["regressors"]: row["validation"] for row in choice.record["table"]}
    assert scores[choice.chosen.regressor_label] == pytest.approx(np.sqrt(3) * SIGMA_M * 1e3, rel=0.2)
    assert scores[choice.best["raw"].regressor_label] > 5 * scores[choice.chosen.regressor_label]


def test_taps_chosen_on_validation_never_read_a_test_row(rig_dataset):
    """Replacing every test row's output with NaN changes neither the table nor the choice; replacing the
    validation rows' does. A search that fitted or scored on test rows (say, the split's parts[2] where
    parts[1] belongs) would turn NaN (diverged) or move."""
    variant = _main_variant(rig_dataset, _fit())
    split = splits.by_episode(variant.rows, rig_dataset.lengths, [2], [3])

    def spoiled(part: int):
        sets = []
        for c in variant.regressor_sets:
            y = c.rows.y.copy()
            y[split.parts[part]] = np.nan
            sets.append(dataclasses.replace(c, rows=specs.Rows(c.rows.x, y, c.rows.episode, c.rows.t)))
        return dataclasses.replace(variant, regressor_sets=sets)

    clean = regressor_search.choose(variant, split).record
    assert regressor_search.choose(spoiled(2), split).record == clean
    assert regressor_search.choose(spoiled(1), split).record != clean


def test_the_kinematic_fir_is_paired_with_the_chosen_model_on_the_same_folds(rig_dataset):
    """fit.json's LOEO entry: per fold, the kinematic FIR recomputed here from that fold's own (val, test)
    episodes equals the recorded one, and the paired interval is chosen − kinematic FIR over those folds.
    A kinematic FIR scored on other folds (or on the exported split) than the chosen model's fails the
    per-fold equality."""
    fit = _fit()
    entry, _ = experiment.run_model(_model(), rig_dataset, None, fit, 0, rig=RIG)
    loeo = entry["loeo"]
    variant = _main_variant(rig_dataset, fit)
    mine, theirs = [], []
    for fold in loeo["per_fold"]:
        split = splits.by_episode(variant.rows, rig_dataset.lengths, fold["val"], fold["test"])
        best = regressor_search.choose(variant, split).best["kinematic"]
        predicted = baselines.linear(best.rows, split)(best.rows.x[split.parts[2]])
        score = scoring.headline(scoring.scores(best.spec, best.rows.y[split.parts[2]], predicted))
        assert fold["network"]["kinematic_fir"]["free_run"] == pytest.approx(score, rel=1e-9)
        mine.append(fold["network"]["network"]["free_run"])
        theirs.append(score)
    assert [f["test"] for f in loeo["per_fold"]] == [[k] for k in range(EPISODES)]
    recorded = loeo["paired_differences"]["free_run"]["network_minus_kinematic_fir"]
    assert recorded == intervals.paired_interval(mine, theirs)
    assert loeo["against_kinematic_fir"]["free_run"]["paired_difference"] == recorded
    # the chosen model here is the kinematic FIR itself (linear only searched): the difference is 0, exactly
    assert recorded["mean"] == 0.0


def test_without_a_rig_the_kinematic_set_is_not_searched_and_says_why(rig_dataset):
    spec = specs.resolve(_model(), rig_dataset.features, rig_dataset.provenance, rig_dataset.root)
    models, notes = regressor_search.candidate_models(_model(), spec, _fit().search, None, 100)
    assert {fs for _, fs, _ in models} == {"raw"} and "no rig section" in notes["kinematic"]


N4SID_SCRIPT = """
import json, numpy as np
from pipeline.evaluation import baselines
from pipeline.fsutil import round_significant


def prediction():
    rng = np.random.default_rng(0)
    n = 3000
    u = np.repeat(rng.normal(size=(n // 10 + 1, 2)), 10, axis=0)[:n]
    x = np.zeros(4); y = np.zeros((n, 2))
    a = np.array([[0.95, 0.1, 0, 0], [-0.1, 0.95, 0, 0], [0, 0, 0.8, 0.3], [0, 0, -0.3, 0.8]])
    b = rng.normal(size=(4, 2)) * 0.1; c = rng.normal(size=(2, 4))
    for t in range(n):
        y[t] = c @ x + 1e-3 * rng.normal(size=2)
        x = a @ x + b @ u[t]
    identified = baselines._identify(u[:2000], y[:2000], 10)
    model = baselines._state_space(identified, 4)
    uu, yy = u[2000:] - model.u_mean, y[2000:] - model.y_mean
    x0 = baselines.initial_state(model, uu[:20], yy[:20])
    pred = baselines.one_step(model, x0, uu, yy) + model.y_mean
    return {"finite": bool(np.all(np.isfinite(pred))),
            "rmse": round_significant(float(np.sqrt(np.mean((pred - y[2000:]) ** 2))), 6),
            "first": round_significant(pred[:50].tolist(), 6)}
"""


def test_n4sid_one_step_is_finite_and_the_same_under_two_blas_settings():
    """N4SID (steady-state Kalman predictor) on a 4-state, 2-output system: the one-step prediction, at
    the precision fit.json records, is the same in this process (OpenBLAS's kernel for this CPU) as in one
    on two threads with the Prescott kernel (another CPU's code path: OPENBLAS_CORETYPE; measured: the
    unrounded predictions differ there in the 14th digit), and finite at the noise level. nfoursid's time-varying recursion (the anchor before issue 22) is what diverged."""
    here: dict = {}
    exec(compile(N4SID_SCRIPT, "n4sid", "exec"), here)
    other = {"OPENBLAS_NUM_THREADS": "2", "OPENBLAS_CORETYPE": "Prescott", "OMP_NUM_THREADS": "2"}
    script = N4SID_SCRIPT + "\nprint(json.dumps(prediction()))\n"
    done = subprocess.run(
        [sys.executable, "-c", script],
        env={**os.environ, **other},
        capture_output=True,
        text=True,
        check=True,
    )
    outputs = [here["prediction"](), json.loads(done.stdout)]
    assert outputs[0]["finite"] and outputs[0]["rmse"] < 3e-3  # noise 1e-3 per channel
    assert outputs[0] == outputs[1]


def _identity_variant(gain: float, seed: int = 0) -> protocol.Variant:
    """A reference → link axis (both rad): link = gain · reference(t) + noise (σ = 1 mrad)."""
    from pipeline.params import NetworkParams

    features = {
        "action": {"shape": [1], "names": ["a1"]},
        "observation.state": {"shape": [1], "names": ["a1"]},
    }
    provenance = {"units": {"action": "rad", "observation.state": "rad"}}
    model = ModelSpecParams(
        name="axis",
        inputs=[SignalParams(feature="action")],
        outputs=[SignalParams(feature="observation.state")],
        input_taps=[0, 1],
    )
    spec = specs.resolve(model, features, provenance, "test")
    rng = np.random.default_rng(seed)
    raw = []
    for _ in range(4):
        u = np.cumsum(rng.normal(0, 0.01, 400))
        raw.append(
            {"action": u[:, None], "observation.state": (gain * u + 1e-3 * rng.standard_normal(400))[:, None]}
        )
    episodes = specs.episodes_for(spec, raw)
    return protocol.Variant(
        "network", spec, episodes, specs.rows(spec, episodes), NetworkParams(hidden=[3]), LMParams(epochs=5)
    )


@pytest.mark.parametrize("gain, identity", [(1.0, True), (1.5, False)])
def test_where_output_equals_input_applies_the_search_starts_from_the_identity(gain, identity):
    """link = reference + noise: no deviation pays on validation, so the identity is the model (its weights
    fixed, predicting the input exactly); link = 1.5 reference: least squares pays and is kept. Without the
    identity gate the first case chooses least squares (it fits the noise), and fails."""
    variant = _identity_variant(gain)
    split = splits.by_episode(variant.rows, [400] * 4, [2], [3])
    fit = FitParams(search=SearchParams(structures=["linear"], input_taps=[], feature_sets=["raw"]))
    fitted = protocol.train(variant, split, fit, 0, "identity")
    gate = fitted.selection["identity_gate"]
    assert gate["kept"] is not identity
    x = variant.rows.x[split.parts[2]]
    predicted = scoring.network_predictor(fitted.net)(x)
    if identity:
        assert fitted.selection["chosen"].startswith("identity") and np.allclose(predicted[:, 0], x[:, 0])
    else:
        assert fitted.selection["chosen"] == "linear" and gate["paired_rmse_difference"]["ci95"][1] < 0


@pytest.mark.parametrize("gain", [1.0, 1.5])
def test_the_identity_gate_never_reads_a_test_row(gain):
    """The gate's paired interval and its decision are made on the validation episode: NaN in every test
    row's output changes neither the gate's record nor the search's table. A gate scored on the split's
    test rows (parts[2] where the validation view belongs) turns NaN or moves."""
    clean = _identity_variant(gain)
    split = splits.by_episode(clean.rows, [400] * 4, [2], [3])
    y = clean.rows.y.copy()
    y[split.parts[2]] = np.nan
    poisoned = dataclasses.replace(clean, rows=specs.Rows(clean.rows.x, y, clean.rows.episode, clean.rows.t))
    fit = FitParams(search=SearchParams(structures=["linear"], input_taps=[], feature_sets=["raw"]))
    records = [protocol.train(v, split, fit, 0, "identity").selection for v in (clean, poisoned)]
    assert records[0]["identity_gate"] == records[1]["identity_gate"]
    assert records[0] == records[1]
