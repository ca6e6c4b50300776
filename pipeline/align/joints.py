"""Per-joint delays: each channel of the joint response (the encoders) against the same channel of the
reference (the commands), by the cross-correlation of `pipeline.align.xcorr`, pooled over the episodes,
with the wave-propagation prior of `pipeline.align.wave` beside it.

Each episode's correlation sums are computed on their own (a task each, on `workers`) and pooled in
episode order, so the estimate is the same however many workers computed them. The prior bounds the search
window from below only where it is a delay the data can show (`wave.Prior.quasi_static` false).
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline import parallel
from pipeline.align import wave, xcorr
from pipeline.parallel import SERIAL, Workers
from pipeline.params import AlignParams, LinkParams

# the align section's fields that xcorr.Settings takes under the same name
SETTINGS_FIELDS = (
    "min_peak_corr",
    "max_ci_s",
    "ambiguity_ratio",
    "prewhiten",
    "ar_order",
    "bootstrap",
    "block_s",
)


def settings_for(align: AlignParams, window_s: tuple[float, float], seed: int) -> xcorr.Settings:
    """The cross-correlation settings of the align section, over the lag window `window_s`."""
    shared = {name: getattr(align, name) for name in SETTINGS_FIELDS}
    return xcorr.Settings(window_s=window_s, seed=seed, windows=align.consistency_windows, **shared)


def describe_method(align: AlignParams, windows_used: list[int] | None = None) -> str:
    """The estimator in words, as align.json states it. `windows_used`: the sub-window counts the joints'
    consistency checks used (fewer than align.consistency_windows for a short record: each part must hold
    enough bootstrap blocks), so that the text says what was done, not what was asked."""
    asked = align.consistency_windows
    if windows_used and sorted(set(windows_used)) != [asked]:
        shown = "/".join(str(w) for w in sorted(set(windows_used)))
        windows = f"{shown} equal sub-windows (align.consistency_windows asks {asked}; a part must hold enough blocks)"
    else:
        windows = f"{asked} equal sub-windows"
    return (
        "FFT cross-correlation as a Pearson coefficient per lag over the valid overlap (means removed per lag)"
        + (", pre-whitened" if align.prewhiten else "")
        + f", cubic-spline sub-sample peak, {align.bootstrap}-replicate "
        f"moving-block bootstrap ({align.block_s:g} s blocks) for the 95 % interval, widened to cover the "
        f"estimates of {windows} where they disagree beyond it "
        "(consistency.non_stationary); delay_s is null wherever there is no reliable estimate"
    )


def _valid_of(cols: dict, feature: str, part: slice, n: int) -> np.ndarray:
    key = f"{feature}_valid"
    return cols[key][part].ravel().astype(bool) if key in cols else np.ones(n, dtype=bool)


def episode_columns(cols: dict, features: list[str], part: slice) -> dict[str, np.ndarray]:
    """One episode's columns of `features` and their validity (all valid where there is no `_valid`)."""
    n = part.stop - part.start
    out = {}
    for feature in features:
        out[feature] = cols[feature][part]
        out[f"{feature}_valid"] = _valid_of(cols, feature, part, n)
    return out


def wave_priors(
    names: list[str],
    reference: list[np.ndarray],
    fps: float,
    links: list[LinkParams] | None,
) -> dict[str, wave.Prior]:
    """The wave-propagation prior of each joint on the arm's paths (`wave.ARM_PATHS`), at the dominant
    frequency of its command over the episodes (`reference`: each episode's command columns)."""
    priors = {}
    for j, name in enumerate(names):
        path = wave.ARM_PATHS.get(name)
        if path is not None and links is not None:
            frequency = wave.dominant_frequency_hz([episode[:, j] for episode in reference], fps)
            priors[name] = wave.prior(name, path, links, frequency)
    return priors


def _joint_terms(
    reference: str, response: str, settings: list[xcorr.Settings], fps: float, episode: dict
) -> list[xcorr.PairTerms]:
    """One episode's correlation sums for every joint channel (a task of its own: episodes are independent)."""
    masks = (episode[f"{reference}_valid"], episode[f"{response}_valid"])
    return [
        xcorr.pair_terms(episode[reference][:, j], episode[response][:, j], 1 / fps, settings[j], masks)
        for j in range(len(settings))
    ]


def joint_delays(
    cols: dict[str, np.ndarray],
    parts: list[slice],
    names: list[str],
    align: AlignParams,
    fps: float,
    seed: int,
    priors: dict[str, wave.Prior] | None = None,
    workers: Workers = SERIAL,
) -> dict[str, dict]:
    """One estimate per channel of `joint_response` against the same channel of `reference`, pooled over
    the episodes; each episode's correlation sums are computed on its own (on `workers`), then pooled in
    episode order, so the estimate is the same however many workers computed them."""
    entries, settings = [], []
    for name in names:
        low = align.min_lag_s
        entry: dict = {
            "reference": f"{align.reference}[{name}]",
            "response": f"{align.joint_response}[{name}]",
        }
        if priors is not None and name in priors:
            entry["prior"] = priors[name].to_json()
            entry["prior_s"] = entry["prior"]["prior_s"]
            if not priors[name].quasi_static:
                low = max(low, priors[name].prior_s)
        entries.append(entry)
        settings.append(settings_for(align, (low, align.max_lag_s), seed))
    wanted = list(dict.fromkeys([align.reference, align.joint_response]))
    per_episode = parallel.map_items(
        functools.partial(_joint_terms, align.reference, align.joint_response, settings, fps),
        [episode_columns(cols, wanted, part) for part in parts],
        workers,
        desc="align: joint correlations",
        names=[f"episode {i}" for i in range(len(parts))],
        unit="episode",
    )
    out = {}
    for j, (name, entry) in enumerate(zip(names, entries, strict=True)):
        estimate = xcorr.pooled([terms[j] for terms in per_episode], 1 / fps, settings[j])
        entry.update(estimate.to_json())
        entry["_estimate"] = estimate
        out[name] = entry
    return out
