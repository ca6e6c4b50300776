"""Sessions of the link for the delay estimator: one continuous run of the station over a synthetic regime or
over a stretch of a real trace, each way, with seeded losses and seeded clocks, seen from the station
(`link.simulate`).

A session is a station's life, not an episode's: every estimator runs over the whole of it with its state
carried (a sliding median over 30 s needs 30 s of history; a 1 s path gives one sample a second), and
scoring starts after `warmup_s` and at the first reply, however late that is (a path whose round trips
are longer than any episode is scored from its first reply on). Intervals resample blocks of `block_s`
seconds of a session (`pipeline.delay.scoring`), not sessions, so a few long sessions still give intervals.
Splits: synthetic sessions draw fresh seeds per split; each training trace gives training and validation
sessions on disjoint stretches (interleaved over the trace); the test traces are networks never seen
before they are scored."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.delay import link, network, rtt_traces
from pipeline.params import Params, TeleopParams

LOOKAHEAD_S = 2.0  # the synthetic delay arrays reach this far past the episode (the target looks ahead)


@dataclass
class Session:
    name: str
    group: str  # the regime, or "trace_<name>"
    regime: str
    log: link.StationLog
    warmup_ticks: int  # ticks before these are not scored (the estimators have seen nothing yet)
    forward_age: np.ndarray | None = None  # burst only: the spells' ages per tick (for the oracle)
    backward_age: np.ndarray | None = None
    split: str = "test"  # train, validation or test
    network: str = ""  # a real trace's network ("trace_<name>") at every time scale; "" on a synthetic regime

    @property
    def fold(self) -> str:
        """What leave-one-network-out holds out together: the network, whatever time scale it is replayed at."""
        return self.network or self.group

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
) -> Session:
    n_all = len(forward)
    lost_f = rng.random(n_all) < spec.loss
    lost_b = rng.random(n_all) < spec.loss
    station = network.Clock.draw(rng, spec.clock_offset_s, spec.clock_drift_ppm)
    robot = network.Clock.draw(rng, spec.clock_offset_s, spec.clock_drift_ppm)
    log = link.simulate(forward, backward, spec.period_s, station, robot, lost_f, lost_b, ticks)
    warm = round(spec.warmup_s / spec.period_s)
    return Session(name, group, regime, log, warm, *(ages or (None, None)))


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


def synthetic(regime: str, spec: LinkSpec, rng: np.random.Generator, name: str) -> Session:
    ticks = round((spec.warmup_s + spec.duration_s) / spec.period_s)
    n_all = ticks + round(LOOKAHEAD_S / spec.period_s)
    forward, backward, ages = synthetic_delays(regime, n_all, spec.period_s, rng, spec.shape)
    return _finish(name, regime, regime, forward, backward, spec, rng, ticks, ages)


def from_trace(
    trace: rtt_traces.Trace, start_s: float, spec: LinkSpec, rng: np.random.Generator, name: str
) -> Session:
    """A window of a real trace: both directions take half of the same measured round trip."""
    ticks = round((spec.warmup_s + spec.duration_s) / spec.period_s)
    one_way = trace_delays(trace, start_s, spec.warmup_s + spec.duration_s, spec.period_s)
    return _finish(name, f"trace_{trace.name}", "trace", one_way, one_way.copy(), spec, rng, ticks)


def scaled_group(name: str, scale: float) -> str:
    """A trace's group: "trace_<name>" as recorded, "trace_<name>_x<scale>" replayed at another time scale."""
    return f"trace_{name}" if scale == 1.0 else f"trace_{name}_x{scale:g}"


def usable_s(trace: rtt_traces.Trace) -> float:
    """The seconds of a trace sessions may start in: room is left at the end for the last round trips."""
    return float(trace.send_s[-1]) - (float(trace.rtt_s.max()) + 1.0 + LOOKAHEAD_S)


