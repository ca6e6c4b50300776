"""OptiTrack Motive CSV exports (format 1.2x): the key/value metadata row, the multi-row header (asset type,
name, ID, quantity, axis), rigid bodies and markers, blank cells for occlusion, and the take's length unit."""

from __future__ import annotations

import csv
import datetime as dt
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources.stream import Stream, parse_number, require_complete_text, require_file

HEADER_ROWS = 7
LENGTH_UNITS = {"Meters": ("m", 1.0), "Centimeters": ("cm", 1e-2), "Millimeters": ("mm", 1e-3)}
FIELDS = {
    "position": ("Position", ["X", "Y", "Z"]),
    "rotation": ("Rotation", ["X", "Y", "Z", "W"]),
    "mean_marker_error": ("Mean Marker Error", [""]),
}


@dataclass
class MotiveTake:
    path: Path
    metadata: dict[str, str]
    types: list[str]
    names: list[str]
    quantities: list[str]
    axes: list[str]
    rows: list[list[str]]

    @property
    def rate_hz(self) -> float:
        for key in ("Export Frame Rate", "Capture Frame Rate"):
            if key in self.metadata:
                try:
                    return float(self.metadata[key])
                except ValueError:
                    raise IngestError(
                        f"{self.path}: metadata {key} = {self.metadata[key]!r} is not a number"
                    ) from None
        raise IngestError(f"{self.path}: metadata has no Export Frame Rate")

    def assets(self) -> dict[str, str]:
        return {name: kind for kind, name in zip(self.types[2:], self.names[2:], strict=False) if name}


def parse_capture_start(text: str, path: Path) -> float:
    """'2019-09-18 04.30.02.695 PM' as seconds since the epoch (Motive writes local time; taken as UTC)."""
    for pattern in ("%Y-%m-%d %I.%M.%S.%f %p", "%Y-%m-%d %H.%M.%S.%f"):
        try:
            return dt.datetime.strptime(text, pattern).replace(tzinfo=dt.UTC).timestamp()
        except ValueError:
            continue
    raise IngestError(f"{path}: Capture Start Time {text!r} is not in Motive's format")


