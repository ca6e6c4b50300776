"""One episode's streams checked, converted into SI units and resampled onto its frame grid (the one time
base every dataset has): what `pipeline.sources` makes of one recorded run.

Every check of a stream runs here (clock going backwards or jumping, a second clock, a rate far from the
declared one, then the values' plausibility in `convert.stream_to_si`), so that a segment of a long recording
is checked exactly as a whole episode is. Video frames are taken as instants (the latest frame at or before
each frame time), every other stream is resampled by `resample.resample` (anti-aliased decimation or
interpolation, never across a gap longer than `ingest.max_gap_s`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import IngestParams, StreamSpec
from pipeline.sources import checks, plausibility, resample
from pipeline.sources.convert import stream_to_si
from pipeline.sources.stream import Stream, check_stream
from pipeline.sources.video import VideoStream


@dataclass
class Prepared:
    """One episode on the frame grid: resampled features, their validity, and what was done to each."""

    name: str
    frame_time_s: np.ndarray
    values: dict[str, np.ndarray]
    valid: dict[str, np.ndarray]
    names: dict[str, list[str]]
    report: dict[str, dict]
    sources: list[str]
    start_time_s: float  # the first frame on the reference stream's clock (seconds since the epoch for ROS)
    start_after_reference_s: float  # the first frame after the reference stream's first sample
    phase_s: dict[str, float] = field(default_factory=dict)  # wall time of read_decode and resample (logged)


def _video_frames(stream: VideoStream, frame_time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The latest video frame at or before each dataset frame (a camera frame is an instant, not a level)."""
    t = stream.shifted()
    index = np.searchsorted(t, frame_time_s + 1e-9, side="right") - 1
    period = float(np.median(np.diff(t))) if len(t) > 1 else np.inf
    valid = (index >= 0) & (frame_time_s <= t[-1] + period)
    return stream.frames[np.clip(index, 0, len(t) - 1)], valid


def _check_gap_bound(stream: Stream, max_gap_s: float) -> None:
    """`ingest.max_gap_s` shorter than a stream's own sample period makes every step of it a gap: nothing
    would be interpolated and each frame would stand alone (a process sampled every 4 s against the 0.05 s
    default). Refused, with the key to raise."""
    if len(stream.time_s) < 2:
        return
    period = float(np.median(np.diff(stream.time_s)))
    if period > max_gap_s:
        raise IngestError(
            f"{stream.label} ({stream.feature}): sampled every {period:.6g} s, longer than ingest.max_gap_s "
            f"({max_gap_s:g} s): every step would be a gap. Is the time in milliseconds read as seconds (then "
            f"time_scale: 0.001, {1000 / period:.4g} samples per second)? Otherwise raise ingest.max_gap_s "
            f"above the period (e.g. {3 * period:.3g} s)"
        )


STAMP_SHIFT_PERIODS = 3  # a step of a stream's stamps against its second clock beyond this many periods
SHIFT_WINDOW = 10  # samples on each side whose median clock difference says the step stays
SPAN_RATIO = 100  # one stream lasting this many times longer (or shorter) than the reference's


def _check_stamp_shift(stream: Stream) -> None:
    """A stream's stamps stepping against its second clock (a ROS message's header against the recorder's
    log time, a tracker's time against its frame counter) and staying there: a clock shift, below
    `clock_jump_s`, which the grid would take for a short gap (interpolated) while every later sample sits
    on a shifted clock. A latency spike goes and comes back, and is not refused."""
    if stream.second_clock_s is None or len(stream.time_s) < 2 * SHIFT_WINDOW + 2:
        return
    difference = stream.time_s - stream.second_clock_s
    period = float(np.median(np.diff(stream.time_s)))
    steps = np.abs(np.diff(difference))
    for i in np.flatnonzero(steps > STAMP_SHIFT_PERIODS * period):
        before = difference[max(0, i + 1 - SHIFT_WINDOW) : i + 1]
        after = difference[i + 1 : i + 1 + SHIFT_WINDOW]
        if len(before) < 3 or len(after) < 3:
            continue
        shift = float(np.median(after) - np.median(before))
        # a recorder's latency jitters (a ROS 1 bag's log time by ±0.1 s): a shift counts beyond the spread
        # on both sides of it
        spread = float(np.ptp(before) + np.ptp(after))
        if abs(shift) > max(STAMP_SHIFT_PERIODS * period, spread):
            raise IngestError(
                f"{stream.label} ({stream.feature}): at sample {i + 1} the time stamps shift by {shift:+.4g} s "
                f"against the source's second clock (the recorder's log time, a frame counter) and stay "
                f"shifted: a stamp clock that stepped ({shift / period:.3g} sample periods), not a gap; read "
                "the other clock (ros/mcap: time: log) or split the recording at the step"
            )


