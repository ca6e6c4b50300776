"""The seed's lead sweep (its Table 3): fit a quick forward model with the response advanced by each
candidate lead and compare their errors.

The quick model is a least-squares polynomial (degree 3 by default) from commanded joint angles to the tip:
linear in its parameters, so each lead costs one `numpy.linalg.lstsq`, and it reproduces the shape of the
seed's experiment. The Levenberg–Marquardt networks of the fit stage are the real models.
"""

from __future__ import annotations

from itertools import combinations_with_replacement

import numpy as np


def poly_features(x: np.ndarray, degree: int) -> np.ndarray:
    columns = [np.ones(len(x))]
    for d in range(1, degree + 1):
        for combo in combinations_with_replacement(range(x.shape[1]), d):
            columns.append(np.prod(x[:, combo], axis=1))
    return np.column_stack(columns)


def advance(values: np.ndarray, lead_frames: float) -> np.ndarray:
    """values(t + lead) by linear interpolation between frames; NaN beyond the end."""
    n = len(values)
    at = np.arange(n) + lead_frames
    out = np.full(values.shape, np.nan)
    inside = at <= n - 1
    for k in range(values.shape[1]):
        out[inside, k] = np.interp(at[inside], np.arange(n), values[:, k])
    return out


def _paired_interval(
    difference: np.ndarray, blocks: np.ndarray, replicates: int, rng: np.random.Generator
) -> tuple[float, float]:
    """95 % moving-block bootstrap interval of the mean of a per-row difference (rows grouped in blocks)."""
    labels, index = np.unique(blocks, return_inverse=True)
    sums = np.bincount(index, weights=difference, minlength=len(labels))
    counts = np.bincount(index, minlength=len(labels)).astype(float)
    weights = rng.multinomial(len(labels), np.full(len(labels), 1.0 / len(labels)), size=replicates)
    means = (weights @ sums) / np.maximum(weights @ counts, 1.0)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


def sweep(
    episodes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    fps: float,
    leads_s: list[float],
    degree: int,
    split: tuple[float, float, float],
    seed: int,
    block_s: float = 1.0,
    bootstrap: int = 1000,
) -> dict:
    """episodes: (commanded angles (n, j), tip (n, 3), valid (n,)). Returns MSE per lead per split (m²), and
    whether the best lead's validation error is distinguishable from its neighbours' on the grid.

    Every lead is scored on the same rows (frames whose target is measured at every lead) and the same
    split, so the comparison between two leads is paired: the interval of the difference of their
    validation MSEs comes from a moving-block bootstrap over `block_s` blocks of validation rows.
    """
    leads_s = sorted({round(float(v), 6) for v in leads_s})
    targets, oks = [], []
    for lead in leads_s:
        per_episode, ok_episode = [], []
        for _command, tip, valid in episodes:
            target = advance(tip, lead * fps)
            # a target is measured only if both frames it is interpolated from are valid
            both_valid = advance(valid[:, None].astype(float), lead * fps)[:, 0] >= 1.0 - 1e-9
            per_episode.append(target)
            ok_episode.append(np.all(np.isfinite(target), axis=1) & both_valid)
        targets.append(per_episode)
        oks.append(ok_episode)
    common = [np.logical_and.reduce([ok[e] for ok in oks]) for e in range(len(episodes))]
    x = np.vstack([command[keep] for (command, _, _), keep in zip(episodes, common, strict=True)])
    block_of = np.concatenate(
        [
            e * 1_000_000 + np.flatnonzero(keep) // max(1, round(block_s * fps))
            for e, keep in enumerate(common)
        ]
    )
    order = np.random.default_rng(seed).permutation(len(x))  # the same split for every lead
    n_train, n_val = int(split[0] * len(x)), int(split[1] * len(x))
    parts = np.split(order, [n_train, n_train + n_val])
    features = poly_features(x, degree)
    rows = {"leads_s": [], "train_mse": [], "val_mse": [], "test_mse": []}
    val_errors = []
    for lead, per_episode in zip(leads_s, targets, strict=True):
        y = np.vstack([target[keep] for target, keep in zip(per_episode, common, strict=True)])
        coefficients, *_ = np.linalg.lstsq(features[parts[0]], y[parts[0]], rcond=None)
        squared = np.sum((features @ coefficients - y) ** 2, axis=1) / y.shape[1]
        rows["leads_s"].append(lead)
        for name, part in zip(("train_mse", "val_mse", "test_mse"), parts, strict=True):
            rows[name].append(float(np.mean(squared[part])))
        val_errors.append(squared[parts[1]])
    best = int(np.argmin(rows["val_mse"]))
    rows["best_lead_s"] = rows["leads_s"][best]
    rng = np.random.default_rng([seed, 7])
    neighbours = {}
    for k in (best - 1, best + 1):
        if 0 <= k < len(leads_s):
            low, high = _paired_interval(val_errors[k] - val_errors[best], block_of[parts[1]], bootstrap, rng)
            neighbours[f"{leads_s[k]:g}"] = {
                "val_mse_minus_best": rows["val_mse"][k] - rows["val_mse"][best],
                "relative": rows["val_mse"][k] / rows["val_mse"][best] - 1.0,
                "ci95": [low, high],
                "distinguishable": bool(low > 0),
            }
    rows["best_vs_neighbours"] = neighbours
    rows["best_distinguishable"] = bool(neighbours) and all(v["distinguishable"] for v in neighbours.values())
    rows["rows"] = {"train": len(parts[0]), "val": len(parts[1]), "test": len(parts[2])}
    rows["model"] = f"least-squares polynomial of degree {degree} from commanded joint angles to the tip"
    rows["comparison"] = (
        f"paired on the same validation rows; 95 % interval of the MSE difference by a {bootstrap}-replicate "
        f"moving-block bootstrap over {block_s:g} s blocks; a frame-random split, so neighbouring frames leak "
        "between train and validation (the quick model has no memory, which keeps that leak small)"
    )
    return rows
