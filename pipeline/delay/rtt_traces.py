"""Real round-trip traces of a networked telerobot (uncore-team/marginal_rtt_modeling, in
`../shared/data/real/network_rtt/`): read them, describe them, and replay them as a one-way delay.

A trace is one round trip per line in ms, each reply triggering the next request, so sample k was sent at
T_k, the sum of the round trips before it, and came back at T_(k+1). Nothing is measured between two
samples. The replay gives a packet sent at T_k + s (0 ≤ s < r_k) the one-way delay

    d(T_k + s) = max(r_k/2 − s, r_(k+1)/2)

- r_k/2 at s = 0: the probe's own one-way delay, half its round trip (the traces hold no one-way stamps,
  so a symmetric split is the usual stand-in);
- r_k/2 − s: a packet sent after the probe on the same FIFO path cannot arrive before it, so during a
  stall (036's 12 s round trip: the moving robot's Wi-Fi dropping out) the packets queue and come out
  together when the link returns, as a real queue drains;
- r_(k+1)/2 otherwise: the state the next probe found, the least-information continuation.
Holding r_k/2 over the whole interval instead (zero-order hold) would charge a packet sent just before the
link returns a whole new stall, double the time spent in stalls, and make a FIFO path reorder; linear
interpolation would invent a slope that a linear extrapolator could "predict" exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError

# the six traces the README lists; the stem names the file `<stem>.csv` and its `<id>_metadata.txt`
TRACE_FILES = {
    "003": "tyrell_roundtrip003_first100k",
    "005": "tyrell_roundtrip005",
    "006": "tyrell_roundtrip006",
    "010": "tyrell_roundtrip010",
    "023": "tyrell_roundtrip023",
    "036": "tyrell_roundtrip036",
}


@dataclass(frozen=True)
class Trace:
    name: str
    rtt_s: np.ndarray  # one round trip per sample
    send_s: np.ndarray  # when each sample's request left: the sum of the round trips before it
    metadata: dict[str, str]

    @property
    def duration_s(self) -> float:
        return float(self.send_s[-1] + self.rtt_s[-1])


def scaled(trace: Trace, factor: float) -> Trace:
    """The trace with every round trip multiplied by `factor`: the same network shape (marginal, sample
    order, one request per reply) at another speed."""
    if factor == 1.0:
        return trace
    return Trace(trace.name, trace.rtt_s * factor, trace.send_s * factor, trace.metadata)


def load(trace_dir: Path | str, name: str) -> Trace:
    """Read trace `name` (e.g. "036"); a missing file, a non-number or a non-positive round trip is an error
    naming the file and the line."""
    if name not in TRACE_FILES:
        raise IngestError(f"unknown round-trip trace {name!r}; known: {sorted(TRACE_FILES)}")
    path = Path(trace_dir) / f"{TRACE_FILES[name]}.csv"
    if not path.is_file():
        raise IngestError(f"{path}: round-trip trace not found (traces are read from {trace_dir})")
    values = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        try:
            value = float(text)
        except ValueError:
            raise IngestError(f"{path}, line {number}: round trip {text!r} is not a number (ms)") from None
        if not np.isfinite(value) or value <= 0:
            raise IngestError(f"{path}, line {number}: round trip {value} ms is not a positive time")
        values.append(value)
    if len(values) < 2:
        raise IngestError(f"{path}: fewer than two round trips")
    rtt_s = np.asarray(values) * 1e-3
    send_s = np.concatenate([[0.0], np.cumsum(rtt_s[:-1])])
    meta_path = Path(trace_dir) / f"tyrell_roundtrip{name}_metadata.txt"
    metadata = {}
    if meta_path.is_file():
        for line in meta_path.read_text().splitlines():
            if ":" in line:
                key, value = line.split(":", 1)
                metadata[key.strip()] = value.strip()
    return Trace(name, rtt_s, send_s, metadata)


def describe(trace: Trace) -> dict:
    """What a predictor faces: level, tails, and how much one sample says about the next."""
    r = trace.rtt_s * 1e3
    lag1 = float(np.corrcoef(r[:-1], r[1:])[0, 1])
    # the same on ranks: the tails (036's 12 s outlier) dominate Pearson's coefficient
    ranks = np.argsort(np.argsort(r))
    return {
        "samples": len(r),
        "duration_s": round(trace.duration_s, 1),
        "network": trace.metadata.get("Network", ""),
        "payload_bytes": trace.metadata.get("Density (bytes)", ""),
        "rtt_ms": {
            "min": round(float(r.min()), 2),
            "median": round(float(np.median(r)), 2),
            "mean": round(float(r.mean()), 2),
            "p95": round(float(np.percentile(r, 95)), 2),
            "p99": round(float(np.percentile(r, 99)), 2),
            "max": round(float(r.max()), 1),
        },
        "p99_over_median": round(float(np.percentile(r, 99) / np.median(r)), 3),
        "lag1_correlation": round(lag1, 3),
        "lag1_rank_correlation": round(float(np.corrcoef(ranks[:-1], ranks[1:])[0, 1]), 3),
        "mean_sample_interval_s": round(float(np.mean(trace.rtt_s)), 4),
    }


def one_way_delay(trace: Trace, start_s: float, duration_s: float, dt_s: float) -> np.ndarray:
    """The one-way delay (s) of a packet sent at each tick of dt_s from start_s on (see the module's doc)."""
    n = round(duration_s / dt_s) + 1
    if start_s < 0 or start_s + n * dt_s > trace.send_s[-1]:
        raise ValueError(
            f"trace {trace.name}: window {start_s:.1f} s + {duration_s:.1f} s exceeds its {trace.send_s[-1]:.1f} s"
        )
    t = start_s + np.arange(n) * dt_s
    k = np.searchsorted(trace.send_s, t, side="right") - 1
    after = np.minimum(k + 1, len(trace.rtt_s) - 1)
    return np.maximum(trace.rtt_s[k] / 2 - (t - trace.send_s[k]), trace.rtt_s[after] / 2)


def episode_starts(trace: Trace, duration_s: float, count: int) -> np.ndarray:
    """Up to `count` non-overlapping windows of duration_s, spread evenly over the whole trace (s)."""
    usable = trace.send_s[-1] - duration_s - 1e-6
    fit = int(usable // duration_s)
    if fit < 1:
        raise ValueError(
            f"trace {trace.name} ({trace.send_s[-1]:.1f} s) is shorter than one {duration_s} s episode"
        )
    slots = np.linspace(0, fit - 1, min(count, fit)).round().astype(int)
    return np.unique(slots) * duration_s
