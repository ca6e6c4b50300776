"""Verdicts: where a network loses to a baseline, and which of several candidates is best, stated as
sentences with the numbers, either way (a comparison is reported whichever side it falls on)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.evaluation.scoring import headline

MODES = ("one_step", "free_run")


def losses(entry: dict) -> list[str]:
    """Where the network's test score is worse than a baseline's, per mode (the metric: the headline); a
    network that diverged where a baseline did not is a loss too."""
    notes = []
    net = entry["network"]
    others = {k: entry[k] for k in ("linear", "kinematic_fir", "trivial") if k in entry}
    others.update({k: v for k, v in entry.get("anchors", {}).items() if "one_step" in v})
    for mode in MODES:
        mine = headline(net[mode])
        for name, other in others.items():
            theirs = headline(other[mode])
            if mine is None and theirs is not None:
                notes.append(f"{mode}: the network diverged where {name} did not")
            elif mine is not None and theirs is not None and theirs < mine:
                notes.append(f"{mode}: {name} {theirs:.4g} < network {mine:.4g}")
    return notes


def best(values: dict[str, float | None]) -> str:
    """The candidate with the highest value (a fit %); a diverged one (None) ranks last."""
    return max(values, key=lambda k: -np.inf if values[k] is None else values[k])


def lowest(values: Mapping[Any, float | None]) -> Any:
    """The candidate with the lowest value (an error); a diverged one (None) ranks last, ties go to the first."""
    return min(values, key=lambda k: np.inf if values[k] is None else values[k])


def fit_percent_verdict(challenger: str, value: float | None, reference: str, reference_value: float) -> str:
    """'<challenger> v % beats <reference>' or '... does not beat <reference> by d points' (fit %: higher is
    better); a diverged challenger (None) does not beat anything."""
    if value is not None and value > reference_value:
        return f"{challenger} {value:.2f} % beats {reference}"
    margin = None if value is None else round(reference_value - value, 2)
    return f"{challenger} {value} % does not beat {reference} by {margin} points"


def paired_verdict(model: str, baseline: str, paired: dict, unit: str = "") -> str:
    """A sentence from a paired interval of (model − baseline) errors (lower is better): better where the
    whole 95 % interval lies below zero, worse where it lies above, else no difference the folds resolve."""
    unit = f" {unit}" if unit else ""
    if paired.get("mean") is None:
        lost = paired.get("diverged_folds", 0)
        return f"{model} against {baseline}: no paired mean ({lost} of {paired.get('folds')} folds diverged)"
    mean, ci = paired["mean"], paired.get("ci95")
    if ci is None:
        return f"{model} − {baseline}: {mean:+.4g}{unit} on {paired['folds']} fold(s), no interval"
    span = f"{mean:+.4g}{unit}, 95 % interval [{ci[0]:+.4g}, {ci[1]:+.4g}]"
    if ci[1] < 0:
        return f"{model} beats {baseline}: {span}"
    if ci[0] > 0:
        return f"{model} loses to {baseline}: {span}"
    return f"{model} and {baseline} do not differ on these folds: {span}"


def against_best_baseline(summary: dict, paired: dict, baselines: list[str], model: str = "network") -> dict:
    """The model against the baseline with the lowest mean fold error (a diverged baseline ranks last),
    with the paired interval of their per-fold differences and the sentence."""
    means = {b: summary[b]["mean"] for b in baselines if b in summary}
    best_name = lowest(means)
    pair = paired[f"{model}_minus_{best_name}"]
    return {
        "best_baseline": best_name,
        "paired_difference": pair,
        "verdict": paired_verdict(model, best_name, pair),
    }
