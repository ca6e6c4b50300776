"""Stage `ingest`: raw logs (one folder per recorded run, or someone else's LeRobot dataset) → one LeRobot v3
dataset on one time base, with provenance in meta/flexid.json and per-stream facts in the metrics.

Memory is bounded by one episode, not by the recordings, in two passes:

1. **Read and prepare**, item by item: an item is one episode folder, or, with `ingest.segment_s`, one segment
   of a long recording (`<folder>_<k>`, frames k·N ≤ j < (k+1)·N of the recording's own frame grid, N =
   segment_s·fps; the last segment takes the rest, so it is 0.5–1.5 segments long). A segment is read
   through its file's time index (mcap's chunk index, rosbags' index) with SEGMENT_PAD_S of the neighbours
   on each side, so that interpolation and the anti-alias filter at its edges see the samples the whole
   recording would give them: its frames are the whole recording's frames over that span (the filter's
   transient decays to below float32 rounding within the pad, see tests/test_ingest_scale.py). Every check
   (NaN, time going backwards, clock jumps, gaps, a missing topic) runs on each segment's streams as on a
   whole episode; a step backwards in the file's order is seen when both messages fall in one segment's
   read window. Formats without a time index (CSV, Motive CSV, .mat, video) are read whole for each
   segment and cut to it: only MCAP and ROS bags are bounded by the segment.
   The items run through `pipeline.parallel.iter_items` on `workers` (Ray tasks, or serially), in order,
   `workers.count` in flight: each task returns its episode's arrays (frames × features, far smaller than
   the raw messages it read) through Ray's object store to this process, which **spills them at once to a
   temporary folder on its own disk** and keeps only a summary (names, shapes, which features had invalid
   frames, the per-stream report). The spill is the driver's, not the workers': a cluster's workers need to
   see the raw logs (as for every stage) but no shared scratch disk, and the driver holds at most
   `iter_items`' lookahead (twice the worker count) of prepared episodes at a time.
2. **Write**: with every summary known (which features need a `<feature>_valid` column is decided over all
   episodes), the spilled episodes are loaded one at a time and written with lerobot's writer.

The outputs do not depend on the number of workers: every item is read and prepared on its own, from its
own files, and the results are written in the items' order.
"""

from __future__ import annotations

import functools
import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__, fsutil, parallel
from pipeline.errors import IngestError, ParamsError
from pipeline.fsutil import sha256_file, write_json
from pipeline.lerobot_io import writer
from pipeline.parallel import SERIAL, Workers
from pipeline.params import IngestParams, Params, StreamSpec
from pipeline.sources import checks, lerobot_input, registry, resample, units
from pipeline.sources.stream import Stream, check_stream
from pipeline.sources.video import VideoStream

log = logging.getLogger("flexid.ingest")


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


def to_si(stream: Stream, spec: StreamSpec) -> Stream:
    """Convert a stream's values into SI units as its spec declares, and check they are plausible."""
    where = f"{stream.label} ({spec.feature})"
    if isinstance(stream, VideoStream):
        return stream
    # scale and offset first: `unit` is the unit of scale·raw + offset (a sensor's gain and zero)
    raw = (
        stream.values * spec.scale + spec.offset if (spec.scale, spec.offset) != (1.0, 0.0) else stream.values
    )
    if spec.bridge is not None:
        volts, _ = units.to_si(raw, stream.unit, where)
        values, unit = (
            units.bridge_to_strain(
                volts, spec.bridge.gauge_factor, spec.bridge.excitation_v, spec.bridge.active_arms
            ),
            "strain",
        )
    elif stream.unit == "counts":
        values = units.counts_to_rad(
            raw, spec.encoder.pulses_per_rev, spec.encoder.gear_ratio, spec.encoder.quadrature
        )
        unit = "rad"
    else:
        values, unit = units.to_si(raw, stream.unit, where)
    units.check_plausible(values, unit, where)
    if spec.select is not None and spec.format != "mat":
        if max(spec.select) >= values.shape[1]:
            raise IngestError(f"{where}: select {spec.select} but the field has {values.shape[1]} channels")
        values = values[:, spec.select]
        stream.names = (
            [stream.names[i] for i in spec.select] if len(stream.names) > max(spec.select) else stream.names
        )
    if len(stream.names) != values.shape[1]:
        stream.names = [f"{spec.feature}[{i}]" for i in range(values.shape[1])]
    stream.values, stream.unit = values, unit
    stream.warnings.extend(checks.check_values(stream, spec.unit))
    if spec.names is not None:
        if len(spec.names) != values.shape[1]:
            raise IngestError(f"{where}: {len(spec.names)} names given for {values.shape[1]} channels")
        stream.names = list(spec.names)
    if len(stream.names) != values.shape[1]:
        stream.names = [f"{spec.feature}[{i}]" for i in range(values.shape[1])]
    stream.values, stream.unit = values, unit
    stream.clock_offset_s = spec.clock_offset_s
    return stream


