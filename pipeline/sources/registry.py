"""Which reader handles which format, and `flexid ingest --inspect FILE`."""

from __future__ import annotations

import glob
from pathlib import Path

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources import lerobot_input, mcap_file, motive, ros, tabular, video
from pipeline.sources.stream import Stream

READERS = {
    "ros": ros.read,
    "mcap": mcap_file.read,
    "motive_csv": motive.read,
    "csv": tabular.read_csv,
    "mat": tabular.read_mat,
    "video": video.read,
}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".webm"}


def read_stream(spec: StreamSpec, path: Path) -> Stream:
    streams = READERS[spec.format](spec, path)
    return streams[0]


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
    if suffix == ".csv":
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
