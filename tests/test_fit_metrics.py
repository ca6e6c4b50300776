"""The committed fit.json (what the README quotes) states the headline relations on the honest split:
errors measured on held-out episodes, leave-one-episode-out intervals that contain their own means and
the exported model's error, and paired differences (per fold, same rows) whose intervals exclude zero."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.evaluation.scoring import headline

METRICS = Path(__file__).resolve().parents[1] / "reports" / "metrics" / "fit.json"


@pytest.fixture(scope="module")
def metrics():
    return json.loads(METRICS.read_text())


@pytest.mark.parametrize("name", ["forward", "inverse"])
def test_exported_numbers_are_by_episode_with_a_leave_one_episode_out_interval(metrics, name):
    entry = metrics["models"][name]
    split = entry["split"]
    assert split["scheme"] == "episode"
    groups = [set(split["episodes"][k]) for k in ("train", "val", "test")]
    assert not (groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2])
    loeo = entry["loeo"]["summary"]["free_run"]["network"]
    assert loeo["folds"] >= 5
    low, high = loeo["ci95"]
    assert low < loeo["mean"] < high
    # the exported model's held-out error is one more draw of the same quantity: inside the fold interval
    assert low <= headline(entry["test"]["network"]["free_run"]) <= high


@pytest.mark.parametrize("name", ["forward", "inverse"])
def test_alignment_and_the_network_win_on_the_same_rows_beyond_their_intervals(metrics, name):
    paired = metrics["models"][name]["loeo"]["paired_differences"]["free_run"]
    # network minus the other, per fold: an interval entirely below zero is a win beyond the fold spread
    for other in ("unaligned", "linear", "trivial"):
        interval = paired[f"network_minus_{other}"]
        assert interval["folds"] >= 5 and interval["ci95"][1] < 0, (other, interval)
    # the effect sizes: alignment removes at least a third of the unaligned error (measured: 57 % and 42 %)
    summary = metrics["models"][name]["loeo"]["summary"]["free_run"]
    assert summary["network"]["mean"] < 0.67 * summary["unaligned"]["mean"]
