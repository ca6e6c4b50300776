"""Plain CSV logs (encoders, strain-gauge amplifiers, DAQ exports) and MATLAB .mat logs (dSPACE/Simulink
rigs log this way), both with an explicit column/field mapping."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources.stream import Stream, parse_number, require_file


def _times(spec: StreamSpec, column: np.ndarray | None, n: int) -> np.ndarray:
    if spec.rate_hz is not None and column is None:
        return np.arange(n) / spec.rate_hz
    return np.asarray(column, dtype=float).ravel() * spec.time_scale


LAST_ROW_EVIDENCE = 50  # rows above the last whose decimals say how the logger writes a column


def _decimals(cell: str) -> int | None:
    """Digits after the decimal point of a plain decimal cell (None for other spellings: 1e-05, nan)."""
    mantissa = cell.strip().lstrip("+-")
    if not mantissa or any(c in mantissa for c in "eEnNiI"):
        return None
    return len(mantissa.split(".", 1)[1]) if "." in mantissa else 0


def check_last_row(path: Path, header: list[str], data: list[list[str]], index: list[int]) -> None:
    """A file cut inside its last cell (`-0.123456` cut to `-0.`, then a newline added, or not) still
    parses; a logger writes every row of a column with the same number of decimals, so a last cell with
    fewer than every row above it in that column is the cut. A complete last row is accepted whether or not
    the file ends with a newline (many exporters write none)."""
    if len(data) < 3:
        return
    above = data[-1 - LAST_ROW_EVIDENCE : -1]
    for i in index:
        written = {_decimals(row[i]) for row in above if i < len(row)}
        if len(written) != 1 or None in written or i >= len(data[-1]):
            continue  # no fixed format to compare with
        (usual,) = written
        last = _decimals(data[-1][i])
        if last is not None and last < usual:
            raise IngestError(
                f"{path}: row {len(data) + 1} (the last), column {header[i]!r}: {data[-1][i].strip()!r} has "
                f"{last} decimal(s) where every row above has {usual}: the file was cut inside its last row "
                "(truncated copy or recording?)"
            )


def _text_rows(path: Path, delimiter: str) -> list[list[str]]:
    """The non-empty rows of a text table, split at `delimiter` (`whitespace`: at runs of spaces and tabs,
    as MATLAB's `load -ascii` and numpy's `loadtxt` read DaISy and benchmark files; CRLF endings included)."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            if delimiter == "whitespace":
                return [line.split() for line in handle if line.strip()]
            return [r for r in csv.reader(handle, delimiter=delimiter) if r]
    except (UnicodeDecodeError, csv.Error) as error:
        raise IngestError(f"{path}: not a text table: {error}") from None


def check_columns(spec: StreamSpec, path: Path) -> None:
    """The columns a text-table stream names are in the file's header row (or its `column_names`): read
    from the first line alone, so that a missing column is refused before any file's rows are read."""
    if spec.header:
        with open(path, newline="", encoding="utf-8-sig", errors="replace") as handle:
            first = next((line for line in handle if line.strip()), "")
        header = [h.strip() for h in _split(first, spec.delimiter)]
    else:
        header = list(spec.column_names)
    wanted = [*([spec.time] if spec.rate_hz is None else []), *(spec.columns or [])]
    missing = [c for c in wanted if c not in header]
    if not missing:
        return
    if spec.header and len(header) == 1:
        raise IngestError(
            f"{path}: the header row is one cell ({header[0][:60]!r}): not {spec.delimiter!r}-separated? Set "
            "ingest.streams[].delimiter (`whitespace`, `;`, a tab; `flexid ingest --inspect` tells)"
        )
    named_by = "the header has" if spec.header else "column_names gives"
    raise IngestError(f"{path}: column(s) {missing} not found; {named_by} {header}")


def _split(line: str, delimiter: str) -> list[str]:
    if delimiter == "whitespace":
        return line.split()
    return next(csv.reader([line.rstrip("\r\n")], delimiter=delimiter), [])


