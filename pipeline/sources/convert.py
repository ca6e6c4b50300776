"""A stream's values into SI units as its `ingest.streams[]` spec declares: the sensor's gain and zero
(`scale`, `offset`), then the declared unit (`pipeline.sources.units`), a strain-gauge bridge's volts to
strain, or encoder counts to link-side radians; then the channel selection and names, and the plausibility
checks that catch a wrong declared unit.

Beside `units.py` rather than in it: `units` converts arrays and knows nothing of streams or specs; this
applies a spec to a `Stream` (its names, its warnings, its clock offset), which is where the readers' output
meets params.yaml.
"""

from __future__ import annotations

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources import checks, units
from pipeline.sources.stream import Stream
from pipeline.sources.video import VideoStream


def stream_to_si(stream: Stream, spec: StreamSpec) -> Stream:
    """Convert a stream's values into SI units as its spec declares, and check they are plausible."""
    where = f"{stream.label} ({spec.feature})"
    if isinstance(stream, VideoStream):
        return stream
    # scale and offset first: `unit` is the unit of scale·raw + offset (a sensor's gain and zero)
    raw = (
        stream.values * spec.scale + spec.offset if (spec.scale, spec.offset) != (1.0, 0.0) else stream.values
    )
    if spec.bridge is not None:
        volts, _ = units.to_si(raw, stream.unit, where)
        values, unit = (
            units.bridge_to_strain(
                volts, spec.bridge.gauge_factor, spec.bridge.excitation_v, spec.bridge.active_arms
            ),
            "strain",
        )
    elif stream.unit == "counts":
        values = units.counts_to_rad(
            raw, spec.encoder.pulses_per_rev, spec.encoder.gear_ratio, spec.encoder.quadrature
        )
        unit = "rad"
    else:
        values, unit = units.to_si(raw, stream.unit, where)
    units.check_plausible(values, unit, where)
    if spec.select is not None and spec.format != "mat":
        if max(spec.select) >= values.shape[1]:
            raise IngestError(f"{where}: select {spec.select} but the field has {values.shape[1]} channels")
        values = values[:, spec.select]
        stream.names = (
            [stream.names[i] for i in spec.select] if len(stream.names) > max(spec.select) else stream.names
        )
    if len(stream.names) != values.shape[1]:
        stream.names = [f"{spec.feature}[{i}]" for i in range(values.shape[1])]
    stream.values, stream.unit = values, unit
    stream.warnings.extend(checks.check_values(stream, spec.unit))
    if spec.names is not None:
        if len(spec.names) != values.shape[1]:
            raise IngestError(f"{where}: {len(spec.names)} names given for {values.shape[1]} channels")
        stream.names = list(spec.names)
    if len(stream.names) != values.shape[1]:
        stream.names = [f"{spec.feature}[{i}]" for i in range(values.shape[1])]
    stream.values, stream.unit = values, unit
    stream.clock_offset_s = spec.clock_offset_s
    return stream
