"""`simulate` (params.yaml): the simulated rig's sensors, circle, excitations and solver."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from pipeline.params.base import (
    MAX_SIMULATION_STEPS,
    Duration,
    NonNegative,
    PerJoint,
    Positive,
    Rate,
    Settle,
    Strict,
    all_positive,
)
from pipeline.params.rig import SimRigParams


class SensorParams(Strict):
    command_rate_hz: Rate = 100.0
    encoder_rate_hz: Rate = 100.0
    encoder_pulses_per_rev: Annotated[int, Field(ge=1, le=10**9)] = 1000
    strain_rate_hz: Rate = 500.0
    gauge_factor: Positive = 2.1
    bridge_excitation_v: Positive = 2.0
    strain_noise: NonNegative = 2e-6
    gauge_position_from_root_m: NonNegative = 0.03
    tracker_rate_hz: Annotated[float, Field(gt=0, le=2000)] = 120.0  # motion capture runs at up to ~1 kHz
    tracker_clock_offset_s: float = 0.0137
    tracker_noise_m: NonNegative = 1e-4
    tracker_dropouts_per_s: Annotated[float, Field(ge=0, le=100)] = 0.1
    tracker_dropout_duration_s: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.05, 0.25]
    start_time_unix_s: NonNegative = 1767268800.0  # 2026-01-01T12:00:00Z: where the rig's clock starts

    @field_validator("tracker_dropout_duration_s")
    @classmethod
    def _ordered(cls, value: list[float]) -> list[float]:
        if not 0 < value[0] <= value[1]:
            raise ValueError(f"needs 0 < min <= max, got {value}")
        return value


class CircleParams(Strict):
    """The seed's circle: radius 0.15 m, centre (Y, Z) = (0, 0.80) m, in the vertical plane x = plane_x_m."""

    radius_m: Positive = 0.15
    centre_yz_m: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.80]
    plane_x_m: Positive = 0.45
    period_s: Annotated[float, Field(gt=0, le=600)] = 5.0
    revolutions: Annotated[float, Field(gt=0, le=100)] = 2.0
    settle_s: Settle = 1.0
    ramp_s: Settle = 0.5


class ExcitationParams(Strict):
    """Identification episodes: joint motions around the circle's centre pose."""

    count: Annotated[int, Field(ge=0, le=100)] = 9
    kind: Literal["smooth_random", "multisine"] = "smooth_random"
    duration_s: Duration = 10.0
    bandwidth_hz: Annotated[float, Field(gt=0, le=100)] = 1.0
    amplitude_rad: PerJoint = [0.3, 0.2, 0.3]
    settle_s: Settle = 1.0

    _positive = field_validator("amplitude_rad")(all_positive)


class SimulateParams(Strict):
    step_s: Annotated[float, Field(ge=1e-5, le=0.01)] = 0.002
    # the dynamic solve's Newton tolerance (relative and absolute): the solve's main cost knob, measured by
    # `flexid bench simulate` (1e-4: about a quarter less wall time, the tip within ~1e-7 m)
    newton_tolerance: Annotated[float, Field(gt=0, le=1e-2)] = 1e-6
    # the gravity equilibrium's (relative; absolute 1e-2 of it): a single solve, so its cost is nothing,
    # but a looser one moves the whole episode's tip by microseconds (1e-5: 2.9 µm)
    static_newton_tolerance: Annotated[float, Field(gt=0, le=1e-2)] = 1e-6
    # a pure transport delay applied to each joint's command inside the rig, seconds
    joint_delay_s: PerJoint = [0.0, 0.0, 0.0]
    # "sane": the values below; "seed_table1": the seed's Table 1 as printed (link 1 radius 0.5 mm,
    # drive springs 23, 1.6e-4 and 0.71e-4 N·m/rad), which is not physical and is refused
    rig_preset: Literal["sane", "seed_table1"] = "sane"
    rig: SimRigParams
    sensors: SensorParams = SensorParams()
    circle: CircleParams = CircleParams()
    excitation: ExcitationParams = ExcitationParams()

    @field_validator("joint_delay_s")
    @classmethod
    def _delays(cls, value: list[float]) -> list[float]:
        if any(not 0 <= v <= 2.0 for v in value):
            raise ValueError(f"each delay must be within [0, 2] s, got {value}")
        return value

    @model_validator(mode="after")
    def _rates(self) -> SimulateParams:
        fastest = max(self.sensors.strain_rate_hz, self.sensors.encoder_rate_hz, self.sensors.command_rate_hz)
        if fastest * self.step_s > 1.0 + 1e-9:
            raise ValueError(
                f"step_s={self.step_s} is longer than the fastest sensor period (1/{fastest} s); "
                "lower simulate.step_s or the sensor rates"
            )
        circle = self.circle
        rig_s = 2 * (circle.settle_s + circle.ramp_s) + circle.period_s * circle.revolutions
        rig_s += self.excitation.count * (self.excitation.duration_s + 2 * self.excitation.settle_s)
        steps = rig_s / self.step_s
        if steps > MAX_SIMULATION_STEPS:
            raise ValueError(
                f"about {rig_s:.0f} s of rig time at step_s={self.step_s} is {steps:.3g} solver steps (the default "
                f"is ~3e4, about a minute); more than {MAX_SIMULATION_STEPS:.0e} steps cannot run in bounded "
                "time: shorten the episodes, fewer excitations, or a longer step"
            )
        return self
