"""Checks that keep corrupted data out of a dataset: each either refuses the stream (IngestError naming the
file and the stream) or returns a warning that ingest states in reports/metrics/ingest.json.

What is refused and what is only stated (the choice is tested by tests/test_corruption_corpus.py):

| class | refused | stated (warning) |
|---|---|---|
| a value beyond float32 (the dataset's dtype) | yes | |
| a forward step longer than `ingest.clock_jump_s` (and 10 periods) in a stream with one clock | yes | |
| more than MAX_FRAMES_PER_EPISODE frames in one episode | yes | |
| a native rate below fps / MAX_INTERPOLATION or above MAX_RATE_HZ (time unit wrong) | yes | |
| speeds beyond a manipulator's (degrees declared as radians, mm as m) | yes | |
| positions that never leave a few mm of the origin (metres declared as mm) | yes | |
| angles that never leave ±2π degrees (radians declared as degrees?) | | yes |
| declared radians beyond two turns (degrees declared as radians, or a motor-side angle) | | yes |
| unit `1` (not declared) for a feature with a physical unit | | yes |
| a lone sample far off both neighbours (an unchecked bag's byte flip) | yes | |
| time going backwards in the file's order, log time included | yes (stream.check_stream, readers) | |
| a Motive take with fewer rows than its header's frame count | | yes (a take cut at a row) |
| a row cut inside (no final newline), cells like `1_000`, zero rows | yes (readers) | |

After these, `pipeline.sources.plausibility` checks each channel against its own physical bounds (the rig's
joint limits by name, a declared `plausible_range`, default force and torque ranges, single-sample jumps at
any position, the first and last samples included) and refuses or masks what it finds (`ingest.implausible`).

The bounds come from the physics of the rigs flexid is for, not from one recording: no servo motor turns
faster than 10,000 rpm (1,047 rad/s, motor side), no manipulator's tip or tracked body moves faster than
20 m/s, a logger runs below 50 kHz, and interpolating more than 20 frames between two samples is inventing
data rather than resampling it.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources import units
from pipeline.sources.stream import Stream

FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_FRAMES_PER_EPISODE = 1_000_000  # 2.8 h at 100 fps: beyond it, a clock jump rather than a recording
MAX_RATE_HZ = 50_000.0
MAX_INTERPOLATION = 20  # frames between two samples
MAX_SPEED = {"rad": 1047.0, "m": 20.0}  # per second: 10,000 rpm; a thrown ball
MAX_PLAIN_TURNS = 2  # declared radians beyond two turns: stated (degrees as radians, or a motor-side angle)
MIN_POSITION_SPAN_M = 0.01  # a tracked or computed position that never leaves a centimetre of the origin
SPIKE_FACTOR = 20.0  # a lone sample this many times the stream's 99th-percentile step off both neighbours
SPIKE_FLOOR = {"rad": 0.05, "m": 0.01}  # and at least this far (encoder and tracker noise stay far below)
# features whose physical quantity DESIGN.md fixes (observation.<stream> of other names are free)
# (joint positions: rad for a revolute joint, m for a prismatic one)
FEATURE_UNITS = {
    # a command is what the controller was told: a position (rad, m) for a position loop, or a force, torque,
    # voltage, current or rate where the actuator takes that (a pump's voltage, a shaker's force)
    "action": ("rad", "m", "N", "N·m", "V", "A", "W", "Pa", "m/s", "rad/s", "m/s^2"),
    "observation.state": ("rad", "m"),
    "observation.link_angle": ("rad",),
    "observation.tip_position": ("m",),
    "observation.strain": ("strain",),
    "observation.force": ("N",),
    "observation.torque": ("N·m",),
    "observation.delay": ("s",),
}


def _where(stream: Stream) -> str:
    return f"{stream.label} ({stream.feature})"


def check_float32(stream: Stream) -> None:
    """Values are stored as float32: one beyond its range would be written as inf."""
    v = stream.values
    if v.size == 0:
        return
    over = np.abs(v) > FLOAT32_MAX
    if over.any():
        i, k = (int(x) for x in np.argwhere(over)[0])
        raise IngestError(
            f"{_where(stream)}: sample {i} (t = {stream.time_s[i]:.6f} s), channel {stream.names[k] if k < len(stream.names) else k}: "
            f"{v[i, k]:.4g} is beyond float32 (±{FLOAT32_MAX:.3g}), the dataset's type: a corrupt value"
        )


def check_one_clock(stream: Stream, clock_jump_s: float) -> None:
    """A stream with a single clock cannot tell a gap from a clock jump; a long step forward is refused."""
    if stream.second_clock_s is not None or len(stream.time_s) < 2:
        return
    dt = np.diff(stream.time_s)
    limit = max(clock_jump_s, 10 * float(np.median(dt)))  # as for two clocks (stream.check_stream)
    long = dt > limit
    if long.any():
        i = int(np.flatnonzero(long)[0]) + 1
        raise IngestError(
            f"{_where(stream)}: time jumps forward by {dt[i - 1]:.6g} s at sample {i} (t = {stream.time_s[i - 1]:.6f} "
            f"→ {stream.time_s[i]:.6f} s); with one clock a jump cannot be told from a pause longer than "
            f"{limit:.3g} s (ingest.clock_jump_s, or 10 sample periods): split the recording into episodes, or "
            "raise ingest.clock_jump_s"
        )


def check_rate(stream: Stream, fps: float) -> None:
    """The native rate says whether the time unit is right (ms read as s, s scaled as ms)."""
    rate = stream.native_rate_hz
    if not np.isfinite(rate):
        return
    if rate > MAX_RATE_HZ:
        raise IngestError(
            f"{_where(stream)}: {rate:.4g} samples per second is faster than any logger here (> {MAX_RATE_HZ:g} Hz); "
            "is the time column in seconds while time_scale scales it as milliseconds?"
        )
    if rate * MAX_INTERPOLATION < fps:
        raise IngestError(
            f"{_where(stream)}: {rate:.4g} samples per second against {fps} frames per second (over "
            f"{MAX_INTERPOLATION} frames invented between samples); is the time in milliseconds "
            "(time_scale: 0.001)? Otherwise lower ingest.fps"
        )


def _steps(stream: Stream) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample changes and their speeds, within the stream's contiguous stretches only."""
    t, v = stream.time_s, stream.values
    dv = np.diff(v, axis=0)
    dt = np.diff(t)[:, None]
    return dv, np.abs(dv) / dt


