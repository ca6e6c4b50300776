"""Paired comparisons that fit heavy-tailed differences, and Holm's correction for the number of tests.

Per-trial differences of force errors between two controllers on the same seeds are heavy-tailed (a burst
spell or a lift-off makes one trial's difference ten times the median's): a paired t-test's p-value then
rests on a normality that is not there (issue 24: flexid − Smith under bursts, t-test p = 0.185 against
p = 0.0013 by the two tests below). So:

- Wilcoxon's signed-rank test (scipy.stats.wilcoxon, exact for n ≤ 50 without ties), for the median shift;
- a sign-flip permutation test of the mean difference (Good, Permutation Tests, 2005, §3): under the null
  each paired difference is as likely negative as positive; exact over all 2^n sign patterns for n ≤ 16,
  else 20 000 seeded random patterns (p counted with the observed pattern, (b + 1)/(m + 1));
- the interval of the mean difference by the percentile bootstrap over trials (Efron & Tibshirani 1993,
  §13; 10 000 seeded resamples), which assumes no shape;
- Holm's step-down correction (Holm 1979) over every test a table reports, so a "significant" survives
  the number of tests made.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy import stats

BOOTSTRAP_RESAMPLES = 10_000
PERMUTATIONS = 20_000
EXACT_UP_TO = 16


def bootstrap_mean_ci(values: np.ndarray, seed: int, level: float = 0.95) -> list[float] | None:
    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return None
    rng = np.random.default_rng([seed, len(x)])
    means = x[rng.integers(0, len(x), (BOOTSTRAP_RESAMPLES, len(x)))].mean(axis=1)
    tail = (1 - level) / 2
    return [float(np.quantile(means, tail)), float(np.quantile(means, 1 - tail))]


def sign_flip_p(diff: np.ndarray, seed: int) -> float | None:
    """Two-sided p of the mean difference under random sign flips (exact for small n)."""
    d = np.asarray(diff, dtype=float)
    if len(d) < 2 or not np.any(d != 0):
        return None
    observed = abs(d.mean())
    if len(d) <= EXACT_UP_TO:
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=len(d))))
        means = np.abs(signs @ d) / len(d)
        return float(np.mean(means >= observed - 1e-15))
    rng = np.random.default_rng([seed, len(d), 1])
    signs = rng.choice((-1.0, 1.0), (PERMUTATIONS, len(d)))
    beyond = int(np.sum(np.abs(signs @ d) / len(d) >= observed - 1e-15))
    return (beyond + 1) / (PERMUTATIONS + 1)


def wilcoxon_p(diff: np.ndarray) -> float | None:
    d = np.asarray(diff, dtype=float)
    if len(d) < 2 or not np.any(d != 0):
        return None
    return float(stats.wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)


def paired(a: np.ndarray, b: np.ndarray, seed: int) -> dict:
    """a − b on the same seeds: mean and median difference, the mean's bootstrap interval, the relative
    change of the means, Wilcoxon's and the sign-flip test's p-values (uncorrected; `holm` adjusts)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    diff = x - y
    return {
        "n": len(diff),
        "mean_difference": float(diff.mean()),
        "median_difference": float(np.median(diff)),
        "ci95_bootstrap": bootstrap_mean_ci(diff, seed),
        "relative_change": float(x.mean() / y.mean() - 1) if y.mean() > 0 else None,
        "p_wilcoxon": wilcoxon_p(diff),
        "p_sign_flip": sign_flip_p(diff, seed),
    }


def holm(p_values: list[float | None]) -> list[float | None]:
    """Holm-adjusted p-values (None stays None and is not counted as a test)."""
    index = [i for i, p in enumerate(p_values) if p is not None]
    m = len(index)
    order = sorted(index, key=lambda i: p_values[i])
    adjusted: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


def verdict(test: dict, alpha: float = 0.05) -> str:
    """'lower' / 'higher' where the Holm-adjusted sign-flip p is below alpha and the bootstrap interval
    excludes zero on that side, else 'no significant difference'."""
    p, ci = test.get("p_holm"), test.get("ci95_bootstrap")
    if p is None or ci is None or p >= alpha:
        return "no significant difference"
    if ci[1] < 0:
        return "lower"
    if ci[0] > 0:
        return "higher"
    return "no significant difference"
