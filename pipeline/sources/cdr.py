"""Columnar decoding of ROS messages whose layout is the same in every message of a topic.

A ROS message's serialised layout (ROS 2's little-endian CDR, ROS 1's packed little-endian encoding) is fixed
by its definition and by the lengths of its strings and sequences. When every message of a topic has the
same payload length and the same length prefixes, every field sits at the same byte offset in every message:
the payloads stacked as an (n, length) byte matrix are then decoded one field at a time by numpy (a column
slice viewed as the field's dtype) instead of one Python object per message. The layout is found by walking
the first message with the topic's own definition (the MCAP schema or the bag's connection definition, parsed
by rosbags), and checked on every message: the payload length, the encapsulation (little-endian CDR), every
length prefix, and the names of a named array (JointState's `name`). Where a check fails, the caller decodes
the topic with the general decoder instead (`NotColumnarError`), so both give the same arrays, bit for bit: the
values are the payload's own IEEE doubles (or its integers and floats widened to float64 exactly, as
`float()` does), the stamps `sec + nanosec * 1e-9` in float64 as `messages.header_time_s` computes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# the numeric base types and their little-endian dtypes; bool (any nonzero byte is True) and byte/char/uint8
# sequences (mcap-ros2 gives them as bytes, which flexid refuses as not numbers) are left to the general decoder
NUMERIC = {
    "int8": "<i1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "int64": "<i8",
    "uint64": "<u8",
    "float32": "<f4",
    "float64": "<f8",
}
SCALAR_ONLY = {"byte": "<u1", "char": "<u1", "uint8": "<u1"}
# rosbags' Nodetype values (rosbags.typesys.msg: BASE=1, NAME=2, ARRAY=3, SEQUENCE=4)
BASE, NAME, ARRAY, SEQUENCE = 1, 2, 3, 4
CDR_LITTLE_ENDIAN = (0x00, 0x01)  # the encapsulation kind of ROS 2's default serialisation
NAME_FIELDS = ("name", "joint_names")  # what messages.own_names looks for


class NotColumnarError(Exception):
    """The columnar decode does not apply; the message says which check failed."""


@dataclass(frozen=True)
class Leaf:
    """A field at a fixed byte offset of the payload: `count` values of `dtype` (count None: one scalar), or a
    string / sequence of strings (`dtype` 'str', with the byte spans of their contents)."""

    offset: int
    dtype: str
    count: int | None
    spans: tuple[tuple[int, int], ...] = ()


@dataclass
class Layout:
    """Where each field of the first message lies, and what must be equal in every message for it to hold."""

    leaves: dict[str, Leaf] = field(default_factory=dict)
    children: dict[str, list[str]] = field(default_factory=dict)  # a nested message's field names
    prefixes: list[int] = field(default_factory=list)  # offsets of the u32 string/sequence lengths
    end: int = 0


class _Walker:
    """One message's walk through its definition. `cdr`: ROS 2 CDR (4-byte encapsulation header, alignment
    to the value's size from the header's end, strings counted with their NUL); else ROS 1 (packed, strings
    without NUL)."""

    def __init__(self, types: dict, payload: bytes, cdr: bool):
        self.types, self.payload, self.cdr = types, payload, cdr
        self.pos = 4 if cdr else 0
        self.layout = Layout()

    def align(self, size: int) -> None:
        if self.cdr and size > 1:
            self.pos += (-(self.pos - 4)) % min(size, 8)

    def u32(self) -> int:
        self.align(4)
        if self.pos + 4 > len(self.payload):
            raise NotColumnarError("a length prefix runs past the payload")
        self.layout.prefixes.append(self.pos)
        value = int.from_bytes(self.payload[self.pos : self.pos + 4], "little")
        self.pos += 4
        return value

    def string_span(self) -> tuple[int, int]:
        length = self.u32()
        start = self.pos
        self.pos += length
        if self.pos > len(self.payload):
            raise NotColumnarError("a string runs past the payload")
        if self.cdr and length == 0:  # serialisers differ on an empty string: length 0, or 1 and a NUL
            return start, start
        if self.cdr:
            if self.payload[self.pos - 1] != 0:
                raise NotColumnarError("a CDR string without its NUL terminator")
            return start, self.pos - 1
        return start, self.pos

    def message(self, typename: str, path: str) -> None:
        if typename not in self.types:
            raise NotColumnarError(f"type {typename} is not in the definition")
        _, fields = self.types[typename]
        self.layout.children[path] = [name for name, _ in fields]
        for name, (kind, spec) in fields:
            self.value(f"{path}.{name}" if path else name, kind, spec)

    def value(self, path: str, kind: int, spec) -> None:
        if kind == NAME:
            self.message(spec, path)
        elif kind == BASE:
            base = spec[0]
            if base == "string":
                self.layout.leaves[path] = Leaf(self.pos, "str", None, (self.string_span(),))
            elif base in NUMERIC or base in SCALAR_ONLY:
                dtype = NUMERIC.get(base) or SCALAR_ONLY[base]
                size = np.dtype(dtype).itemsize
                self.align(size)
                self.layout.leaves[path] = Leaf(self.pos, dtype, None)
                self.pos += size
            else:
                raise NotColumnarError(f"field {path!r} has base type {base}")
        elif kind in (ARRAY, SEQUENCE):
            (element_kind, element), length = spec
            count = self.u32() if kind == SEQUENCE else length
            if element_kind == BASE and element[0] == "string":
                self.layout.leaves[path] = Leaf(
                    self.pos, "str", count, tuple(self.string_span() for _ in range(count))
                )
            elif element_kind == BASE and element[0] in NUMERIC:
                dtype = NUMERIC[element[0]]
                size = np.dtype(dtype).itemsize
                if count:
                    self.align(size)
                self.layout.leaves[path] = Leaf(self.pos, dtype, count)
                self.pos += size * count
            elif element_kind == NAME and count == 0:
                self.layout.children[path] = []
            elif element_kind == NAME:
                for i in range(count):
                    self.message(element, f"{path}[{i}]")
            else:
                raise NotColumnarError(f"field {path!r} is a {element[0]} array")
        else:
            raise NotColumnarError(f"field {path!r} has node type {kind}")
        if self.pos > len(self.payload):
            raise NotColumnarError(f"field {path!r} runs past the payload")


def parse_definition(text: str, typename: str) -> dict:
    """The message definition (ROS 1 or ROS 2 `.msg` text with its dependencies, as MCAP schemas and ROS 1
    connections carry it) as rosbags' field table: {type name: (constants, fields)}."""
    from rosbags.typesys import get_types_from_msg

    try:
        return get_types_from_msg(text, typename)
    except Exception as error:  # rosbags' parser raises its own errors on a definition it does not read
        raise NotColumnarError(f"definition of {typename} not parsed: {error}") from None


