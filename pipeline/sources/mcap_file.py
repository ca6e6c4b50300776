"""Bare MCAP files of ROS 2 messages: columnar through the chunk index (cdr.py, cdr_mcap.py), else through
mcap's reader with mcap-ros2-support's decoder (CRCs checked either way).

A file whose chunks are indexed (every writer of mcap's libraries indexes them) is read by time window through
that index; an unindexed one is read linearly by mcap, once per window. A topic whose messages all share one
layout is decoded column by column from the chunks' message indexes (measured on a 60 MB rig log: 21x the
mcap-ros2 loop, reports/bench/ingest.json); any other topic, and any topic of a file the columnar reader
does not expect, message by message by mcap-ros2: the same arrays, bit for bit.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources import cdr, cdr_mcap, messages
from pipeline.sources.stream import Stream, require_file

log = logging.getLogger("flexid.ingest")
# read_topics' default for `columnar` (pipeline/bench/ingest.py measures ingest with it off, as it ran before)
COLUMNAR = True


def _reader(handle):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    return make_reader(handle, validate_crcs=True, decoder_factories=[DecoderFactory()])


def _summary(reader, path: Path):
    summary = reader.get_summary()
    if summary is None:
        raise IngestError(f"{path}: MCAP file has no summary (truncated: the recording was not closed)")
    return summary


def _check_topics(summary, specs: list[StreamSpec], path: Path) -> None:
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    for spec in specs:
        if spec.topic not in topics:
            raise IngestError(f"{path}: topic {spec.topic!r} not found; the file has {sorted(topics)}")


def check_topics(specs: list[StreamSpec], path: Path) -> None:
    """The topics `specs` name are in the file, from its summary section alone (channels and schemas, read
    from the file's end): no chunk is read, so a missing topic is refused before any log is read whole."""
    require_file(path)
    with open(path, "rb") as handle:
        try:
            summary = _summary(_reader(handle), path)
        except IngestError:
            raise
        except Exception as error:
            raise _not_readable(path, error) from None
    _check_topics(summary, specs, path)


def _not_readable(path: Path, error: Exception) -> IngestError:
    # mcap raises InvalidMagic, CRC and record errors; the decoder its own
    return IngestError(
        f"{path}: not a readable MCAP file (truncated or corrupt?): {type(error).__name__}: {error}"
    )


def _columnar(
    handle, summary, by_topic: dict[str, list[messages.TopicRows]], path: Path, window_ns
) -> dict[str, str]:
    """Fill the rows of every topic the columnar decoder takes (cdr.py); returns the others, with why."""
    try:
        decoded, fallback = cdr_mcap.read_columns(handle, summary, list(by_topic), path, window_ns)
    except Exception as error:  # whatever the fast path trips on, mcap's reader reads (or refuses) the file
        decoded, fallback = {}, dict.fromkeys(by_topic, f"{type(error).__name__}: {error}")
    for topic, columns in decoded.items():
        try:
            blocks = []
            for rows in by_topic[topic]:
                values, names = columns.values(rows.spec.field)
                stamps = columns.header_time_s() if rows.spec.time == "header" else None
                blocks.append((values, names, stamps))
        except cdr.NotColumnarError as why:
            fallback[topic] = str(why)
            continue
        log_s = columns.log_time_ns.astype(np.float64) * 1e-9  # as message.log_time * 1e-9 per message
        for rows, (values, names, stamps) in zip(by_topic[topic], blocks, strict=True):
            rows.add_columns(values, names, stamps, log_s)
    for topic, why in fallback.items():
        log.debug("%s %s: general decoder (%s)", path, topic, why)
    return fallback


def read_topics(
    specs: list[StreamSpec],
    path: Path,
    window_ns: tuple[int, int] | None = None,
    columnar: bool | None = None,
) -> list[Stream]:
    """One stream per spec, every topic of the file read in one pass (each message decoded once, however
    many streams take a field of it). `window_ns`: only the messages logged in [start, end) ns, found
    through the file's chunk index (mcap seeks to the chunks that overlap it and decompresses only those),
    so a segment of a long log costs memory and time for that segment, not for the log.

    Each topic is decoded by the columnar decoder (cdr.py, through the chunk index) where its checks hold,
    else (or with `columnar=False`) message by message by mcap-ros2-support; both give the same arrays."""
    require_file(path)
    columnar = COLUMNAR if columnar is None else columnar
    gathered = [messages.TopicRows(spec, f"{path} {spec.topic}") for spec in specs]
    by_topic: dict[str, list[messages.TopicRows]] = {}
    for spec, rows in zip(specs, gathered, strict=True):
        by_topic.setdefault(spec.topic, []).append(rows)
    start_ns, end_ns = window_ns if window_ns is not None else (None, None)
    with open(path, "rb") as handle:
        try:
            reader = _reader(handle)
            summary = _summary(reader, path)
            _check_topics(summary, specs, path)
            general = list(by_topic)
            if columnar:
                general = list(_columnar(handle, summary, by_topic, path, (start_ns, end_ns)))
            # in the file's order: sorting by log time would hide a log clock that went backwards
            for _, channel, message, decoded in (
                reader.iter_decoded_messages(
                    topics=general, starting_at=start_ns, ending_before=end_ns, log_time_order=False
                )
                if general
                else ()
            ):
                for rows in by_topic[channel.topic]:
                    rows.add(decoded, message.log_time * 1e-9)
        except IngestError:
            raise
        except Exception as error:
            raise _not_readable(path, error) from None
    return [rows.stream(path) for rows in gathered]


def read(
    spec: StreamSpec, path: Path, window_ns: tuple[int, int] | None = None, columnar: bool | None = None
) -> list[Stream]:
    return read_topics([spec], path, window_ns, columnar)


def first_sample(spec: StreamSpec, path: Path) -> tuple[float, float, float]:
    """(the stream's first sample on its own clock, that message's log time, the file's last log time), in
    seconds, from the index and the topic's first message: what a long log's segments are planned from."""
    require_file(path)
    rows = messages.TopicRows(spec, f"{path} {spec.topic}")
    log_s = None
    with open(path, "rb") as handle:
        try:
            reader = _reader(handle)
            summary = _summary(reader, path)
            _check_topics(summary, [spec], path)
            # in log-time order mcap reads the chunks as it needs them; in the file's order (its insertion-order
            # queue) it reads every chunk into the queue before it yields the first message: the whole file
            for _, _, message, decoded in reader.iter_decoded_messages(
                topics=[spec.topic], log_time_order=True
            ):
                rows.add(decoded, message.log_time * 1e-9)
                log_s = message.log_time * 1e-9
                break
        except IngestError:
            raise
        except Exception as error:
            raise _not_readable(path, error) from None
    stream = rows.stream(path)  # refuses a topic without messages, or without the stamps `time` asks for
    if summary.statistics is not None:
        end_ns = summary.statistics.message_end_time
    else:
        end_ns = max((c.message_end_time for c in summary.chunk_indexes), default=0)
    return float(stream.time_s[0]), float(log_s), end_ns * 1e-9


def metadata(path: Path) -> dict[str, dict[str, str]]:
    require_file(path)
    with open(path, "rb") as handle:
        return {record.name: dict(record.metadata) for record in _reader(handle).iter_metadata()}


def inspect(path: Path) -> list[str]:
    require_file(path)
    with open(path, "rb") as handle:
        try:
            summary = _reader(handle).get_summary()
        except Exception as error:
            raise IngestError(f"{path}: not a readable MCAP file: {type(error).__name__}: {error}") from None
    if summary is None or summary.statistics is None:
        raise IngestError(f"{path}: MCAP file has no summary (truncated?)")
    stats = summary.statistics
    span = (stats.message_end_time - stats.message_start_time) * 1e-9
    lines = [f"{path}: MCAP, {stats.message_count} messages over {span:.3f} s"]
    for channel_id, channel in sorted(summary.channels.items(), key=lambda kv: kv[1].topic):
        count = stats.channel_message_counts.get(channel_id, 0)
        rate = count / span if span > 0 else float("nan")
        schema = summary.schemas[channel.schema_id].name
        lines.append(f"  {channel.topic:<40} {schema:<50} {count:>8} msgs  {rate:8.2f} Hz")
    for name, values in metadata(path).items():
        lines.append(f"  metadata {name}: {values}")
    return lines
