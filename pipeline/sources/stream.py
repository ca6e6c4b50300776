"""A time series read from one source, and the checks every stream passes before it is resampled."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError


def require_file(path: Path, folder_ok: bool = False) -> None:
    """Refuse a missing or empty input before any reader library sees it (their own errors are obscure)."""
    if not (path.exists() if folder_ok else path.is_file()):
        raise IngestError(f"{path}: file not found")
    if path.is_file() and path.stat().st_size == 0:
        raise IngestError(f"{path}: empty file")


# a number as a logger writes it (NaN and inf spelt out pass here and are refused by check_stream, with the
# sample named); Python's float() also takes `1_000` and ` 1 `, which no logger writes
_NUMBER = re.compile(
    r"[-+]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?|nan|NaN|NAN|inf|Inf|INF|infinity|Infinity)"
)


def parse_number(cell: str) -> float:
    """A text cell as a float, stricter than float(): raises ValueError for anything but a plain decimal number
    or a spelt-out NaN/inf (`1_000`, `0x10`, `1e`, ` 1` are refused)."""
    if _NUMBER.fullmatch(cell) is None:
        raise ValueError(cell)
    return float(cell)


def require_complete_text(path: Path) -> None:
    """A text log cut inside its last row ends without a newline: `-0.123` cut to `-0.` still parses."""
    with open(path, "rb") as handle:
        handle.seek(0, 2)
        if handle.tell() == 0:
            return
        handle.seek(-1, 2)
        last = handle.read(1)
    if last not in (b"\n", b"\r"):
        raise IngestError(
            f"{path}: the last row does not end with a newline: the file was cut inside it (truncated "
            "copy or recording?); if the row is complete, add the newline"
        )


@dataclass
class Stream:
    """One stream of samples: times (n,) in seconds on the source's clock, values (n, k) in SI units.

    `gaps_s` are intervals the source itself marks as missing (occluded tracker frames), which resampling
    must not bridge whatever their length. `second_clock_s`, where a source has one (a ROS message's log
    time beside its header stamp, a tracker's frame counter beside its time column), lets a clock jump be
    told apart from a gap.
    """

    feature: str
    source: str
    field: str
    time_s: np.ndarray
    values: np.ndarray
    names: list[str]
    unit: str
    clock_offset_s: float = 0.0
    gaps_s: list[tuple[float, float]] = field(default_factory=list)
    second_clock_s: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # stated in ingest.json (pipeline.sources.checks)
    asset: str = ""  # what the source calls the thing measured, where that matters: Motive's "Marker"

    @property
    def label(self) -> str:
        return f"{self.source} [{self.field}]"

    @property
    def native_rate_hz(self) -> float:
        if len(self.time_s) < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.time_s)))

    def shifted(self) -> np.ndarray:
        """Times on the episode clock: the source's clock plus its declared offset."""
        return self.time_s + self.clock_offset_s


def within(stream: Stream, start_s: float, end_s: float) -> Stream:
    """The samples of `stream` whose own time is in [start_s, end_s), for a source without a time index (CSV,
    Motive CSV, .mat, video), read whole and then cut to one segment of a long recording. The source's own
    gaps are kept where they touch the window; a video's frames are cut with their times."""
    keep = (stream.time_s >= start_s) & (stream.time_s < end_s)
    changes = {
        "time_s": stream.time_s[keep],
        "values": stream.values[keep],
        "second_clock_s": None if stream.second_clock_s is None else stream.second_clock_s[keep],
        "gaps_s": [(a, b) for a, b in stream.gaps_s if b >= start_s and a < end_s],
        "notes": list(stream.notes),
        "warnings": list(stream.warnings),
    }
    if getattr(stream, "frames", None) is not None:
        changes["frames"] = stream.frames[keep]
    return dataclasses.replace(stream, **changes)


def check_stream(stream: Stream, clock_jump_s: float = 0.5) -> None:
    """Refuse empty streams, NaNs, time going backwards, duplicated timestamps and clock jumps."""
    t, v = stream.time_s, stream.values
    where = stream.label
    if len(t) == 0:
        raise IngestError(f"{where}: no samples (empty stream)")
    if v.ndim != 2 or len(v) != len(t):
        raise IngestError(f"{where}: {len(t)} timestamps but values of shape {v.shape}")
    if not np.all(np.isfinite(t)):
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise IngestError(f"{where}: timestamp {bad} is not a number")
    bad_rows = ~np.all(np.isfinite(v), axis=1)
    if bad_rows.any():
        i = int(np.flatnonzero(bad_rows)[0])
        raise IngestError(
            f"{where}: {int(bad_rows.sum())} sample(s) with NaN or infinite values, the first at sample {i} "
            f"(t = {t[i]:.6f} s, channels {[n for n, ok in zip(stream.names, np.isfinite(v[i]), strict=True) if not ok]})"
        )
    if len(t) < 2:
        raise IngestError(f"{where}: a single sample is not a time series")
    dt = np.diff(t)
    if np.any(dt < 0):
        i = int(np.flatnonzero(dt < 0)[0]) + 1
        raise IngestError(f"{where}: time goes backwards at sample {i}: {t[i]:.6f} s after {t[i - 1]:.6f} s")
    if np.any(dt == 0):
        i = int(np.flatnonzero(dt == 0)[0]) + 1
        raise IngestError(f"{where}: duplicated timestamp {t[i]:.6f} s at samples {i - 1} and {i}")
    if stream.second_clock_s is not None:
        drift = np.diff(t - stream.second_clock_s)
        jump = np.abs(drift) > max(clock_jump_s, 10 * float(np.median(dt)))
        if jump.any():
            i = int(np.flatnonzero(jump)[0]) + 1
            raise IngestError(
                f"{where}: clock jump at sample {i}: the time stamps jump by {dt[i - 1]:+.6f} s while the "
                f"source's second clock advances {np.diff(stream.second_clock_s)[i - 1]:+.6f} s"
            )
