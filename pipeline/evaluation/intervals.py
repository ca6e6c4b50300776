"""Intervals over held-out groups (folds, episodes) and paired comparisons on the same groups.

- `interval`: the mean over folds and its 95 % Student-t interval (n − 1 degrees of freedom), the usual
  interval for a leave-one-episode-out mean where each fold gives one number (Hastie, Tibshirani and
  Friedman, *The Elements of Statistical Learning*, §7.10; the folds share training data, so the interval is
  optimistic, Bengio and Grandvalet 2004, and is reported as the spread of folds rather than a test).
- `paired_interval`: the same over per-fold differences of two models scored on the same test rows, so the
  episode-to-episode spread they share cancels (a paired comparison).
- `bootstrap_groups`: percentile intervals from resampling whole groups with replacement (a block
  bootstrap with the episode as the block: rows within an episode are correlated in time, episodes are
  not; Efron and Tibshirani 1993, ch. 13; Künsch 1989).

A fold whose score is None diverged (`scoring.scores`): it is counted (`diverged_folds`) and the mean
over all folds is then None (a model that diverged on a held-out episode has no mean error); the interval
of the folds that gave a number is reported beside it, labelled as such, never in its place."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from pipeline.fsutil import METRIC_SIGNIFICANT_DIGITS, round_significant


def _t_interval(v: np.ndarray) -> dict:
    from scipy import stats

    if len(v) < 2:
        return {"mean": float(v.mean()) if len(v) else None, "ci95": None, "folds": len(v)}
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
    return {
        "mean": float(v.mean()),
        "ci95": [float(v.mean() - half), float(v.mean() + half)],
        "folds": len(v),
    }


def interval(values: Sequence[float | None]) -> dict:
    """Mean and the 95 % Student-t interval of the mean over the folds. Where a fold diverged (None) the
    mean over all folds is None, the diverged folds are counted, and the interval over the folds that gave
    a number comes beside it (`finite_folds`): a diverged fold never silently leaves a mean."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    lost = len(values) - len(v)
    if not lost:
        return _t_interval(v)
    return {
        "mean": None,
        "ci95": None,
        "folds": len(values),
        "diverged_folds": lost,
        "finite_folds": {
            **_t_interval(v),
            "note": f"over the {len(v)} folds that did not diverge ({lost} did): not the model's mean",
        },
    }


def paired_interval(mine: Sequence[float | None], other: Sequence[float | None]) -> dict:
    """`interval` of the per-fold differences mine − other; a fold where either diverged has no difference
    and is counted as diverged (the mean difference is then None)."""
    if len(mine) != len(other):
        raise ValueError(f"paired folds differ in number: {len(mine)} and {len(other)}")
    diffs = [difference(a, b) for a, b in zip(mine, other, strict=True)]
    return interval(diffs)


def difference(a: float | None, b: float | None) -> float | None:
    """a − b, or None where either diverged (a single split's paired difference: one draw, no interval).

    Two scores equal at the precision the metrics files record (`fsutil.METRIC_SIGNIFICANT_DIGITS`) differ
    by 0: two models that are the same model (the search chose the least squares the baseline also is)
    differ only in the last bits of a summation order, which a BLAS build or a thread count changes; such a
    difference is 0, not a number that differs between machines. Any other difference is exact."""
    if a is None or b is None:
        return None
    a, b = float(a), float(b)
    if round_significant(a, METRIC_SIGNIFICANT_DIGITS) == round_significant(b, METRIC_SIGNIFICANT_DIGITS):
        return 0.0
    return a - b


def bootstrap_groups(
    n_groups: int,
    statistics: Mapping[str, Callable[[np.ndarray], float]],
    rng: np.random.Generator,
    resamples: int,
    level: float = 0.95,
) -> dict[str, list[float]]:
    """Percentile intervals of each statistic over `resamples` resamples of whole groups.

    Each statistic receives the indices of the groups drawn (with replacement, `n_groups` of them) and
    returns one number; every statistic sees the same draws, so intervals of, say, a mean and a percentile
    of one error come from one bootstrap. The caller computes the point estimates (on all groups) itself:
    a statistic may be cheapened for the resamples (a thinned percentile), which the point need not be."""
    if n_groups < 1:
        raise ValueError("a bootstrap over groups needs at least one group")
    # all draws at once, in the order `delay.scoring.block_bootstrap` makes them (same generator, same picks)
    picks = rng.integers(n_groups, size=(resamples, n_groups))
    draws = {name: [statistic(pick) for pick in picks] for name, statistic in statistics.items()}
    tail = round(50 * (1 - level), 9)  # 2.5 for 0.95 exactly (not 2.5000000000000022)
    return {
        name: [float(np.percentile(values, q)) for q in (tail, 100 - tail)] for name, values in draws.items()
    }


def paired_block_rmse(
    y: np.ndarray, mine: np.ndarray, theirs: np.ndarray, seed: int, blocks: int = 10, resamples: int = 2000
) -> dict:
    """RMSE(mine) − RMSE(theirs) on the rows `y` and its 95 % percentile interval from resampling `blocks`
    contiguous blocks of rows (a moving-block bootstrap with fixed blocks: rows within a block are
    correlated in time; Künsch 1989), both predictions on the same draws (paired)."""
    edges = np.linspace(0, len(y), blocks + 1).astype(int)
    sq_mine = np.asarray([np.sum((y[a:b] - mine[a:b]) ** 2) for a, b in itertools.pairwise(edges)])
    sq_theirs = np.asarray([np.sum((y[a:b] - theirs[a:b]) ** 2) for a, b in itertools.pairwise(edges)])
    counts = np.diff(edges) * y.shape[1]

    def difference(pick: np.ndarray) -> float:
        n = counts[pick].sum()
        return float(np.sqrt(sq_mine[pick].sum() / n) - np.sqrt(sq_theirs[pick].sum() / n))

    point = difference(np.arange(blocks))
    ci = bootstrap_groups(blocks, {"d": difference}, np.random.default_rng(seed), resamples)["d"]
    return {"difference": point, "ci95": ci, "blocks": blocks, "resamples": resamples}
