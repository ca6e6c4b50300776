"""A distributional model of the round trip's marginal at the station: a two-component log-normal mixture
of the replies of the last W seconds, with change detection, conditioned on what the station knows now.

Why this model: the traces' own authors model these round trips as heavy-tailed marginals (log-normal and
log-logistic mixtures, with change detection to separate a network's regimes; uncore-team/
marginal_rtt_modeling), and a robust compensator needs a quantile, not only a point. Two log-normal
components hold the body and the slow mode (a Wi-Fi retry, a 4G scheduling gap) apart; one log-normal
would put the 95 % quantile of a bimodal path between its modes.

At the station, every `refit_s` of link time:
1. change detection: a two-sided Page CUSUM (Page 1954) on the standardised log round trips of the newest
   readings (a reading counted once, however many replies repeat it) against the current fit's moments; when it alarms the window restarts at the alarm (a new network state
   is not averaged with the old one);
2. the mixture is refitted by EM (Dempster, Laird & Rubin 1977) on the log round trips of the replies in
   the window since the last restart, at most W seconds (a reply per `thin_s` of link time at most: the
   replies of one stretch repeat one another, and a time-weighted marginal is what each tick faces).

Per tick, the station knows one more thing than the marginal: the newest echoed command was sent `age` ago
and the command sent one period after it has not come back, so that one's round trip Y' exceeds
a = age − period: given the marginal, Y' | Y' > a has quantiles F⁻¹(F(a) + p·(1 − F(a))). The command sent
now cannot come back before that one (one FIFO path), so its round trip is at least the remaining Y' − a,
and otherwise a fresh draw of the marginal. The p-quantile issued is max(F⁻¹(p), F⁻¹(F(a) + p·(1 − F(a))) − a)
(the larger of the two quantiles: a lower bound of the quantile of their maximum, exact when one
dominates, as in a long stall or on a path that delivers). The point is its median (the MAE-optimal point
of a predictive), the bound candidate its (1 − α) quantile. While a is below the marginal's median (the
echo is not overdue) the remaining part is small and the plain marginal is issued.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri

MIN_SAMPLES = 8  # fewer replies in the window: the fit falls back to one component
EM_ITERATIONS = 30  # from the quartiles; a refit starts from the previous fit and needs fewer
EM_REFIT_ITERATIONS = 10
CUSUM_DRIFT = 0.5  # Page's k (in standard deviations of the fitted marginal) ...
CUSUM_THRESHOLD = 8.0  # ... and h: a sustained shift of about one σ alarms within ~16 readings
READING_STEP_S = 1e-4  # two replies within 0.1 ms repeat one reading (drift: 50 ppm of 1 s is 50 µs)
CUSUM_MIN_READINGS = 30  # a fit on fewer readings is no reference to detect a change against


@dataclass(frozen=True)
class Mixture:
    """Two log-normal components: weights, means and standard deviations of log round trip (log s)."""

    weight: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    def cdf(self, y_s: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (np.log(np.maximum(y_s, 1e-12))[..., None] - self.mean) / self.std
        return np.sum(self.weight * ndtr(z), axis=-1)

    def quantile(self, p: np.ndarray) -> np.ndarray:
        """F⁻¹(p) by bisection in log s between the components' extreme quantiles."""
        p = np.clip(np.asarray(p, dtype=float), 1e-12, 1 - 1e-12)
        z = ndtri(p)[..., None]
        lo = np.min(self.mean + z * self.std, axis=-1)  # F is a mixture: its quantile lies between
        hi = np.max(self.mean + z * self.std, axis=-1)
        for _ in range(30):  # 2⁻³⁰ of the bracket: far below the 1 ms resolution
            mid = 0.5 * (lo + hi)
            below = self.cdf(np.exp(mid)) < p
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
        return np.exp(0.5 * (lo + hi))


def fit_mixture(log_rtt: np.ndarray, start: Mixture | None = None) -> Mixture:
    """EM for two Gaussian components on log round trips, from `start` (the previous fit) or from the
    lower and upper quartiles; a standard-deviation floor of 1 % (log) keeps a constant path finite."""
    x = np.asarray(log_rtt, dtype=float)
    floor = 0.01
    if len(x) < MIN_SAMPLES:
        mean = float(np.mean(x))
        std = max(float(np.std(x)), floor)
        return Mixture(np.array([1.0, 0.0]), np.array([mean, mean]), np.array([std, std]))
    fresh = start is None or not np.all(np.isfinite(start.mean))
    if fresh:
        q1, q3 = np.percentile(x, [25, 90])
        spread = max(float(np.std(x)), floor)
        weight, mean, std = np.array([0.7, 0.3]), np.array([q1, q3]), np.array([spread, spread])
    else:
        weight = np.clip(start.weight, 0.02, 0.98)
        weight = weight / weight.sum()
        mean, std = start.mean.copy(), np.maximum(start.std, floor)
    for _ in range(EM_ITERATIONS if fresh else EM_REFIT_ITERATIONS):
        log_p = np.log(weight) - np.log(std) - 0.5 * ((x[:, None] - mean) / std) ** 2
        log_p -= log_p.max(axis=1, keepdims=True)
        r = np.exp(log_p)
        r /= r.sum(axis=1, keepdims=True)
        n = r.sum(axis=0) + 1e-12
        weight = n / n.sum()
        mean = (r * x[:, None]).sum(axis=0) / n
        std = np.maximum(np.sqrt((r * (x[:, None] - mean) ** 2).sum(axis=0) / n), floor)
    order = np.argsort(mean)  # component 0 the body (the lower mode)
    return Mixture(weight[order], mean[order], std[order])


