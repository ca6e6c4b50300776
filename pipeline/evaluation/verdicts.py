"""Verdicts: where a network loses to a baseline, and which of several candidates is best, stated as
sentences with the numbers, either way (a comparison is reported whichever side it falls on)."""

from __future__ import annotations

import numpy as np

from pipeline.evaluation.scoring import headline

MODES = ("one_step", "free_run")


def losses(entry: dict) -> list[str]:
    """Where the network's test score is worse than a baseline's, per mode (the metric: the headline); a
    network that diverged where a baseline did not is a loss too."""
    notes = []
    net = entry["network"]
    others = {"linear": entry["linear"], "trivial": entry["trivial"]}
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


def fit_percent_verdict(challenger: str, value: float | None, reference: str, reference_value: float) -> str:
    """'<challenger> v % beats <reference>' or '... does not beat <reference> by d points' (fit %: higher is
    better); a diverged challenger (None) does not beat anything."""
    if value is not None and value > reference_value:
        return f"{challenger} {value:.2f} % beats {reference}"
    margin = None if value is None else round(reference_value - value, 2)
    return f"{challenger} {value} % does not beat {reference} by {margin} points"