def check_speed(stream: Stream) -> None:
    """Speeds beyond a manipulator's: a wrong declared unit (degrees as rad, mm as m), or garbage."""
    limit = MAX_SPEED.get(stream.unit)
    if limit is None or len(stream.time_s) < 3:
        return
    _, speed = _steps(stream)
    # the 99th percentile: a lone glitch is check_spikes' business; a wrong unit moves every sample
    typical = np.percentile(speed, 99, axis=0)
    worst = int(np.argmax(typical))
    if typical[worst] > limit:
        hint = {"rad": "degrees or encoder counts", "m": "millimetres"}[stream.unit]
        raise IngestError(
            f"{_where(stream)}: channel {stream.names[worst] if worst < len(stream.names) else worst} moves at "
            f"{typical[worst]:.4g} {stream.unit}/s (99th percentile), beyond any manipulator ({limit:g} {stream.unit}/s); "
            f"are the values {hint}? Declare the source's unit in params.yaml (ingest.streams[].unit)"
        )


def check_spikes(stream: Stream) -> None:
    """A lone sample far off both of its neighbours, which agree with each other: a flipped byte in a log
    without checksums (ROS 1 bags, CSV), not a motion: no joint or tracked body goes and comes back in one
    sample. A step (a command jump) changes once and stays, and is not a spike."""
    floor = SPIKE_FLOOR.get(stream.unit)
    v = stream.values
    if floor is None or len(v) < 5:
        return
    a = v[1:-1] - v[:-2]  # into sample i
    b = v[2:] - v[1:-1]  # out of sample i
    through = np.abs(v[2:] - v[:-2])
    size = np.minimum(np.abs(a), np.abs(b))
    typical = np.percentile(np.abs(np.diff(v, axis=0)), 99, axis=0)
    threshold = np.maximum(SPIKE_FACTOR * typical, floor)
    spike = (np.sign(a) != np.sign(b)) & (size > threshold) & (through < 0.25 * size)
    if spike.any():
        i, k = (int(x) for x in np.argwhere(spike)[0])
        n = int(spike.any(axis=1).sum())
        raise IngestError(
            f"{_where(stream)}: sample {i + 1} (t = {stream.time_s[i + 1]:.6f} s), channel "
            f"{stream.names[k] if k < len(stream.names) else k} jumps by {a[i, k]:+.4g} {stream.unit} and back "
            f"({b[i, k]:+.4g}) while its neighbours agree; {n} such sample(s): corrupt data (a flipped byte?), "
            f"not motion (this stream's steps are within {typical[k]:.3g} {stream.unit} 99 % of the time)"
        )


