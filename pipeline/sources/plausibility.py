"""Plausibility by class: each stream, in SI units and before it is resampled, checked against the physical
bounds of what it measures, per channel, from what the dataset knows (the unit, the feature, the channel's
name in the rig's joint limits, a declared `plausible_range`), not from the recording's own statistics alone.

Two kinds of evidence, two outcomes:

- **The whole stream is off** (most samples beyond a joint's limits, a tip travelling further than the arm
  reaches, speeds beyond the bound at the 90th percentile): the declared unit or the time scale is wrong
  (degrees declared as radians, millimetres as metres, a time column already in seconds given
  `time_scale: 0.01`). Always refused, naming the key to correct: nothing sensible can be masked.
- **Single samples are off** (a value beyond the range, a jump beyond the channel's speed bound at any
  position, the first and last samples included): a corrupt sample (a flipped bit, a logger's garbage).
  Refused by default (`ingest.implausible: refuse`: IngestError naming the file, the stream, the sample,
  the channel and the value); with `implausible: mask` each such sample is removed from the stream, stated
  as a warning, the frames it would have touched are marked invalid (`<feature>_valid`; the source's own gap
  between its neighbours, so resampling does not bridge it) and the mask (sample, time, channel, value,
  why) is written into the stream's entry of the dataset's meta/flexid.json. Never kept or dropped silently.

Bounds (each finding names the one it broke):

| quantity | range | speed (one step) |
|---|---|---|
| a joint named in `ingest.limits.joints` (default: `rig.joint_limits`) | its `position_rad` | its `speed_rad_s` |
| else a revolute joint of the URDF `ingest.limits.urdf` names | its `<limit lower upper>` | its `velocity` |
| another joint position (`action`, `observation.state`, `observation.link_angle` in rad) | | 50 rad/s |
| any other angle (a motor-side encoder) | | 1,047 rad/s (10,000 rpm) |
| the tip or a tracked body (m) | travel ≤ twice the arm's reach (`ingest.limits.reach_m`) | 20 m/s |
| force (N), torque (N·m) | `plausible_range`, default ±1e5 (10 t; a 300 kg payload's wrist torque is 3e3) | |

and, whatever the bounds, a single sample off a value its four neighbours hold bit for bit by more than
twelve of the channel's smallest steps (`held_spike_findings`: a low mantissa bit flipped where the arm
stands still, 2.4e-4 rad, far inside every bound; while it moves such a flip is below the recordings' own
lone departures, measured there), and, whatever the unit, a single stamp of a regularly sampled stream off
the midpoint of its neighbours by more than 3/4 of a period while they are two periods apart (a flipped bit
of a stamp; a lost message moves its neighbours apart instead). For the whole stream only, a joint position's acceleration at its 90th
percentile beyond 1,000 rad/s² (real arms stay below 15): a time axis compressed by a wrong `time_scale`
moves the acceleration by its square, where a slow heavy arm's speed (KUKA KR300: 0.4 rad/s, ×100 =
43 rad/s) can stay under a speed bound.

A spike is measured as the sample's distance from the line through its two neighbours (the motion cancels:
+0.04 rad on a joint moving at 0.94 rad/s is found), an end by its distance from the line through the next
two. The whole-stream speeds and accelerations use samples at most 100 Hz apart, so that a fast logger's
noise over its short step does not read as speed.

50 rad/s is above every manipulator joint we know of (fast SCARA axes reach 45 rad/s, hobby servos 6 rad/s);
a command (`action`) may step, so for it a jump counts only where it goes and comes back (a spike) or
where it is at the first or last sample (where no step can be told from a corrupt sample). A jump's bound
is speed·Δt plus five times the channel's noise (from the median absolute second difference, robust to the
jump itself), so a quantised encoder at 1 kHz does not trip it.
"""

from __future__ import annotations

import functools
import itertools
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import IngestParams, StreamSpec
from pipeline.params.rig import JointLimitParams
from pipeline.sources import units
from pipeline.sources.stream import Stream

