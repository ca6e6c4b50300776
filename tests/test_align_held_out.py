"""Align's delays for leave-one-episode-out folds (issue 22, item 4): the delays a fold's rows are aligned
with are estimated without its test episode, and fit's fold re-aligns its rows with them.

An injected anomaly (one episode whose response lags by far more than the others') must move the delays
every episode is aligned with, and must not move the delays of the fold that tests that episode."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import signal

from pipeline.align import held_out, shift
from pipeline.errors import FlexidError
from pipeline.evaluation import folds, protocol
from pipeline.lerobot_io.dataset import Dataset
from pipeline.nn import spec as specs
from pipeline.params import ModelSpecParams, NetworkParams, SignalParams

FPS = 100.0
FRAMES = 2000  # 20 s an episode: the rig's records are 10-12 s at 100 fps, with three channels
TRUE_S, ANOMALY_S = 0.20, 0.32


def _episode(rng: np.random.Generator, delay_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A band-limited command (1 Hz) and a response that is the command delayed by `delay_s` plus 1 % noise."""
    source = signal.sosfiltfilt(
        signal.butter(4, 1.0, fs=FPS, output="sos"), rng.standard_normal(FRAMES + 300)
    )
    grid = np.arange(len(source)) / FPS - 1.5
    t = np.arange(FRAMES) / FPS
    command = np.interp(t, grid, source)
    response = np.interp(t - delay_s, grid, source) + 0.01 * np.std(source) * rng.standard_normal(FRAMES)
    return command, response


def _recording(delays_s: list[float]) -> tuple[dict, list[slice]]:
    rng = np.random.default_rng(7)
    pairs = [_episode(rng, d) for d in delays_s]
    cols = {
        "action": np.concatenate([c for c, _ in pairs])[:, None].astype(np.float32),
        "observation.state": np.concatenate([r for _, r in pairs])[:, None].astype(np.float32),
    }
    return cols, [slice(k * FRAMES, (k + 1) * FRAMES) for k in range(len(delays_s))]


@pytest.fixture(scope="module")
def joint_params(default_params):
    """The default align section on one joint channel, without the tip (no rig) and with a short bootstrap."""
    align = default_params.align.model_copy(update={"tip_response": None, "bootstrap": 40})
    return default_params.model_copy(update={"align": align, "rig": None})


def test_an_anomalous_test_episode_cannot_move_its_folds_delays(joint_params):
    cols, parts = _recording([ANOMALY_S, TRUE_S, TRUE_S, TRUE_S])
    every = held_out.advances(cols, parts, ["joint1"], joint_params, FPS, with_tip=False)
    without = held_out.without_each_episode(cols, parts, ["joint1"], joint_params, FPS, with_tip=False)
    (pooled,) = every["observation.state"]
    (fold0,) = without[0]["observation.state"]
    (fold1,) = without[1]["observation.state"]
    # the anomaly pulls the delay every episode is aligned with (measured: 0.224 s) ...
    assert pooled - TRUE_S > 0.005
    # ... and cannot reach the fold that tests it: the clean episodes' delay, within the estimator's 2 ms
    assert abs(fold0 - TRUE_S) < 0.002
    # a fold whose training episodes hold the anomaly sees it (more of it than the pooled estimate)
    assert fold1 - TRUE_S > pooled - TRUE_S
    summary = held_out.summary(every, without)
    assert summary["per_episode"][0]["largest_change_ms"] == pytest.approx(
        abs(pooled - fold0) * 1e3, abs=1e-3
    )


def _source_and_aligned(delays: dict) -> tuple[Dataset, Dataset, dict]:
    cols, parts = _recording([TRUE_S] * 4)
    episodes = [{k: v[p] for k, v in cols.items()} for p in parts]
    for e in episodes:
        e["observation.state_valid"] = np.ones(FRAMES, bool)
    features = {
        "action": {"dtype": "float32", "shape": [1], "names": ["joint1"]},
        "observation.state": {"dtype": "float32", "shape": [1], "names": ["joint1"]},
        "observation.state_valid": {"dtype": "bool", "shape": [1], "names": None},
    }
    provenance = {"units": {"action": "rad", "observation.state": "rad"}, "fps": FPS}
    source = Dataset("unaligned", episodes, features, provenance)
    dtypes = {k: f["dtype"] for k, f in features.items()}
    aligned = Dataset(
        "aligned", shift.realigned_episodes(episodes, dtypes, delays, FPS), features, dict(provenance)
    )
    return source, aligned, dtypes


