"""The evaluation protocol (`pipeline.evaluation`) as a reviewer checks it.

Fold-level leakage: a test episode (or a test block) is poisoned with NaN or absurd values; everything the
protocol trains or selects before it scores (the network's scalers and weights, its early stop, the
free-run tuning, the linear ARX, the trivial rule's mean, the anchors' training series) must come out
bit-for-bit the same. Anchor sanity: a prediction that left the output's range by the stated multiple is
flagged as diverged, never scored as a number, and a diverged fold is counted, never dropped."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.evaluation import baselines, folds, intervals, protocol, scoring, splits, verdicts
from pipeline.nn import spec as specs
from pipeline.params import (
    FitParams,
    FreeRunParams,
    LMParams,
    ModelSpecParams,
    NetworkParams,
    SearchParams,
    SignalParams,
)
from tests.fit_helpers import NONLINEAR_FEATURES as FEATURES
from tests.fit_helpers import NONLINEAR_PROVENANCE as PROVENANCE
from tests.fit_helpers import nonlinear_system

EPISODES, FRAMES = 5, 240
POISONS = [np.nan, 1e9]


def _spec(training: str = "series_parallel") -> specs.Spec:
    model = ModelSpecParams(
        name="leak",
        inputs=[SignalParams(feature="observation.force")],
        outputs=[SignalParams(feature="observation.position")],
        input_taps=[1, 2],
        output_taps=[1, 2],
        training=training,
    )
    return specs.resolve(model, FEATURES, PROVENANCE, "test")


def _variant(spec: specs.Spec, poison: dict[int, tuple[int, float]] | None = None) -> protocol.Variant:
    """Five episodes of a known NARX; `poison` maps an episode to (first frame, value): from that frame on
    its input and output are replaced by the value."""
    raw = []
    for k in range(EPISODES):
        u, y = nonlinear_system(FRAMES, 40 + k)
        if poison and k in poison:
            first, value = poison[k]
            u, y = u.copy(), y.copy()
            u[first:], y[first:] = value, value
        raw.append({"observation.force": u[:, None], "observation.position": y[:, None]})
    episodes = specs.episodes_for(spec, raw)
    network = NetworkParams(hidden=[3], activation="tansig")
    trainer = LMParams(epochs=15, max_fail=3)
    return protocol.Variant("network", spec, episodes, specs.rows(spec, episodes), network, trainer)


# the structure search runs inside `protocol.train` (nested in every fold): a small one, with a network in it
FIT = FitParams(
    free_run=FreeRunParams(horizon_frames=20, epochs=4, max_fail=2),
    search=SearchParams(structures=["linear", "linear+network"], hidden=[[3]], initialisations=2),
)


def _trained_state(variant: protocol.Variant, split: splits.Split) -> dict:
    """Everything the protocol learns or selects on a split before it scores."""
    fitted = protocol.train(variant, split, FIT, 0, "leak")
    _, last_output = baselines.trivial(variant.spec, variant.rows, split)
    # the same rows without output taps: the trivial rule is then the training mean
    spec = variant.spec
    static = specs.Spec(
        spec.name, spec.inputs, spec.outputs, spec.input_taps, [], spec.training, spec.features
    )
    static_rows = specs.rows(static, variant.episodes, spec.memory)
    rule, training_mean = baselines.trivial(static, static_rows, split)
    assert rule == "training mean"
    probe = np.zeros((1, spec.n_regressors))
    return {
        "weights": {k: v.clone() for k, v in fitted.net.state_dict().items()},  # scalers included
        "stop": (fitted.result.stop_reason, fitted.result.epochs, fitted.result.best_epoch),
        "free_run": fitted.free_run,
        "selection": fitted.selection,  # the structure search's table: validation scores, never test
        "linear_theta": baselines.linear_theta(variant.rows, split),
        "trivial_mean": training_mean(probe[:, : static.n_regressors]),
        "trivial": last_output(probe),
        "anchor_series": baselines._series_of(variant.episodes, split.train_segments),
    }


def _assert_same(clean: dict, poisoned: dict) -> None:
    assert clean["weights"].keys() == poisoned["weights"].keys()
    for name, tensor in clean["weights"].items():
        assert torch.equal(tensor, poisoned["weights"][name]), name
    assert clean["stop"] == poisoned["stop"]
    assert clean["free_run"] == poisoned["free_run"]
    assert clean["selection"] == poisoned["selection"]
    for key in ("linear_theta", "trivial_mean", "trivial"):
        np.testing.assert_array_equal(clean[key], poisoned[key])
    for a, b in zip(clean["anchor_series"], poisoned["anchor_series"], strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("value", POISONS)
def test_a_poisoned_test_episode_changes_nothing_the_split_by_episode_learns(value):
    spec = _spec("free_run")  # the free-run tuning (validation episodes) is exercised too
    clean = _variant(spec)
    lengths = [len(e.y) for e in clean.episodes]
    split = splits.episode_split(clean.rows, lengths, (0.6, 0.2, 0.2), seed=3)
    (test,) = split.episodes["test"]
    poisoned = _variant(spec, {test: (0, value)})
    assert split.describe() == splits.episode_split(poisoned.rows, lengths, (0.6, 0.2, 0.2), 3).describe()
    state = _trained_state(clean, split)
    assert "skipped" not in state["free_run"]  # the tuning really ran on the validation episode
    _assert_same(state, _trained_state(poisoned, split))
    # and the poison is visible where it belongs: the test scores
    if np.isnan(value):
        scored = protocol.assess(poisoned, split, baselines.linear(poisoned.rows, split))
        assert scored["one_step"]["diverged"]


@pytest.mark.parametrize("value", POISONS)
def test_every_leave_one_episode_out_fold_trains_without_its_test_episode(monkeypatch, value):
    """The fold protocol itself (`folds.fold_scores`), instrumented at its `train` call: fold k's network,
    scaler and early stop are the same whether episode k is clean or poisoned."""
    spec = _spec()
    clean = _variant(spec)
    lengths = [len(e.y) for e in clean.episodes]
    learned: list[dict] = []
    real_train = folds.train

    def recording_train(variant, split, fit, seed, desc):
        fitted = real_train(variant, split, fit, seed, desc)
        learned.append(
            {
                "weights": {k: v.clone() for k, v in fitted.net.state_dict().items()},
                "stop": (fitted.result.stop_reason, fitted.result.epochs, fitted.result.best_epoch),
            }
        )
        return fitted

    monkeypatch.setattr(folds, "train", recording_train)
    for k, (val, test) in enumerate(splits.loeo_folds(EPISODES, EPISODES)):
        assert test == [k] and k not in val
        learned.clear()
        clean_row = folds.fold_scores([clean], lengths, FIT, 0, (k, val, test))
        poisoned_row = folds.fold_scores([_variant(spec, {k: (0, value)})], lengths, FIT, 0, (k, val, test))
        (a, b) = learned
        assert a["stop"] == b["stop"]
        for name, tensor in a["weights"].items():
            assert torch.equal(tensor, b["weights"][name]), (k, name)
        assert clean_row["network"]["stop_reason"] == poisoned_row["network"]["stop_reason"]
        # the test episode is what was scored: its poison shows in the fold's test error
        assert poisoned_row["network"]["linear"]["one_step"] != clean_row["network"]["linear"]["one_step"]


@pytest.mark.parametrize("value", POISONS)
def test_contiguous_splits_learn_nothing_from_the_test_block(value):
    """One or two episodes: the test block (every frame from b on) can be poisoned without changing the
    model, the stop, the linear ARX, the trivial mean or the anchors' series; the same for the DaISy-style
    estimation/validation halves, whose anchors estimate on the whole first half."""
    spec = _spec()
    clean = _variant(spec)
    lengths = [len(e.y) for e in clean.episodes]
    block = splits.blocks(clean.rows, lengths, (0.6, 0.2, 0.2), spec.memory)
    first_test = {e: lo for e, lo, _ in block.segments}
    poisoned = _variant(spec, {e: (lo, value) for e, lo in first_test.items()})
    _assert_same(_trained_state(clean, block), _trained_state(poisoned, block))

    halves = splits.estimation_validation(clean.rows, FRAMES, FRAMES // 2, 0.85, spec.memory)
    assert halves.train_segments == [(0, 0, FRAMES // 2)]
    poisoned = _variant(spec, {0: (FRAMES // 2, value)})
    _assert_same(_trained_state(clean, halves), _trained_state(poisoned, halves))


def test_split_parts_are_disjoint_and_separated_by_the_memory():
    spec = _spec()
    rows = _variant(spec).rows
    lengths = [FRAMES] * EPISODES
    for split in (
        splits.blocks(rows, lengths, (0.6, 0.2, 0.2), spec.memory),
        splits.estimation_validation(rows, FRAMES, FRAMES // 2, 0.85, spec.memory),
    ):
        train, val, test = split.parts
        assert not set(train) & set(val) and not set(train) & set(test) and not set(val) & set(test)
        for e, lo, _ in split.segments:
            mine = rows.episode == e
            # every test row reads frames t - memory .. t: none before the test block's first frame
            assert rows.t[np.intersect1d(test, np.flatnonzero(mine))].min() - spec.memory >= lo
            assert rows.t[np.intersect1d(train, np.flatnonzero(mine))].max() < lo
    for val, test in splits.loeo_folds(EPISODES, EPISODES):
        split = splits.by_episode(rows, lengths, val, test)
        assert set(rows.episode[split.parts[0]]).isdisjoint(val + test)
        assert set(rows.episode[split.parts[2]]) == set(test)


# ---------------------------------------------------------------------------------------- anchor sanity


def _position_spec() -> specs.Spec:
    model = ModelSpecParams(
        name="tip",
        inputs=[SignalParams(feature="observation.force")],
        outputs=[SignalParams(feature="observation.tip_position", channels=["x", "y"])],
    )
    features = {
        "observation.force": {"shape": [1], "names": ["drive"]},
        "observation.tip_position": {"shape": [2], "names": ["x", "y"]},
    }
    provenance = {"units": {"observation.force": "N", "observation.tip_position": "m"}}
    return specs.resolve(model, features, provenance, "test")


def test_an_absurd_anchor_is_flagged_as_diverged_not_scored():
    """N4SID's one-step once reached 1e11 mm on the flexarm (fit.json): with the divergence rule that is a
    divergence (every error null, `diverged` true), and the headline the folds compare is None."""
    spec = _position_spec()
    rng = np.random.default_rng(0)
    y = 0.8 + 0.1 * rng.standard_normal((200, 2))  # a tip within ~0.5 m
    absurd = y + 1e8  # 1e11 mm away, finite
    sane = y + 1e-3
    flagged = scoring.scores(spec, y, absurd)
    assert flagged["diverged"] and flagged["euclidean_mm"]["observation.tip_position"] is None
    assert flagged["mean_fit_percent"] is None and scoring.headline(flagged) is None
    kept = scoring.scores(spec, y, sane)
    assert not kept["diverged"] and scoring.headline(kept) == pytest.approx(np.sqrt(2), rel=1e-9)


def test_the_anchor_path_flags_an_absurd_anchor_beside_a_sane_one(monkeypatch):
    """Through `anchors_for` (the path fit, its folds and real take): an N4SID whose one-step is 1e11 mm
    off is diverged under the rule and the SysIdentPy beside it is scored normally."""
    spec = _spec()
    variant = _variant(spec)
    lengths = [len(e.y) for e in variant.episodes]
    split = splits.by_episode(variant.rows, lengths, [1], [0])

    def series(offset: float):
        def fit_anchor(spec, episodes, *rest):
            split = rest[-2]
            out = {}
            for e, lo, hi in split.segments:
                y = episodes[e].y[lo:hi]
                out[e] = (lo, y + offset, y + 1e-3)
            return baselines.Anchor(out, spec.memory, f"offset {offset}", {})

        return fit_anchor

    monkeypatch.setattr(baselines, "n4sid", series(1e8))
    monkeypatch.setattr(baselines, "sysidentpy_narx", series(1e-3))
    settings = FitParams().anchors
    flagged = baselines.anchors_for(spec, variant.episodes, variant.rows, split, settings)
    assert flagged["n4sid"]["one_step"]["diverged"] and scoring.headline(flagged["n4sid"]["one_step"]) is None
    assert not flagged["n4sid"]["free_run"]["diverged"]
    assert scoring.headline(flagged["sysidentpy"]["one_step"]) == pytest.approx(1e-3, rel=1e-9)


def test_the_divergence_rule_is_a_stated_multiple_of_the_output_range():
    y = np.column_stack([np.linspace(0.0, 2.0, 50), np.full(50, 5.0)])  # range 2, and a constant channel
    m = scoring.DIVERGENCE_MULTIPLE
    inside = y.copy()
    inside[10, 0] = 2.0 + 0.9 * m * 2.0
    inside[11, 1] = 5.0 - 0.9 * m * 5.0  # a constant channel: measured against its magnitude
    assert not scoring.diverged(y, inside).any()
    beyond = inside.copy()
    beyond[20, 0] = 0.0 - 1.1 * m * 2.0
    beyond[21, 1] = 5.0 + 1.1 * m * 5.0
    beyond[22, 0] = np.inf
    assert np.flatnonzero(scoring.diverged(y, beyond)).tolist() == [20, 21, 22]
    assert np.flatnonzero(scoring.diverged(y, beyond, None)).tolist() == [22]


def test_a_free_run_that_grows_without_bound_but_stays_finite_is_a_divergence():
    """An unstable model (DaISy's ARX(5,5) reached 1e19): y(t) = 1.5 y(t-1) stays finite over the episode,
    so only the multiple of the range catches it."""
    spec = _spec()
    variant = _variant(spec)
    lengths = [len(e.y) for e in variant.episodes]
    split = splits.by_episode(variant.rows, lengths, [1], [0])
    unstable = lambda x: 1.5 * x[:, [2]] + 0.1  # noqa: E731 (regressors: u(t-1), u(t-2), y(t-1), y(t-2))
    flagged = protocol.assess(variant, split, unstable)
    assert flagged["free_run"]["diverged"] and flagged["free_run"]["mean_fit_percent"] is None
    assert not flagged["one_step"]["diverged"]  # one step ahead the same model is merely poor
    free = scoring.free_run(variant.spec, unstable, variant.episodes, split, variant.rows)
    assert np.all(np.isfinite(free))  # finite throughout: only the multiple of the range catches it


def test_a_diverged_anchor_is_never_a_win_or_a_number_in_the_verdicts():
    spec = _position_spec()
    rng = np.random.default_rng(1)
    y = 0.8 + 0.1 * rng.standard_normal((100, 2))
    good = scoring.scores(spec, y, y + 1e-3)
    worse = scoring.scores(spec, y, y + 2e-3)
    absurd = scoring.scores(spec, y, y + 1e8)
    entry = {
        "network": {"one_step": worse, "free_run": worse},
        "linear": {"one_step": good, "free_run": good},
        "trivial": {"one_step": absurd, "free_run": absurd},
        "anchors": {"n4sid": {"one_step": absurd, "free_run": absurd}},
    }
    notes = verdicts.losses(entry)
    assert notes == [f"{mode}: linear 1.414 < network 2.828" for mode in verdicts.MODES]
    diverged_net = {**entry, "network": {"one_step": absurd, "free_run": absurd}}
    assert "one_step: the network diverged where linear did not" in verdicts.losses(diverged_net)
    assert not any("n4sid" in n for n in verdicts.losses(diverged_net))  # both diverged: no comparison


def test_a_diverged_fold_is_counted_never_dropped():
    assert intervals.interval([1.0, 2.0, 3.0]) == {
        "mean": 2.0,
        "ci95": pytest.approx([-0.484, 4.484], abs=1e-3),
        "folds": 3,
    }
    counted = intervals.interval([1.0, None, 2.0, 3.0])
    # a diverged fold leaves no mean behind: the model's mean is None, the finite folds' beside it, labelled
    assert counted["folds"] == 4 and counted["diverged_folds"] == 1 and counted["mean"] is None
    assert counted["finite_folds"]["mean"] == 2.0 and counted["finite_folds"]["folds"] == 3
    all_lost = intervals.interval([None, None])
    assert all_lost["mean"] is None and all_lost["diverged_folds"] == 2
    paired = intervals.paired_interval([1.0, 2.0, None, 4.0], [0.5, None, 1.0, 1.0])
    assert paired["mean"] is None and paired["diverged_folds"] == 2
    assert paired["finite_folds"]["mean"] == pytest.approx(1.75)
    with pytest.raises(ValueError, match="differ in number"):
        intervals.paired_interval([1.0], [1.0, 2.0])


def test_fold_summaries_count_a_diverged_fold():
    row = {"network": {"network": {}, "linear": {}, "trivial": {}, "stop_reason": "validation stop"}}
    per_fold = []
    for k, net in enumerate([1.0, None, 3.0]):
        fold = {"network": {name: dict(row["network"][name]) for name in ("network", "linear", "trivial")}}
        fold["network"]["stop_reason"] = "validation stop" if k else "epoch limit"
        for mode in verdicts.MODES:
            fold["network"]["network"][mode] = net
            fold["network"]["linear"][mode] = 2.0
            fold["network"]["trivial"][mode] = 4.0
        per_fold.append(fold)
    summary, paired = folds.summarise(per_fold, ["network"])
    network = summary["free_run"]["network"]
    assert network["diverged_folds"] == 1 and network["folds"] == 3 and network["mean"] is None
    assert paired["one_step"]["network_minus_linear"]["diverged_folds"] == 1
    assert paired["one_step"]["network_minus_trivial"]["finite_folds"]["mean"] == pytest.approx(-2.0)
    verdict = summary["free_run"]["against_best_baseline"]
    assert verdict["best_baseline"] == "linear" and "1 of 3 folds diverged" in verdict["verdict"]
    assert summary["validation_stops"] == "2 of 3 folds"


# ------------------------------------------------------------------------------------------ bootstrap


def test_the_group_bootstrap_serves_the_delay_stage_and_covers_the_mean():
    """`bootstrap_groups` with fit-delay's statistic (MAE over resampled blocks) and generator gives
    `delay.scoring.block_bootstrap`'s interval exactly (it can replace that copy), and a group mean's
    interval brackets the mean of all groups."""
    from pipeline.delay import scoring as delay_scoring

    rng = np.random.default_rng(7)
    errors = [np.abs(rng.normal(0.01 * (1 + k % 3), 0.004, 200 + 10 * k)) for k in range(12)]
    sums = np.array([e.sum() for e in errors])
    counts = np.array([len(e) for e in errors])
    expected = delay_scoring.interval(
        delay_scoring.block_bootstrap(sums[None], counts, np.random.default_rng(5), 300)[0], 1e3
    )
    thin = [e[::5] for e in errors]
    got = intervals.bootstrap_groups(
        len(errors),
        {
            "mae": lambda pick: sums[pick].sum() / counts[pick].sum(),
            "p95": lambda pick: np.percentile(np.concatenate([thin[i] for i in pick]), 95),
        },
        np.random.default_rng(5),
        300,
    )
    assert [round(v * 1e3, 4) for v in got["mae"]] == expected
    low, high = got["mae"]
    assert low < sums.sum() / counts.sum() < high
    p95_low, p95_high = got["p95"]
    assert p95_low < np.percentile(np.concatenate(thin), 95) < p95_high
    # the interval narrows with more groups of the same kind (whole groups are resampled, not rows)
    wide = intervals.bootstrap_groups(3, {"mae": lambda p: sums[:3][p].sum() / counts[:3][p].sum()}, rng, 300)
    assert wide["mae"][1] - wide["mae"][0] > high - low
