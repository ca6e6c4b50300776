"""ROS 1 bags and ROS 2 bags (SQLite3 or MCAP storage) through rosbags' AnyReader and its typestores.

A ROS 2 bag folder is read through the storage files its metadata.yaml lists, not the folder: given the
folder, rosbags 0.11.9 numbers topics in metadata.yaml's order, and where the storage numbers them
differently (rosbag2's own test bags do) every query matches nothing and it silently yields no messages.
Given the .db3/.mcap files it uses the storage's own numbering and reads them all.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import yaml

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources import cdr, messages
from pipeline.sources.stream import Stream, require_file

log = logging.getLogger("flexid.ingest")
# read_topics' default for `columnar` (pipeline/bench/ingest.py measures ingest with it off, as it ran before)
COLUMNAR = True


def storage_files(path: Path) -> list[Path]:
    """The files to open for `path`: itself, or the storage files of a ROS 2 bag folder."""
    if not path.is_dir():
        return [path]
    metadata = path / "metadata.yaml"
    if not metadata.is_file():
        raise IngestError(f"{path}: a folder without metadata.yaml is not a ROS 2 bag")
    try:
        info = yaml.safe_load(metadata.read_text())["rosbag2_bagfile_information"]
        files = [path / name for name in info["relative_file_paths"]]
    except (yaml.YAMLError, KeyError, TypeError) as error:
        raise IngestError(f"{metadata}: not a rosbag2 metadata file: {error}") from None
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise IngestError(f"{path}: storage file(s) listed in metadata.yaml are missing: {missing}")
    return files


def _typestore(name: str | None, path: Path):
    if name is None:
        return None
    from rosbags.typesys import Stores, get_typestore

    try:
        return get_typestore(Stores[name])
    except KeyError:
        raise IngestError(
            f"{path}: unknown typestore {name!r}; use one of {[s.name for s in Stores]}"
        ) from None


def _open(path: Path, typestore: str | None = None):
    from rosbags.highlevel import AnyReader

    require_file(path, folder_ok=True)  # a ROS 2 bag is a folder
    try:
        reader = AnyReader(storage_files(path), default_typestore=_typestore(typestore, path))
        reader.open()
    except IngestError:
        raise
    except Exception as error:  # rosbags raises its own ReaderError, or struct/zlib errors on garbage
        raise IngestError(
            f"{path}: not a readable ROS bag (truncated or corrupt?): {type(error).__name__}: {error}"
        ) from None
    return reader


def _connections(reader, specs: list[StreamSpec], path: Path) -> list:
    wanted = []
    for spec in specs:
        connections = [c for c in reader.connections if c.topic == spec.topic]
        if not connections:
            topics = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
            raise IngestError(f"{path}: topic {spec.topic!r} not found; the bag has {topics}")
        wanted += [c for c in connections if c not in wanted]
    return wanted


def check_topics(specs: list[StreamSpec], path: Path) -> None:
    """The topics `specs` name are in the bag, from its connections alone (a ROS 1 bag's index records, a
    ROS 2 bag's metadata): no message is read, so a missing topic is refused before any log is read whole."""
    reader = _open(path, specs[0].typestore)
    try:
        _connections(reader, specs, path)
    finally:
        reader.close()


def _raw_messages(
    reader, connections: list, where: str, start_ns: int | None = None, stop_ns: int | None = None
):
    """(connection, log time in ns, serialised message), a bag that cannot be read told as flexid's error."""
    try:
        yield from reader.messages(connections=connections, start=start_ns, stop=stop_ns)
    except Exception as error:
        raise IngestError(
            f"{where}: cannot read messages (truncated or corrupt?): {type(error).__name__}: {error}"
        ) from None


def _deserialize(reader, connection, raw: bytes, path: Path):
    """The message decoded by rosbags, a message that does not decode naming its own topic."""
    try:
        return reader.deserialize(raw, connection.msgtype)
    except Exception as error:
        raise IngestError(
            f"{path} {connection.topic}: cannot decode {connection.msgtype} ({error}): the message definition in use "
            "(the bag's own, or rosbags' typestore where the bag carries none) does not match the "
            "bytes; the bag is corrupt, or it needs `typestore` (e.g. ROS2_FOXY) in the stream's mapping"
        ) from None


def _messages(
    reader, connections: list, path: Path, where: str, start_ns: int | None = None, stop_ns: int | None = None
):
    """(connection, log time in s, decoded message), with rosbags' errors told as flexid's (a message that
    does not decode names its own topic; a bag that cannot be read, `where`)."""
    for connection, log_ns, raw in _raw_messages(reader, connections, where, start_ns, stop_ns):
        yield connection, log_ns * 1e-9, _deserialize(reader, connection, raw, path)


def _columnar(
    reader, topic: str, raws: list, log_ns: list[int], rows_of_topic: list, path: Path
) -> str | None:
    """Fill the topic's rows by the columnar decoder (cdr.py) from its serialised messages; None where it
    did, else why not (the general decoder then reads the same messages)."""
    types = {connection.msgtype for connection, _ in raws}
    try:
        if len(types) != 1:
            raise cdr.NotColumnarError(f"the topic carries {sorted(types)}")
        payloads = cdr.stack_bytes([raw for _, raw in raws])
        columns = cdr.columns(
            reader.typestore.fielddefs, types.pop(), payloads, np.array(log_ns, np.int64), reader.is2
        )
        blocks = []
        for rows in rows_of_topic:
            values, names = columns.values(rows.spec.field)
            blocks.append((values, names, columns.header_time_s() if rows.spec.time == "header" else None))
    except Exception as why:  # a failed check, or whatever else the fast path trips on: rosbags decodes it
        log.debug("%s %s: general decoder (%s)", path, topic, why)
        return f"{type(why).__name__}: {why}"
    log_s = columns.log_time_ns.astype(np.float64) * 1e-9  # as log_ns * 1e-9 per message
    for rows, (values, names, stamps) in zip(rows_of_topic, blocks, strict=True):
        rows.add_columns(values, names, stamps, log_s)
    return None


def read_topics(
    specs: list[StreamSpec],
    path: Path,
    window_ns: tuple[int, int] | None = None,
    columnar: bool | None = None,
) -> list[Stream]:
    """One stream per spec (the specs share `typestore`), every topic read in one pass, each message decoded
    once. `window_ns`: only the messages in [start, stop) ns, which rosbags finds through the bag's own index
    (ROS 1 chunk and index records, the SQLite timestamp index, MCAP's chunk index), so a segment of a long
    bag costs memory for that segment, not for the bag.

    rosbags' reader gives each message's bytes; a topic whose messages share one layout is decoded from
    them by the columnar decoder (cdr.py: ROS 1's encoding or ROS 2's CDR), else (or with
    `columnar=False`) message by message by rosbags' deserialiser: the same arrays either way."""
    columnar = COLUMNAR if columnar is None else columnar
    reader = _open(path, specs[0].typestore)
    try:
        connections = _connections(reader, specs, path)
        gathered = [messages.TopicRows(spec, f"{path} {spec.topic}") for spec in specs]
        by_topic: dict[str, list[messages.TopicRows]] = {}
        for spec, rows in zip(specs, gathered, strict=True):
            by_topic.setdefault(spec.topic, []).append(rows)
        start_ns, stop_ns = window_ns if window_ns is not None else (None, None)
        where = f"{path} {specs[0].topic}"
        raws: dict[str, list] = {topic: [] for topic in by_topic}
        log_ns: dict[str, list[int]] = {topic: [] for topic in by_topic}
        for connection, ns, raw in _raw_messages(reader, connections, where, start_ns, stop_ns):
            raws[connection.topic].append((connection, raw))
            log_ns[connection.topic].append(ns)
        for topic, rows_of_topic in by_topic.items():
            if (
                raws[topic]
                and columnar
                and _columnar(reader, topic, raws[topic], log_ns[topic], rows_of_topic, path) is None
            ):
                continue
            for (connection, raw), ns in zip(raws[topic], log_ns[topic], strict=True):
                message = _deserialize(reader, connection, raw, path)
                for rows in rows_of_topic:
                    rows.add(message, ns * 1e-9)
    finally:
        reader.close()
    return [rows.stream(path) for rows in gathered]


def read(
    spec: StreamSpec, path: Path, window_ns: tuple[int, int] | None = None, columnar: bool | None = None
) -> list[Stream]:
    return read_topics([spec], path, window_ns, columnar)


def first_sample(spec: StreamSpec, path: Path) -> tuple[float, float, float]:
    """(the stream's first sample on its own clock, that message's log time, the bag's last log time), in
    seconds: what a long bag's segments are planned from."""
    reader = _open(path, spec.typestore)
    try:
        connections = _connections(reader, [spec], path)
        rows = messages.TopicRows(spec, f"{path} {spec.topic}")
        log_s = None
        for _, log_s, message in _messages(reader, connections, path, f"{path} {spec.topic}"):
            rows.add(message, log_s)
            break
        end_s = reader.end_time * 1e-9
    finally:
        reader.close()
    stream = rows.stream(path)
    return float(stream.time_s[0]), float(log_s), end_s


def inspect(path: Path) -> list[str]:
    reader = _open(path)
    try:
        span = (reader.end_time - reader.start_time) * 1e-9
        lines = [
            f"{path}: ROS bag, {reader.message_count} messages over {span:.3f} s "
            f"(from {reader.start_time * 1e-9:.3f} to {reader.end_time * 1e-9:.3f} s since the epoch)"
        ]
        for c in sorted(reader.connections, key=lambda c: c.topic):
            rate = c.msgcount / span if span > 0 else float("nan")
            lines.append(f"  {c.topic:<40} {c.msgtype:<50} {c.msgcount:>8} msgs  {rate:8.2f} Hz")
        return lines
    finally:
        reader.close()
