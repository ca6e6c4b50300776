"""Resampling onto one time base: anti-aliasing, interpolation, and gaps flagged instead of bridged."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import IngestError
from pipeline.sources import resample
from pipeline.sources.stream import Stream, check_stream


def _stream(t, v, **extra) -> Stream:
    v = np.asarray(v, dtype=float).reshape(len(t), -1)
    return Stream(
        "observation.x",
        "test.csv",
        "x",
        np.asarray(t, dtype=float),
        v,
        [f"x{i}" for i in range(v.shape[1])],
        "1",
        **extra,
    )


def test_fast_stream_is_low_passed_before_decimation():
    t = np.arange(0, 4, 1e-3)  # 1 kHz
    slow, fast = (
        np.sin(2 * np.pi * 2 * t),
        0.5 * np.sin(2 * np.pi * 190 * t),
    )  # 190 Hz aliases to 10 Hz at 100 fps
    frames = np.arange(0.5, 3.5, 0.01)
    out = resample.resample(_stream(t, slow + fast), frames, 100, 0.05)
    naive = np.interp(frames, t, slow + fast)
    truth = np.sin(2 * np.pi * 2 * frames)
    assert out.method.startswith("Butterworth")
    assert np.max(np.abs(out.values[:, 0] - truth)) < 0.02  # the 2 Hz signal survives the filter
    assert np.max(np.abs(naive - truth)) > 0.3  # while plain sampling folds 190 Hz down to 10 Hz
    assert out.valid.all()


def test_slow_stream_is_interpolated_linearly():
    t = np.arange(0, 2, 1 / 30)
    v = 3 * t + 1
    frames = np.arange(0, 1.9, 0.01)
    out = resample.resample(_stream(t, v), frames, 100, 0.1)
    assert out.method == "linear interpolation"
    np.testing.assert_allclose(out.values[:, 0], 3 * frames + 1, atol=1e-12)


def test_long_gap_is_flagged_and_held_not_interpolated():
    t = np.concatenate([np.arange(0, 1, 0.01), np.arange(1.5, 2.5, 0.01)])
    v = np.where(t < 1.2, 0.0, 10.0)
    frames = np.arange(0, 2.4, 0.01)
    out = resample.resample(_stream(t, v), frames, 100, max_gap_s=0.05)
    in_gap = (frames > 0.99 + 1e-9) & (frames < 1.5 - 1e-9)
    assert not out.valid[in_gap].any() and out.valid[~in_gap].all()
    assert np.all(out.values[in_gap, 0] == 0.0)  # the last valid value, not a ramp toward 10
    assert len(out.gaps_s) == 1


def test_short_gap_is_interpolated_and_counted():
    t = np.delete(np.arange(0, 1, 0.01), [50, 51])  # 30 ms missing, under max_gap_s
    out = resample.resample(_stream(t, t), np.arange(0, 0.98, 0.01), 100, max_gap_s=0.05)
    assert out.valid.all() and out.short_gaps == 1


def test_source_marked_gap_is_never_bridged():
    t = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    out = resample.resample(
        _stream(t, t, gaps_s=[(0.02, 0.03)]), np.arange(0, 0.051, 0.005), 200, max_gap_s=1.0
    )
    frames = np.arange(0, 0.051, 0.005)
    inside = (frames > 0.02 + 1e-9) & (frames < 0.03 - 1e-9)
    assert not out.valid[inside].any() and out.valid[~inside].all()


@settings(max_examples=30, deadline=None)
@given(rate=st.floats(5, 2000), fps=st.integers(10, 200), offset=st.floats(-0.5, 0.5))
def test_linear_signal_survives_any_rate_and_offset(rate, fps, offset):
    t = np.arange(0, 3, 1 / rate)
    stream = _stream(t, 2 * t, clock_offset_s=offset)
    frames = resample.frame_grid([stream], fps, origin_s=offset)
    out = resample.resample(stream, frames, fps, max_gap_s=5 / rate + 1e-9)
    # a straight line passes the zero-phase filter and the interpolation unchanged, away from the ends
    middle = (frames > offset + 0.5) & (frames < offset + 2.5)
    np.testing.assert_allclose(out.values[middle, 0], 2 * (frames[middle] - offset), atol=2e-3)


@pytest.mark.parametrize(
    ("t", "v", "message"),
    [
        ([], [], "no samples"),
        ([0.0, 0.1, 0.05, 0.2], [0, 1, 2, 3], "time goes backwards at sample 2"),
        ([0.0, 0.1, 0.1, 0.2], [0, 1, 2, 3], "duplicated timestamp 0.100000 s"),
        ([0.0, 0.1, 0.2, 0.3], [0, np.nan, 2, 3], "NaN or infinite values, the first at sample 1"),
        ([0.0], [1.0], "single sample"),
    ],
)
def test_bad_time_series_are_refused(t, v, message):
    with pytest.raises(IngestError, match=message):
        check_stream(
            _stream(t, v)
            if len(t)
            else Stream("observation.x", "test.csv", "x", np.zeros(0), np.zeros((0, 1)), ["x"], "1")
        )


def test_clock_jump_is_told_apart_from_a_gap():
    t = np.arange(0, 1, 0.01)
    counter = t.copy()
    gap = _stream(
        np.concatenate([t[:50], t[50:] + 2.0]),
        np.ones(100),
        second_clock_s=np.concatenate([counter[:50], counter[50:] + 2.0]),
    )
    check_stream(gap)  # both clocks skip together: frames are missing, not a jump
    jump = _stream(np.concatenate([t[:50], t[50:] + 2.0]), np.ones(100), second_clock_s=counter)
    with pytest.raises(IngestError, match="clock jump at sample 50"):
        check_stream(jump)