def _video_frames(stream: VideoStream, frame_time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The latest video frame at or before each dataset frame (a camera frame is an instant, not a level)."""
    t = stream.shifted()
    index = np.searchsorted(t, frame_time_s + 1e-9, side="right") - 1
    period = float(np.median(np.diff(t))) if len(t) > 1 else np.inf
    valid = (index >= 0) & (frame_time_s <= t[-1] + period)
    return stream.frames[np.clip(index, 0, len(t) - 1)], valid


# each segment of a long recording is read with this much of its neighbours on each side: interpolation at
# its edge frames uses the samples around them, and the anti-alias filter's start-up transient (its slowest
# pole, of a 4th-order Butterworth at 0.4·fps = 40 Hz, decays by 1e-6 in 0.14 s) dies out before the first
# frame; a header clock may also run this far from the log clock the index is on
SEGMENT_PAD_S = 1.0


@dataclass(frozen=True)
class Item:
    """One episode to read and prepare: a recording folder whole, or one segment of it."""

    folder: str
    name: str
    segment: int | None = None
    origin_s: float | None = None  # the recording's frame 0 (its reference stream's first sample)
    first_frame: int | None = None  # frames first_frame <= k < stop_frame of the recording
    stop_frame: int | None = None  # None: to the end
    window_s: tuple[float, float] | None = None  # the episode clock to read: the frames ± SEGMENT_PAD_S
    log_minus_episode_s: tuple[
        tuple[tuple, float], ...
    ] = ()  # per indexed file: its log clock − episode clock


@dataclass
class Summary:
    """What the write pass needs of an episode whose arrays are spilled: small (no frames)."""

    name: str
    frames: int
    names: dict[str, list[str]]
    shapes: dict[str, tuple[int, ...]]  # each feature's per-frame shape
    invalid: dict[str, bool]  # whether the feature has an invalid frame
    report: dict[str, dict]
    sources: list[str]
    start_time_s: float
    start_after_reference_s: float
    spilled: Path | None = None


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
    by_feature = {}
    for stream, spec in zip(streams, specs, strict=True):
        check_stream(stream, ingest.clock_jump_s)
        checks.check_one_clock(stream, ingest.clock_jump_s)
        if not isinstance(stream, VideoStream):
            checks.check_rate(stream, ingest.fps)
        by_feature[spec.feature] = to_si(stream, spec)
    reference = by_feature[ingest.reference]
    origin = float(reference.shifted()[0]) if origin_s is None else origin_s
    # gaps and the first frame are stated from the episode's start: a segment's own first frame time
    start = origin if first_frame is None else origin + first_frame / ingest.fps
    try:
        grid = resample.frame_grid(list(by_feature.values()), ingest.fps, origin, first_frame, stop_frame)
    except ValueError as error:
        raise IngestError(f"episode {name}: {error}") from None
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
            out = resample.resample(stream, grid, ingest.fps, ingest.max_gap_s, ingest.anti_alias)
            values[feature], valid[feature] = out.values, out.valid
            entry["method"] = out.method
            entry["gaps"] = [[round(a - start, 6), round(b - start, 6)] for a, b in out.gaps_s]
            entry["short_gaps_interpolated"] = out.short_gaps
        entry["invalid_frames"] = int((~valid[feature]).sum())
        entry["notes"] = stream.notes
        entry["warnings"] = stream.warnings
        names[feature] = stream.names
        report[feature] = entry
    sources = sorted({s.source for s in by_feature.values()})
    return Prepared(name, grid, values, valid, names, report, sources, float(grid[0]), float(grid[0] - start))


def _episode_folders(ingest: IngestParams) -> list[Path]:
    root = Path(ingest.episodes_dir)
    if ingest.episodes is not None:
        folders = [root / e for e in ingest.episodes]
    elif root.is_dir():
        folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    else:
        raise IngestError(f"{root}: episodes folder not found (ingest.episodes_dir)")
    if not folders:
        raise IngestError(f"{root}: no episode folders in it")
    for folder in folders:
        if not folder.is_dir():
            raise IngestError(f"{folder}: episode folder not found (ingest.episodes)")
    return folders


def _segments(ingest: IngestParams, folder: Path) -> list[Item]:
    """A long recording's segments: on its own frame grid (frame 0 at the reference stream's first sample),
    segment_s·fps frames each, the remainder in the last (so the last is 0.5 to 1.5 segments long)."""
    spec = next(s for s in ingest.streams if s.feature == ingest.reference)
    origin_s, end_s = registry.stream_span(spec, registry.episode_file(spec, folder))
    offsets = tuple(registry.log_offsets(ingest.streams, folder).items())
    per_segment = max(1, round(ingest.segment_s * ingest.fps))
    count = max(1, round((end_s - origin_s) * ingest.fps / per_segment))
    width = len(str(count - 1))
    items = []
    for k in range(count):
        first, stop = k * per_segment, (k + 1) * per_segment if k < count - 1 else None
        window = (
            origin_s + first / ingest.fps - SEGMENT_PAD_S,
            np.inf if stop is None else origin_s + stop / ingest.fps + SEGMENT_PAD_S,
        )
        items.append(
            Item(str(folder), f"{folder.name}_{k:0{width}d}", k, origin_s, first, stop, window, offsets)
        )
    return items


def plan(ingest: IngestParams) -> list[Item]:
    """The items to read: one per episode folder, or with `segment_s`, one per segment of each folder."""
    folders = _episode_folders(ingest)
    if ingest.segment_s is None:
        return [Item(str(folder), folder.name) for folder in folders]
    items = []
    for folder in tqdm(folders, desc="ingest: plan segments", unit="folder", leave=False):
        items += _segments(ingest, folder)
    log.info(
        "%d folder(s) cut into %d segment(s) of %g s (ingest.segment_s)",
        len(folders),
        len(items),
        ingest.segment_s,
    )
    return items


def prepare_item(ingest: IngestParams, item: Item) -> Prepared:
    """Read one item's streams and prepare its episode (a Ray task, or a call in this process)."""
    started = time.perf_counter()
    folder = Path(item.folder)
    if item.segment is None:
        streams = registry.read_streams(ingest.streams, folder)
        read_s = time.perf_counter() - started
        prepared = prepare_episode(item.name, streams, ingest.streams, ingest)
    else:
        window = item.window_s
        try:
            streams = registry.read_streams(ingest.streams, folder, window, dict(item.log_minus_episode_s))
            read_s = time.perf_counter() - started
            prepared = prepare_episode(
                item.name, streams, ingest.streams, ingest, item.origin_s, item.first_frame, item.stop_frame
            )
        except IngestError as error:
            raise IngestError(
                f"{item.name} (segment {item.segment} of {folder}, {window[0] + SEGMENT_PAD_S:.3f} s on): {error}"
            ) from None
    prepared.phase_s = {"read_decode": read_s, "resample": time.perf_counter() - started - read_s}
    return prepared