def test_realigned_episodes_are_the_frames_align_writes():
    """`realigned_episodes` on loaded episodes and `aligned_episodes` (what align writes) on columns agree
    bit for bit, the cut from the largest advance included."""
    delays = {"observation.state": [0.2137]}
    source, aligned, _ = _source_and_aligned(delays)
    cols = {k: np.concatenate([e[k] for e in source.episodes]) for k in source.features}
    parts = [slice(k * FRAMES, (k + 1) * FRAMES) for k in range(4)]
    written = shift.aligned_episodes(cols, parts, source.features, delays, FPS)
    assert [len(e) for e in written] == [FRAMES - 22] * 4  # ceil(21.37 frames)
    for mine, theirs in zip(aligned.episodes, written, strict=True):
        for k, values in theirs.frames.items():
            np.testing.assert_array_equal(mine[k].reshape(values.shape), values)


def _variant(dataset: Dataset) -> protocol.Variant:
    model = ModelSpecParams(
        name="joint",
        inputs=[SignalParams(feature="action")],
        outputs=[SignalParams(feature="observation.state")],
        input_taps=[0, 10],
    )
    spec = specs.resolve(model, dataset.features, dataset.provenance, "test")
    episodes = specs.episodes_for(spec, dataset.episodes)
    return protocol.Variant("network", spec, episodes, specs.rows(spec, episodes), NetworkParams(), None)


def test_a_fold_is_aligned_with_the_delays_estimated_without_its_test_episode():
    applied = {"observation.state": [0.2]}
    source, aligned, _ = _source_and_aligned(applied)
    # fold 0's delays differ (its episode left out), fold 1's came out equal
    without = [{"observation.state": [0.2043]}, applied, applied, applied]
    aligned.provenance["held_out_delays"] = {"all_episodes_s": applied, "without_episode_s": without}
    held = folds.HeldOutDelays.of(aligned, source)
    variants = [_variant(aligned)]
    lengths = [len(e.y) for e in variants[0].episodes]

    def rebuild(episodes):  # the stage's own builder: every variant made again from the fold's episodes
        return [_variant(dataclasses.replace(aligned, episodes=episodes))]

    same, same_lengths, entry = folds.fold_variants(variants, lengths, held, [1], rebuild)
    assert same is variants and same_lengths == lengths and "came out equal" in entry["rows"]

    moved, moved_lengths, entry = folds.fold_variants(variants, lengths, held, [0], rebuild)
    assert entry["largest_change_ms"] == pytest.approx(4.3)
    expected = specs.rows(variants[0].spec, specs.episodes_for(variants[0].spec, held.realigned(without[0])))
    np.testing.assert_array_equal(moved[0].rows.x, expected.x)
    np.testing.assert_array_equal(moved[0].rows.y, expected.y)
    # the responses moved by 0.43 frames: the fold's targets are not the aligned dataset's
    assert np.abs(moved[0].rows.y - variants[0].rows.y[: len(moved[0].rows.y)]).max() > 1e-3
    assert moved_lengths == lengths  # the same cut (ceil of 20.43 frames = 21)


def test_a_source_that_does_not_give_back_the_aligned_frames_is_refused():
    applied = {"observation.state": [0.2]}
    source, aligned, _ = _source_and_aligned(applied)
    aligned.provenance["held_out_delays"] = {"all_episodes_s": applied, "without_episode_s": [applied] * 4}
    other, _, _ = _source_and_aligned(applied)
    other.episodes[2]["observation.state"] = other.episodes[2]["observation.state"] + 1e-3
    with pytest.raises(FlexidError, match="not the dataset align read"):
        folds.HeldOutDelays.of(aligned, other)
    with pytest.raises(FlexidError, match="needs the unaligned dataset"):
        folds.HeldOutDelays.of(aligned, None)
    assert folds.HeldOutDelays.of(source, source) is None  # no held-out delays: nothing to re-align