def fit_over_time(
    obs: dict[str, np.ndarray], window_s: float, refit_s: float, thin_s: float, period_s: float
) -> tuple[np.ndarray, list[Mixture | None], np.ndarray]:
    """The station's fits as it goes: per refit instant (tick), the mixture fitted on the replies known
    then, and the ticks where change detection restarted the window."""
    n = len(obs["rtt_s"])
    thin = max(1, round(thin_s / period_s))
    ticks = np.flatnonzero(obs["new"])
    ticks = ticks[np.isfinite(obs["rtt_s"][ticks])]
    # at most one reply per `thin` ticks (the newest of each)
    keep = np.concatenate([ticks[1:] // thin != ticks[:-1] // thin, [True]]) if len(ticks) else ticks
    ticks = ticks[keep.astype(bool)] if len(ticks) else ticks
    log_rtt = np.log(obs["rtt_s"][ticks])
    # the CUSUM counts readings, not replies: on a path sampled once a second the replies of one second
    # repeat one reading (to the clocks' drift, ppm × the round trip), which would otherwise count five
    # hundred times; a new reading moves by more than READING_STEP_S
    rtt = np.exp(log_rtt)
    distinct = np.concatenate([[True], np.abs(np.diff(rtt)) > READING_STEP_S])
    step = max(1, round(refit_s / period_s))
    window = max(1, round(window_s / period_s))
    refits = np.arange(step, n + step, step)
    fits: list[Mixture | None] = []
    restarts = []
    restart_at = 0  # tick the window restarts from
    current: Mixture | None = None
    seen = 0  # replies already run through the CUSUM
    up = down = 0.0
    fitted_on = 0  # distinct readings the current fit was made on
    for k in refits:
        upto = int(np.searchsorted(ticks, k, side="left"))
        if current is not None and fitted_on >= CUSUM_MIN_READINGS:
            # Page's CUSUM on the new readings against the current fit's moments
            mean = float(current.weight @ current.mean)
            std = float(np.sqrt(current.weight @ (current.std**2 + (current.mean - mean) ** 2)))
            z = (log_rtt[seen:upto] - mean) / std
            for i in np.flatnonzero(distinct[seen:upto]):
                zi = z[i]
                up = max(0.0, up + zi - CUSUM_DRIFT)
                down = max(0.0, down - zi - CUSUM_DRIFT)
                if up > CUSUM_THRESHOLD or down > CUSUM_THRESHOLD:
                    restart_at = int(ticks[seen + i])
                    restarts.append(restart_at)
                    up = down = 0.0
                    current = None
                    break
        seen = upto
        first = int(np.searchsorted(ticks, max(k - window, restart_at), side="left"))
        sample = log_rtt[first:upto]
        if len(sample) == 0:
            fits.append(current)
            continue
        fitted_on = int(distinct[first:upto].sum())
        current = fit_mixture(sample, current)
        fits.append(current)
    return refits, fits, np.asarray(restarts, dtype=int)


def conditional_quantiles(
    obs: dict[str, np.ndarray],
    levels: tuple[float, ...],
    window_s: float,
    period_s: float,
    refit_s: float = 1.0,
    thin_s: float = 0.02,
) -> np.ndarray:
    """(len(levels), ticks): per tick the `levels` quantiles of the round trip of the command sent now,
    the fitted marginal given that it exceeds age − period (module doc). NaN before the first fit."""
    n = len(obs["rtt_s"])
    refits, fits, _ = fit_over_time(obs, window_s, refit_s, thin_s, period_s)
    step = max(1, round(refit_s / period_s))
    out = np.full((len(levels), n), np.nan)
    survived = np.nan_to_num(obs["age_s"] - period_s, nan=0.0)
    for k, fit in zip(refits, fits, strict=True):  # a fit made at tick k serves the ticks until the next
        if fit is None or k >= n:
            continue
        span = slice(int(k), min(n, int(k) + step))
        a = survived[span]
        floor_p = fit.cdf(a)
        overdue = floor_p > 0.5  # only an overdue echo leaves a remaining wait worth inverting per tick
        for j, p in enumerate(levels):
            values = np.full(len(a), float(fit.quantile(np.array([p]))[0]))
            if overdue.any():
                remaining = fit.quantile(floor_p[overdue] + p * (1.0 - floor_p[overdue])) - a[overdue]
                values[overdue] = np.maximum(values[overdue], remaining)
            out[j, span] = values
    return out


def estimate(obs: dict[str, np.ndarray], window_s: float, period_s: float) -> np.ndarray:
    """The point: the conditional median (the MAE-optimal point of the model's predictive)."""
    return conditional_quantiles(obs, (0.5,), window_s, period_s)[0]
