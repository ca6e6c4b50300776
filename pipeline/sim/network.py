"""The teleoperation network: a one-way delay that changes with time, packet loss, and the reordering that
a falling delay produces, carrying timestamped packets both ways.

Delay regimes, as in seed 000: constant 50 ms; variable 20–200 ms as a correlated process (an
Ornstein–Uhlenbeck process reflected into the band: a predictor can only learn what has structure);
burst, alternating 10 ms and 300 ms spells of random length.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

REGIMES = ("constant", "variable", "burst")


def delay_trace(
    regime: str,
    duration_s: float,
    dt_s: float,
    rng: np.random.Generator,
    constant_s: float = 0.05,
    band_s: tuple[float, float] = (0.02, 0.2),
    correlation_s: float = 0.5,
    burst_s: tuple[float, float] = (0.01, 0.3),
    spell_s: tuple[float, float] = (0.3, 1.5),
) -> np.ndarray:
    """The one-way delay (s) a packet sent at each tick of dt_s would see."""
    n = round(duration_s / dt_s) + 1
    if regime == "constant":
        return np.full(n, constant_s)
    if regime == "variable":
        low, high = band_s
        mean, spread = (low + high) / 2, (high - low) / 4
        d = np.empty(n)
        d[0] = rng.uniform(low, high)
        a = np.exp(-dt_s / correlation_s)
        noise = spread * np.sqrt(1 - a * a) * rng.standard_normal(n)
        for k in range(1, n):
            x = mean + a * (d[k - 1] - mean) + noise[k]
            if x < low:  # reflect at the band's edges rather than pile up on them
                x = 2 * low - x
            if x > high:
                x = 2 * high - x
            d[k] = min(max(x, low), high)
        return d
    if regime == "burst":
        d = np.empty(n)
        k, level = 0, int(rng.integers(2))
        while k < n:
            length = max(1, int(rng.uniform(*spell_s) / dt_s))
            d[k : k + length] = burst_s[level]
            k += length
            level = 1 - level
        return d
    raise ValueError(f"unknown delay regime {regime!r}; use one of {REGIMES}")


@dataclass(order=True)
class Packet:
    arrival_s: float
    send_s: float = field(compare=False)
    payload: object = field(compare=False)


class Channel:
    """One direction of the link. `send` stamps a packet; `receive(t)` returns the newest packet (by send
    time) that has arrived by t, so a packet overtaken by a later one is dropped as stale (reordering)."""

    def __init__(self, delay_s: np.ndarray, dt_s: float, loss: float, rng: np.random.Generator):
        self.delay_s, self.dt_s, self.loss, self.rng = delay_s, dt_s, loss, rng
        self.in_flight: list[Packet] = []
        self.latest: Packet | None = None
        self.sent = self.lost = self.reordered = 0

    def delay_at(self, t_s: float) -> float:
        return float(self.delay_s[min(int(t_s / self.dt_s + 1e-9), len(self.delay_s) - 1)])

    def send(self, t_s: float, payload: object) -> None:
        self.sent += 1
        if self.rng.random() < self.loss:
            self.lost += 1
            return
        heapq.heappush(self.in_flight, Packet(t_s + self.delay_at(t_s), t_s, payload))

    def receive(self, t_s: float) -> Packet | None:
        while self.in_flight and self.in_flight[0].arrival_s <= t_s + 1e-12:
            packet = heapq.heappop(self.in_flight)
            if self.latest is None or packet.send_s > self.latest.send_s:
                self.latest = packet
            else:
                self.reordered += 1
        return self.latest
