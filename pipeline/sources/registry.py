"""Which reader handles which format, and `flexid ingest --inspect FILE`."""

from __future__ import annotations

import glob
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources import lerobot_input, mcap_file, motive, ros, tabular, video
from pipeline.sources.stream import Stream, within

READERS = {
    "ros": ros.read,
    "mcap": mcap_file.read,
    "motive_csv": motive.read,
    "csv": tabular.read_csv,
    "mat": tabular.read_mat,
    "video": video.read,
}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".webm"}
# text tables, read by the csv reader (`delimiter`, `header`): DaISy and benchmark archives use .dat / .txt
TEXT_TABLE_SUFFIXES = {".csv", ".dat", ".txt", ".tsv"}
# formats read through their file's time index: by window, and every stream of one file in one pass
INDEXED = {"ros": ros, "mcap": mcap_file}
NANOSECONDS = 1_000_000_000


def check_names(spec: StreamSpec, path: Path) -> None:
    """What a stream names inside its file exists there, from the file's header, directory or index alone
    (no samples read): a text table's columns (its header line), a `.mat`'s variables and a struct's fields
    (their v5 headers), a ROS bag's or MCAP file's topics (its connections, its summary) and the message field
    (the topic's first message, decoded through the index: a bag reads every message of a topic before it
    decodes one, so a misspelt field would otherwise wait for the whole bag). Each refusal names the file,
    the key and what the file has instead."""
    if spec.format == "csv":
        tabular.check_columns(spec, path)
    elif spec.format == "mat":
        tabular.check_fields(spec, path)
    elif spec.format in INDEXED:
        INDEXED[spec.format].check_topics([spec], path)
        INDEXED[spec.format].first_sample(spec, path)  # the field, its numbers and the stamps `time` asks for


def read_stream(spec: StreamSpec, path: Path) -> Stream:
    streams = READERS[spec.format](spec, path)
    return streams[0]


def file_key(spec: StreamSpec, path: Path) -> tuple:
    """The streams read in one pass of one file: same indexed file, same message definitions."""
    if spec.format in INDEXED:
        return (spec.format, str(path), spec.typestore)
    return (spec.format, str(path), spec.feature)  # read on its own


def read_streams(
    specs: list[StreamSpec],
    folder: Path,
    window_s: tuple[float, float] | None = None,
    log_minus_episode_s: dict[tuple, float] | None = None,
) -> list[Stream]:
    """The streams of one episode folder, in the order of `specs`. The streams of one ROS bag or MCAP file
    are read in one pass of it (each message decoded once).

    `window_s`: only [start, end) seconds of the episode clock (the reference stream's clock): a segment of a
    long recording. An indexed file is read through its time index, on its log clock, at
    `log_minus_episode_s[file_key]` from the episode clock; a source without a time index (CSV, Motive CSV,
    .mat, video) is read whole and cut to the window on its own clock (time + clock_offset_s)."""
    paths = [episode_file(spec, folder) for spec in specs]
    groups: dict[tuple, list[int]] = {}
    for i, (spec, path) in enumerate(zip(specs, paths, strict=True)):
        groups.setdefault(file_key(spec, path), []).append(i)
    streams: list[Stream | None] = [None] * len(specs)
    for key, members in groups.items():
        group = [specs[i] for i in members]
        path = paths[members[0]]
        if group[0].format in INDEXED:
            window_ns = None
            if window_s is not None:
                shift = (log_minus_episode_s or {})[key]
                start = int(np.floor((window_s[0] + shift) * NANOSECONDS))
                end = int(np.ceil((window_s[1] + shift) * NANOSECONDS)) if np.isfinite(window_s[1]) else None
                window_ns = (max(start, 0), end)
            read = INDEXED[group[0].format].read_topics(group, path, window_ns)
        else:
            read = [read_stream(group[0], path)]
            if window_s is not None:
                offset = group[0].clock_offset_s
                read = [within(read[0], window_s[0] - offset, window_s[1] - offset)]
        for i, stream in zip(members, read, strict=True):
            streams[i] = stream
    return streams


def log_offsets(specs: list[StreamSpec], folder: Path) -> dict[tuple, float]:
    """For each indexed file of an episode folder, its log clock minus the episode clock (from the first
    message of its first stream: header stamps may run on another clock than the recorder's log time)."""
    offsets: dict[tuple, float] = {}
    for spec in specs:
        path = episode_file(spec, folder)
        key = file_key(spec, path)
        if spec.format in INDEXED and key not in offsets:
            own_s, log_s, _ = INDEXED[spec.format].first_sample(spec, path)
            offsets[key] = log_s - (own_s + spec.clock_offset_s)
    return offsets


def stream_span(spec: StreamSpec, path: Path) -> tuple[float, float]:
    """(first sample, an upper bound of the last) of one stream on the episode clock (time + clock_offset_s):
    from the index and one message for an indexed file, from the whole stream otherwise."""
    if spec.format in INDEXED:
        own_s, log_s, end_log_s = INDEXED[spec.format].first_sample(spec, path)
        first = own_s + spec.clock_offset_s
        return first, end_log_s - log_s + first
    stream = read_stream(spec, path)
    return float(stream.time_s[0]) + spec.clock_offset_s, float(stream.time_s[-1]) + spec.clock_offset_s


def episode_file(spec: StreamSpec, folder: Path) -> Path:
    """The file a stream reads in one episode folder: `files[episode]`, else `file` with `{episode}` put in;
    a glob pattern must match exactly one file (two matches would make the choice silent)."""
    try:
        name = spec.file_for(folder.name)
    except ValueError as error:
        raise IngestError(f"{folder}: {error}") from None
    if not glob.has_magic(name):
        return folder / name
    matches = sorted(folder.glob(name))
    if len(matches) != 1:
        found = [m.name for m in matches] if matches else "nothing"
        raise IngestError(
            f"{folder}: {spec.feature}: the pattern {name!r} must match exactly one file, it matches {found}; "
            "name the file, or give ingest.streams[].files per episode"
        )
    return matches[0]


def guess_format(path: Path) -> str:
    if path.is_dir():
        if (path / "meta" / "info.json").is_file():
            return "lerobot"
        if (path / "metadata.yaml").is_file():
            return "ros"
        raise IngestError(f"{path}: a folder that is neither a LeRobot dataset nor a ROS 2 bag")
    suffix = path.suffix.lower()
    if (
        suffix == ".parquet"
        or path.name == "info.json"
        or (path.suffix == ".jsonl" and path.parent.name == "meta")
    ):
        return "lerobot"  # a file of a LeRobot dataset: inspected as the dataset it belongs to
    if suffix in (".bag", ".db3"):
        return "ros"
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".mat":
        return "mat"
    if suffix in VIDEO_SUFFIXES:
        return "video"
    if suffix in TEXT_TABLE_SUFFIXES:
        with open(path, encoding="utf-8-sig", errors="replace") as handle:
            return "motive_csv" if handle.readline().startswith("Format Version") else "csv"
    raise IngestError(f"{path}: unknown file type {suffix!r}")


def inspect(path: Path) -> list[str]:
    path = Path(path)
    if not path.exists():
        raise IngestError(f"{path}: file not found")
    kind = guess_format(path)
    return {
        "lerobot": lerobot_input.inspect,
        "ros": ros.inspect,
        "mcap": mcap_file.inspect,
        "mat": tabular.inspect_mat,
        "video": video.inspect,
        "motive_csv": motive.inspect,
        "csv": tabular.inspect_csv,
    }[kind](path)
