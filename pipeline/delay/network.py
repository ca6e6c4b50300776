"""The teleoperation network: a one-way delay that changes with time, packet loss, and the reordering that
a falling delay produces, carrying timestamped packets both ways; and the two ends' clocks, which are not
synchronised.

Delay regimes:
- `constant`: 50 ms, as in seed 000.
- `variable`: an Ornstein–Uhlenbeck process around the seed's 20–200 ms band's centre (110 ms). Its time
  scale and spread are not the seed's (which were ~4 ms increments per 2 ms packet and reordered ~47 % of
  packets, which no path in the real traces does): the correlation time is 0.7 s, read off the two real
  traces that are correlated at all (lag-1 correlation 0.55 at 0.39 s spacing → τ = 0.66 s for trace 023;
  0.27 at 1.07 s → τ = 0.82 s for trace 010), and the spread σ is the largest for which a FIFO path's
  packets sent 2 ms apart overtake each other less than 1 % of the time: increments of σ·sqrt(2·dt/τ) below
  2 ms/2.33 give σ ≈ 10 ms. No reflection at band edges (it would make the process non-Gaussian and the
  closed-form bound wrong); a floor of 5 ms is almost never reached (8 σ below the mean).
- `burst`: alternating 10 ms and 300 ms spells of uniformly random length (0.3–1.5 s), as in seed 000.
- `trace`: a replay of a real round-trip trace (`pipeline.delay.rtt_traces`): each one-way delay is half the
  round trip measured over the interval the packet is sent in.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

REGIMES = ("constant", "variable", "burst", "trace")
SYNTHETIC_REGIMES = ("constant", "variable", "burst")


@dataclass(frozen=True)
class RegimeShape:
    """The synthetic regimes' parameters (seconds)."""

    constant_s: float = 0.05
    variable_mean_s: float = 0.11
    variable_sigma_s: float = 0.01
    variable_correlation_s: float = 0.7
    variable_floor_s: float = 0.005
    burst_s: tuple[float, float] = (0.01, 0.3)
    spell_s: tuple[float, float] = (0.3, 1.5)


def ou_path(
    n: int, dt_s: float, mean_s: float, sigma_s: float, tau_s: float, rng: np.random.Generator
) -> np.ndarray:
    """A stationary Ornstein–Uhlenbeck path sampled every dt_s (exact discretisation, AR(1) with a = e^(−dt/τ)),
    computed with scipy's lfilter rather than a Python loop."""
    from scipy.signal import lfilter

    a = np.exp(-dt_s / tau_s)
    noise = sigma_s * np.sqrt(1 - a * a) * rng.standard_normal(n)
    noise[0] = sigma_s * rng.standard_normal()  # start in the stationary distribution
    return mean_s + lfilter([1.0], [1.0, -a], noise)


def delay_trace(
    regime: str,
    duration_s: float,
    dt_s: float,
    rng: np.random.Generator,
    shape: RegimeShape | None = None,
) -> np.ndarray:
    """The one-way delay (s) a packet sent at each tick of dt_s would see, for a synthetic regime."""
    shape = shape or RegimeShape()
    n = round(duration_s / dt_s) + 1
    if regime == "constant":
        return np.full(n, shape.constant_s)
    if regime == "variable":
        d = ou_path(n, dt_s, shape.variable_mean_s, shape.variable_sigma_s, shape.variable_correlation_s, rng)
        return np.maximum(d, shape.variable_floor_s)
    if regime == "burst":
        return burst_path(n, dt_s, rng, shape)[0]
    if regime == "trace":
        raise ValueError(
            "the trace regime replays a recorded trace: use pipeline.delay.rtt_traces.one_way_delay"
        )
    raise ValueError(f"unknown delay regime {regime!r}; use one of {REGIMES}")


def burst_path(
    n: int, dt_s: float, rng: np.random.Generator, shape: RegimeShape
) -> tuple[np.ndarray, np.ndarray]:
    """Alternating spells: the delay per tick and the age of the current spell per tick (ticks since it began;
    the Bayes-optimal predictor needs the run so far). The first spell starts at a random point of its run."""
    d = np.empty(n)
    age = np.empty(n, dtype=np.int64)
    level = int(rng.integers(2))
    length = spell_ticks(rng, shape, dt_s)
    k = -int(rng.integers(length))  # enter the first spell part-way, as a stationary observer would
    while k < n:
        lo = max(k, 0)
        hi = min(k + length, n)
        d[lo:hi] = shape.burst_s[level]
        age[lo:hi] = np.arange(lo - k, hi - k)
        k += length
        level = 1 - level
        length = spell_ticks(rng, shape, dt_s)
    return d, age


