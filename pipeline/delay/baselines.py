"""The estimators a network engineer would use, on exactly what the station observes (`StationLog.observed`):
each predicts the target, the round trip of the command sent at this tick (s).

- `last`: the newest round-trip sample.
- `srtt`: RFC 6298's smoothed round trip, SRTT ← (1 − α)·SRTT + α·R and RTTVAR ← (1 − β)·RTTVAR + β·|SRTT − R|,
  updated once per received sample (not per tick), first sample R: SRTT = R, RTTVAR = R/2. The estimate is
  SRTT (RTTVAR feeds TCP's timeout, not the delay estimate; it is kept in the online class for that use).
- `age_aware`: max(newest sample, age of the newest echoed command − one period): the command sent one tick
  after the echoed one has not come back yet, so its round trip is at least that.
- `median`: the median of the samples received in the last W seconds (a window in seconds, not in replies:
  replies come every control tick on one path and once a second on another, and a network's marginal only
  shows over many of its own round trips). At a tick with no sample in the window it holds its last value.
- `line`: the OU one-line predictor, level + a·(x − level), x the newest sample. For an Ornstein–Uhlenbeck
  delay of mean μ observed one round trip Δ ago this is the conditional mean with level 2μ and
  a = e^(−Δ/τ); here `a` and the level are fitted on training data (`fit_line`), the level either a
  constant (a known regime) or the sliding median over W seconds (an unknown network).
- `rls`: recursive least squares at the target's real horizon. The feature vector at tick k is
  [1, x_k, x_{k−1}, …] (x = newest sample seen at tick k); its label is the round trip of command k, which
  the station learns when command k's echo comes back, about one round trip later. So the regression learns
  to forecast exactly as far ahead as the target lies, with no simulator truth. Exponential forgetting λ
  per label; a fixed ridge towards "the last value"; scale-free (in units of the first sample).

Each has a vectorised form over an episode (`estimate`, used for tuning and evaluation) and an online class
with `reset()` and `update(tick) -> s` (for a controller stepping the link); a test checks they agree.
scipy's lfilter runs the exponential recursions; pandas' rolling median (a skip list, NaN-skipping) the
sliding median over the tick grid.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

NAMES = ("last", "srtt_rfc6298", "srtt_tuned", "age_aware", "median", "rls", "line")


def ffill(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Carry the last valid value forward (NaN before the first)."""
    index = np.where(valid, np.arange(len(values)), -1)
    index = np.maximum.accumulate(index)
    out = np.where(index >= 0, values[np.maximum(index, 0)], np.nan)
    return out


