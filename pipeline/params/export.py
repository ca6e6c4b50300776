"""`export` (params.yaml): which model folders become artifacts, and the gate's thresholds."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator

from pipeline.params.base import Positive, Strict
from pipeline.params.teleop import SyntheticRegime, TeleopTask


class ExportToleranceParams(Strict):
    """Largest |exported − in-memory| output allowed on held-back inputs, per output, in its unit."""

    forward_m: Positive = 1e-6  # 1 µm (float64 network); the tracker's noise is 100 µm
    inverse_rad: Positive = 1e-6  # 1 µrad (float64 network); one encoder count is 63 µrad
    delay_s: Positive = 1e-5  # 10 µs against a 2 ms control period
    hidden: Positive = 1e-4  # the GRU's state and relative correction (dimensionless; a float32 graph)


class ExportClosedLoopParams(Strict):
    """The seed's Table 4 as a gate: the inverse model drives the simulated arm along the circle."""

    enabled: bool = True
    radius_error_max_mm: Positive = 1.0  # the seed's network: 1.0 mm (rigid IK 6.7 mm)
    centre_error_max_mm: Positive = 6.9  # the seed's network: 6.9 mm (rigid IK 24.7 mm)
    rms_path_error_max_mm: Positive = 3.0
    beat_rigid_ik: bool = True  # the model's RMS path error must also be below rigid IK's on the same arm


class ExportDQNParams(Strict):
    """The DQN policy's gate: the exported policy in its environment (one regime) on the same seeds as the
    in-memory policy; returns must match, and Q values and corrections agree on the observations met there."""

    regime: SyntheticRegime = "variable"
    task: TeleopTask = "contour"
    # env.reset(seed=...) seeds: a stream the finetune stage never trains on ([seed, 14, phase, episode])
    seeds: Annotated[list[Annotated[int, Field(ge=0, le=2**32 - 1)]], Field(min_length=1, max_length=64)] = [
        0,
        1,
        2,
    ]
    return_abs: Positive = 1e-9  # same actions give the same episode, so the returns are equal to rounding
    q_values: Positive = 1e-9  # float64 graph: Q values and corrections (N·m) to rounding


class ExportParams(Strict):
    """Stage `export`: which model folders become validated artifacts, and the gate's thresholds."""

    # folders under --models: fit's networks by their `name` (any of fit.models; the one reading the
    # desired tip and giving the commands also drives the closed loop), delay_rnn (fit-delay), dqn (finetune)
    models: Annotated[list[Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+$")]], Field(min_length=1)] = [
        "forward",
        "inverse",
        "delay_rnn",
        "dqn",
    ]
    opset: Annotated[int, Field(ge=18, le=23)] = 20  # ONNX opset of the dynamo exporter
    held_back_rows: Annotated[int, Field(ge=8, le=100_000)] = 2048  # rows (windows) for the numerical check
    example_rows: Annotated[int, Field(ge=1, le=1024)] = (
        32  # rows kept in examples.npz for a runtime's self-test
    )
    tolerance: ExportToleranceParams = ExportToleranceParams()
    closed_loop: ExportClosedLoopParams = ExportClosedLoopParams()
    dqn: ExportDQNParams = ExportDQNParams()

    @field_validator("models")
    @classmethod
    def _unique_models(cls, models: list[str]) -> list[str]:
        repeated = sorted({m for m in models if models.count(m) > 1})
        if repeated:
            raise ValueError(f"export.models names {repeated} more than once")
        return models
