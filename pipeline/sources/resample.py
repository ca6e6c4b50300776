"""Resampling of one stream onto the dataset's fixed frame grid.

- A stream faster than 1.5× the frame rate is low-pass filtered before it is sampled (4th-order
  Butterworth, zero phase, cut-off at 0.4 × fps, under the grid's Nyquist frequency), segment by segment so
  the filter never runs across a gap; a jittery stream is first put on a uniform grid at its own rate.
- Every stream is then linearly interpolated at the frame times.
- Nothing is interpolated across a gap longer than `max_gap_s`, nor across a gap the source marks itself
  (occluded frames): those frames are invalid. Invalid frames hold the last valid value (the first valid
  one before the stream starts), so every value stays finite for LeRobot's statistics, and the dataset
  carries an `<feature>_valid` flag saying which frames were measured.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from pipeline.sources.stream import Stream

ANTI_ALIAS_RATIO = 1.5
CUTOFF_OF_FPS = 0.4
# timestamps stored as float32 (many loggers) are off by ~1e-7 s: a frame that close to a stream's end counts
FRAME_TOLERANCE = 1e-3


@dataclass
class Resampled:
    values: np.ndarray  # (n_frames, k), finite
    valid: np.ndarray  # (n_frames,) bool
    method: str
    gaps_s: list[tuple[float, float]] = field(default_factory=list)  # on the episode clock
    short_gaps: int = 0  # gaps shorter than max_gap_s that were interpolated across


def _segments(time_s: np.ndarray, breaks: np.ndarray) -> list[slice]:
    """Contiguous index ranges between the samples where a gap starts."""
    edges = np.concatenate([[0], np.flatnonzero(breaks) + 1, [len(time_s)]])
    return [slice(a, b) for a, b in itertools.pairwise(edges) if b > a]


def _lowpass(
    time_s: np.ndarray, values: np.ndarray, rate_hz: float, cutoff_hz: float
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase low-pass of one contiguous segment; returns (times, filtered values) on a uniform grid."""
    n = len(time_s)
    # the span in samples is a whole number for a clean log, but 1/median(dt) makes it 9999.9999…: without
    # the tolerance the grid lost the last sample, and the frame on it was flagged invalid (a false warning)
    steps = int(np.floor((time_s[-1] - time_s[0]) * rate_hz + FRAME_TOLERANCE))
    uniform_t = np.minimum(time_s[0] + np.arange(steps + 1) / rate_hz, time_s[-1])
    if len(uniform_t) < 2:
        return time_s, values
    on_grid = np.stack([np.interp(uniform_t, time_s, values[:, k]) for k in range(values.shape[1])], axis=1)
    sos = signal.butter(4, cutoff_hz, fs=rate_hz, output="sos")
    pad = min(3 * (2 * len(sos) + 1), len(uniform_t) - 1)
    if n < 4 or pad < 1:
        return uniform_t, on_grid
    filtered = signal.sosfiltfilt(sos, on_grid, axis=0, padlen=pad)
    return _to_last_sample(uniform_t, filtered, float(time_s[-1]), rate_hz)


def _to_last_sample(
    uniform_t: np.ndarray, filtered: np.ndarray, last_s: float, rate_hz: float
) -> tuple[np.ndarray, np.ndarray]:
    """A jittery log's span is no whole number of median steps: the uniform grid then stops up to one step
    short of the last sample, and a frame between the two (the episode's last) was flagged invalid ("no gap:
    frames outside the stream's samples"). The filtered series is carried on to the last sample by its last
    step's slope (less than one step: an error of order step² · |v''|), after filtering, so that the filtered
    samples themselves stay what the uniform grid gives (a segment of a long log keeps the whole log's)."""
    beyond = last_s - uniform_t[-1]
    if beyond <= FRAME_TOLERANCE / rate_hz:
        return uniform_t, filtered
    slope = (filtered[-1] - filtered[-2]) / (uniform_t[-1] - uniform_t[-2])
    return np.append(uniform_t, last_s), np.vstack([filtered, filtered[-1] + slope * beyond])