def sample_events(obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The ticks where a new sample arrived, and the samples."""
    ticks = np.flatnonzero(obs["new"])
    return ticks, obs["rtt_s"][ticks]


def on_ticks(n: int, ticks: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-event values held over the ticks until the next event."""
    out = np.full(n, np.nan)
    out[ticks] = values
    return ffill(out, ~np.isnan(out))


def last(obs: dict[str, np.ndarray]) -> np.ndarray:
    return obs["rtt_s"].astype(float).copy()


def srtt(obs: dict[str, np.ndarray], alpha: float = 0.125) -> np.ndarray:
    ticks, samples = sample_events(obs)
    if len(samples) == 0:
        return np.full(len(obs["rtt_s"]), np.nan)
    # SRTT_n = (1 − α) SRTT_{n−1} + α R_n with SRTT_0 = R_0: lfilter with the initial state set so
    # that the first output is R_0 exactly
    smoothed = lfilter([alpha], [1.0, alpha - 1.0], samples, zi=[(1 - alpha) * samples[0]])[0]
    return on_ticks(len(obs["rtt_s"]), ticks, smoothed)


def age_aware(obs: dict[str, np.ndarray], period_s: float) -> np.ndarray:
    return np.fmax(obs["rtt_s"], obs["age_s"] - period_s)


def median(obs: dict[str, np.ndarray], window_s: float, period_s: float) -> np.ndarray:
    """The median of the samples received in the last `window_s` seconds, at every tick (an even count: the
    mean of the two middle ones); held over ticks whose window is empty; NaN before the first sample."""
    import pandas as pd

    rtt = obs["rtt_s"]
    samples = np.where(obs["new"], rtt, np.nan)
    ticks = max(1, round(window_s / period_s))
    out = pd.Series(samples).rolling(ticks, min_periods=1).median().to_numpy()
    return ffill(out, ~np.isnan(out))


def line(
    obs: dict[str, np.ndarray], slope: float, level_s: float | None, window_s: float | None, period_s: float
) -> np.ndarray:
    """level + slope·(x − level): the level a constant (level_s) or the sliding median over window_s."""
    x = obs["rtt_s"]
    level = np.full(len(x), level_s) if level_s is not None else median(obs, window_s, period_s)
    return level + slope * (x - level)


def rls_features(x: np.ndarray, order: int) -> np.ndarray:
    """[1, x_k, x_{k−1}, …, x_{k−order+1}] per tick (NaN where the history is not there yet)."""
    cols = [np.ones(len(x))]
    for lag in range(order):
        cols.append(np.concatenate([np.full(lag, np.nan), x[: len(x) - lag]]))
    return np.column_stack(cols)


def rls(
    obs: dict[str, np.ndarray], order: int = 2, forgetting: float = 0.999, ridge: float = 1e-2
) -> np.ndarray:
    x_raw = obs["rtt_s"]
    first = np.flatnonzero(~np.isnan(x_raw))
    n = len(x_raw)
    if len(first) == 0:
        return np.full(n, np.nan)
    scale = x_raw[first[0]]
    x = x_raw / scale
    phi = rls_features(x, order)
    d = order + 1
    prior = np.zeros(d)
    prior[1] = 1.0
    ticks, samples = sample_events(obs)
    echoed = obs["echo_seq"][ticks]
    usable = ~np.isnan(phi[echoed]).any(axis=1)
    ticks, phi_e, y_e = ticks[usable], phi[echoed[usable]], samples[usable] / scale
    estimate = np.full(n, np.nan)
    if len(ticks) == 0:
        return x_raw.copy()
    outer = (phi_e[:, :, None] * phi_e[:, None, :]).reshape(len(ticks), -1)
    cross = phi_e * y_e[:, None]
    a = [1.0, -forgetting]
    s = lfilter([1.0], a, outer, axis=0)
    b = lfilter([1.0], a, cross, axis=0)
    # a fixed ridge towards the prior (not one that forgets): a constant delay makes the features collinear
    s = s.reshape(-1, d, d) + ridge * np.eye(d)
    b = b + ridge * prior
    theta = np.linalg.solve(s, b[:, :, None])[:, :, 0]
    # each tick uses the fit after the last label it has
    which = np.searchsorted(ticks, np.arange(n), side="right") - 1
    fitted = which >= 0
    theta_t = np.where(fitted[:, None], theta[np.maximum(which, 0)], prior)
    ok = ~np.isnan(phi).any(axis=1)
    estimate[ok] = np.einsum("ij,ij->i", phi[ok], theta_t[ok]) * scale
    estimate[~ok] = x_raw[~ok]
    return estimate


@dataclass(frozen=True)
class Choice:
    """One baseline with its parameters."""

    name: str
    params: tuple[tuple[str, float], ...] = ()

    def run(self, obs: dict[str, np.ndarray], period_s: float) -> np.ndarray:
        kw = dict(self.params)
        if self.name == "last":
            return last(obs)
        if self.name in ("srtt_rfc6298", "srtt_tuned"):
            return srtt(obs, kw.get("alpha", 0.125))
        if self.name == "age_aware":
            return age_aware(obs, period_s)
        if self.name == "median":
            return median(obs, kw["window_s"], period_s)
        if self.name == "rls":
            return rls(obs, int(kw.get("order", 2)), kw.get("forgetting", 0.999))
        if self.name == "line":
            return line(obs, kw["slope"], kw.get("level_s"), kw.get("window_s"), period_s)
        raise ValueError(f"unknown baseline {self.name!r}; use one of {NAMES}")

    def online(self, period_s: float) -> OnlineEstimator:
        kw = dict(self.params)
        if self.name == "last":
            return LastObserved()
        if self.name in ("srtt_rfc6298", "srtt_tuned"):
            return SmoothedRTT(kw.get("alpha", 0.125))
        if self.name == "age_aware":
            return AgeAware(period_s)
        if self.name == "median":
            return SlidingMedian(kw["window_s"], period_s)
        if self.name == "rls":
            return HorizonRLS(int(kw.get("order", 2)), kw.get("forgetting", 0.999))
        if self.name == "line":
            return LinePredictor(kw["slope"], kw.get("level_s"), kw.get("window_s"), period_s)
        raise ValueError(f"unknown baseline {self.name!r}; use one of {NAMES}")

    def label(self) -> str:
        return self.name + "".join(f" {k}={v:g}" for k, v in self.params)


def grid(
    alphas: list[float], windows_s: list[float], orders: list[int], forgettings: list[float]
) -> dict[str, list[Choice]]:
    """The candidates each station-only baseline is tuned over (RFC 6298's α = 1/8 is fixed: it is the
    standard). The fitted line predictor is not here: its candidates are fitted (`fit_line`)."""
    return {
        "last": [Choice("last")],
        "srtt_rfc6298": [Choice("srtt_rfc6298", (("alpha", 0.125),))],
        "srtt_tuned": [Choice("srtt_tuned", (("alpha", a),)) for a in alphas],
        "age_aware": [Choice("age_aware")],
        "median": [Choice("median", (("window_s", float(w)),)) for w in windows_s],
        "rls": [Choice("rls", (("order", float(o)), ("forgetting", f))) for o in orders for f in forgettings],
    }


SLOPES = np.round(np.linspace(0.0, 1.0, 101), 2)  # the line's slope is fitted on a 0.01 grid


def fit_line(
    observed: list[dict[str, np.ndarray]],
    targets: list[np.ndarray],
    masks: list[np.ndarray],
    groups: list[str],
    window_s: float | None,
    period_s: float,
) -> Choice:
    """The line predictor fitted on training sessions by the loss it is scored by (absolute error), the
    slope on a 0.01 grid. window_s None: a constant level, the intercept c = median(y − a·x) (the MAE-optimal
    one for a given slope) and level = c/(1 − a). Otherwise the level is the station's sliding median and
    only the slope is fitted, by the mean over groups of MAE relative to the group's median target (one
    slope for networks whose scales differ 200-fold)."""
    x = [o["rtt_s"][m] for o, m in zip(observed, masks, strict=True)]
    y = [t[m] for t, m in zip(targets, masks, strict=True)]
    if window_s is None:
        xs, ys = np.concatenate(x), np.concatenate(y)
        best = None
        for a in SLOPES[:-1]:
            c = float(np.median(ys - a * xs))
            score = float(np.mean(np.abs(c + a * xs - ys)))
            if best is None or score < best[0]:
                best = (score, float(a), c / (1 - a))
        return Choice("line", (("slope", best[1]), ("level_s", best[2])))
    level = [median(o, window_s, period_s)[m] for o, m in zip(observed, masks, strict=True)]
    scale: dict[str, list[np.ndarray]] = {}
    for g, t in zip(groups, y, strict=True):
        scale.setdefault(g, []).append(t)
    scale_of = {g: float(np.median(np.concatenate(v))) for g, v in scale.items()}
    scores = []
    for a in SLOPES:
        by_group: dict[str, list[float]] = {}
        for g, xi, yi, li in zip(groups, x, y, level, strict=True):
            by_group.setdefault(g, []).append(np.abs(li + a * (xi - li) - yi).sum())
        counts = {g: sum(len(yi) for gi, yi in zip(groups, y, strict=True) if gi == g) for g in by_group}
        scores.append(np.mean([sum(v) / counts[g] / scale_of[g] for g, v in by_group.items()]))
    return Choice("line", (("slope", float(SLOPES[int(np.argmin(scores))])), ("window_s", float(window_s))))


# ---- online forms: one tick at a time, for a controller (the dqn environment) ----


@dataclass(frozen=True)
class StationTick:
    """What the station knows at one control tick (s; NaN before the first reply)."""

    rtt_s: float
    new: bool
    age_s: float
    fwd_apparent_s: float
    bwd_apparent_s: float
    echo_seq: int

    @classmethod
    def from_log(cls, obs: dict[str, np.ndarray], k: int) -> StationTick:
        return cls(
            float(obs["rtt_s"][k]),
            bool(obs["new"][k]),
            float(obs["age_s"][k]),
            float(obs["fwd_apparent_s"][k]),
            float(obs["bwd_apparent_s"][k]),
            int(obs["echo_seq"][k]),
        )


class OnlineEstimator:
    """reset() at the start of an episode; update(tick) once per control tick returns the estimated round
    trip (s) of the command sent at that tick (NaN until the first reply)."""

    def reset(self) -> None:
        raise NotImplementedError

    def update(self, tick: StationTick) -> float:
        raise NotImplementedError


class LastObserved(OnlineEstimator):
    def reset(self) -> None:
        pass

    def update(self, tick: StationTick) -> float:
        return tick.rtt_s


class SmoothedRTT(OnlineEstimator):
    def __init__(self, alpha: float = 0.125, beta: float = 0.25):
        self.alpha, self.beta = alpha, beta
        self.reset()

    def reset(self) -> None:
        self.srtt_s = self.rttvar_s = float("nan")

    def update(self, tick: StationTick) -> float:
        if tick.new:
            r = tick.rtt_s
            if np.isnan(self.srtt_s):
                self.srtt_s, self.rttvar_s = r, r / 2
            else:  # RFC 6298 §2.3: RTTVAR first, with the old SRTT
                self.rttvar_s = (1 - self.beta) * self.rttvar_s + self.beta * abs(self.srtt_s - r)
                self.srtt_s = (1 - self.alpha) * self.srtt_s + self.alpha * r
        return self.srtt_s


class AgeAware(OnlineEstimator):
    def __init__(self, period_s: float):
        self.period_s = period_s

    def reset(self) -> None:
        pass

    def update(self, tick: StationTick) -> float:
        return float(np.fmax(tick.rtt_s, tick.age_s - self.period_s))


class SlidingMedian(OnlineEstimator):
    """The median of the samples of the last window_s seconds, in a sorted list (O(log n) per sample: the
    window holds thousands of samples at one reply per tick)."""

    def __init__(self, window_s: float, period_s: float):
        self.ticks = max(1, round(window_s / period_s))
        self.reset()

    def reset(self) -> None:
        from sortedcontainers import SortedList

        self.sorted = SortedList()
        self.arrivals: deque[tuple[int, float]] = deque()
        self.value = float("nan")
        self.k = 0

    def update(self, tick: StationTick) -> float:
        k = self.k
        self.k += 1
        while self.arrivals and self.arrivals[0][0] <= k - self.ticks:
            self.sorted.remove(self.arrivals.popleft()[1])
        if tick.new:
            self.arrivals.append((k, tick.rtt_s))
            self.sorted.add(tick.rtt_s)
        n = len(self.sorted)
        if n:
            self.value = (
                float(self.sorted[n // 2]) if n % 2 else 0.5 * (self.sorted[n // 2 - 1] + self.sorted[n // 2])
            )
        return self.value


class LinePredictor(OnlineEstimator):
    """level + slope·(x − level), the level a constant or a `SlidingMedian`."""

    def __init__(self, slope: float, level_s: float | None, window_s: float | None, period_s: float):
        self.slope, self.level_s = slope, level_s
        self.median = SlidingMedian(window_s, period_s) if level_s is None else None
        self.reset()

    def reset(self) -> None:
        if self.median is not None:
            self.median.reset()

    def update(self, tick: StationTick) -> float:
        level = self.level_s if self.median is None else self.median.update(tick)
        return level + self.slope * (tick.rtt_s - level)


class HorizonRLS(OnlineEstimator):
    def __init__(self, order: int = 2, forgetting: float = 0.999, ridge: float = 1e-2):
        self.order, self.forgetting, self.ridge = order, forgetting, ridge
        self.reset()

    def reset(self) -> None:
        d = self.order + 1
        self.prior = np.zeros(d)
        self.prior[1] = 1.0
        self.s = np.zeros((d, d))
        self.b = np.zeros(d)
        self.theta = self.prior.copy()
        self.history: deque[float] = deque(maxlen=self.order)
        self.features: dict[int, np.ndarray] = {}  # per sent command: the features it was sent with
        self.scale = float("nan")
        self.k = 0

    def update(self, tick: StationTick) -> float:
        k = self.k
        self.k += 1
        if np.isnan(tick.rtt_s):
            self.history.clear()
            return float("nan")
        if np.isnan(self.scale):
            self.scale = tick.rtt_s
        if tick.new and tick.echo_seq in self.features:
            phi = self.features[tick.echo_seq]  # a repeated echo is a second label for it
            self.s = self.forgetting * self.s + np.outer(phi, phi)
            self.b = self.forgetting * self.b + phi * (tick.rtt_s / self.scale)
            d = self.order + 1
            self.theta = np.linalg.solve(self.s + self.ridge * np.eye(d), self.b + self.ridge * self.prior)
        for old in [s for s in self.features if s < tick.echo_seq]:
            del self.features[old]  # never labelled: lost or overtaken
        self.history.appendleft(tick.rtt_s / self.scale)
        if len(self.history) < self.order:
            return tick.rtt_s
        phi = np.concatenate([[1.0], np.asarray(self.history)])
        self.features[k] = phi
        return float(phi @ self.theta) * self.scale