def trace_session_starts(
    trace: rtt_traces.Trace, session_s: float, count: int, warmup_s: float = 0.0
) -> tuple[np.ndarray, float]:
    """Up to `count` non-overlapping sessions spread over the trace, each `session_s` long or, on a trace
    too short for that, an equal share of it; room is left at the end for the last round trips. Returns the
    starts and the sessions' length (s)."""
    usable = usable_s(trace)
    length = min(session_s, usable / count)
    if length - warmup_s < 2 * float(np.median(trace.rtt_s)) or length <= warmup_s:
        raise ValueError(
            f"trace {trace.name} ({trace.send_s[-1]:.1f} s) is too short for {count} sessions of two round "
            f"trips after a {warmup_s:g} s warm-up"
        )
    fit = int(usable // length)
    slots = np.unique(np.linspace(0, fit - 1, min(count, fit)).round().astype(int))
    return slots * length, length


@dataclass
class Sessions:
    train: list[Session]
    validation: list[Session]
    test: list[Session]
    traces: dict  # each trace's description, split and sha256


SPLIT_STREAMS = {"train": 0, "validation": 2, "test": 1}  # the seed streams (test keeps the old stream 1)


def build(
    regimes: list[str],
    counts: dict[str, int],
    session_s: float,
    traces: dict[str, tuple[str, rtt_traces.Trace]],
    trace_counts: dict[str, int],
    trace_session_s: float,
    spec: LinkSpec,
    seed: int,
    time_scales: tuple[float, ...] | list[float] = (1.0,),
) -> Sessions:
    """Training, validation and test sessions: per synthetic regime `counts[split]` sessions of session_s on
    fresh seeds; per trace (name → (its split, the trace)) sessions spread over it, a training trace's
    slots dealt out to training and validation in turn, a test trace's all to test.

    time_scales: a training trace is also replayed with every round trip (and so every gap between its
    samples) multiplied by each of these, a network of the same shape at another speed. The six traces'
    medians span 5 ms to 1.2 s but the three training ones only 0.37–1.2 s, and a correction stepping on a
    fixed 10 ms clock learnt on networks that change once a second does not transfer to one that changes
    every 5 ms (the GRU lost on 003 and 036, the two fastest test networks, issue 23). Rescaled copies let
    the fitted parts see, and leave-one-network-out validation score them on, the speeds a test network can
    have; a copy too short for its sessions is skipped (and said so in the description)."""
    out: dict[str, list[Session]] = {"train": [], "validation": [], "test": []}
    synthetic_spec = LinkSpec(**{**spec.__dict__, "duration_s": session_s})
    for r_index, regime in enumerate(regimes):
        for split, count in counts.items():
            for k in range(count):
                rng = np.random.default_rng([seed, 13, r_index, SPLIT_STREAMS[split], k])
                session = synthetic(regime, synthetic_spec, rng, f"{regime}_{split}_{k:03d}")
                session.split = split
                out[split].append(session)
    described = {}
    for name, (split, trace) in traces.items():
        if split == "train":
            plan = _interleave(trace_counts["train"], trace_counts["validation"])
        else:
            plan = ["test"] * test_sessions_on(trace, trace_session_s, trace_counts)
        described[name] = {"split": split, **rtt_traces.describe(trace)}
        # a test trace is replayed as recorded; a training trace also at the other time scales
        for j, scale in enumerate(
            [1.0] + [c for c in time_scales if c != 1.0] if split == "train" else [1.0]
        ):
            at = rtt_traces.scaled(trace, scale)
            try:
                starts, length = trace_session_starts(at, trace_session_s, len(plan), spec.warmup_s)
            except ValueError as too_short:
                if scale == 1.0:
                    raise
                described[name].setdefault("time_scales", {})[f"x{scale:g}"] = {"skipped": str(too_short)}
                continue
            trace_spec = LinkSpec(**{**spec.__dict__, "duration_s": length - spec.warmup_s})
            group = scaled_group(name, scale)
            for k, (start, part) in enumerate(zip(starts, plan, strict=False)):
                # the recorded scale keeps the seed stream it always had
                stream = [seed, 13, 100 + int(name), k] + ([] if scale == 1.0 else [1000 + j])
                session = from_trace(
                    at, float(start), trace_spec, np.random.default_rng(stream), f"{group}_{part}_{k:03d}"
                )
                session.group, session.split, session.network = group, part, f"trace_{name}"
                out[part].append(session)
            counts_of = {p: plan[: len(starts)].count(p) for p in set(plan)}
            if scale == 1.0:
                described[name].update({"session_s": round(length, 3), "sessions": counts_of})
            else:
                described[name].setdefault("time_scales", {})[f"x{scale:g}"] = {
                    "session_s": round(length, 3),
                    "sessions": counts_of,
                }
    return Sessions(out["train"], out["validation"], out["test"], described)


def test_sessions_on(trace: rtt_traces.Trace, session_s: float, trace_counts: dict[str, int]) -> int:
    """A test trace's session count: `trace_counts["test"]` where that many sessions of session_s fit, else
    as many as fit, and where fewer than `trace_counts["short_test"]` fit, that many equal shares of it (a
    short trace is shared out, not cut into slivers no window fills)."""
    fit = int(usable_s(trace) // session_s)
    wanted = trace_counts["test"]
    return wanted if fit >= wanted else min(wanted, max(fit, trace_counts.get("short_test", wanted)))


STALL_WINDOW_MEDIANS = 2.0  # a sample this many times its trace's median round trip opens a stall window


def stall_windows(
    trace: rtt_traces.Trace, scale: float, history_s: float, margin_s: float, spec: LinkSpec, seed: int
) -> list[Session]:
    """Windows of a training trace, replayed at `scale`, around every sample whose round trip exceeds
    STALL_WINDOW_MEDIANS times the trace's median: the one place a rule that acts only while replies are
    overdue (`pipeline.delay.gap.overdue`) can differ from the point under it, so scoring both here is
    scoring their difference over the whole trace, not over the few minutes of its validation stretches
    (which hold no such gap: `selection.reply_gaps_over_2_medians`). Each window carries `history_s` of the
    link before its first slow sample (a sliding median's full window, clipped at the trace's start) and
    is scored from `margin_s` before its first slow sample to `margin_s` after the round trip of its last;
    windows that would overlap are merged, and one that would run past the room `usable_s` leaves is cut
    there (left out if nothing of it is left after its first slow sample)."""
    at = rtt_traces.scaled(trace, scale)
    slow = np.flatnonzero(at.rtt_s > STALL_WINDOW_MEDIANS * float(np.median(at.rtt_s)))
    spans: list[list[float]] = []  # [window start, first slow sample's send, window end]
    for k in slow:
        start = max(0.0, float(at.send_s[k]) - history_s - spec.warmup_s)
        end = float(at.send_s[k] + at.rtt_s[k]) + margin_s
        if spans and start < spans[-1][2]:
            spans[-1][2] = max(spans[-1][2], end)
        else:
            spans.append([start, float(at.send_s[k]), end])
    group = f"{scaled_group(trace.name, scale)}_stalls"
    out = []
    for k, (start, first_s, end) in enumerate(spans):
        end = min(end, usable_s(at))  # the last round trips need room after the window
        if end <= first_s:
            continue
        window = LinkSpec(**{**spec.__dict__, "duration_s": end - start - spec.warmup_s})
        rng = np.random.default_rng([seed, 13, 300 + int(trace.name), round(1 / scale), k])
        session = from_trace(at, start, window, rng, f"{group}_{k:03d}")
        scored_from = max(first_s - margin_s - start, spec.warmup_s)
        session.warmup_ticks = round(scored_from / spec.period_s)
        session.group, session.split, session.network = group, "validation", f"trace_{trace.name}"
        out.append(session)
    return out


def stall_windows_from_params(params: Params, period_s: float) -> list[Session]:
    """The stall windows of every training trace at every time scale it is replayed at (fit-delay's)."""
    section, cfg = params.teleop, params.fit_delay
    spec = link_spec(params, period_s)
    out = []
    for name in cfg.train_traces:
        trace = rtt_traces.load(Path(section.trace_dir), name)
        for scale in dict.fromkeys([1.0, *cfg.trace_time_scales]):
            out += stall_windows(trace, scale, max(cfg.median_windows_s), cfg.block_s, spec, params.seed)
    return out


def _interleave(train: int, validation: int) -> list[str]:
    """train and validation labels spread evenly over the slots (validation every k-th slot)."""
    total = train + validation
    chosen = set(np.linspace(1, total - 1, validation).round().astype(int)) if validation else set()
    while len(chosen) < validation:  # rounding collided: take the first free slots
        chosen.add(min(set(range(total)) - chosen))
    return ["validation" if i in chosen else "train" for i in range(total)]


def shape_of(section: TeleopParams) -> network.RegimeShape:
    """The synthetic regimes' shape from the teleop section (the channel teleop-sim runs too)."""
    return network.RegimeShape(
        variable_mean_s=section.variable_mean_s,
        variable_sigma_s=section.variable_sigma_s,
        variable_correlation_s=section.variable_correlation_s,
    )


def link_spec(params: Params, period_s: float) -> LinkSpec:
    """fit-delay's link from params: the teleop section's channel, fit_delay's session length and warm-up."""
    section, cfg = params.teleop, params.fit_delay
    return LinkSpec(
        period_s,
        cfg.session_s,
        cfg.warmup_s,
        section.loss,
        section.clock_offset_s,
        section.clock_drift_ppm,
        shape_of(section),
    )


def from_params(params: Params, period_s: float) -> Sessions:
    """The fit-delay stage's sessions from params (teleop: the channel; fit_delay: the splits), each trace
    described with its file's sha256."""
    from pipeline.fsutil import sha256_file

    section, cfg = params.teleop, params.fit_delay
    spec = link_spec(params, period_s)
    splits = [("train", n) for n in cfg.train_traces] + [("test", n) for n in cfg.test_traces]
    traces = {name: (split, rtt_traces.load(Path(section.trace_dir), name)) for split, name in splits}
    counts = {"train": cfg.train_sessions, "validation": cfg.validation_sessions, "test": cfg.test_sessions}
    trace_counts = {
        "train": cfg.train_sessions_per_trace,
        "validation": cfg.validation_sessions_per_trace,
        "test": cfg.test_sessions_per_trace,
        "short_test": cfg.short_test_trace_sessions,
    }
    built = build(
        cfg.regimes,
        counts,
        cfg.session_s,
        traces,
        trace_counts,
        cfg.trace_session_s,
        spec,
        params.seed,
        cfg.trace_time_scales,
    )
    for name in built.traces:
        built.traces[name]["sha256"] = sha256_file(
            Path(section.trace_dir) / f"{rtt_traces.TRACE_FILES[name]}.csv"
        )
    return built
