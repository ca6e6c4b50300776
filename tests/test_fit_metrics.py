"""The fit stage's headline protocol on a known system whose answers follow from how it was made: errors on
held-out episodes, one leave-one-episode-out fold per episode with Student-t intervals over the folds, and
paired differences (per fold, on the same rows) that exclude zero where the effect is large by construction.

The system (tests/fit_helpers.nonlinear_system) is a saturating actuator into a second-order plant, and the
model is a NARX with exactly its regressors (y(t-1), y(t-2), u(t-1), u(t-2)). The "unaligned" dataset is
the same recording with the output 8 frames late: u(t-1) and u(t-2) then fall in other hold levels of the
input (held 5 frames) than the one that drives y, so the unaligned model sees no input at all and its
free run errs by about the output's own spread (RMSE near the standard deviation of y), while the aligned
one has the system's structure (measured: under 1 % of that spread). The linear ARX on the same regressors
cannot follow the saturation, and the trivial predictor's free run holds the initial output."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from pipeline.evaluation.scoring import headline
from pipeline.params import FitParams, ModelSpecParams, SignalParams
from pipeline.stages import fit
from tests.fit_helpers import assert_anchors_sane, nonlinear_system, write_dataset

pytestmark = pytest.mark.slow

EPISODES, FRAMES, LATE = 5, 300, 8
NAMES = {"observation.force": ["drive"], "observation.position": ["carriage"]}
UNITS = {"observation.force": "N", "observation.position": "m"}


@pytest.fixture(scope="module")
def known(tmp_path_factory, smoke_params):
    root = tmp_path_factory.mktemp("known")
    aligned, unaligned = [], []
    for k in range(EPISODES):
        u, y = nonlinear_system(FRAMES, 10 + k)
        aligned.append({"observation.force": u, "observation.position": y})
        late = np.concatenate([np.zeros(LATE), y[:-LATE]])
        unaligned.append({"observation.force": u, "observation.position": late})
    signals = {
        "inputs": [SignalParams(feature="observation.force")],
        "outputs": [SignalParams(feature="observation.position")],
    }
    params = smoke_params.model_copy(
        update={
            "fit": FitParams(
                models=[ModelSpecParams(name="narx", input_taps=[1, 2], output_taps=[1, 2], **signals)],
                network={"hidden": [6], "activation": "tansig"},
                lm={"epochs": 30, "max_fail": 8},
                search={"initialisations": 1},  # each structure once (test time)
                fractions=[0.6, 0.2, 0.2],
                anchors={"n4sid_orders": [2], "n4sid_block_rows": 5},
            )
        }
    )
    metrics = fit.run(
        params,
        write_dataset(root / "aligned", aligned, NAMES, UNITS),
        write_dataset(root / "unaligned", unaligned, NAMES, UNITS),
        root / "models",
        root / "fit.json",
        root / "plots",
    )
    outputs = np.concatenate([e["observation.position"] for e in aligned])
    return metrics["models"]["narx"], float(outputs.std())


def _t_interval(values: list[float]) -> tuple[float, float, float]:
    v = np.asarray(values, dtype=float)
    half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
    return float(v.mean()), float(v.mean() - half), float(v.mean() + half)


def test_every_episode_is_held_out_once_and_the_exported_split_is_disjoint(known):
    entry, _ = known
    split = entry["split"]
    assert split["scheme"] == "episode"
    groups = [set(split["episodes"][k]) for k in ("train", "val", "test")]
    assert all(groups) and not (groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2])
    loeo = entry["loeo"]
    assert loeo["folds"] == EPISODES and len(loeo["per_fold"]) == EPISODES
    assert sorted(e for f in loeo["per_fold"] for e in f["test"]) == list(range(EPISODES))
    for f in loeo["per_fold"]:
        assert not set(f["val"]) & set(f["test"])
    assert loeo["summary"]["free_run"]["network"]["folds"] == EPISODES


def test_fold_intervals_are_student_t_over_the_per_fold_errors(known):
    entry, _ = known
    loeo = entry["loeo"]
    for mode in ("one_step", "free_run"):
        for name, values in (
            ("network", [f["network"]["network"][mode] for f in loeo["per_fold"]]),
            ("linear", [f["network"]["linear"][mode] for f in loeo["per_fold"]]),
            ("unaligned", [f["unaligned"]["network"][mode] for f in loeo["per_fold"]]),
        ):
            mean, low, high = _t_interval(values)
            summary = loeo["summary"][mode][name]
            assert summary["mean"] == pytest.approx(mean, rel=1e-9), (mode, name)
            assert summary["ci95"] == pytest.approx([low, high], rel=1e-9, abs=1e-12), (mode, name)


def test_the_network_wins_on_the_same_rows_beyond_the_fold_spread(known):
    entry, scale = known
    loeo = entry["loeo"]
    paired = loeo["paired_differences"]["free_run"]
    mine = [f["network"]["network"]["free_run"] for f in loeo["per_fold"]]
    for other, per_fold in (
        ("unaligned", [f["unaligned"]["network"]["free_run"] for f in loeo["per_fold"]]),
        ("linear", [f["network"]["linear"]["free_run"] for f in loeo["per_fold"]]),
        ("trivial", [f["network"]["trivial"]["free_run"] for f in loeo["per_fold"]]),
    ):
        mean, low, high = _t_interval([a - b for a, b in zip(mine, per_fold, strict=True)])
        interval = paired[f"network_minus_{other}"]
        assert interval["folds"] == EPISODES
        assert interval["mean"] == pytest.approx(mean, rel=1e-9)
        assert interval["ci95"] == pytest.approx([low, high], rel=1e-9)
        assert high < 0, (other, interval)  # a win beyond the spread of the folds
    summary = loeo["summary"]["free_run"]
    # the unaligned model sees no input: its free run is about the output's spread (RMSE ~ std of y)
    assert summary["unaligned"]["mean"] > 0.5 * scale
    # the aligned NARX has the system's own structure: under 5 % of that spread, and a tenth of unaligned
    assert summary["network"]["mean"] < 0.05 * scale
    assert summary["network"]["mean"] < 0.1 * summary["unaligned"]["mean"]
    # the exported model (trained on its own split) meets the same bound on its held-out episode
    exported = headline(entry["test"]["network"]["free_run"])
    assert exported < 0.05 * scale


def test_anchors_on_the_known_system_are_sane(known):
    entry, scale = known
    assert set(entry["test"]["anchors"]) == {"sysidentpy", "n4sid"}
    assert_anchors_sane(entry["test"]["anchors"], scale)
