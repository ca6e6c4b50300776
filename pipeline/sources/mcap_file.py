"""Bare MCAP files of ROS 2 messages through mcap's reader with mcap-ros2-support's decoder (CRCs checked)."""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources import messages
from pipeline.sources.stream import Stream, require_file


def _reader(handle):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    return make_reader(handle, validate_crcs=True, decoder_factories=[DecoderFactory()])


def read(spec: StreamSpec, path: Path) -> list[Stream]:
    require_file(path)
    where = f"{path} {spec.topic}"
    gathered = messages.TopicRows(spec, where)
    with open(path, "rb") as handle:
        try:
            reader = _reader(handle)
            summary = reader.get_summary()
            if summary is None:
                raise IngestError(
                    f"{path}: MCAP file has no summary (truncated: the recording was not closed)"
                )
            topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
            if spec.topic not in topics:
                raise IngestError(f"{path}: topic {spec.topic!r} not found; the file has {sorted(topics)}")
            # in the file's order: sorting by log time would hide a log clock that went backwards
            for _, _, message, decoded in reader.iter_decoded_messages(
                topics=[spec.topic], log_time_order=False
            ):
                gathered.add(decoded, message.log_time * 1e-9)
        except IngestError:
            raise
        except Exception as error:  # mcap raises InvalidMagic, CRC and record errors; the decoder its own
            raise IngestError(
                f"{path}: not a readable MCAP file (truncated or corrupt?): {type(error).__name__}: {error}"
            ) from None
    return [gathered.stream(path)]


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
