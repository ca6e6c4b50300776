"""`teleop` (params.yaml): the simulated iiwa behind a network channel; the task and regime names that
teleop, fit_delay and finetune share."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from pipeline.params.base import MAX_TELEOP_RIG_S, Positive, Strict

TraceName = Literal["003", "005", "006", "010", "023", "036"]
# one name per concept: the teleoperation tasks and the network regimes, as teleop, fit_delay and finetune know them
TeleopTask = Literal["hold", "contour", "press_turn"]
SyntheticRegime = Literal["constant", "variable", "burst"]
Regime = Literal["constant", "variable", "burst", "trace"]
TELEOP_TASKS: tuple[str, ...] = TeleopTask.__args__  # every task, in this order (the default)
REGIMES: tuple[str, ...] = Regime.__args__  # every regime, in this order (the default)


class TeleopParams(Strict):
    """The simulated iiwa 7 R800 behind a network channel (seed 000), and the channel itself."""

    repo_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")] = "flexid/teleop"
    fps: Annotated[int, Field(ge=1, le=500)] = 100  # encoders at 100 Hz, as in the seed
    tasks: Annotated[list[TeleopTask], Field(min_length=1)] = list(TELEOP_TASKS)
    regimes: Annotated[list[Regime], Field(min_length=1)] = list(REGIMES)
    episodes_per_case: Annotated[int, Field(ge=1, le=1000)] = 3
    duration_s: Annotated[float, Field(gt=1.0, le=600)] = 6.6
    loss: Annotated[float, Field(ge=0, lt=1)] = 0.01  # packet loss probability, each way
    randomise: Annotated[float, Field(ge=0, le=0.5)] = 0.1  # mass, inertia and friction ± this fraction
    # the two ends' clocks: offset uniform in ±clock_offset_s, drift uniform in ±clock_drift_ppm, each end
    clock_offset_s: Annotated[float, Field(ge=0, le=10)] = 0.03
    clock_drift_ppm: Annotated[float, Field(ge=0, le=1000)] = 50.0
    # the variable regime (Ornstein–Uhlenbeck; see pipeline/sim/network.py for why these values)
    variable_mean_s: Positive = 0.11
    variable_sigma_s: Positive = 0.01
    variable_correlation_s: Positive = 0.7
    # the trace regime: real round-trip traces (../shared/data/real/network_rtt), replayed in turn
    trace_dir: str = "../shared/data/real/network_rtt"
    traces: list[TraceName] = ["003", "005", "006", "010", "023", "036"]

    @model_validator(mode="after")
    def _traces_for_trace_regime(self) -> TeleopParams:
        if "trace" in self.regimes and not self.traces:
            raise ValueError("the trace regime needs at least one trace in teleop.traces")
        return self

    @model_validator(mode="after")
    def _bounded(self) -> TeleopParams:
        rig_s = len(self.tasks) * len(self.regimes) * self.episodes_per_case * self.duration_s
        if rig_s > MAX_TELEOP_RIG_S:
            raise ValueError(
                f"{len(self.tasks)} tasks × {len(self.regimes)} regimes × {self.episodes_per_case} episodes × "
                f"{self.duration_s} s is {rig_s:.0f} s of 1 kHz simulation; at most "
                f"{MAX_TELEOP_RIG_S:.0f} s"
            )
        return self