JOINT_FEATURES = ("action", "observation.state", "observation.link_angle")
DEFAULT_JOINT_SPEED_RAD_S = 50.0
DEFAULT_SPEED = {"rad": 1047.0, "m": 20.0}  # per second: 10,000 rpm motor side; a thrown ball
DEFAULT_RANGE = {"N": 1e5, "N·m": 1e5}  # ± in SI: beyond any manipulator's force or joint torque
NOISE_SIGMAS = 5.0
WHOLE_STREAM_FRACTION = 0.01  # beyond a bound at more samples than this: a unit, not a corrupt sample
SPEED_PERCENTILE = 90  # a wrong unit or time scale moves every step; corrupt samples move a few
# a joint accelerating beyond this at the 90th percentile of its samples (real arms: KUKA KR300 5, TIAGo 1,
# SO-101 14 rad/s²)
DEFAULT_JOINT_ACCELERATION_RAD_S2 = 1000.0
WHOLE_STREAM_RATE_HZ = 100.0  # whole-stream speeds and accelerations from samples at most this often
# a stamp of a regularly sampled stream (its stamps within REGULAR_FRACTION of a period of the line through
# their neighbours, typically) off that line by more than STAMP_OFF_PERIODS, while its neighbours are two
# periods apart: a corrupt stamp (a flipped bit of a ROS 1 `nsec`), not a late or a missing message (those
# move a neighbour, or leave three periods between them)
REGULAR_FRACTION = 0.01
STAMP_OFF_PERIODS = 0.75
MIN_PRISMATIC_TRAVEL_M = 1e-3  # a prismatic command that never travels a millimetre: m declared as mm?


@dataclass(frozen=True)
class Bounds:
    """Per channel: the range [low, high], the speed bound (per second), and where each came from."""

    low: np.ndarray
    high: np.ndarray
    range_from: list[str]
    speed: np.ndarray
    speed_from: list[str]
    max_travel: float  # the largest span one channel may cover (inf: none known)
    commanded: bool  # a command may step: jumps count only as spikes or at the stream's ends


@dataclass(frozen=True)
class Finding:
    """One implausible sample: where it is, its value and the bound it broke."""

    sample: int
    time_s: float
    channel: str
    value: float
    reason: str

    def record(self) -> dict:
        return {
            "sample": self.sample,
            "time_s": round(self.time_s, 9),
            "channel": self.channel,
            "value": float(self.value),
            "reason": self.reason,
        }


@functools.lru_cache(maxsize=8)
def urdf_joint_limits(path: str) -> dict[str, JointLimitParams]:
    """The limits a URDF declares, by joint name: a revolute joint's <limit lower upper velocity> (rad,
    rad/s), a continuous joint's velocity alone (it has no range); prismatic and fixed joints are not
    angles and are left out. Read once per file."""
    try:
        root = ElementTree.parse(Path(path)).getroot()
    except (OSError, ElementTree.ParseError) as error:
        raise IngestError(f"{path}: not a readable URDF (ingest.limits.urdf): {error}") from None
    limits = {}
    for joint in root.iter("joint"):
        kind, name, limit = joint.get("type"), joint.get("name"), joint.find("limit")
        if kind not in ("revolute", "continuous") or name is None or limit is None:
            continue
        try:
            lower, upper = (
                float(limit.get(k)) if limit.get(k) is not None else None for k in ("lower", "upper")
            )
            velocity = float(limit.get("velocity")) if limit.get("velocity") is not None else None
        except ValueError:
            raise IngestError(f"{path}: joint {name!r}: a <limit> attribute is not a number") from None
        position = [lower, upper] if kind == "revolute" and lower is not None and upper is not None else None
        if position is not None and not lower < upper:
            position = None  # URDF writes lower = upper = 0 for "not given"
        limits[name] = JointLimitParams(position_rad=position, speed_rad_s=velocity if velocity else None)
    return limits


