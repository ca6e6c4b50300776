"""A topic's message payloads out of an MCAP file through its chunk index, for the columnar decoder (cdr.py).

The summary's chunk indexes say where each chunk and its message indexes lie; each message index lists the
offsets of one channel's messages inside the decompressed chunk. So a topic's payloads are found without
parsing a record per message in Python: the chunk is read, decompressed (none or zstd) and its CRC checked
as mcap's own reader does with `validate_crcs=True`, and the message records at the indexed offsets are read
as numpy gathers (opcode, channel, log time, length), then sorted by offset: the file's order, in which
mcap's reader yields them with `log_time_order=False` (chunks in the summary's order, records in each
chunk's order). Anything this reader does not expect (no summary, a chunk without message indexes, an
unknown compression, a failed CRC, a record that is not the indexed channel's message, a topic on two
channels, an encoding other than CDR with a ros2msg schema) is a `NotColumnarError`: mcap's reader then reads the
topic, and raises its own error where the file is damaged.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from pipeline.sources import cdr

CHUNK_OPCODE, MESSAGE_INDEX_OPCODE, MESSAGE_OPCODE = 0x06, 0x07, 0x05
# a Message record: opcode u8, record length u64, channel_id u16, sequence u32, log_time u64, publish_time u64
MESSAGE_HEADER_BYTES = 1 + 8 + 2 + 4 + 8 + 8


def _gather(buffer: np.ndarray, at: np.ndarray, dtype: str) -> np.ndarray:
    size = np.dtype(dtype).itemsize
    if len(at) and (at.min() < 0 or at.max() + size > len(buffer)):
        raise cdr.NotColumnarError("a message index points outside its chunk")
    return np.ascontiguousarray(buffer[at[:, None] + np.arange(size)]).view(dtype).ravel()


def _records(chunk: bytes, chunk_offset: int) -> bytes:
    """The decompressed, CRC-checked records of a Chunk record (its bytes from the opcode on)."""
    if chunk[0] != CHUNK_OPCODE:
        raise cdr.NotColumnarError(f"no chunk at offset {chunk_offset}")
    uncompressed_size, crc = int.from_bytes(chunk[25:33], "little"), int.from_bytes(chunk[33:37], "little")
    name_length = int.from_bytes(chunk[37:41], "little")
    compression = chunk[41 : 41 + name_length].decode("ascii", "replace")
    start = 41 + name_length + 8
    data = chunk[start : start + int.from_bytes(chunk[start - 8 : start], "little")]
    if compression == "zstd":
        import zstandard

        try:
            data = zstandard.decompress(data, uncompressed_size)
        except zstandard.ZstdError as error:
            raise cdr.NotColumnarError(
                f"chunk at offset {chunk_offset} does not decompress: {error}"
            ) from None
    elif compression != "":
        raise cdr.NotColumnarError(f"chunk compression {compression!r}")
    if len(data) != uncompressed_size:
        raise cdr.NotColumnarError(
            f"chunk at offset {chunk_offset} has {len(data)} bytes, not {uncompressed_size}"
        )
    if crc != 0 and zlib.crc32(data) != crc:
        raise cdr.NotColumnarError(f"chunk at offset {chunk_offset} fails its CRC")
    return data


def _index_offsets(blob: bytes, at: int, channel_id: int) -> np.ndarray:
    """(log_time, offset) rows of the MessageIndex record at `at` of `blob`."""
    if blob[at] != MESSAGE_INDEX_OPCODE or int.from_bytes(blob[at + 9 : at + 11], "little") != channel_id:
        raise cdr.NotColumnarError("a message index record is not where the chunk index says")
    length = int.from_bytes(blob[at + 11 : at + 15], "little")
    entries = np.frombuffer(blob, "<u8", count=length // 8, offset=at + 15)
    return entries.reshape(-1, 2).astype(np.int64)


def _channels(summary, topics: list[str]) -> tuple[dict[str, int], dict[str, str]]:
    by_topic: dict[str, list] = {}
    for channel in summary.channels.values():
        by_topic.setdefault(channel.topic, []).append(channel)
    found, refused = {}, {}
    for topic in topics:
        channels = by_topic.get(topic, [])
        schema = summary.schemas.get(channels[0].schema_id) if len(channels) == 1 else None
        if len(channels) != 1:
            refused[topic] = f"{len(channels)} channels carry the topic"
        elif channels[0].message_encoding != "cdr" or schema is None or schema.encoding != "ros2msg":
            refused[topic] = (
                f"encoding {channels[0].message_encoding} with a {getattr(schema, 'encoding', None)} schema"
            )
        else:
            found[topic] = channels[0].id
    return found, refused


def read_columns(
    handle, summary, topics: list[str], path: Path, window_ns: tuple[int | None, int | None] = (None, None)
) -> tuple[dict[str, cdr.Columns], dict[str, str]]:
    """The topics' checked columns, and for each topic this decoder leaves to the general one, why.
    `window_ns`: only messages logged in [start, end) ns (None: unbounded), as mcap's `starting_at` and
    `ending_before` select them."""
    start_ns, end_ns = window_ns
    wanted, fallback = _channels(summary, topics)
    if not wanted:
        return {}, fallback
    if not summary.chunk_indexes:
        return {}, {**fallback, **dict.fromkeys(wanted, "no chunk index")}
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {topic: [] for topic in wanted}
    times: dict[str, list[np.ndarray]] = {topic: [] for topic in wanted}
    try:
        for chunk_index in summary.chunk_indexes:
            if start_ns is not None and chunk_index.message_end_time < start_ns:
                continue
            if end_ns is not None and chunk_index.message_start_time >= end_ns:
                continue
            offsets = chunk_index.message_index_offsets
            if not offsets:
                raise cdr.NotColumnarError(
                    f"chunk at offset {chunk_index.chunk_start_offset} has no message index"
                )
            mine = {topic: ch for topic, ch in wanted.items() if ch in offsets}
            if not mine:
                continue
            base = min(offsets.values())
            handle.seek(base)
            index_blob = handle.read(chunk_index.message_index_length)
            handle.seek(chunk_index.chunk_start_offset)
            records = _records(handle.read(chunk_index.chunk_length), chunk_index.chunk_start_offset)
            buffer = np.frombuffer(records, np.uint8)
            for topic, channel_id in mine.items():
                at = np.sort(_index_offsets(index_blob, offsets[channel_id] - base, channel_id)[:, 1])
                if np.any(_gather(buffer, at, "<u1") != MESSAGE_OPCODE):
                    raise cdr.NotColumnarError("a message index points at a record that is not a message")
                if np.any(_gather(buffer, at + 9, "<u2") != channel_id):
                    raise cdr.NotColumnarError("a message index points at another channel's message")
                log_ns = _gather(buffer, at + 15, "<u8").astype(np.int64)
                keep = np.ones(len(at), bool)
                if start_ns is not None:
                    keep &= log_ns >= start_ns
                if end_ns is not None:
                    keep &= log_ns < end_ns
                at, log_ns = at[keep], log_ns[keep]
                lengths = _gather(buffer, at + 1, "<u8").astype(np.int64) - (MESSAGE_HEADER_BYTES - 9)
                if len(at) and (
                    lengths.min() < 0 or (at + MESSAGE_HEADER_BYTES + lengths).max() > len(buffer)
                ):
                    raise cdr.NotColumnarError("a message runs past its chunk")
                parts[topic].append((buffer, np.column_stack([at + MESSAGE_HEADER_BYTES, lengths])))
                times[topic].append(log_ns)
    except cdr.NotColumnarError as why:
        return {}, {**fallback, **dict.fromkeys(wanted, str(why))}
    except (ValueError, IndexError, OSError) as error:  # a damaged file: mcap's reader names what is wrong
        return {}, {**fallback, **dict.fromkeys(wanted, f"{type(error).__name__}: {error}")}
    decoded: dict[str, cdr.Columns] = {}
    definitions: dict[int, dict] = {}
    for topic, channel_id in wanted.items():
        schema = summary.schemas[summary.channels[channel_id].schema_id]
        try:
            if schema.id not in definitions:
                definitions[schema.id] = cdr.parse_definition(
                    schema.data.decode("utf-8", "replace"), schema.name
                )
            log_ns = np.concatenate(times[topic]) if times[topic] else np.zeros(0, np.int64)
            payloads = cdr.stack(parts[topic])
            decoded[topic] = cdr.columns(definitions[schema.id], schema.name, payloads, log_ns, True)
        except cdr.NotColumnarError as why:
            fallback[topic] = str(why)
    return decoded, fallback