def spell_ticks(rng: np.random.Generator, shape: RegimeShape, dt_s: float) -> int:
    return max(1, int(rng.uniform(*shape.spell_s) / dt_s))


@dataclass(frozen=True)
class Clock:
    """One end's clock: reads offset_s + (1 + drift_ppm·1e-6)·t at true time t. Neither end knows the other's."""

    offset_s: float = 0.0
    drift_ppm: float = 0.0

    def read(self, t_s: np.ndarray | float) -> np.ndarray | float:
        return self.offset_s + (1.0 + self.drift_ppm * 1e-6) * np.asarray(t_s)

    @classmethod
    def draw(cls, rng: np.random.Generator, offset_s: float, drift_ppm: float) -> Clock:
        """A clock with offset uniform in ±offset_s and drift uniform in ±drift_ppm."""
        return cls(float(rng.uniform(-offset_s, offset_s)), float(rng.uniform(-drift_ppm, drift_ppm)))


@dataclass(order=True)
class Packet:
    arrival_s: float
    send_s: float = field(compare=False)
    payload: object = field(compare=False)


class Channel:
    """One direction of the link. `send` stamps a packet; `receive(t)` returns the newest packet (by send
    time) that has arrived by t, so a packet overtaken by a later one is dropped as stale (reordering).
    `lost`, when given, says which sends (by index) are lost, so that another model of the same link
    (`pipeline.delay.link`) sees the same losses; otherwise each send is lost with probability `loss`."""

    def __init__(
        self,
        delay_s: np.ndarray,
        dt_s: float,
        loss: float,
        rng: np.random.Generator,
        lost: np.ndarray | None = None,
    ):
        self.delay_s, self.dt_s, self.loss, self.rng = delay_s, dt_s, loss, rng
        self.lost_mask = lost
        # the per-send delays and losses as Python lists once (the same values, float64 → float, bool_ →
        # bool): a send reads a list, not a numpy scalar
        self._delays = np.asarray(delay_s, dtype=float).tolist()
        self._lost = None if lost is None else np.asarray(lost, dtype=bool).tolist()
        # the packets in flight as (arrival_s, packet), a heap: tuples compare their arrivals in C, and two
        # equal arrivals then compare their packets, which `Packet`'s ordering (arrival alone) finds equal, so
        # neither is less: every comparison has the outcome the packets' own gave, the heap pops equal
        # arrivals in the same order and `reordered` counts the same
        self.in_flight: list[tuple[float, Packet]] = []
        self.latest: Packet | None = None
        self.sent = self.lost = self.reordered = 0

    def delay_at(self, t_s: float) -> float:
        delays = self._delays
        return delays[min(int(t_s / self.dt_s + 1e-9), len(delays) - 1)]

    def send(self, t_s: float, payload: object) -> None:
        index = self.sent
        self.sent += 1
        lost = self._lost
        dropped = lost[min(index, len(lost) - 1)] if lost is not None else self.rng.random() < self.loss
        if dropped:
            self.lost += 1
            return
        arrival_s = t_s + self.delay_at(t_s)
        heapq.heappush(self.in_flight, (arrival_s, Packet(arrival_s, t_s, payload)))

    def receive(self, t_s: float) -> Packet | None:
        in_flight = self.in_flight
        while in_flight and in_flight[0][0] <= t_s + 1e-12:
            packet = heapq.heappop(in_flight)[1]
            if self.latest is None or packet.send_s > self.latest.send_s:
                self.latest = packet
            else:
                self.reordered += 1
        return self.latest


def reorder_fraction(delay_s: np.ndarray, dt_s: float) -> float:
    """The fraction of packets sent dt_s apart that overtake their predecessor (d[k+1] + dt < d[k])."""
    return float(np.mean(delay_s[1:] + dt_s < delay_s[:-1])) if len(delay_s) > 1 else 0.0