def resample(
    stream: Stream, frame_time_s: np.ndarray, fps: float, max_gap_s: float, anti_alias: bool = True
) -> Resampled:
    t = stream.shifted()
    v = stream.values
    dt = np.diff(t)
    long_gap = dt > max_gap_s
    marked = np.zeros(len(dt), dtype=bool)
    for start, _ in stream.gaps_s:  # the source's own gaps, on its clock: between sample i and i + 1
        i = int(np.searchsorted(stream.time_s, start, side="right")) - 1
        if 0 <= i < len(dt):
            marked[i] = True
    breaks = long_gap | marked
    median_dt = float(np.median(dt))
    short = int(np.sum((dt > 2.5 * median_dt) & ~breaks))

    rate = 1.0 / median_dt
    filtered = anti_alias and rate > ANTI_ALIAS_RATIO * fps
    pieces_t, pieces_v = [], []
    for seg in _segments(t, breaks):
        if filtered and seg.stop - seg.start > 3:
            seg_t, seg_v = _lowpass(t[seg], v[seg], rate, CUTOFF_OF_FPS * fps)
        else:
            seg_t, seg_v = t[seg], v[seg]
        pieces_t.append(seg_t)
        pieces_v.append(seg_v)

    n_frames = len(frame_time_s)
    values = np.empty((n_frames, v.shape[1]))
    valid = np.zeros(n_frames, dtype=bool)
    tolerance_s = FRAME_TOLERANCE / fps
    for seg_t, seg_v in zip(pieces_t, pieces_v, strict=True):
        inside = (frame_time_s >= seg_t[0] - tolerance_s) & (frame_time_s <= seg_t[-1] + tolerance_s)
        if inside.any():
            for k in range(v.shape[1]):
                values[inside, k] = np.interp(frame_time_s[inside], seg_t, seg_v[:, k])
            valid |= inside
    if not valid.any():
        values[:] = v[0]
    else:
        # hold the last valid value through invalid frames (the first valid one before the start)
        index = np.where(valid, np.arange(n_frames), -1)
        np.maximum.accumulate(index, out=index)
        first = int(np.flatnonzero(valid)[0])
        index[index < 0] = first
        values = values[index]
    gaps = [(float(t[i]), float(t[i + 1])) for i in np.flatnonzero(breaks)]
    if filtered:
        method = f"Butterworth low-pass (4th order, zero phase) at {CUTOFF_OF_FPS * fps:g} Hz, then linear interpolation"
    else:
        method = "linear interpolation"
    return Resampled(values, valid, method, gaps, short)


def frame_grid(
    streams: list[Stream],
    fps: float,
    origin_s: float,
    first_frame: int | None = None,
    stop_frame: int | None = None,
) -> np.ndarray:
    """Frame times k/fps after `origin_s` that every stream covers (the intersection of their spans); with
    `first_frame`/`stop_frame`, only frames first_frame <= k < stop_frame (one segment of a long recording,
    on the recording's own grid, so that its frames are those the whole recording would have)."""
    start = max(float(s.shifted()[0]) for s in streams)
    end = min(float(s.shifted()[-1]) for s in streams)
    if end <= start:
        spans = ", ".join(f"{s.feature}: {s.shifted()[0]:.3f}–{s.shifted()[-1]:.3f} s" for s in streams)
        raise ValueError(f"the streams do not overlap in time ({spans}); check their clock offsets")
    k0 = int(np.ceil((start - origin_s) * fps - FRAME_TOLERANCE))
    k1 = int(np.floor((end - origin_s) * fps + FRAME_TOLERANCE))
    if first_frame is not None:
        k0 = max(k0, first_frame)
    if stop_frame is not None:
        k1 = min(k1, stop_frame - 1)
    return origin_s + np.arange(k0, k1 + 1) / fps
