"""Field access into decoded ROS messages (rosbags' dataclasses and mcap-ros2's dynamic objects alike).

A field is a dotted path (`desired.positions`, `wrench.force`, `pose.position`). What it reaches becomes a
row of floats: a number, a numeric array, or a message whose fields are all numbers (a Vector3 gives x, y,
z). Channel names come from the message's own `name`/`joint_names` list when it has one of the right length.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.errors import IngestError
from pipeline.sources.stream import Stream


def _fields_of(obj: Any) -> list[str]:
    if hasattr(obj, "__dataclass_fields__"):
        return [f for f in obj.__dataclass_fields__ if not f.startswith("_")]
    slots = getattr(obj, "__slots__", None)
    if slots:
        return [s for s in slots if not s.startswith("_")]
    return [k for k in vars(obj) if not k.startswith("_")] if hasattr(obj, "__dict__") else []


def resolve(message: Any, path: str, where: str) -> Any:
    node = message
    for part in path.split("."):
        if not hasattr(node, part):
            raise IngestError(
                f"{where}: field {path!r} not found: {type(node).__name__} has {_fields_of(node)}"
            )
        node = getattr(node, part)
    return node


def to_row(value: Any, path: str, where: str) -> tuple[np.ndarray, list[str]]:
    if isinstance(value, int | float | np.number):
        return np.array([float(value)]), [path]
    if isinstance(value, np.ndarray | list | tuple):
        try:
            row = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise IngestError(
                f"{where}: field {path!r} holds {type(value).__name__} of non-numbers"
            ) from None
        if row.size == 0:
            raise IngestError(
                f"{where}: field {path!r} is empty in this message (the driver did not fill it)"
            )
        return row.ravel(), [f"{path}[{i}]" for i in range(row.size)]
    leaves = _fields_of(value)
    if leaves and all(isinstance(getattr(value, f), int | float | np.number) for f in leaves):
        return np.array([float(getattr(value, f)) for f in leaves]), [f"{path}.{f}" for f in leaves]
    raise IngestError(
        f"{where}: field {path!r} is a {type(value).__name__}, not numbers; pick one of {leaves}"
    )


def own_names(message: Any, width: int) -> list[str] | None:
    for attribute in ("name", "joint_names"):
        names = getattr(message, attribute, None)
        if isinstance(names, list | tuple) and len(names) == width and all(isinstance(n, str) for n in names):
            return list(names)
    return None


def header_time_s(message: Any) -> float | None:
    header = getattr(message, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    sec = getattr(stamp, "sec", getattr(stamp, "secs", None))
    nanosec = getattr(stamp, "nanosec", getattr(stamp, "nsecs", 0))
    return None if sec is None else float(sec) + float(nanosec) * 1e-9


def rows_to_arrays(rows: list[np.ndarray], where: str, path: str) -> np.ndarray:
    widths = {len(r) for r in rows}
    if len(widths) > 1:
        raise IngestError(f"{where}: field {path!r} changes width between messages ({sorted(widths)})")
    return np.vstack(rows) if rows else np.zeros((0, 0))


class TopicRows:
    """One field of one topic, gathered message by message with both clocks (header stamp and log time),
    then turned into a Stream: the part the ROS bag and MCAP readers share.

    A named array (JointState's `name`, a controller state's `joint_names`) is matched by name in every
    message, not by position: the first message's names fix the columns; a later message with the same
    names in another order is reordered to them, and one with other names (or none) is refused, naming the
    file, the topic and the message's index in the file's order and its log time."""

    def __init__(self, spec, where: str):
        self.spec, self.where = spec, where
        self.rows: list[np.ndarray] = []
        self.stamps: list[float | None] = []
        self.log_times: list[float] = []
        self.names: list[str] | None = None
        self.named = False  # the names are the message's own (so every message's are checked)
        self.block: tuple[np.ndarray, np.ndarray | None, np.ndarray] | None = None

    def add(self, message: Any, log_time_s: float) -> None:
        row, default_names = to_row(
            resolve(message, self.spec.field, self.where), self.spec.field, self.where
        )
        names = own_names(message, len(row))
        if self.names is None:
            self.names, self.named = names or default_names, names is not None
        elif self.named and names != self.names:
            row = self._by_name(row, names, log_time_s)
        self.rows.append(row)
        self.log_times.append(log_time_s)
        self.stamps.append(header_time_s(message) if self.spec.time == "header" else None)

    def _by_name(self, row: np.ndarray, names: list[str] | None, log_time_s: float) -> np.ndarray:
        """`row` in the first message's name order, or a refusal where its names are not the same set."""
        if names is not None and len(set(names)) == len(names) and set(names) == set(self.names):
            position = {name: i for i, name in enumerate(names)}
            return row[[position[name] for name in self.names]]
        raise IngestError(
            f"{self.where}: message {len(self.rows)} (in the file's order; log time {log_time_s:.6f} s) names "
            f"its {self.spec.field!r} values {names} where the first message named them {self.names}: "
            "a named array is matched by name, and these names are not the same set"
        )

    def add_columns(
        self, values: np.ndarray, names: list[str], stamps: np.ndarray | None, log_s: np.ndarray
    ) -> None:
        """All of the topic's messages at once (the columnar decoder's output, cdr.Columns), in place of add()."""
        self.block = (values, stamps, log_s)
        self.names, self.named = names, True

    def stream(self, path) -> Stream:
        if self.block is not None:
            values, stamps, log_s = self.block
        elif not self.rows:
            raise IngestError(f"{self.where}: the topic has no messages")
        else:
            log_s, values, stamps = np.array(self.log_times), None, None
        back = np.flatnonzero(np.diff(log_s) < 0)
        if back.size:
            i = int(back[0]) + 1
            raise IngestError(
                f"{self.where}: the log time goes backwards at message {i} (of {len(log_s)}, in the file's order): "
                f"{log_s[i]:.6f} s after {log_s[i - 1]:.6f} s; the recorder's clock was reset or the file is damaged"
            )
        if self.spec.time == "header":
            if self.block is None:
                if any(s is None for s in self.stamps):
                    raise IngestError(
                        f"{self.where}: messages have no header stamp; set time: log for this stream"
                    )
                stamps = np.array(self.stamps)
            time_s, second = stamps, log_s
        else:
            time_s, second = log_s, None
        if values is None:
            values = rows_to_arrays(self.rows, self.where, self.spec.field)
        label = f"{self.spec.topic}.{self.spec.field}"
        return Stream(
            self.spec.feature,
            str(path),
            label,
            time_s,
            values,
            self.names or [],
            self.spec.unit,
            second_clock_s=second,
        )