def _lerobot_episodes(ingest: IngestParams, notes: list[str]):
    """Someone else's LeRobot dataset: its episodes, prepared one by one (lerobot_input reads its table)."""
    root = Path(ingest.streams[0].file)  # the dataset folder itself
    names, episodes, read_notes = lerobot_input.read_all(ingest.streams, root)
    notes.extend(read_notes)
    if not names:
        raise IngestError(f"{root}: the dataset holds no episodes (zero rows)")
    for name, streams in zip(names, episodes, strict=True):
        started = time.perf_counter()
        prepared = prepare_episode(name, streams, ingest.streams, ingest)
        prepared.phase_s = {"read_decode": 0.0, "resample": time.perf_counter() - started}
        yield prepared


def prepared_episodes(ingest: IngestParams, workers: Workers, notes: list[str], phase_s: dict[str, float]):
    """Every episode, prepared, in order; at most a few (iter_items' lookahead) held at a time. The
    planning's wall time goes into `phase_s["plan"]`."""
    if ingest.streams[0].format == "lerobot":
        yield from _lerobot_episodes(ingest, notes)
        return
    started = time.perf_counter()
    items = plan(ingest)
    phase_s["plan"] += time.perf_counter() - started
    task = functools.partial(prepare_item, ingest)
    # in order, as each is done: the driver holds at most a few prepared episodes (iter_items' lookahead)
    yield from parallel.iter_items(
        task, items, workers, desc="ingest: read", names=[i.name for i in items], unit="episode"
    )


