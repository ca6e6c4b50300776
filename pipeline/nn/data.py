"""Turning dataset episodes into training rows: optional input taps (NARX history), invalid frames dropped,
and the seed's random 70/15/15 split beside a contiguous one (the honest split for time series)."""

from __future__ import annotations

import numpy as np


def tapped(x: np.ndarray, taps: list[int]) -> tuple[np.ndarray, int]:
    """Rows [x(t − k) for k in taps] for every t with a full history; returns (rows, first usable t)."""
    first = max(taps)
    rows = [x[first - k : len(x) - k] for k in taps]
    return np.concatenate(rows, axis=1), first


def rows(
    episodes: list[dict[str, np.ndarray]],
    inputs: list[str],
    outputs: list[str],
    taps: list[int],
    valid: str | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack episodes into (X, Y, episode index per row); rows whose `valid` flag is False are dropped."""
    xs, ys, which = [], [], []
    for index, episode in enumerate(episodes):
        x = np.concatenate([episode[name].reshape(len(episode[name]), -1) for name in inputs], axis=1)
        y = np.concatenate([episode[name].reshape(len(episode[name]), -1) for name in outputs], axis=1)
        x, first = tapped(x, taps)
        y = y[first:]
        keep = np.ones(len(y), bool) if valid is None else episode[valid].reshape(-1)[first:].astype(bool)
        xs.append(x[keep])
        ys.append(y[keep])
        which.append(np.full(int(keep.sum()), index))
    return np.vstack(xs), np.vstack(ys), np.concatenate(which)


def split(
    n: int, fractions: tuple[float, float, float], scheme: str, episode: np.ndarray, seed: int
) -> list[np.ndarray]:
    """Index arrays for train, validation and test.

    random: a seeded permutation of all rows (the seed's way; neighbouring frames of one trajectory land
    in different sets, which flatters the test error). contiguous: within each episode, the first 70 % of
    its rows train, the next 15 % validate, the last 15 % test.
    """
    if scheme == "random":
        order = np.random.default_rng(seed).permutation(n)
        a, b = int(fractions[0] * n), int((fractions[0] + fractions[1]) * n)
        return [np.sort(order[:a]), np.sort(order[a:b]), np.sort(order[b:])]
    parts: list[list[np.ndarray]] = [[], [], []]
    for e in np.unique(episode):
        idx = np.flatnonzero(episode == e)
        a, b = int(fractions[0] * len(idx)), int((fractions[0] + fractions[1]) * len(idx))
        for k, piece in enumerate((idx[:a], idx[a:b], idx[b:])):
            parts[k].append(piece)
    return [np.concatenate(p) for p in parts]