def read_csv(spec: StreamSpec, path: Path) -> list[Stream]:
    """A text table: comma-separated with a header row by default; any one-character delimiter or runs of
    whitespace (`delimiter`), and files without a header row whose columns `column_names` names (`header:
    false`). Every cell is parsed strictly (`parse_number`): a logger writes no `1_000`."""
    require_file(path)
    rows = _text_rows(path, spec.delimiter)
    if spec.header:
        if len(rows) < 2:
            raise IngestError(f"{path}: no data rows under the header")
        header, data, first_row = [h.strip() for h in rows[0]], rows[1:], 2
    else:
        if not rows:
            raise IngestError(f"{path}: no data rows")
        header, data, first_row = list(spec.column_names), rows, 1
        if len(rows[0]) != len(header):
            raise IngestError(
                f"{path}: column_names gives {len(header)} names but row 1 has {len(rows[0])} cells "
                f"(delimiter {spec.delimiter!r}; `flexid ingest --inspect {path}` shows the layout)"
            )
    wanted = list(spec.columns or [])
    use_time = spec.rate_hz is None
    if use_time:
        wanted = [spec.time, *wanted]
    check_columns(spec, path)
    index = [header.index(c) for c in wanted]
    if data and len(data[-1]) == len(header):
        check_last_row(path, header, data, index)
    table = np.empty((len(data), len(index)))
    for offset, row in enumerate(data):
        number = first_row + offset
        if len(row) != len(header):
            raise IngestError(
                f"{path}: row {number} has {len(row)} cells, the header {len(header)} (truncated file?)"
            )
        for j, i in enumerate(index):
            cell = row[i].strip()
            try:
                table[offset, j] = parse_number(cell) if cell else np.nan
            except ValueError:
                raise IngestError(
                    f"{path}: row {number}, column {header[i]!r}: {cell!r} is not a number"
                    + (" (a header row? set header: true)" if not spec.header and offset == 0 else "")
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


def _variables(path: Path) -> dict[str, tuple[str, list[str] | None]]:
    """A `.mat` file's variables: name → (MATLAB class, a struct's field names or None), from each variable's
    header alone (the data is skipped, not read; a compressed struct's first bytes are inflated for its field
    names). `scipy.io.whosmat` would also work out each shape, which fails on some files that `loadmat`
    reads (the KUKA recordings: a `TypeError` in `shape_from_header`), so the v5 headers are walked here the
    way whosmat walks them, without the shapes."""
    import scipy.io
    from scipy.io.matlab import _mio5, matfile_version

    with open(path, "rb") as handle:
        major, _ = matfile_version(handle)
        if major == 2:
            raise NotImplementedError("HDF5")
        if major == 0:  # MATLAB v4: whosmat handles it (v4 has no structs)
            return {name: (kind, None) for name, _, kind in scipy.io.whosmat(str(path))}
        size = os.fstat(handle.fileno()).st_size
        handle.seek(126)
        byte_order = "<" if handle.read(2) == b"IM" else ">"
        handle.seek(0)
        reader = _mio5.MatFile5Reader(handle)
        reader.initialize_read()
        reader.read_file_header()
        variables = {}
        while not reader.end_of_stream():
            start = handle.tell()
            header, next_position = reader.read_var_header()
            name = (header.name or b"").decode("latin1") or "__function_workspace__"
            kind = "logical" if header.is_logical else _mio5.mclass_info.get(header.mclass, "unknown")
            if next_position > size:  # the last variable cut short: loadmat would fail on it
                raise ValueError(f"variable {name!r} ends at byte {next_position}, past the file's {size}")
            fields = None
            if kind == "struct" and not name.startswith("__"):
                handle.seek(start)
                fields = _struct_field_names(handle, byte_order, next_position - start)
            variables[name] = (kind, fields)
            handle.seek(next_position)
    return variables


MI_INT8, MI_INT32, MI_MATRIX, MI_COMPRESSED = (
    1,
    5,
    14,
    15,
)  # MATLAB v5 data types (MAT-File Format, table 1-1)


def _struct_field_names(handle, byte_order: str, element_bytes: int) -> list[str] | None:
    """The field names of the v5 struct whose data element starts at the handle's position, read from the
    element's header (MAT-File Format, "Structure MAT-File Data Element": array flags, dimensions, name,
    field name length, field names), inflating only the first bytes of a compressed element. None when the
    layout is not the documented one (the read then checks the fields)."""
    import struct
    import zlib

    raw = handle.read(8)
    mdtype, nbytes = struct.unpack(byte_order + "II", raw)
    if mdtype == MI_COMPRESSED:
        inflate = zlib.decompressobj()
        left = min(nbytes, element_bytes - 8)
        data = bytearray()

        def need(count: int) -> bool:
            nonlocal left
            while len(data) < count and (left > 0 or inflate.unconsumed_tail):
                chunk = inflate.unconsumed_tail or handle.read(min(left, 65536))
                if not inflate.unconsumed_tail:
                    left -= len(chunk)
                data.extend(inflate.decompress(chunk, max(count - len(data), 4096)))
            return len(data) >= count
    else:
        data = bytearray(raw)
        handle_start = handle.tell()

        def need(count: int) -> bool:
            if len(data) < count:
                handle.seek(handle_start + len(data) - 8)
                data.extend(handle.read(count - len(data)))
            return len(data) >= count

    def element(offset: int) -> tuple[int, bytes, int] | None:
        """(data type, data, the next element's offset) of the element at `offset`."""
        if not need(offset + 8):
            return None
        first, second = struct.unpack(byte_order + "II", bytes(data[offset : offset + 8]))
        if first >> 16:  # small data element: type and size in one word, the data in the next 4 bytes
            kind, count = first & 0xFFFF, first >> 16
            return kind, bytes(data[offset + 4 : offset + 4 + count]), offset + 8
        end = offset + 8 + second
        if not need(end):
            return None
        return first, bytes(data[offset + 8 : end]), offset + 8 + (second + 7) // 8 * 8

    try:
        if not need(8) or struct.unpack(byte_order + "I", bytes(data[:4]))[0] != MI_MATRIX:
            return None  # (the matrix's own tag: its data is the whole variable, never read here)
        offset = 8  # the matrix's sub-elements: flags, dimensions, name, field name length, field names
        parts = []
        for _ in range(5):
            found = element(offset)
            if found is None:
                return None
            parts.append(found)
            offset = found[2]
        (_, length_bytes, _), (names_type, names, _) = parts[3], parts[4]
        (length,) = struct.unpack(byte_order + "i", length_bytes[:4])
        if names_type != MI_INT8 or length <= 0:
            return None
        cells = [names[i : i + length] for i in range(0, len(names), length)]
        return [cell.split(b"\0", 1)[0].decode("latin1") for cell in cells]
    except (struct.error, zlib.error):
        return None


def check_fields(spec: StreamSpec, path: Path) -> None:
    """The variables a `.mat` stream names (its `field`, and its `time` without `rate_hz`) are in the file,
    and a struct's field under them (`rec.q`'s `q`), from the file's variable headers alone (no data read),
    so that a wrong name in the last episode's file is refused before any file is read whole. Deeper fields
    (`rec.a.q`'s `q`) need the struct's data: they are checked when it is read."""
    try:
        variables = _variables(path)
    except NotImplementedError:
        raise IngestError(f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with -v7") from None
    except Exception as error:  # damaged files: the same message as the read's
        raise IngestError(
            f"{path}: not a readable MATLAB file (truncated or corrupt?): {type(error).__name__}: {error}"
        ) from None
    keys = {"field": spec.field, **({"time": spec.time} if spec.rate_hz is None else {})}
    for key, dotted in keys.items():
        top, *inner = dotted.split(".")
        if top not in variables:
            have = ", ".join(
                f"{n} ({kind})" for n, (kind, _) in sorted(variables.items()) if not n.startswith("__")
            )
            raise IngestError(
                f"{path}: {key} {dotted!r}: variable {top!r} not found; the file has {have or 'no variables'}"
                f" (`flexid ingest --inspect {path}` lists the fields inside each struct)"
            )
        fields = variables[top][1]
        if inner and fields is not None and inner[0] not in fields:
            raise IngestError(
                f"{path}: {key} {dotted!r}: field {top + '.' + inner[0]!r} not found; {top} has {fields}"
            )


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


SMALL_FIELD_ELEMENTS = 8  # `--inspect` of a .mat shows fields up to this size with their values


def _time_axis(array: np.ndarray) -> tuple[int, float] | None:
    """(samples, rate in Hz) when `array` looks like a time field: 1-D, increasing, nearly uniform steps."""
    if array.ndim != 1 or len(array) <= SMALL_FIELD_ELEMENTS or array.dtype.kind not in "fiu":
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
        value = _small_value(array)
        lines.append(f"  {name:<40} {array.dtype!s:<10} {array.shape!s:<12} {value or hint}".rstrip())
    return lines


def _small_value(array: np.ndarray) -> str:
    """The value of a scalar or a short field (a gear ratio, a gain, a channel count, a name), which a
    mapping needs as `scale` or `encoder` keys: a field is worth showing whole when it has a few elements."""
    if array.size == 0 or array.size > SMALL_FIELD_ELEMENTS or array.dtype.kind not in "fiubUS":
        return ""
    if array.dtype.kind in "US":
        return f"= {str(array.item() if array.ndim == 0 else array.tolist())!r}"
    shown = [f"{v:.10g}" for v in np.asarray(array, dtype=float).ravel()]
    return f"= {shown[0]}" if array.size == 1 else f"= [{', '.join(shown)}]"


def _sniff_delimiter(line: str) -> str:
    """The delimiter of a text table's first line: `,` or `;` where present; a tab where it separates clean
    cells; else runs of whitespace (DaISy pads its columns with spaces and ends each row with a tab)."""
    line = line.rstrip("\r\n")
    counts = {d: line.count(d) for d in (",", ";")}
    best = max(counts, key=counts.get)
    if counts[best]:
        return best
    cells = line.split("\t")
    if len(cells) > 1 and all(c and c == c.strip() for c in cells):
        return "\t"
    return "whitespace"


def _is_numeric(row: list[str]) -> bool:
    try:
        for cell in row:
            if cell.strip():
                parse_number(cell.strip())
    except ValueError:
        return False
    return any(cell.strip() for cell in row)


def inspect_csv(path: Path) -> list[str]:
    """A text table's layout: its delimiter and whether its first row is a header (sniffed), the columns
    with their range, and which column looks like a time (increasing, uniform steps, with its rate). What it
    says is what `ingest.streams[]` needs: `delimiter`, `header`, `column_names`, `columns`, `time`/`rate_hz`."""
    require_file(path)
    with open(path, encoding="utf-8-sig", errors="replace") as handle:
        first = next((line for line in handle if line.strip()), "")
    if not first:
        raise IngestError(f"{path}: empty file")
    delimiter = _sniff_delimiter(first)
    rows = _text_rows(path, delimiter)
    header = not _is_numeric(rows[0])
    names = [h.strip() for h in rows[0]] if header else [f"column_{i + 1}" for i in range(len(rows[0]))]
    data = rows[1:] if header else rows
    width = len(names)
    shown = {"whitespace": "whitespace", ",": "comma", ";": "semicolon", "\t": "tab"}[delimiter]
    lines = [
        f"{path}: text table, {len(data)} rows × {width} columns, {shown}-separated, "
        + ("a header row" if header else "no header row")
    ]
    keys = [] if delimiter == "," else [f"delimiter: {delimiter if delimiter != chr(9) else chr(92) + 't'}"]
    if not header:
        keys += ["header: false", f"column_names: [{', '.join(names)}] (your names)"]
    if keys:
        lines.append("  ingest.streams[] keys for it: " + "; ".join(keys))
    columns: list[np.ndarray] = []
    for i in range(width):
        try:
            cells = [row[i].strip() for row in data if len(row) == width]
            columns.append(np.array([parse_number(c) if c else np.nan for c in cells], dtype=float))
        except ValueError:
            columns.append(np.array([]))
    times = {i: axis for i, c in enumerate(columns) if (axis := _time_axis(c)) is not None}
    for i, name in enumerate(names):
        column = columns[i]
        if column.size == 0:
            lines.append(f"  column {i}: {name} (not numeric)")
            continue
        finite = column[np.isfinite(column)]
        span = f"{finite.min():.6g} … {finite.max():.6g}" if finite.size else "no finite value"
        hint = ""
        if i in times:
            hint = f"; increasing, uniform steps: a time column? {times[i][1]:.6g} Hz if in seconds (time: {name})"
        lines.append(f"  column {i}: {name}: {span}{hint}")
    if not times:
        lines.append("  no time column (increasing, uniform steps): give rate_hz (sample k at k/rate_hz)")
    return lines
