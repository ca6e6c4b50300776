"""Stage `ingest`: raw logs (one folder per recorded run, or someone else's LeRobot dataset) → one LeRobot v3
dataset on one time base, with provenance in meta/flexid.json and per-stream facts in the metrics."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__, fsutil
from pipeline.errors import IngestError, ParamsError
from pipeline.fsutil import sha256_file, write_json
from pipeline.lerobot_io import writer
from pipeline.parallel import SERIAL, Workers
from pipeline.params import IngestParams, Params, StreamSpec, load_params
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


def prepare_episode(
    name: str, streams: list[Stream], specs: list[StreamSpec], ingest: IngestParams
) -> Prepared:
    by_feature = {}
    for stream, spec in zip(streams, specs, strict=True):
        check_stream(stream, ingest.clock_jump_s)
        checks.check_one_clock(stream, ingest.clock_jump_s)
        if not isinstance(stream, VideoStream):
            checks.check_rate(stream, ingest.fps)
        by_feature[spec.feature] = to_si(stream, spec)
    reference = by_feature[ingest.reference]
    origin = float(reference.shifted()[0])
    try:
        grid = resample.frame_grid(list(by_feature.values()), ingest.fps, origin)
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
            entry["gaps"] = [[round(a - origin, 6), round(b - origin, 6)] for a, b in out.gaps_s]
            entry["short_gaps_interpolated"] = out.short_gaps
        entry["invalid_frames"] = int((~valid[feature]).sum())
        entry["notes"] = stream.notes
        entry["warnings"] = stream.warnings
        names[feature] = stream.names
        report[feature] = entry
    sources = sorted({s.source for s in by_feature.values()})
    return Prepared(
        name, grid, values, valid, names, report, sources, float(grid[0]), float(grid[0] - origin)
    )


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


def read_episodes(ingest: IngestParams) -> tuple[list[Prepared], list[str]]:
    notes: list[str] = []
    prepared = []
    if ingest.streams[0].format == "lerobot":
        root = Path(ingest.streams[0].file)  # the dataset folder itself
        names, episodes, notes = lerobot_input.read_all(ingest.streams, root)
        for name, streams in zip(names, episodes, strict=True):
            prepared.append(prepare_episode(name, streams, ingest.streams, ingest))
        if not prepared:
            raise IngestError(f"{root}: the dataset holds no episodes (zero rows)")
        return prepared, notes
    for folder in tqdm(_episode_folders(ingest), desc="ingest: read", unit="episode", leave=False):
        streams = [registry.read_stream(spec, registry.episode_file(spec, folder)) for spec in ingest.streams]
        prepared.append(prepare_episode(folder.name, streams, ingest.streams, ingest))
    return prepared, notes


def build_features(prepared: list[Prepared]) -> tuple[dict[str, dict], list[str]]:
    """Features, described once for all episodes; a `_valid` flag for every stream that ever had a gap."""
    first = prepared[0]
    features: dict[str, dict] = {}
    flagged = []
    for feature, values in first.values.items():
        for episode in prepared[1:]:
            if (
                episode.names[feature] != first.names[feature]
                or episode.values[feature].shape[1:] != values.shape[1:]
            ):
                raise IngestError(
                    f"feature {feature}: episode {episode.name} has channels {episode.names[feature]}, "
                    f"episode {first.name} {first.names[feature]}; every episode must carry the same"
                )
        if values.ndim == 4:
            features[feature] = writer.video_feature(values.shape[1], values.shape[2])
        else:
            features[feature] = writer.float_feature(first.names[feature])
        if any(not e.valid[feature].all() for e in prepared):
            features[f"{feature}_valid"] = writer.valid_feature()
            flagged.append(feature)
    return features, flagged


def episodes_for_writer(prepared: list[Prepared], flagged: list[str]):
    for episode in prepared:
        frames = {}
        for feature, values in episode.values.items():
            frames[feature] = values if values.ndim == 4 else values.astype(np.float32)
        for feature in flagged:
            frames[f"{feature}_valid"] = episode.valid[feature][:, None].astype(bool)
        yield writer.Episode(episode.name, frames)


def run(params: Params, out_dir: Path, metrics_path: Path, workers: Workers = SERIAL) -> dict:
    if params.ingest is None:
        raise ParamsError("params: the ingest section is missing")
    ingest = params.ingest
    fsutil.check_output(out_dir, "ingest")  # before any work: --out . or a folder that is not ours
    prepared, notes = read_episodes(ingest)
    features, flagged = build_features(prepared)
    warnings = list(notes)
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
    for warning in warnings:
        log.warning(warning)
    sources = sorted({s for e in prepared for s in e.sources})
    hashes = {}
    for source in sources:
        path = Path(source)
        hashes[source] = sha256_file(path) if path.is_file() else "(folder)"
    provenance = {
        "created_by": f"flexid {__version__} ingest",
        "repo_id": ingest.repo_id,
        "fps": ingest.fps,
        "reference": ingest.reference,
        "max_gap_s": ingest.max_gap_s,
        "invalid_fill": "hold the last valid value; see <feature>_valid",
        "time_base": "frame k of an episode is at start_time_s + k/fps on the reference stream's clock; frames "
        "cover the span every stream covers",
        "sources": hashes,
        "episodes": [
            {
                "index": i,
                "name": e.name,
                "start_time_s": e.start_time_s,
                "start_after_reference_s": round(e.start_after_reference_s, 9),
                "frames": len(e.frame_time_s),
                "sources": e.sources,
                "streams": e.report,
            }
            for i, e in enumerate(prepared)
        ],
        "notes": notes,
        "params": ingest.model_dump(),
    }
    total = sum(len(e.frame_time_s) for e in prepared)
    log.info("writing %d episodes, %d frames at %d fps to %s", len(prepared), total, ingest.fps, out_dir)
    with tqdm(total=total, desc="ingest: write", unit="frame", leave=False) as bar:
        written = writer.write(
            out_dir,
            ingest.repo_id,
            ingest.fps,
            features,
            episodes_for_writer(prepared, flagged),
            ingest.task,
            ingest.robot_type,
            provenance,
            progress=lambda name, n: bar.update(n),
        )
    log.info(
        "wrote %d frames in %.1f s (%.0f frames/s)",
        written["frames"],
        written["write_s"],
        written["frames"] / max(written["write_s"], 1e-9),
    )
    metrics = {
        "fps": ingest.fps,
        "episodes": len(prepared),
        "frames": total,
        "features": {name: list(f["shape"]) for name, f in features.items()},
        "per_episode": {
            e.name: {
                "frames": len(e.frame_time_s),
                "duration_s": round(len(e.frame_time_s) / ingest.fps, 6),
                "streams": {
                    f: {k: v for k, v in r.items() if k not in ("notes",)} for f, r in e.report.items()
                },
            }
            for e in prepared
        },
        "warnings": warnings,
    }
    write_json(metrics_path, metrics)
    return metrics


def main(params_path: Path, out_dir: Path, metrics_path: Path, workers: Workers = SERIAL) -> dict:
    return run(load_params(params_path), Path(out_dir), Path(metrics_path), workers)