def bounds_for(stream: Stream, spec: StreamSpec, ingest: IngestParams) -> Bounds:
    """The bounds of each channel of `stream` (in SI units) from its unit, feature, name and the limits."""
    k = stream.values.shape[1]
    low, high = np.full(k, -np.inf), np.full(k, np.inf)
    speed = np.full(k, np.inf)
    range_from, speed_from = [""] * k, [""] * k
    limits = ingest.physical_limits
    joints = limits.joints if limits is not None else {}
    key = "ingest.limits.joints" if ingest.limits is not None else "rig.joint_limits"
    unit = stream.unit
    if spec.plausible_range is not None:
        (lo, hi), _ = units.to_si(np.asarray(spec.plausible_range, dtype=float), spec.unit, stream.label)
        low[:], high[:] = lo, hi
        range_from = ["ingest.streams[].plausible_range"] * k
    elif unit in DEFAULT_RANGE:
        low[:], high[:] = -DEFAULT_RANGE[unit], DEFAULT_RANGE[unit]
        range_from = [f"the default range of {unit} (declare plausible_range)"] * k
    if unit in DEFAULT_SPEED:
        joint_position = unit == "rad" and stream.feature in JOINT_FEATURES
        speed[:] = DEFAULT_JOINT_SPEED_RAD_S if joint_position else DEFAULT_SPEED[unit]
        speed_from = ["any manipulator's joint" if joint_position else f"the default bound of {unit}"] * k
    urdf = urdf_joint_limits(limits.urdf) if limits is not None and limits.urdf is not None else {}
    if unit == "rad":
        for c, name in enumerate(stream.names[:k]):
            limit = joints.get(name)
            where = (f"{key}.{name}.position_rad", f"{key}.{name}.speed_rad_s")
            if limit is None and name in urdf:
                limit = urdf[name]
                where = (f"{limits.urdf}: joint {name} lower/upper", f"{limits.urdf}: joint {name} velocity")
            if limit is None:
                continue
            if limit.position_rad is not None:
                low[c], high[c] = limit.position_rad
                range_from[c] = where[0]
            if limit.speed_rad_s is not None:
                speed[c] = limit.speed_rad_s
                speed_from[c] = where[1]
    reach = limits.reach_m if limits is not None else None
    max_travel = (
        2 * reach
        if (unit == "m" and reach is not None and stream.feature == "observation.tip_position")
        else np.inf
    )
    return Bounds(low, high, range_from, speed, speed_from, max_travel, stream.feature == "action")


def _channel(stream: Stream, c: int) -> str:
    return stream.names[c] if c < len(stream.names) else str(c)


def _where(stream: Stream) -> str:
    return f"{stream.label} ({stream.feature})"


def _time_hint(spec: StreamSpec) -> str:
    if spec.format in ("csv", "mat") and spec.time_scale != 1.0:
        return f", or is time_scale {spec.time_scale:g} wrong (a time column already in seconds?)"
    return ""


def check_whole_stream(stream: Stream, spec: StreamSpec, bounds: Bounds) -> list[str]:
    """Evidence that the declared unit or time scale is wrong: refused. Returns the warnings to state."""
    v, t, unit = stream.values, stream.time_s, stream.unit
    if v.size == 0:
        return []
    beyond = (v < bounds.low) | (v > bounds.high)
    fraction = beyond.mean(axis=0)
    worst = int(np.argmax(fraction))
    if fraction[worst] > WHOLE_STREAM_FRACTION:
        peak = float(np.max(np.abs(v[:, worst])))
        raise IngestError(
            f"{_where(stream)}: channel {_channel(stream, worst)}: {fraction[worst]:.0%} of the samples are "
            f"beyond [{bounds.low[worst]:.4g}, {bounds.high[worst]:.4g}] {unit} ({bounds.range_from[worst]}), "
            f"up to {peak:.4g} {unit}: is the declared unit {spec.unit!r} right (degrees as radians?)"
        )
    travel = np.ptp(v, axis=0)
    if np.any(travel > bounds.max_travel):
        c = int(np.argmax(travel))
        raise IngestError(
            f"{_where(stream)}: channel {_channel(stream, c)} travels {travel[c]:.4g} m, more than the arm's "
            f"workspace ({bounds.max_travel:.3g} m: twice the reach, ingest.limits.reach_m or the rig's links): "
            "millimetres declared (or "
            "labelled by the take's header) as metres?"
        )
    # speed and acceleration over samples at most WHOLE_STREAM_RATE_HZ apart: a fast logger's noise,
    # divided by its short step, would read as speed (1 kHz, σ = 2 mrad: 3 rad/s)
    stride = max(1, round(stream.native_rate_hz / WHOLE_STREAM_RATE_HZ))
    ts, vs = t[::stride], v[::stride]
    if len(ts) >= 3 and np.isfinite(bounds.speed).any():
        speed = np.abs(np.diff(vs, axis=0)) / np.diff(ts)[:, None]
        typical = np.percentile(speed, SPEED_PERCENTILE, axis=0)
        over = typical > bounds.speed
        if over.any():
            c = int(np.argmax(np.where(over, typical / bounds.speed, 0)))
            raise IngestError(
                f"{_where(stream)}: channel {_channel(stream, c)} moves at {typical[c]:.4g} {unit}/s "
                f"({SPEED_PERCENTILE}th percentile of its steps), beyond {bounds.speed[c]:.4g} {unit}/s "
                f"({bounds.speed_from[c]}): is the declared unit {spec.unit!r} right{_time_hint(spec)}?"
            )
    if unit == "rad" and stream.feature in JOINT_FEATURES and len(ts) >= 4:
        dt = np.diff(ts)
        acceleration = np.abs(np.diff(np.diff(vs, axis=0) / dt[:, None], axis=0)) / dt[1:, None]
        typical = np.percentile(acceleration, SPEED_PERCENTILE, axis=0)
        c = int(np.argmax(typical))
        if typical[c] > DEFAULT_JOINT_ACCELERATION_RAD_S2:
            raise IngestError(
                f"{_where(stream)}: channel {_channel(stream, c)} accelerates at {typical[c]:.4g} rad/s² "
                f"({SPEED_PERCENTILE}th percentile), beyond any manipulator's joint "
                f"({DEFAULT_JOINT_ACCELERATION_RAD_S2:g} rad/s²): is the declared unit {spec.unit!r} "
                f"right{_time_hint(spec)}?"
            )
    warnings = []
    if unit == "m" and stream.feature in JOINT_FEATURES and np.all(travel < MIN_PRISMATIC_TRAVEL_M):
        warnings.append(
            f"a prismatic position that never travels {MIN_PRISMATIC_TRAVEL_M * 1e3:g} mm (at most "
            f"{float(travel.max()) * 1e3:.3g} mm): if these are metres, declare unit: m"
        )
    return warnings