def layout_of(types: dict, typename: str, payload: bytes, cdr: bool) -> Layout:
    """The layout of one message (the topic's first), from its definition."""
    if cdr and len(payload) >= 4 and tuple(payload[:2]) != CDR_LITTLE_ENDIAN:
        raise NotColumnarError(f"encapsulation {payload[:2].hex()} is not little-endian CDR")
    walker = _Walker(types, payload, cdr)
    walker.message(typename, "")
    # rmw may pad a CDR payload to a multiple of 4 bytes; anything longer is not this definition
    if not 0 <= len(payload) - walker.pos < 4:
        raise NotColumnarError(f"the definition covers {walker.pos} of the payload's {len(payload)} bytes")
    walker.layout.end = walker.pos
    return walker.layout


def _column(matrix: np.ndarray, offset: int, dtype: str, count: int) -> np.ndarray:
    """(n, count) values of `dtype` at `offset` of each row of the byte matrix."""
    width = np.dtype(dtype).itemsize * count
    return np.ascontiguousarray(matrix[:, offset : offset + width]).view(dtype).reshape(len(matrix), count)


@dataclass
class Columns:
    """A topic's payloads as an (n, length) byte matrix, with the layout every one of them was checked to
    have, and the log times (ns) of its messages."""

    layout: Layout
    payloads: np.ndarray
    log_time_ns: np.ndarray

    def strings(self, path: str) -> list[str]:
        leaf = self.layout.leaves[path]
        first = self.payloads[0]
        try:
            return [bytes(first[a:b]).decode("utf-8") for a, b in leaf.spans]
        except UnicodeDecodeError:
            raise NotColumnarError(f"{path!r} is not UTF-8") from None

    def same_bytes(self, spans: tuple[tuple[int, int], ...]) -> int | None:
        """The first message whose bytes in `spans` differ from the first message's, or None."""
        for a, b in spans:
            block = self.payloads[:, a:b]
            differs = np.any(block != block[0], axis=1)
            if differs.any():
                return int(np.flatnonzero(differs)[0])
        return None

    def values(self, path: str) -> tuple[np.ndarray, list[str]]:
        """What `messages.to_row` and `own_names` give for `path`, as an (n, k) float64 array and k names."""
        leaves, children = self.layout.leaves, self.layout.children
        if path in leaves and leaves[path].dtype != "str":
            leaf = leaves[path]
            if leaf.count is None:
                return _column(self.payloads, leaf.offset, leaf.dtype, 1).astype(np.float64), [path]
            if leaf.count == 0:
                raise NotColumnarError(f"{path!r} is empty")  # the general decoder names it
            if leaf.dtype == "<u1":
                raise NotColumnarError(f"{path!r} is a byte array")
            values = _column(self.payloads, leaf.offset, leaf.dtype, leaf.count).astype(np.float64)
            return values, self._own_names(leaf.count) or [f"{path}[{i}]" for i in range(leaf.count)]
        if children.get(path):
            parts = [f"{path}.{name}" for name in children[path]]
            if not all(p in leaves and leaves[p].count is None and leaves[p].dtype != "str" for p in parts):
                raise NotColumnarError(f"{path!r} is not a message of numbers")
            columns = [_column(self.payloads, leaves[p].offset, leaves[p].dtype, 1) for p in parts]
            return np.hstack([c.astype(np.float64) for c in columns]), parts
        raise NotColumnarError(f"{path!r} is not a numeric field")

    def _own_names(self, width: int) -> list[str] | None:
        for attribute in NAME_FIELDS:
            leaf = self.layout.leaves.get(attribute)
            if leaf is not None and leaf.dtype == "str" and leaf.count == width:
                differs = self.same_bytes(leaf.spans)
                if differs is not None:
                    # a changed order: the general decoder reorders it by name or refuses it, naming the message
                    raise NotColumnarError(
                        f"{attribute} differ from the first message's at message {differs}"
                    )
                return self.strings(attribute)
        return None

    def header_time_s(self) -> np.ndarray:
        leaves = self.layout.leaves
        for sec, nanosec in (
            ("header.stamp.sec", "header.stamp.nanosec"),
            ("header.stamp.secs", "header.stamp.nsecs"),
        ):
            if sec in leaves and nanosec in leaves:
                seconds = _column(self.payloads, leaves[sec].offset, leaves[sec].dtype, 1)[:, 0]
                fraction = _column(self.payloads, leaves[nanosec].offset, leaves[nanosec].dtype, 1)[:, 0]
                return seconds.astype(np.float64) + fraction.astype(np.float64) * 1e-9
        raise NotColumnarError("no header stamp")


