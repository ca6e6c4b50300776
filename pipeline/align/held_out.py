"""The delays each episode's leave-one-episode-out fold may use: estimated again without that episode.

Why: fit's fold k scores its model on episode k. Had the fold's rows been aligned with delays estimated on
every episode, episode k's own responses would have informed how its test rows are shifted (a leak, small
on the rig: a few milliseconds, under half a frame, but a leak). So align estimates, for each episode, the
same delays (`joints.joint_delays`, `tip_clock.tip_and_clock`, the wave priors from the other episodes'
commands) on the other episodes alone, and writes them beside the applied ones into the aligned dataset's
metadata; fit's folds read them (`pipeline.evaluation.folds`) and re-align the unaligned episodes with
them (`shift.realigned_episodes`), or reuse the aligned rows where the delays come out equal.

The values are the advances exactly as applied (unrounded: a rounded delay would not reproduce the
aligned frames bit for bit), None where a channel has no reliable estimate.
"""

from __future__ import annotations

import numpy as np

from pipeline.align.joints import joint_delays, wave_priors
from pipeline.align.shift import applied_advances
from pipeline.align.tip_clock import tip_and_clock
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params

NOTE = (
    "without_episode_s[k]: every advance estimated again on the other episodes (episode k left out), as "
    "applied (seconds, unrounded; null: no reliable estimate); fit's leave-one-episode-out fold testing "
    "episode k aligns its rows with these"
)


def advances(
    cols: dict[str, np.ndarray],
    parts: list[slice],
    names: list[str],
    params: Params,
    fps: float,
    with_tip: bool,
    workers: Workers = SERIAL,
) -> dict[str, list[float | None]]:
    """What the aligned dataset would apply had it been made from the episodes `parts` only: the joints'
    delays (their wave priors from these episodes' commands) and, `with_tip`, the tip's clock and delay."""
    align = params.align
    links = params.rig.links if params.rig is not None else None
    priors = wave_priors(names, [cols[align.reference][p] for p in parts], fps, links)
    joints = joint_delays(cols, parts, names, align, fps, params.seed, priors, workers)
    tip_entry = tip_and_clock(cols, parts, align, params, fps, workers)[0] if with_tip else None
    return applied_advances(align.joint_response, joints, align.tip_response, tip_entry)


def without_each_episode(
    cols: dict[str, np.ndarray],
    parts: list[slice],
    names: list[str],
    params: Params,
    fps: float,
    with_tip: bool,
    workers: Workers = SERIAL,
) -> list[dict[str, list[float | None]]]:
    """For each episode k, `advances` on every episode but k (a fold needs at least two to estimate from)."""
    return [
        advances(cols, parts[:k] + parts[k + 1 :], names, params, fps, with_tip, workers)
        for k in range(len(parts))
    ]


def summary(applied: dict[str, list[float | None]], without: list[dict[str, list[float | None]]]) -> dict:
    """align.json's account: per left-out episode, the largest change of any advance (ms) and whether one
    became (un)reliable; a change of a fraction of a frame still changes the interpolated frames."""
    per_episode = []
    for k, other in enumerate(without):
        changes = [
            abs(a - b) * 1e3
            for feature, values in applied.items()
            for a, b in zip(values, other.get(feature, [None] * len(values)), strict=True)
            if a is not None and b is not None
        ]
        flipped = sum(
            (a is None) != (b is None)
            for feature, values in applied.items()
            for a, b in zip(values, other.get(feature, [None] * len(values)), strict=True)
        ) + sum(feature not in applied for feature in other)
        per_episode.append(
            {
                "episode": k,
                "largest_change_ms": round(max(changes, default=0.0), 3),
                "reliability_changed": int(flipped),
            }
        )
    return {
        "what": "every delay estimated again without each episode (what fit's fold testing it applies)",
        "largest_change_ms": max((e["largest_change_ms"] for e in per_episode), default=0.0),
        "per_episode": per_episode,
    }
