"""The estimators a network engineer would use, on exactly what the station observes (`StationLog.observed`):
each predicts the target, the round trip of the command sent at this tick (s).

- `last`: the newest round-trip sample.
- `srtt`: RFC 6298's smoothed round trip, SRTT ← (1 − α)·SRTT + α·R and RTTVAR ← (1 − β)·RTTVAR + β·|SRTT − R|,
  updated once per received sample (not per tick), first sample R: SRTT = R, RTTVAR = R/2. The estimate is
  SRTT (RTTVAR feeds TCP's timeout, not the delay estimate; it is kept in the online class for that use).
- `age_aware`: max(newest sample, age of the newest echoed command − one period): the command sent one tick
  after the echoed one has not come back yet, so its round trip is at least that.
- `median`: the median of the last W samples.
- `rls`: recursive least squares at the target's real horizon. The feature vector at tick k is
  [1, x_k, x_{k−1}, …] (x = newest sample seen at tick k); its label is the round trip of command k, which
  the station learns when command k's echo comes back, about one round trip later. So the regression learns
  to forecast exactly as far ahead as the target lies, with no simulator truth. Exponential forgetting λ
  per label; a fixed ridge towards "the last value"; scale-free (in units of the first sample).

Each has a vectorised form over an episode (`estimate`, used for tuning and evaluation) and an online class
with `reset()` and `update(tick) -> s` (for a controller stepping the link); a test checks they agree.
scipy's lfilter runs the exponential recursions; scipy.ndimage's median filter the sliding median.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

NAMES = ("last", "srtt_rfc6298", "srtt_tuned", "age_aware", "median", "rls")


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


def median(obs: dict[str, np.ndarray], window: int = 15) -> np.ndarray:
    """The median of the last `window` samples (odd), the first sample standing in for those before it;
    scipy.ndimage's median filter shifted to look back only."""
    from scipy.ndimage import median_filter

    if window % 2 == 0:
        raise ValueError(f"the sliding median's window must be odd (got {window})")
    ticks, samples = sample_events(obs)
    if len(samples) == 0:
        return np.full(len(obs["rtt_s"]), np.nan)
    medians = median_filter(samples, size=window, mode="nearest", origin=(window - 1) // 2)
    return on_ticks(len(obs["rtt_s"]), ticks, medians)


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
            return median(obs, int(kw.get("window", 15)))
        if self.name == "rls":
            return rls(obs, int(kw.get("order", 2)), kw.get("forgetting", 0.999))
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
            return SlidingMedian(int(kw.get("window", 15)))
        if self.name == "rls":
            return HorizonRLS(int(kw.get("order", 2)), kw.get("forgetting", 0.999))
        raise ValueError(f"unknown baseline {self.name!r}; use one of {NAMES}")

    def label(self) -> str:
        return self.name + "".join(f" {k}={v:g}" for k, v in self.params)


def grid(
    alphas: list[float], windows: list[int], orders: list[int], forgettings: list[float]
) -> dict[str, list[Choice]]:
    """The candidates each baseline is tuned over (RFC 6298's α = 1/8 is fixed: it is the standard)."""
    return {
        "last": [Choice("last")],
        "srtt_rfc6298": [Choice("srtt_rfc6298", (("alpha", 0.125),))],
        "srtt_tuned": [Choice("srtt_tuned", (("alpha", a),)) for a in alphas],
        "age_aware": [Choice("age_aware")],
        "median": [Choice("median", (("window", float(w)),)) for w in windows],
        "rls": [Choice("rls", (("order", float(o)), ("forgetting", f))) for o in orders for f in forgettings],
    }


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
    def __init__(self, window: int = 15):
        self.window = window
        self.reset()

    def reset(self) -> None:
        self.samples: deque[float] = deque(maxlen=self.window)
        self.value = float("nan")

    def update(self, tick: StationTick) -> float:
        if tick.new:
            if not self.samples:  # the first sample stands in for the ones before it
                self.samples.extend([tick.rtt_s] * (self.window - 1))
            self.samples.append(tick.rtt_s)
            self.value = float(np.median(self.samples))
        return self.value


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