def load(path: Path) -> MotiveTake:
    require_file(path)
    require_complete_text(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            rows = list(csv.reader(handle))
    except (UnicodeDecodeError, csv.Error) as error:
        raise IngestError(f"{path}: not a text CSV file: {error}") from None
    if len(rows) < HEADER_ROWS or not rows[0] or rows[0][0] != "Format Version":
        raise IngestError(
            f"{path}: not a Motive CSV export (row 1 must start with 'Format Version', and 7 header rows)"
        )
    first = rows[0]
    metadata = {first[i]: first[i + 1] for i in range(0, len(first) - 1, 2)}
    types, names, ids, quantities, axes = rows[2], rows[3], rows[4], rows[5], rows[6]
    if len(types) < 2 or types[1] != "Type" or names[1] != "Name" or axes[:2] != ["Frame", "Time (Seconds)"]:
        raise IngestError(
            f"{path}: header rows 3-7 are not Motive's (Type, Name, ID, quantity, 'Frame, Time (Seconds), ...')"
        )
    del ids
    width = len(axes)
    # a blank line holds no frame (an exporter's or an editor's, mid-file or at the end): skipped; the frame
    # counter and the header's frame count still tell a missing frame
    data = [row for row in rows[HEADER_ROWS:] if row]
    for number, row in enumerate(data, start=HEADER_ROWS + 1):
        if len(row) != width:
            raise IngestError(
                f"{path}: row {number} has {len(row)} cells, the header {width} (truncated file?)"
            )
    return MotiveTake(path, metadata, types, names, quantities, axes, data)


def read(spec: StreamSpec, path: Path) -> list[Stream]:
    take = load(path)
    assets = take.assets()
    if spec.rigid_body not in assets:
        raise IngestError(f"{path}: asset {spec.rigid_body!r} not in the take; it has {sorted(assets)}")
    if spec.field not in FIELDS:
        raise IngestError(f"{path}: field {spec.field!r} is not one of {sorted(FIELDS)}")
    quantity, axis_names = FIELDS[spec.field]
    columns = []
    for axis in axis_names:
        match = [
            i
            for i in range(2, len(take.axes))
            if take.names[i] == spec.rigid_body and take.quantities[i] == quantity and take.axes[i] == axis
        ]
        if not match:
            raise IngestError(
                f"{path}: {spec.rigid_body} has no {quantity} {axis or ''} column".replace("  ", " ")
            )
        columns.append(match[0])
    unit = "1"
    factor = 1.0
    if spec.field == "position" or spec.field == "mean_marker_error":
        declared = take.metadata.get("Length Units", "Meters")
        if declared not in LENGTH_UNITS:
            raise IngestError(f"{path}: Length Units {declared!r} is not one of {sorted(LENGTH_UNITS)}")
        file_unit, factor = LENGTH_UNITS[declared]
        if spec.unit not in ("1", file_unit):
            raise IngestError(
                f"{path}: params declare unit {spec.unit!r} for {spec.feature} but the take says Length Units "
                f"{declared}; remove the unit or correct it"
            )
        unit = "m"
    if spec.field == "rotation" and take.metadata.get("Rotation Type", "Quaternion") != "Quaternion":
        raise IngestError(f"{path}: Rotation Type is {take.metadata['Rotation Type']!r}; export quaternions")

    frames, times, values, blank = [], [], [], []
    for number, row in enumerate(take.rows, start=HEADER_ROWS + 1):
        try:
            if not row[0].isdigit():
                raise ValueError(row[0])
            frames.append(int(row[0]))
            times.append(parse_number(row[1]))
        except ValueError:
            raise IngestError(
                f"{path}: row {number}: frame {row[0]!r} / time {row[1]!r} are not numbers"
            ) from None
        cells = [row[c] for c in columns]
        if any(c == "" for c in cells):
            blank.append(True)
            values.append([np.nan] * len(cells))
            continue
        try:
            values.append([parse_number(c) for c in cells])
        except ValueError:
            raise IngestError(f"{path}: row {number}: a {quantity} cell is not a number: {cells}") from None
        blank.append(False)
    if not frames:
        raise IngestError(f"{path}: the take has no frames")
    frame = np.array(frames, dtype=float)
    time_s = np.array(times)
    occluded = np.array(blank)
    if occluded.all():
        raise IngestError(f"{path}: {spec.rigid_body} is occluded in every frame")
    origin = (
        parse_capture_start(take.metadata.get("Capture Start Time", ""), path)
        if spec.time_origin == "capture_start"
        else 0.0
    )
    rate = take.rate_hz
    keep = ~occluded
    # the gaps the tracker itself reports: between the visible frames around each occluded run
    visible_t = time_s[keep] + origin
    gaps = []
    index_visible = np.flatnonzero(keep)
    for a, b in itertools.pairwise(index_visible):
        if b - a > 1:
            gaps.append((float(time_s[a] + origin), float(time_s[b] + origin)))
    stream = Stream(
        spec.feature,
        str(path),
        f"{spec.rigid_body}.{spec.field}",
        visible_t,
        np.array(values)[keep] * factor,
        spec.names or [f"{spec.rigid_body}.{a.lower() or spec.field}" for a in axis_names],
        unit,
        gaps_s=gaps,
        second_clock_s=frame[keep] / rate + origin,
    )
    stream.asset = assets[spec.rigid_body]
    stream.notes.append(f"{int(occluded.sum())} occluded frame(s) of {len(frames)}")
    stream.warnings.extend(_frame_count(take, frame))
    return [stream]


def _frame_count(take: MotiveTake, frame: np.ndarray) -> list[str]:
    """The header's exported frame count against the rows: more rows than it says is a damaged file; fewer is
    a take cut at a row boundary (or an export of a range), stated, since the rows that are there are whole."""
    key = next((k for k in ("Total Exported Frames", "Total Frames in Take") if k in take.metadata), None)
    if key is None:
        return []
    try:
        declared = int(take.metadata[key])
    except ValueError:
        raise IngestError(
            f"{take.path}: metadata {key} = {take.metadata[key]!r} is not a whole number"
        ) from None
    rows = len(take.rows)
    if rows > declared:
        raise IngestError(
            f"{take.path}: {rows} frame rows but the header's {key} is {declared}: a damaged file"
        )
    if rows < declared:
        return [
            f"{rows} frame rows of the {declared} the header's {key} declares ({100 * rows / declared:.1f} %): a truncated file or an exported range"
        ]
    return []


def inspect(path: Path) -> list[str]:
    take = load(path)
    times = [float(r[1]) for r in take.rows if r[1]]
    lines = [
        f"{path}: Motive CSV export, format {take.metadata.get('Format Version', '?')}, take "
        f"{take.metadata.get('Take Name', '?')!r}, {len(take.rows)} frames at {take.rate_hz:g} Hz, "
        f"time {min(times):.3f}–{max(times):.3f} s, length unit {take.metadata.get('Length Units', '?')}, "
        f"rotation {take.metadata.get('Rotation Type', '?')}, capture start {take.metadata.get('Capture Start Time', '?')}"
    ]
    for name, kind in take.assets().items():
        columns = [i for i in range(2, len(take.axes)) if take.names[i] == name]
        blank = sum(1 for r in take.rows if any(r[i] == "" for i in columns))
        quantities = sorted({take.quantities[i] for i in columns})
        lines.append(
            f"  {kind:<12} {name:<24} {len(columns)} columns ({', '.join(quantities)}), {blank} frames with blanks"
        )
    return lines