def summary_of(episode: Prepared, spilled: Path | None = None) -> Summary:
    return Summary(
        episode.name,
        len(episode.frame_time_s),
        episode.names,
        {f: tuple(v.shape[1:]) for f, v in episode.values.items()},
        {f: not bool(v.all()) for f, v in episode.valid.items()},
        episode.report,
        episode.sources,
        episode.start_time_s,
        episode.start_after_reference_s,
        spilled,
    )


def _stored(values: np.ndarray) -> np.ndarray:
    """A feature's values as the dataset stores them: video frames as they are, the rest float32."""
    return values if values.ndim == 4 else values.astype(np.float32, copy=False)


def spill(episode: Prepared, folder: Path) -> Summary:
    """Write one episode's arrays (as the dataset will store them) to `folder`; return its summary."""
    folder.mkdir(parents=True)
    for j, feature in enumerate(episode.values):
        np.save(folder / f"{j}.values.npy", _stored(episode.values[feature]))
        np.save(folder / f"{j}.valid.npy", episode.valid[feature])
    return summary_of(episode, folder)


def writer_episode(
    name: str, values: dict[str, np.ndarray], valid: dict[str, np.ndarray], flagged: list[str]
) -> writer.Episode:
    frames = {feature: _stored(v) for feature, v in values.items()}
    for feature in flagged:
        frames[f"{feature}_valid"] = valid[feature][:, None].astype(bool)
    return writer.Episode(name, frames)


def episodes_for_writer(prepared: list[Prepared], flagged: list[str]):
    """Episodes held in memory (small benches) for the writer."""
    for episode in prepared:
        yield writer_episode(episode.name, episode.values, episode.valid, flagged)


def spilled_for_writer(summaries: list[Summary], flagged: list[str]):
    """The spilled episodes for the writer, loaded one at a time."""
    for summary in summaries:
        features = list(summary.shapes)
        values = {f: np.load(summary.spilled / f"{j}.values.npy") for j, f in enumerate(features)}
        valid = {f: np.load(summary.spilled / f"{j}.valid.npy") for j, f in enumerate(features)}
        yield writer_episode(summary.name, values, valid, flagged)


def build_features(summaries: list[Summary]) -> tuple[dict[str, dict], list[str]]:
    """Features, described once for all episodes; a `_valid` flag for every stream that ever had a gap."""
    first = summaries[0]
    features: dict[str, dict] = {}
    flagged = []
    for feature, shape in first.shapes.items():
        for episode in summaries[1:]:
            if episode.names[feature] != first.names[feature] or episode.shapes[feature] != shape:
                raise IngestError(
                    f"feature {feature}: episode {episode.name} has channels {episode.names[feature]}, "
                    f"episode {first.name} {first.names[feature]}; every episode must carry the same"
                )
        if len(shape) == 3:
            features[feature] = writer.video_feature(shape[0], shape[1])
        else:
            features[feature] = writer.float_feature(first.names[feature])
        if any(e.invalid[feature] for e in summaries):
            features[f"{feature}_valid"] = writer.valid_feature()
            flagged.append(feature)
    return features, flagged


def _warnings(prepared: list[Summary], ingest: IngestParams) -> list[str]:
    warnings = []
    for episode in prepared:
        for feature, entry in episode.report.items():
            if entry["invalid_frames"]:
                gaps = entry.get("gaps", [])
                where = (
                    f"{len(gaps)} gap(s) over {ingest.max_gap_s} s or marked by the source, the first "
                    f"{gaps[0][0]:.3f}–{gaps[0][1]:.3f} s after the episode's start"
                    if gaps
                    else "no gap: frames outside the stream's samples"
                )
                warnings.append(
                    f"{episode.name} {feature}: {entry['invalid_frames']} frame(s) invalid ({where})"
                )
            for warning in entry.get("warnings", []):
                warnings.append(f"{episode.name} {feature} ({entry['source']}): {warning}")
            if entry.get("short_gaps_interpolated"):
                warnings.append(
                    f"{episode.name} {feature}: {entry['short_gaps_interpolated']} short gap(s) "
                    "interpolated across"
                )
    return warnings


def _params_record(ingest: IngestParams) -> dict:
    # segment_s unset is one episode per folder, what every dataset before it was: left out, so that such a
    # dataset's provenance (and its hash) stays what it was
    return ingest.model_dump(exclude={"segment_s"} if ingest.segment_s is None else None)


