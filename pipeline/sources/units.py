"""Unit conversions into SI, declared per stream in params.yaml, and plausibility checks that catch a
wrong declared unit (degrees declared as radians, millimetres as metres)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.errors import IngestError

# unit as declared -> (SI unit, factor)
SCALE = {
    "rad": ("rad", 1.0),
    "deg": ("rad", math.pi / 180.0),
    "m": ("m", 1.0),
    "mm": ("m", 1e-3),
    "cm": ("m", 1e-2),
    "N": ("N", 1.0),
    "N·m": ("N·m", 1.0),
    "Nm": ("N·m", 1.0),
    "strain": ("strain", 1.0),
    "microstrain": ("strain", 1e-6),
    "s": ("s", 1.0),
    "m/s": ("m/s", 1.0),
    "m/s^2": ("m/s^2", 1.0),
    "rad/s": ("rad/s", 1.0),
    "deg/s": ("rad/s", math.pi / 180.0),
    "1": ("1", 1.0),
    # a duty cycle or a valve's opening, the commonest command of a process: stored as a fraction
    "%": ("1", 1e-2),
    # plain electrical quantities (a motor's voltage and current, a DAQ channel); a strain-gauge bridge's
    # volts become strain only with the stream's `bridge` settings
    "V": ("V", 1.0),
    "mV": ("V", 1e-3),
    "µV": ("V", 1e-6),
    "uV": ("V", 1e-6),
    "kV": ("V", 1e3),
    "A": ("A", 1.0),
    "mA": ("A", 1e-3),
    "µA": ("A", 1e-6),
    "uA": ("A", 1e-6),
    "W": ("W", 1.0),
    "kW": ("W", 1e3),
    "ohm": ("ohm", 1.0),
    "Hz": ("Hz", 1.0),
    "kN": ("N", 1e3),
    "kPa": ("Pa", 1e3),
    "Pa": ("Pa", 1.0),
    "bar": ("Pa", 1e5),
    "g": ("kg", 1e-3),
    "kg": ("kg", 1.0),
    "ms": ("s", 1e-3),
    "mm/s": ("m/s", 1e-3),
    "rpm": ("rad/s", 2 * math.pi / 60.0),
}
# beyond these magnitudes a value cannot be in the SI unit it claims (a joint does not turn 160 times)
PLAUSIBLE = {"rad": 1000.0, "m": 100.0, "strain": 0.1}


def to_si(values: np.ndarray, unit: str, where: str) -> tuple[np.ndarray, str]:
    if unit not in SCALE:
        raise IngestError(
            f"{where}: unknown unit {unit!r}; use one of {sorted(SCALE)} (or counts with an encoder)"
        )
    si, factor = SCALE[unit]
    return values * factor, si


def counts_to_rad(
    counts: np.ndarray, pulses_per_rev: int, gear_ratio: float, quadrature: int = 1
) -> np.ndarray:
    """Encoder counts on the motor shaft to link-side radians: one output revolution is ppr·quad·N counts."""
    return counts * (2 * math.pi / (pulses_per_rev * quadrature * gear_ratio))


def bridge_to_strain(
    volts: np.ndarray, gauge_factor: float, excitation_v: float, arms: int = 1
) -> np.ndarray:
    """Bridge output to strain for a bridge with `arms` active gauges (1 = quarter bridge): ε = 4V/(n·GF·Vex)."""
    return 4.0 * volts / (arms * gauge_factor * excitation_v)


def check_plausible(values: np.ndarray, si_unit: str, where: str) -> None:
    limit = PLAUSIBLE.get(si_unit)
    if limit is None or values.size == 0:
        return
    peak = float(np.max(np.abs(values)))
    if peak > limit:
        hint = {"rad": "degrees or encoder counts", "m": "millimetres", "strain": "volts or microstrain"}[
            si_unit
        ]
        raise IngestError(
            f"{where}: values up to {peak:.4g} are not plausible in {si_unit}; are they {hint}? "
            "Declare the unit of the source in params.yaml (ingest.streams[].unit)"
        )
