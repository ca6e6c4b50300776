"""The rules every section of params.yaml follows, in one place.

- Strictness (`Strict`): an unknown key is an error, no type is coerced into another, NaN and ±inf are refused.
- Units: SI everywhere, the unit in the key's name (``_m``, ``_s``, ``_hz``, ``_nm_per_rad``); the annotated types
  below bound a quantity by what it is (a rate in Hz, an episode's duration in s).
- Cost bounds: the sizes that decide how long a stage runs or how much memory it takes are bounded, so that a
  typo'd parameter is refused before any work instead of running for a day (each section's validator estimates
  its cost: solver steps, Levenberg–Marquardt weights, seconds of 1 kHz simulation).

Reading a file and turning validation errors into messages that name the key: `pipeline.params.load`.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

N_JOINTS = 3

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
PerJoint = Annotated[list[float], Field(min_length=N_JOINTS, max_length=N_JOINTS)]
# bounds on sizes that decide how long a stage runs: beyond them it cannot finish in bounded time or memory
Rate = Annotated[float, Field(gt=0, le=10000)]  # a sensor or logger rate, Hz
Duration = Annotated[float, Field(gt=0, le=3600)]  # one episode's length, s
Settle = Annotated[float, Field(ge=0, le=60)]  # a hold before or after motion, s
Epochs = Annotated[int, Field(ge=1, le=100000)]
Tap = Annotated[int, Field(ge=0, le=1000)]  # a delay-line tap, frames

# cost bounds: beyond them a stage cannot finish in bounded time or memory
MAX_SIMULATION_STEPS = 2e6  # solver steps of one simulate run (the default is ~3e4, about a minute)
MAX_LM_WEIGHTS = 16000  # Levenberg–Marquardt holds JᵀJ, weights × weights float64 (2 GB at this bound)
MAX_TELEOP_RIG_S = 7200.0  # seconds of 1 kHz teleoperation simulation in one teleop-sim run


def lm_cost(weights: int) -> str:
    """What `weights` cost Levenberg–Marquardt, against the bound: the refusal's reason, in GB."""
    return (
        f"Levenberg–Marquardt's JᵀJ alone would need {weights**2 * 8 / 1e9:,.1f} GB; at most "
        f"{MAX_LM_WEIGHTS:,d} weights ({MAX_LM_WEIGHTS**2 * 8 / 1e9:.1f} GB)"
    )


def split_fractions(values: list[float]) -> list[float]:
    if any(v <= 0 for v in values) or abs(sum(values) - 1) > 1e-9:
        raise ValueError(f"train/val/test fractions must be > 0 and sum to 1, got {values}")
    return values


class Strict(BaseModel):
    """Unknown keys are errors; no type is coerced into another (the string "100" is not a number, "yes" is
    not a bool, 2.0 is not an int; an int is taken where a float is expected); NaN and ±inf are refused
    everywhere (no key takes them)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def all_positive(values: list[float]) -> list[float]:
    if any(v <= 0 for v in values):
        raise ValueError(f"every value must be > 0, got {values}")
    return values


def all_non_negative(values: list[float]) -> list[float]:
    if any(v < 0 for v in values):
        raise ValueError(f"every value must be >= 0, got {values}")
    return values