def run(params: Params, out_dir: Path, metrics_path: Path, workers: Workers = SERIAL) -> dict:
    if params.ingest is None:
        raise ParamsError("params: the ingest section is missing")
    ingest = params.ingest
    fsutil.check_output(out_dir, "ingest")  # before any work: --out . or a folder that is not ours
    notes: list[str] = []
    # wall times of the phases, logged for people and for `flexid bench scale-ingest` (read_decode and resample
    # are summed over the items: with several workers they overlap); "read_loop" is the whole first pass
    phase_s = dict.fromkeys(("plan", "read_decode", "resample", "spill", "read_loop", "hash", "write"), 0.0)
    loop_started = time.perf_counter()
    Path(out_dir).parent.mkdir(parents=True, exist_ok=True)
    # beside the output: the disk that must hold the dataset holds its spilled arrays (about its size)
    with tempfile.TemporaryDirectory(prefix=".ingest-spill-", dir=Path(out_dir).parent) as scratch:
        summaries: list[Summary] = []
        for index, episode in enumerate(prepared_episodes(ingest, workers, notes, phase_s)):
            for phase, seconds in episode.phase_s.items():
                phase_s[phase] += seconds
            started = time.perf_counter()
            summaries.append(spill(episode, Path(scratch) / f"{index:06d}"))
            phase_s["spill"] += time.perf_counter() - started
            del episode
        phase_s["read_loop"] = time.perf_counter() - loop_started
        features, flagged = build_features(summaries)
        warnings = list(notes) + _warnings(summaries, ingest)
        for warning in warnings:
            log.warning(warning)
        sources = sorted({s for e in summaries for s in e.sources})
        hashes = {}
        started = time.perf_counter()
        for source in sources:
            path = Path(source)
            hashes[source] = sha256_file(path) if path.is_file() else "(folder)"
        phase_s["hash"] = time.perf_counter() - started
        provenance = {
            "created_by": f"flexid {__version__} ingest",
            "repo_id": ingest.repo_id,
            "fps": ingest.fps,
            "reference": ingest.reference,
            "max_gap_s": ingest.max_gap_s,
            "invalid_fill": "hold the last valid value; see <feature>_valid",
            "time_base": "frame k of an episode is at start_time_s + k/fps on the reference stream's clock; "
            "frames cover the span every stream covers",
            "sources": hashes,
            "episodes": [
                {
                    "index": i,
                    "name": e.name,
                    "start_time_s": e.start_time_s,
                    "start_after_reference_s": round(e.start_after_reference_s, 9),
                    "frames": e.frames,
                    "sources": e.sources,
                    "streams": e.report,
                }
                for i, e in enumerate(summaries)
            ],
            "notes": notes,
            "params": _params_record(ingest),
        }
        total = sum(e.frames for e in summaries)
        log.info("writing %d episodes, %d frames at %d fps to %s", len(summaries), total, ingest.fps, out_dir)
        started = time.perf_counter()
        with tqdm(total=total, desc="ingest: write", unit="frame", leave=False) as bar:
            written = writer.write(
                out_dir,
                ingest.repo_id,
                ingest.fps,
                features,
                spilled_for_writer(summaries, flagged),
                ingest.task,
                ingest.robot_type,
                provenance,
                progress=lambda name, n: bar.update(n),
            )
        phase_s["write"] = time.perf_counter() - started  # lerobot's import and set-up included
    log.info(
        "wrote %d frames in %.1f s (%.0f frames/s)",
        written["frames"],
        written["write_s"],
        written["frames"] / max(written["write_s"], 1e-9),
    )
    # one line a bench reads (pipeline/bench/scale_ingest.py); wall times stay out of the metrics, which
    # must be the same on every run
    log.info("phases: %s", " ".join(f"{phase}={seconds:.3f}s" for phase, seconds in phase_s.items()))
    metrics = {
        "fps": ingest.fps,
        "episodes": len(summaries),
        "frames": total,
        "features": {name: list(f["shape"]) for name, f in features.items()},
        "per_episode": {
            e.name: {
                "frames": e.frames,
                "duration_s": round(e.frames / ingest.fps, 6),
                "streams": {
                    f: {k: v for k, v in r.items() if k not in ("notes",)} for f, r in e.report.items()
                },
            }
            for e in summaries
        },
        "warnings": warnings,
    }
    write_json(metrics_path, metrics)
    return metrics
