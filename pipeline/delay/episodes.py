"""Episodes of the link for the delay estimator: a synthetic regime or a window of a real trace, each way,
with seeded losses and seeded clocks, seen from the station (`link.simulate`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.delay import link
from pipeline.sim import network, rtt_traces

LOOKAHEAD_S = 2.0  # the synthetic delay arrays reach this far past the episode (the target looks ahead)


@dataclass
class Episode:
    name: str
    group: str  # the regime, or "trace_<name>"
    regime: str
    log: link.StationLog
    warmup_ticks: int  # ticks before these are not scored (the estimators have seen nothing yet)
    forward_age: np.ndarray | None = None  # burst only: the spells' ages per tick (for the oracle)
    backward_age: np.ndarray | None = None

    @property
    def scored(self) -> np.ndarray:
        mask = np.zeros(len(self.log), dtype=bool)
        mask[self.warmup_ticks :] = True
        return mask & (self.log.echo_seq >= 0)


@dataclass(frozen=True)
class LinkSpec:
    period_s: float
    duration_s: float
    warmup_s: float
    loss: float
    clock_offset_s: float
    clock_drift_ppm: float
    shape: network.RegimeShape


def _finish(
    name: str,
    group: str,
    regime: str,
    forward: np.ndarray,
    backward: np.ndarray,
    spec: LinkSpec,
    rng: np.random.Generator,
    ticks: int,
    ages: tuple[np.ndarray, np.ndarray] | None = None,
) -> Episode:
    n_all = len(forward)
    lost_f = rng.random(n_all) < spec.loss
    lost_b = rng.random(n_all) < spec.loss
    station = network.Clock.draw(rng, spec.clock_offset_s, spec.clock_drift_ppm)
    robot = network.Clock.draw(rng, spec.clock_offset_s, spec.clock_drift_ppm)
    log = link.simulate(forward, backward, spec.period_s, station, robot, lost_f, lost_b, ticks)
    warm = round(spec.warmup_s / spec.period_s)
    return Episode(name, group, regime, log, warm, *(ages or (None, None)))


def synthetic_delays(
    regime: str, n_all: int, period_s: float, rng: np.random.Generator, shape: network.RegimeShape
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Forward and backward one-way delays per tick (independent draws of the regime), and for the burst
    regime the spells' ages (the oracle's input)."""
    if regime == "burst":
        forward, f_age = network.burst_path(n_all, period_s, rng, shape)
        backward, b_age = network.burst_path(n_all, period_s, rng, shape)
        return forward, backward, (f_age, b_age)
    span = (n_all - 1) * period_s
    forward = network.delay_trace(regime, span, period_s, rng, shape)
    backward = network.delay_trace(regime, span, period_s, rng, shape)
    return forward, backward, None


def trace_delays(trace: rtt_traces.Trace, start_s: float, duration_s: float, period_s: float) -> np.ndarray:
    """One-way delays per tick from a trace window, running on past it by the window's longest one-way
    delay, which the last commands' round trips need. Both directions take this (half the round trip)."""
    window = rtt_traces.one_way_delay(trace, start_s, duration_s, period_s)
    return rtt_traces.one_way_delay(trace, start_s, duration_s + float(window.max()) + 4 * period_s, period_s)


def synthetic(regime: str, spec: LinkSpec, rng: np.random.Generator, name: str) -> Episode:
    ticks = round((spec.warmup_s + spec.duration_s) / spec.period_s)
    n_all = ticks + round(LOOKAHEAD_S / spec.period_s)
    forward, backward, ages = synthetic_delays(regime, n_all, spec.period_s, rng, spec.shape)
    return _finish(name, regime, regime, forward, backward, spec, rng, ticks, ages)


def from_trace(
    trace: rtt_traces.Trace, start_s: float, spec: LinkSpec, rng: np.random.Generator, name: str
) -> Episode:
    """A window of a real trace: both directions take half of the same measured round trip."""
    ticks = round((spec.warmup_s + spec.duration_s) / spec.period_s)
    one_way = trace_delays(trace, start_s, spec.warmup_s + spec.duration_s, spec.period_s)
    return _finish(name, f"trace_{trace.name}", "trace", one_way, one_way.copy(), spec, rng, ticks)


def trace_starts(trace: rtt_traces.Trace, spec: LinkSpec, count: int) -> np.ndarray:
    """Non-overlapping episode windows spread over the trace, leaving room at the end for the look-ahead."""
    room = float(trace.rtt_s.max()) + 1.0
    usable = rtt_traces.Trace(
        trace.name, trace.rtt_s, trace.send_s[trace.send_s < trace.send_s[-1] - room], {}
    )
    if len(usable.send_s) < 2:
        raise ValueError(f"trace {trace.name} is too short for one episode")
    return rtt_traces.episode_starts(usable, spec.warmup_s + spec.duration_s + LOOKAHEAD_S, count)