def _check_spans(by_feature: dict[str, Stream], reference: str) -> None:
    """A stream lasting a hundred times longer or shorter than the reference's has a time unit that is
    off (milliseconds read as seconds: 1000×): said so here, before the grid would report its samples as
    gaps or its frames as invalid."""

    def span(stream: Stream) -> float:
        return float(stream.time_s[-1] - stream.time_s[0]) if len(stream.time_s) > 1 else 0.0

    ref = span(by_feature[reference])
    if ref <= 0:
        return
    for feature, stream in by_feature.items():
        ratio = span(stream) / ref
        if ratio > SPAN_RATIO or 0 < ratio < 1 / SPAN_RATIO:
            raise IngestError(
                f"{stream.label} ({feature}): spans {span(stream):.6g} s while the reference {reference} "
                f"spans {ref:.6g} s ({ratio:.3g}×): is one time column in milliseconds read as seconds "
                "(time_scale: 0.001), or already in seconds but scaled (time_scale)?"
            )


def _relabelled(by_feature: dict[str, Stream]) -> str | None:
    """Why markers of one Motive take do not overlap: not a clock offset (one take has one clock), but
    Motive's labelling. A marker that is lost and found again may come back under another label (or as
    `Unlabeled N`), so each label holds a part of the take and two labels can cover disjoint spans."""
    markers = {f: s for f, s in by_feature.items() if s.asset == "Marker"}
    if len(markers) < 2 or len({s.source for s in markers.values()}) != 1:
        return None
    start = min(float(s.time_s[0]) for s in markers.values())
    spans = ", ".join(
        f"{s.field.rsplit('.', 1)[0]} ({feature}) seen {s.time_s[0] - start:.3f}–{s.time_s[-1] - start:.3f} s"
        for feature, s in markers.items()
    )
    return (
        f"the markers of take {next(iter(markers.values())).source} do not overlap in time ({spans} from the "
        "first one seen): one "
        "take has one clock, so no clock offset explains it; Motive relabelled them (a marker lost and found "
        "again may come back under another label or as 'Unlabeled N', so each label covers a part of the "
        "take). Map one marker, or define a rigid body on the markers in Motive and map it (rigid_body: its "
        "name, field: position)"
    )


def prepare_episode(
    name: str,
    streams: list[Stream],
    specs: list[StreamSpec],
    ingest: IngestParams,
    origin_s: float | None = None,
    first_frame: int | None = None,
    stop_frame: int | None = None,
) -> Prepared:
    """Check, convert and resample one episode's streams onto its frame grid. A segment of a long recording
    gives the recording's `origin_s` and its frames [first_frame, stop_frame): its grid is the recording's."""
    by_feature, masks = {}, {}
    for stream, spec in zip(streams, specs, strict=True):
        check_stream(stream, ingest.clock_jump_s)
        checks.check_one_clock(stream, ingest.clock_jump_s)
        _check_stamp_shift(stream)
        if not isinstance(stream, VideoStream):
            checks.check_rate(stream, ingest.fps)
        stream = stream_to_si(stream, spec)
        if not isinstance(stream, VideoStream):
            # after the unit conversion (bounds are in SI), before resampling (a masked sample is a gap)
            stream, masks[spec.feature] = plausibility.check(stream, spec, ingest)
        by_feature[spec.feature] = stream
    _check_spans(by_feature, ingest.reference)
    reference = by_feature[ingest.reference]
    origin = float(reference.shifted()[0]) if origin_s is None else origin_s
    # gaps and the first frame are stated from the episode's start: a segment's own first frame time
    start = origin if first_frame is None else origin + first_frame / ingest.fps
    try:
        grid = resample.frame_grid(list(by_feature.values()), ingest.fps, origin, first_frame, stop_frame)
    except ValueError as error:
        raise IngestError(f"episode {name}: {_relabelled(by_feature) or error}") from None
    if len(grid) < 2:
        raise IngestError(f"episode {name}: the streams overlap for less than two frames")
    checks.check_frames(name, len(grid), ingest.fps)
    values, valid, names, report = {}, {}, {}, {}
    for feature, stream in by_feature.items():
        entry = {
            "source": stream.source,
            "field": stream.field,
            "unit": stream.unit,
            "samples": len(stream.time_s),
            "native_rate_hz": round(stream.native_rate_hz, 4),
            "clock_offset_s": stream.clock_offset_s,
        }
        if isinstance(stream, VideoStream):
            values[feature], valid[feature] = _video_frames(stream, grid)
            entry["method"] = "latest frame at or before each frame time"
            entry["gaps"] = []
        else:
            _check_gap_bound(stream, ingest.max_gap_s)
            out = resample.resample(stream, grid, ingest.fps, ingest.max_gap_s, ingest.anti_alias)
            values[feature], valid[feature] = out.values, out.valid
            entry["method"] = out.method
            entry["gaps"] = [[round(a - start, 6), round(b - start, 6)] for a, b in out.gaps_s]
            entry["short_gaps_interpolated"] = out.short_gaps
        entry["invalid_frames"] = int((~valid[feature]).sum())
        if masks.get(feature):  # only where there is one: a clean stream's record stays as it was
            entry["implausible_samples"] = masks[feature]
        entry["notes"] = stream.notes
        entry["warnings"] = stream.warnings
        names[feature] = stream.names
        report[feature] = entry
    sources = sorted({s.source for s in by_feature.values()})
    return Prepared(name, grid, values, valid, names, report, sources, float(grid[0]), float(grid[0] - start))