def check_magnitude(stream: Stream, declared_unit: str) -> list[str]:
    """Lower bounds: values too small for their unit. Returns the warnings to state."""
    warnings = []
    v = stream.values
    if v.size == 0:
        return warnings
    if stream.unit == "m" and stream.feature == "observation.tip_position":
        peak = float(np.max(np.abs(v)))
        if peak < MIN_POSITION_SPAN_M:
            raise IngestError(
                f"{_where(stream)}: positions never leave {peak:.3g} m of the origin; a manipulator's tip is "
                "further out: are they metres declared (or labelled by the take's header) as millimetres?"
            )
    if declared_unit == "rad" and stream.unit == "rad":
        peak = float(np.max(np.abs(v)))
        if peak > MAX_PLAIN_TURNS * 2 * np.pi:
            warnings.append(
                f"angles up to {peak:.3g} rad ({peak / (2 * np.pi):.2g} turns): if these are degrees, declare "
                "unit: deg (a motor-side angle may turn this far: then this is only a note)"
            )
    if declared_unit == "deg" and stream.unit == "rad":
        peak_deg = float(np.degrees(np.max(np.abs(v))))
        if peak_deg < 2 * np.pi:
            warnings.append(
                f"declared in degrees but never beyond ±{peak_deg:.3g}°: if these are radians, declare unit: rad"
            )
    return warnings


def check_declared_unit(stream: Stream, declared_unit: str) -> list[str]:
    """A feature with a physical unit, mapped from a source whose unit was not declared."""
    expected = FEATURE_UNITS.get(stream.feature)
    if expected is None or stream.unit in expected:
        return []
    if stream.feature == "action" and stream.unit == "1" and declared_unit != "1":
        return []  # a command declared dimensionless (a duty cycle, a valve's opening in %): no forgotten unit
    if stream.unit == "1" and declared_unit == "1":
        return [
            f"no unit declared (unit '1'): stored as read, not converted to {' or '.join(expected)} and not "
            "checked; declare the source's unit in params.yaml (ingest.streams[].unit)"
        ]
    raise IngestError(
        f"{_where(stream)}: {stream.feature} holds {' or '.join(expected)}, but the stream's unit "
        f"{declared_unit!r} is {stream.unit}; map another feature name, or declare the right unit"
    )


def declared_si_unit(spec: StreamSpec, where: str) -> str | None:
    """The SI unit a stream's values will have, from its declaration alone (None where the file says it: a
    Motive take's length unit, a video). An unknown unit is refused here, before any file is read."""
    if spec.format in ("motive_csv", "video"):
        return None
    if spec.bridge is not None:
        return "strain"
    if spec.unit == "counts":
        return "rad"
    if spec.unit not in units.SCALE:
        raise IngestError(
            f"{where} ({spec.feature}): unknown unit {spec.unit!r}; use one of {sorted(units.SCALE)} "
            "(or counts with an encoder)"
        )
    return units.SCALE[spec.unit][0]


def check_declaration(spec: StreamSpec, where: str) -> None:
    """What a declaration allows to check without its data, before the first file is opened (a long log
    takes seconds to read; a wrong unit is known at once): the declared unit against the physical quantity
    the feature's name fixes (FEATURE_UNITS), as check_declared_unit does again on the data. `where`: the
    file it names."""
    si = declared_si_unit(spec, where)
    expected = FEATURE_UNITS.get(spec.feature)
    if si is None or expected is None or si in expected or si == "1":
        return
    raise IngestError(
        f"{where} ({spec.feature}): {spec.feature} holds {' or '.join(expected)}, but the declared unit "
        f"{spec.unit!r} is {si}; map another feature name (observation.<name>), or declare the right unit"
    )


def check_frames(episode: str, n_frames: int, fps: float) -> None:
    if n_frames > MAX_FRAMES_PER_EPISODE:
        raise IngestError(
            f"episode {episode}: {n_frames:,d} frames ({n_frames / fps / 3600:.1f} h at {fps} fps) is more than "
            f"{MAX_FRAMES_PER_EPISODE:,d}: a clock jump in one of its streams (or two recordings in one file)? "
            "Split the recording into episodes"
        )


def check_values(stream: Stream, declared_unit: str) -> list[str]:
    """Every check on a stream in SI units; returns the warnings to state."""
    check_float32(stream)
    warnings = check_declared_unit(stream, declared_unit)
    check_speed(stream)
    check_spikes(stream)
    warnings += check_magnitude(stream, declared_unit)
    return warnings
