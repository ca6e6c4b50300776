"""What ingest reads, item by item: one episode folder, or with `ingest.segment_s` one segment of a long
recording, each read and prepared on its own (a Ray task, or a call in this process), in order.

A segment `<folder>_<k>` is frames k·N ≤ j < (k+1)·N of the recording's own frame grid (N = segment_s·fps;
the last segment takes the rest, so it is 0.5–1.5 segments long). It is read through its file's time index
(mcap's chunk index, rosbags' index) with SEGMENT_PAD_S of the neighbours on each side, so that
interpolation and the anti-alias filter at its edges see the samples the whole recording would give them:
its frames are the whole recording's frames over that span. Formats without a time index (CSV, Motive CSV,
.mat, video) are read whole for each segment and cut to it.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import parallel
from pipeline.errors import IngestError
from pipeline.parallel import Workers
from pipeline.params import IngestParams
from pipeline.sources import checks, lerobot_input, registry
from pipeline.sources.episode import Prepared, prepare_episode

log = logging.getLogger("flexid.ingest")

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
    seen: dict[Path, Path] = {}
    for folder in folders:  # one recording under two names (a symlinked folder) would leak across LOEO folds
        first = seen.setdefault(folder.resolve(), folder)
        if first != folder:
            raise IngestError(
                f"{folder}: the same recording as {first} (both are {folder.resolve()}); each recording is one "
                "episode (ingest.episodes_dir, ingest.episodes)"
            )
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


def preflight_files(ingest: IngestParams) -> None:
    """Every stream's declaration (its unit against its feature), its file in every episode folder and what
    it names inside that file (a text table's columns from its header line, a `.mat`'s variables and struct
    fields from their headers, a bag's or MCAP file's topics from its index or summary and the message field
    from the topic's first message), checked before any file is read
    whole: a missing file, column, field or topic in the last folder, or a wrong unit, is an error within a
    second, not after the other folders' logs were read."""
    for folder in _episode_folders(ingest):
        for spec in ingest.streams:
            path = registry.episode_file(spec, folder)
            checks.check_declaration(spec, str(path))
            if not path.exists():
                raise IngestError(f"{path}: file not found ({spec.feature}: ingest.streams[].file)")
            if spec.format != "lerobot" and not path.resolve().is_relative_to(folder.resolve()):
                log.warning(
                    "%s: %s reads %s, outside its episode folder (a link): another episode's log?",
                    path,
                    spec.feature,
                    path.resolve(),
                )
            # a ROS 2 bag is a folder; an empty file is refused by its reader with its own message
            readable = (spec.format == "ros" and path.is_dir()) or (path.is_file() and path.stat().st_size)
            if spec.format in ("csv", "mat", "ros", "mcap") and readable:
                registry.check_names(spec, path)  # header line, variable headers, topic index: no long read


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


def lerobot_root(ingest: IngestParams) -> Path:
    """The LeRobot dataset a `format: lerobot` source names: `file` relative to the episode folder, as for
    every format (`episodes_dir`, or `episodes_dir/<the one folder of episodes>`); an absolute path as it is.
    Every stream of a lerobot source reads one dataset (it brings its own episodes)."""
    files = sorted({s.file for s in ingest.streams})
    if ingest.episodes is not None and len(ingest.episodes) != 1:
        raise IngestError(
            f"ingest.episodes {ingest.episodes}: a lerobot source brings its own episodes; name at most one "
            "folder (the dataset's, or the one that holds it)"
        )
    folder = Path(ingest.episodes_dir)
    if ingest.episodes is not None:
        folder = folder / ingest.episodes[0]
    roots = {}
    for file in files:
        path = folder / file  # an absolute `file` stays itself
        if not path.exists():
            raise IngestError(
                f"{path}: not found (ingest.streams[].file {file!r}, relative to the episode folder {folder})"
            )
        # the folder or any file in it (the key table's promise): `so101` and `so101/meta/info.json` are one
        roots[file] = lerobot_input.dataset_root(path).resolve()
    if len(set(roots.values())) != 1:
        named = ", ".join(f"{file!r} ({root})" for file, root in roots.items())
        raise IngestError(f"ingest.streams: a lerobot source is one dataset, the streams name {named}")
    return folder / files[0]


def _lerobot_episodes(ingest: IngestParams, notes: list[str]) -> Iterator[Prepared]:
    """Someone else's LeRobot dataset: its episodes, prepared one by one (lerobot_input reads its table)."""
    root = lerobot_root(ingest)
    names, episodes, read_notes = lerobot_input.read_all(ingest.streams, root)
    notes.extend(read_notes)
    if not names:
        raise IngestError(f"{root}: the dataset holds no episodes (zero rows)")
    for name, streams in zip(names, episodes, strict=True):
        started = time.perf_counter()
        prepared = prepare_episode(name, streams, ingest.streams, ingest)
        prepared.phase_s = {"read_decode": 0.0, "resample": time.perf_counter() - started}
        yield prepared


def prepared_episodes(
    ingest: IngestParams, workers: Workers, notes: list[str], phase_s: dict[str, float]
) -> Iterator[Prepared]:
    """Every episode, prepared, in order; at most a few (iter_items' lookahead) held at a time. The
    planning's wall time goes into `phase_s["plan"]`."""
    if ingest.streams[0].format == "lerobot":
        for spec in ingest.streams:
            checks.check_declaration(spec, str(lerobot_root(ingest)))
        yield from _lerobot_episodes(ingest, notes)
        return
    started = time.perf_counter()
    preflight_files(ingest)
    items = plan(ingest)
    phase_s["plan"] += time.perf_counter() - started
    task = functools.partial(prepare_item, ingest)
    # in order, as each is done: the driver holds at most a few prepared episodes (iter_items' lookahead)
    yield from parallel.iter_items(
        task, items, workers, desc="ingest: read", names=[i.name for i in items], unit="episode"
    )