def _noise(v: np.ndarray) -> np.ndarray:
    """Per channel, the white-noise level from the median absolute deviation of the second differences
    (var(Δ²x) = 6σ² for white noise; the median ignores the few corrupt samples being looked for)."""
    if len(v) < 4:
        return np.zeros(v.shape[1])
    d2 = np.diff(v, n=2, axis=0)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return 1.4826 * mad / np.sqrt(6.0)


def sample_findings(stream: Stream, bounds: Bounds) -> list[Finding]:
    """Single implausible samples: beyond the range, or a jump beyond the speed bound (a spike anywhere, a
    jump at the first or last sample; any jump of a measured, not commanded, quantity)."""
    v, t = stream.values, stream.time_s
    findings: dict[tuple[int, int], Finding] = {}
    beyond = (v < bounds.low) | (v > bounds.high)
    for i, c in np.argwhere(beyond):
        findings[(int(i), int(c))] = Finding(
            int(i),
            float(t[i]),
            _channel(stream, int(c)),
            float(v[i, c]),
            f"beyond [{bounds.low[c]:.4g}, {bounds.high[c]:.4g}] {stream.unit} ({bounds.range_from[c]})",
        )
    if len(t) >= 3 and np.isfinite(bounds.speed).any():
        step = np.diff(v, axis=0)
        dt = np.diff(t)[:, None]
        noise = NOISE_SIGMAS * _noise(v)[None, :]
        # a sample's distance from the line through its neighbours (inside) or from the line through the next
        # two (the ends): the motion cancels, and getting there and back takes at least |e|/Δt
        inner = v[1:-1] - (v[:-2] * dt[1:] + v[2:] * dt[:-1]) / (dt[:-1] + dt[1:])
        through = np.abs(v[2:] - v[:-2])
        spike = (np.abs(inner) > bounds.speed * np.minimum(dt[:-1], dt[1:]) + noise) & (
            through < np.abs(inner)
        )
        first = v[0] - (v[1] - step[1] * dt[0] / dt[1])
        last = v[-1] - (v[-2] + step[-2] * dt[-1] / dt[-2])
        odd = np.zeros_like(v, dtype=bool)
        odd[1:-1] = spike
        # an end off the line through its next two, unless a spike there explains the line being off
        odd[0] = (np.abs(first) > bounds.speed * dt[0] + noise[0]) & ~odd[1]
        odd[-1] = (np.abs(last) > bounds.speed * dt[-1] + noise[0]) & ~odd[-2]
        if not bounds.commanded:  # a measurement cannot step: the sample after a jump beyond the bound,
            # unless the jump is into or out of a sample already found
            jump = np.abs(step) > bounds.speed * dt + noise
            odd[1:] |= jump & ~odd[:-1] & ~odd[1:]
        for i, c in np.argwhere(odd):
            i, c = int(i), int(c)
            j = i - 1 if i > 0 else 0  # the step into sample i (out of it for the first)
            findings.setdefault(
                (i, c),
                Finding(
                    i,
                    float(t[i]),
                    _channel(stream, c),
                    float(v[i, c]),
                    f"a step of {step[j, c]:+.4g} {stream.unit} in {np.diff(t)[j]:.4g} s, beyond "
                    f"{bounds.speed[c]:.4g} {stream.unit}/s ({bounds.speed_from[c]})",
                ),
            )
    return [findings[key] for key in sorted(findings)]


