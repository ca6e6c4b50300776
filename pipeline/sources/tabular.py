"""Plain CSV logs (encoders, strain-gauge amplifiers, DAQ exports) and MATLAB .mat logs (dSPACE/Simulink
rigs log this way), both with an explicit column/field mapping."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources.stream import Stream, parse_number, require_complete_text, require_file


def _times(spec: StreamSpec, column: np.ndarray | None, n: int) -> np.ndarray:
    if spec.rate_hz is not None and column is None:
        return np.arange(n) / spec.rate_hz
    return np.asarray(column, dtype=float).ravel() * spec.time_scale


def read_csv(spec: StreamSpec, path: Path) -> list[Stream]:
    require_file(path)
    require_complete_text(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            rows = [r for r in csv.reader(handle) if r]
    except (UnicodeDecodeError, csv.Error) as error:
        raise IngestError(f"{path}: not a text CSV file: {error}") from None
    if len(rows) < 2:
        raise IngestError(f"{path}: no data rows under the header")
    header = [h.strip() for h in rows[0]]
    wanted = list(spec.columns or [])
    use_time = spec.rate_hz is None
    if use_time:
        wanted = [spec.time, *wanted]
    missing = [c for c in wanted if c not in header]
    if missing:
        raise IngestError(f"{path}: column(s) {missing} not found; the header has {header}")
    index = [header.index(c) for c in wanted]
    table = np.empty((len(rows) - 1, len(index)))
    for number, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise IngestError(
                f"{path}: row {number} has {len(row)} cells, the header {len(header)} (truncated file?)"
            )
        for j, i in enumerate(index):
            cell = row[i].strip()
            try:
                table[number - 2, j] = parse_number(cell) if cell else np.nan
            except ValueError:
                raise IngestError(
                    f"{path}: row {number}, column {header[i]!r}: {cell!r} is not a number"
                ) from None
    time_s = _times(spec, table[:, 0] if use_time else None, len(table))
    values = table[:, 1:] if use_time else table
    return [
        Stream(
            spec.feature,
            str(path),
            ",".join(spec.columns or []),
            time_s,
            values,
            spec.names or list(spec.columns or []),
            spec.unit,
        )
    ]


def _load_mat(path: Path) -> dict:
    import scipy.io

    require_file(path)
    try:
        return scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except NotImplementedError:
        raise IngestError(f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with -v7") from None
    except Exception as error:  # scipy raises ValueError/TypeError/MatReadError on damaged files
        raise IngestError(
            f"{path}: not a readable MATLAB file (truncated or corrupt?): {type(error).__name__}: {error}"
        ) from None


def _field(mat: dict, dotted: str, path: Path) -> np.ndarray:
    parts = dotted.split(".")
    if parts[0] not in mat:
        raise IngestError(
            f"{path}: field {parts[0]!r} not found; the file has {sorted(k for k in mat if not k.startswith('__'))}"
        )
    node = mat[parts[0]]
    for depth, part in enumerate(parts[1:], start=1):
        names = getattr(node, "_fieldnames", None)
        if names is None or part not in names:
            raise IngestError(
                f"{path}: field {'.'.join(parts[: depth + 1])!r} not found; {'.'.join(parts[:depth])} has {names}"
            )
        node = getattr(node, part)
    array = np.asarray(node)
    if array.dtype.kind not in "fiub":
        raise IngestError(f"{path}: field {dotted!r} holds {array.dtype}, not numbers")
    return array.astype(float)


def read_mat(spec: StreamSpec, path: Path) -> list[Stream]:
    mat = _load_mat(path)
    values = _field(mat, spec.field, path)
    if values.ndim == 1:
        values = values[:, None]
    if spec.transpose:
        values = values.T
    if values.ndim != 2:
        raise IngestError(
            f"{path}: field {spec.field!r} has shape {values.shape}; expected samples × channels"
        )
    if spec.select is not None:
        if max(spec.select) >= values.shape[1]:
            raise IngestError(
                f"{path}: select {spec.select} but {spec.field!r} has {values.shape[1]} channels"
            )
        values = values[:, spec.select]
    column = None if spec.rate_hz is not None else _field(mat, spec.time, path)
    time_s = _times(spec, column, len(values))
    if len(time_s) != len(values):
        raise IngestError(
            f"{path}: {spec.time!r} has {len(time_s)} samples but {spec.field!r} {len(values)}; set transpose: true if "
            "the field is stored channels × samples"
        )
    names = spec.names or [f"{spec.field}[{i}]" for i in range(values.shape[1])]
    return [Stream(spec.feature, str(path), spec.field, time_s, values, names, spec.unit)]


def _time_axis(array: np.ndarray) -> tuple[int, float] | None:
    """(samples, rate in Hz) when `array` looks like a time field: 1-D, increasing, nearly uniform steps."""
    if array.ndim != 1 or len(array) < 3 or array.dtype.kind not in "fiu":
        return None
    step = np.diff(array.astype(float))
    if not np.all(step > 0):
        return None
    median = float(np.median(step))
    if np.max(np.abs(step - median)) > 0.05 * median:
        return None
    return len(array), 1.0 / median


def _orientation(shape: tuple[int, ...], samples: int | None) -> str:
    if len(shape) != 2:
        return ""
    rows, cols = shape
    if samples is not None and rows == samples and cols != samples:
        return f"samples × channels ({cols} channels)"
    if samples is not None and cols == samples and rows != samples:
        return f"channels × samples ({rows} channels): transpose: true"
    if samples is None and rows != cols:
        if rows > cols:
            return f"samples × channels? ({cols} channels; no time field, the longer side taken as time)"
        return f"channels × samples? ({rows} channels): transpose: true (no time field; the longer side)"
    return ""


def inspect_mat(path: Path) -> list[str]:
    """Every field with its dtype and shape; the time fields found, with their sample rate; and each 2-D
    field's orientation against them (samples × channels, or channels × samples needing `transpose`)."""
    mat = _load_mat(path)
    fields: list[tuple[str, np.ndarray]] = []

    def walk(node, name):
        names = getattr(node, "_fieldnames", None)
        if names is not None:
            for f in names:
                walk(getattr(node, f), f"{name}.{f}")
            return
        fields.append((name, np.asarray(node)))

    for key in sorted(k for k in mat if not k.startswith("__")):
        walk(mat[key], key)
    times = {name: axis for name, array in fields if (axis := _time_axis(array)) is not None}
    # the time field: one named like a time whose length most 2-D fields share, else any increasing one
    lengths = [n for _, a in fields if a.ndim == 2 for n in a.shape]
    # integer steps are a sample counter (rec.time_disc: 0, 1, 2, ...), not seconds: listed, never chosen
    counters = sorted(n for n, a in fields if n in times and a.dtype.kind in "iu")
    seconds = [n for n in times if n not in counters]
    # the time field: one named like a time whose length most 2-D fields share, else any increasing one
    lengths = [n for _, a in fields if a.ndim == 2 for n in a.shape]
    ranked = sorted(seconds, key=lambda n: ("time" not in n.lower(), -lengths.count(times[n][0]), n))
    samples = times[ranked[0]][0] if ranked else (times[counters[0]][0] if counters else None)
    lines = [f"{path}: MATLAB file"]
    for name in ranked:
        n, rate = times[name]
        lines.append(
            f"  time field {name}: {n} samples, {rate:.6g} Hz if in seconds (time: {name}; else time_scale)"
        )
    for name in counters:
        lines.append(
            f"  counter field {name}: {times[name][0]} samples (a sample index, not seconds: rate_hz)"
        )
    if not times:
        lines.append("  no time field (1-D, increasing, uniform steps): give rate_hz")
    for name, array in fields:
        hint = _orientation(array.shape, samples) if array.dtype.kind in "fiub" else ""
        lines.append(f"  {name:<40} {array.dtype!s:<10} {array.shape!s:<12} {hint}".rstrip())
    return lines


def inspect_csv(path: Path) -> list[str]:
    require_file(path)
    with open(path, newline="", encoding="utf-8-sig") as handle:
        rows = [r for r in csv.reader(handle) if r]
    if not rows:
        raise IngestError(f"{path}: empty file")
    return [
        f"{path}: CSV, {len(rows) - 1} rows",
        *[f"  column {i}: {name}" for i, name in enumerate(rows[0])],
    ]
