"""Honest splits of regression rows for time series.

- by episode (and leave-one-episode-out folds): train, validation and test episodes are disjoint (the default where there are >= 3);
- blocks: for datasets of one or two episodes, each episode's first part trains, the next validates, the
  last tests, and the first `memory` frames of each later block are dropped, so no validation or test row
  reads a frame that a training row also reads (the gap is at least the model's memory);
- estimation / validation: one recording's classical protocol (first part estimates, the rest tests);
- held out: every row of chosen episodes tests (a saved model trained elsewhere);
- random over frames: the seed's split, kept only as a labelled comparison: with taps, almost every test
  frame has a training frame one step away, so it measures interpolation, not prediction.

A split also lists its test segments (episode, first frame, end frame): the stretches a free-run
simulation runs over, started from the measured outputs of the first `memory` frames."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import FlexidError
from pipeline.nn.spec import Rows

LEAK_LABEL = (
    "frame-random: neighbouring frames of one trajectory land in train and test (leaks; comparison only)"
)


@dataclass
class Split:
    scheme: str
    parts: list[np.ndarray]  # row indices: train, val, test
    segments: list[tuple[int, int, int]]  # test stretches (episode, lo, hi) for free-run simulation
    episodes: dict[str, list[int]] = field(default_factory=dict)
    label: str = ""
    train_segments: list[tuple[int, int, int]] = field(default_factory=list)  # for series-based anchors

    def describe(self) -> dict:
        return {
            "scheme": self.scheme,
            "label": self.label,
            "rows": {k: len(p) for k, p in zip(("train", "val", "test"), self.parts, strict=True)},
            "episodes": self.episodes,
        }


def _episode_counts(n: int, fractions: tuple[float, float, float]) -> tuple[int, int]:
    n_test = max(1, round(fractions[2] * n))
    n_val = max(1, round(fractions[1] * n))
    if n - n_test - n_val < 1:
        raise FlexidError(f"a split by episode needs at least 3 episodes, got {n}")
    return n_val, n_test


def by_episode(
    rows: Rows,
    lengths: list[int],
    val: list[int],
    test: list[int],
) -> Split:
    """Rows of the `val` and `test` episodes validate and test; every other episode trains."""
    train = [e for e in range(len(lengths)) if e not in val and e not in test]
    parts = [np.flatnonzero(np.isin(rows.episode, group)) for group in (train, val, test)]
    return Split(
        "episode",
        parts,
        [(e, 0, lengths[e]) for e in test],
        {"train": train, "val": list(val), "test": list(test)},
        "train, validation and test episodes disjoint",
        [(e, 0, lengths[e]) for e in train],
    )


def episode_split(rows: Rows, lengths: list[int], fractions: tuple[float, float, float], seed: int) -> Split:
    """A seeded draw of the validation and test episodes in the proportions of `fractions`."""
    n_val, n_test = _episode_counts(len(lengths), fractions)
    order = np.random.default_rng(seed).permutation(len(lengths)).tolist()
    return by_episode(rows, lengths, sorted(order[:n_val]), sorted(order[n_val : n_val + n_test]))


def loeo_folds(n_episodes: int, max_folds: int) -> list[tuple[list[int], list[int]]]:
    """Leave-one-episode-out: fold k tests episode k and validates on the next one (cyclically)."""
    if n_episodes < 3:
        raise FlexidError(f"leave-one-episode-out needs at least 3 episodes, got {n_episodes}")
    return [([(k + 1) % n_episodes], [k]) for k in range(min(n_episodes, max_folds))]


def blocks(rows: Rows, lengths: list[int], fractions: tuple[float, float, float], memory: int) -> Split:
    """Contiguous blocks per episode, separated by a gap of `memory` frames."""
    bounds = [(int(fractions[0] * length), int((fractions[0] + fractions[1]) * length)) for length in lengths]
    return contiguous(
        rows,
        lengths,
        bounds,
        memory,
        "blocks",
        f"contiguous blocks per episode {list(fractions)}, separated by a gap of {memory} frames (the memory)",
    )


def estimation_validation(
    rows: Rows, length: int, estimation_frames: int, train_share: float, memory: int
) -> Split:
    """One recording in the classical protocol (Ljung, *System Identification*, 1999, §16.4): the first
    `estimation_frames` estimate, the rest validates (here: tests). A network's early stop needs rows of its
    own: the estimation stretch after its first `train_share`, past a gap of `memory` frames (none with
    `train_share=1`, for least squares). The series-based
    anchors, which stop on nothing, estimate on the whole stretch, as the protocol has it."""
    cut = int(train_share * estimation_frames)
    return contiguous(
        rows,
        [length],
        [(cut, estimation_frames)],
        memory,
        "halves",
        "first half estimation, second half validation",
        series_through_validation=True,
        needs_validation=cut < estimation_frames,
    )


def contiguous(
    rows: Rows,
    lengths: list[int],
    bounds: list[tuple[int, int]],
    memory: int,
    scheme: str,
    label: str,
    series_through_validation: bool = False,
    needs_validation: bool = True,
) -> Split:
    """Per episode e with bounds (a, b): frames [0, a) train, [a + memory, b) validate, [b + memory, end)
    test; the gap of `memory` frames keeps every validation and test row from reading a training frame.
    The series-based anchors train on [0, a), or on [0, b) with `series_through_validation`; a model that
    stops on nothing (least squares) may have no validation rows (`needs_validation=False`)."""
    train, val, test, segments, train_segments = [], [], [], [], []
    for e, (length, (a, b)) in enumerate(zip(lengths, bounds, strict=True)):
        mine = rows.episode == e
        t = rows.t
        train.append(np.flatnonzero(mine & (t < a)))
        val.append(np.flatnonzero(mine & (t >= a + memory) & (t < b)))
        test.append(np.flatnonzero(mine & (t >= b + memory)))
        segments.append((e, b, length))
        train_segments.append((e, 0, b if series_through_validation else a))
    parts = [np.concatenate(p) for p in (train, val, test)]
    required = (0, 1, 2) if needs_validation else (0, 2)
    if any(len(parts[k]) == 0 for k in required):
        raise FlexidError(
            f"the contiguous split leaves an empty part ({[len(p) for p in parts]} rows): episodes of "
            f"{lengths} frames are too short for a gap of {memory} frames"
        )
    return Split(scheme, parts, segments, {"all": list(range(len(lengths)))}, label, train_segments)


def held_out(rows: Rows, lengths: list[int], chosen: list[int]) -> Split:
    """Every row of the `chosen` episodes tests; nothing trains or validates (a saved model trained
    elsewhere, `flexid evaluate`)."""
    return Split(
        "evaluate",
        [np.zeros(0, int), np.zeros(0, int), np.flatnonzero(np.isin(rows.episode, chosen))],
        [(e, 0, lengths[e]) for e in chosen],
        {"test": chosen},
        "every row of the chosen episodes (the model was trained elsewhere)",
    )


def random_frames(rows: Rows, fractions: tuple[float, float, float], seed: int) -> Split:
    n = len(rows.x)
    order = np.random.default_rng(seed).permutation(n)
    a, b = int(fractions[0] * n), int((fractions[0] + fractions[1]) * n)
    parts = [np.sort(order[:a]), np.sort(order[a:b]), np.sort(order[b:])]
    return Split("random", parts, [], {}, LEAK_LABEL)


def make(
    scheme: str, rows: Rows, lengths: list[int], fractions: tuple[float, float, float], memory: int, seed: int
) -> Split:
    """The split `scheme` names; `auto` is by episode where there are at least 3 episodes, else blocks."""
    if scheme == "auto":
        scheme = "episode" if len(lengths) >= 3 else "blocks"
    if scheme == "episode":
        return episode_split(rows, lengths, fractions, seed)
    if scheme == "blocks":
        return blocks(rows, lengths, fractions, memory)
    if scheme == "random":
        return random_frames(rows, fractions, seed)
    raise FlexidError(f"unknown split scheme {scheme!r}")