# a lone sample off the value its neighbours hold bit for bit by more than HELD_QUANTA of the channel's
# smallest non-zero step. Set from the clean recordings flexid reads (the rig's 12 episodes, KUKA KR300,
# TIAGo arm and wrist, Motive, SO-101): their largest such departure is 6 steps (TIAGo's measured joint
# positions), so twice that trips none of them
HELD_QUANTA = 12.0
LOCAL_MIN_SAMPLES = 8


def _quantum(v: np.ndarray, off: np.ndarray, departing: np.ndarray) -> np.ndarray:
    """Per channel, the smallest non-zero step between consecutive samples: an encoder's count (a toggle
    of a count or two is a legitimate lone sample), a float's resolution for a smooth signal. The steps
    into and out of the `departing` samples (off their held neighbours by `off`) count only where a
    departure of the same size recurs (an encoder toggling a count); a lone one could be the corrupt
    sample itself, in a channel that is otherwise constant. No step at all: the float resolution of the
    channel's values."""
    step = np.abs(np.diff(v, axis=0))
    step[departing[1:] | departing[:-1]] = 0
    smallest = np.where(step > 0, step, np.inf).min(axis=0)
    for c in range(v.shape[1]):
        sizes, counts = np.unique(np.abs(off[departing[:, c], c]), return_counts=True)
        if np.any(counts > 1):
            smallest[c] = min(smallest[c], float(sizes[counts > 1].min()))
    resolution = np.spacing(np.max(np.abs(v), axis=0))
    return np.where(np.isfinite(smallest), smallest, resolution)


def held_spike_findings(stream: Stream) -> list[Finding]:
    """Single samples off a held value, however small against the physical bounds (a flipped low mantissa
    bit: 2^-13 to 2^-12 of the value, 2.4e-4 rad on a 1.5 rad joint): its four neighbours bit-identical (two
    on each side; at an end the next or previous three; next to an end the one there and the two on the
    other side), the sample off them by more than HELD_QUANTA of the channel's smallest non-zero step. A
    held value (a stationary arm's controller repeating its position) has no noise: such a departure is
    corrupt. Two departures of the very same size in one channel read as an encoder's count, not as two
    flips (the quantum then is that size).

    Why only held stretches: a local test on a moving signal (the sample's distance from the cubic
    through its neighbours, x_i − (−x_{i−2} + 4x_{i−1} + 4x_{i+1} − x_{i+2})/6, against a robust scale
    (1.4826·MAD) of the same statistic over the stream) was measured on the same clean recordings: their
    own lone departures reach 45 (TIAGo's desired positions), 970 (the rig's torques), 1,040 (its
    set-points) and 1.9e12 (TIAGo's measured positions, whose moving residuals are mostly float rounding)
    times that scale. In absolute terms TIAGo's measured positions depart from that cubic by up to 3.9e-4
    to 1.5e-3 rad per joint while the arm moves (desired: 9.2e-4 rad), at or beyond what bit 40 moves a
    sample (3e-5 to 4.9e-4 rad): no threshold passes the clean recording and finds that flip there.
    """
    v, t = stream.values, stream.time_s
    n = len(v)
    if n < LOCAL_MIN_SAMPLES:
        return []
    held = np.zeros_like(v, dtype=bool)
    reference = np.zeros_like(v)
    held[2:-2] = (v[:-4] == v[1:-3]) & (v[1:-3] == v[3:-1]) & (v[3:-1] == v[4:])
    reference[2:-2] = v[1:-3]
    held[0] = (v[1] == v[2]) & (v[2] == v[3])
    held[-1] = (v[-2] == v[-3]) & (v[-3] == v[-4])
    held[1] = (v[0] == v[2]) & (v[2] == v[3])  # one neighbour before: it and the next two
    held[-2] = (v[-1] == v[-3]) & (v[-3] == v[-4])
    reference[0], reference[-1], reference[1], reference[-2] = v[1], v[-2], v[2], v[-3]
    off = v - reference
    floor = HELD_QUANTA * _quantum(v, off, held & (off != 0))
    odd = held & (np.abs(off) > floor) & (floor > 0)
    return [
        Finding(
            int(i),
            float(t[i]),
            _channel(stream, int(c)),
            float(v[i, c]),
            f"{off[i, c]:+.4g} {stream.unit} off the value {reference[i, c]:.17g} its neighbours hold bit for "
            f"bit, {abs(off[i, c]) / (floor[c] / HELD_QUANTA):.3g} times the channel's smallest step "
            f"({floor[c] / HELD_QUANTA:.3g} {stream.unit}; beyond {HELD_QUANTA:g}): a lone corrupt sample "
            "(a flipped bit?)",
        )
        for i, c in np.argwhere(odd)
    ]