def stack(buffers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The payloads given as (byte buffer, (start, length) rows) stacked as one (n, length) byte matrix;
    NotColumnarError where their lengths differ."""
    lengths = np.concatenate([spans[:, 1] for _, spans in buffers]) if buffers else np.zeros(0, np.int64)
    if len(lengths) == 0:
        raise NotColumnarError("no messages")
    if np.any(lengths != lengths[0]):
        i = int(np.flatnonzero(lengths != lengths[0])[0])
        raise NotColumnarError(
            f"payload length changes at message {i} ({lengths[i]} bytes after {lengths[0]})"
        )
    width = np.arange(int(lengths[0]))
    return np.vstack([buffer[spans[:, :1] + width] for buffer, spans in buffers])


def stack_bytes(payloads: list[bytes]) -> np.ndarray:
    """Serialised messages (bytes each) as one (n, length) byte matrix; NotColumnarError where lengths differ."""
    if not payloads:
        raise NotColumnarError("no messages")
    length = len(payloads[0])
    if any(len(p) != length for p in payloads):
        i = next(i for i, p in enumerate(payloads) if len(p) != length)
        raise NotColumnarError(
            f"payload length changes at message {i} ({len(payloads[i])} bytes after {length})"
        )
    return np.frombuffer(b"".join(payloads), np.uint8).reshape(len(payloads), length)


def columns(types: dict, typename: str, payloads: np.ndarray, log_time_ns: np.ndarray, cdr: bool) -> Columns:
    """The checked columns of a topic: the first message's layout, and every message's encapsulation and
    length prefixes equal to the first's (so every field sits at the first message's offsets)."""
    layout = layout_of(types, typename, bytes(payloads[0]), cdr)
    if cdr and not np.all(payloads[:, :2] == np.array(CDR_LITTLE_ENDIAN, np.uint8)):
        i = int(np.flatnonzero(np.any(payloads[:, :2] != np.array(CDR_LITTLE_ENDIAN, np.uint8), axis=1))[0])
        raise NotColumnarError(f"message {i} is not little-endian CDR")
    for offset in layout.prefixes:
        block = payloads[:, offset : offset + 4]
        differs = np.any(block != block[0], axis=1)
        if differs.any():
            raise NotColumnarError(
                f"a string or sequence length changes at message {int(np.flatnonzero(differs)[0])}"
            )
    return Columns(layout, payloads, log_time_ns)