def stamp_findings(stream: Stream) -> list[Finding]:
    """Single stamps off a regular stream's clock (the values are not looked at: any unit)."""
    t = stream.time_s
    if len(t) < 5:
        return []
    period = float(np.median(np.diff(t)))
    off = t[1:-1] - (t[:-2] + t[2:]) / 2
    if float(np.median(np.abs(off))) > REGULAR_FRACTION * period:
        return []  # irregular sampling (events, network probes): no clock to compare a stamp with
    regular_neighbours = np.abs((t[2:] - t[:-2]) - 2 * period) < 0.1 * period
    bad = np.flatnonzero((np.abs(off) > STAMP_OFF_PERIODS * period) & regular_neighbours) + 1
    return [
        Finding(
            int(i),
            float(t[i]),
            "(time)",
            float(t[i]),
            f"its stamp lies {off[i - 1]:+.4g} s off the midpoint of its neighbours, which are two periods "
            f"({period:.4g} s) apart: a corrupt stamp (a flipped bit?)",
        )
        for i in bad
    ]


def _merged(first: list[Finding], second: list[Finding]) -> list[Finding]:
    """The findings of both checks, one per sample and channel (the first check's where both found it)."""
    seen = {(f.sample, f.channel) for f in first}
    return first + [f for f in second if (f.sample, f.channel) not in seen]


def _value(finding: Finding, unit: str) -> str:
    return f"stamp {finding.value:.6f} s" if finding.channel == "(time)" else f"{finding.value:.6g} {unit}"


def _refusal(stream: Stream, found: list[Finding]) -> IngestError:
    first = found[0]
    return IngestError(
        f"{_where(stream)}: sample {first.sample} (t = {first.time_s:.6f} s), channel {first.channel}: "
        f"{_value(first, stream.unit)} is implausible: {first.reason}; {len(found)} such sample(s) "
        "(a corrupt sample? ingest.implausible: mask keeps the stream and marks them invalid)"
    )


def _masked(stream: Stream, found: list[Finding]) -> Stream:
    """The stream without the implausible samples, each removed sample a gap of the source's own (between
    its kept neighbours), so that resampling marks the frames around it invalid instead of bridging it."""
    drop = np.zeros(len(stream.time_s), dtype=bool)
    drop[[f.sample for f in found]] = True
    kept = np.flatnonzero(~drop)
    t = stream.time_s
    gaps = list(stream.gaps_s)
    for a, b in itertools.pairwise(kept):
        if b - a > 1:
            gaps.append((float(t[a]), float(t[b])))
    stream.time_s, stream.values = t[kept], stream.values[kept]
    if stream.second_clock_s is not None:
        stream.second_clock_s = stream.second_clock_s[kept]
    stream.gaps_s = sorted(gaps)
    return stream


def check(stream: Stream, spec: StreamSpec, ingest: IngestParams) -> tuple[Stream, list[dict]]:
    """Refuse a stream whose unit or time scale the evidence contradicts; refuse or mask its implausible
    samples (`ingest.implausible`). Returns the stream (its warnings updated, masked samples removed) and
    the mask: one record per removed sample, for the dataset's metadata."""
    if stream.values.size == 0:
        return stream, []
    bounds = bounds_for(stream, spec, ingest)
    if stream.unit != "1":  # a stream without a unit has no physical bounds; its stamps are still checked
        stream.warnings.extend(check_whole_stream(stream, spec, bounds))
    found = sorted(
        _merged(sample_findings(stream, bounds), held_spike_findings(stream) if stream.unit != "1" else [])
        + stamp_findings(stream),
        key=lambda f: (f.sample, f.channel),
    )
    if not found:
        return stream, []
    if ingest.implausible == "refuse":
        raise _refusal(stream, found)
    for f in found:
        stream.warnings.append(
            f"sample {f.sample} (t = {f.time_s:.6f} s), channel {f.channel}: {_value(f, stream.unit)} "
            f"masked as implausible: {f.reason}"
        )
    return _masked(stream, found), [f.record() for f in found]
