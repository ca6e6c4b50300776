"""`finetune` (params.yaml): seed 000's residual DQN, its training and the controllers' evaluation."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator, model_validator

from pipeline.params.base import Positive, Strict
from pipeline.params.teleop import REGIMES, TELEOP_TASKS, Regime, TeleopTask


class FinetuneParams(Strict):
    """Stage `finetune` (seed 000's DQN): pre-train on the nominal iiwa, fine-tune on randomised ones, then
    evaluate five controllers on seeded trials with robots the policy never trained on."""

    tasks: Annotated[list[TeleopTask], Field(min_length=1)] = list(TELEOP_TASKS)
    # trace: fit-delay's held-out test traces (fit_delay.test_traces) replayed, evaluation only; the policy
    # trains on the synthetic regimes listed here
    regimes: Annotated[list[Regime], Field(min_length=1)] = list(REGIMES)
    trials: Annotated[int, Field(ge=2, le=1000)] = 6  # seeded trials per controller, task and regime
    eval_duration_s: Annotated[float, Field(gt=1.0, le=60)] = 2.0  # E_f of the contact phase is from 1 s on
    train_duration_s: Annotated[float, Field(gt=0.1, le=60)] = 2.0
    pretrain_episodes: Annotated[int, Field(ge=1)] = 16  # nominal robot
    finetune_episodes: Annotated[int, Field(ge=1)] = 16  # randomised robots
    randomise: Annotated[float, Field(ge=0, le=0.5)] = 0.1  # mass, inertia, friction ± this fraction
    loss: Annotated[float, Field(ge=0, lt=1)] = 0.01  # packet loss each way
    action_every: Annotated[int, Field(ge=1, le=50)] = 5  # control periods per decision (100 Hz)
    levels_nm: Annotated[list[float], Field(min_length=2)] = [-0.5, -0.25, 0.0, 0.25, 0.5]
    gate_nm: Annotated[float, Field(gt=0, le=2.0)] = 2.0  # the seed's ±2 N·m, at most
    hidden: Annotated[list[Annotated[int, Field(ge=1, le=4096)]], Field(min_length=1)] = [64, 64]
    lr: Positive = 1e-3
    gamma: Annotated[float, Field(ge=0, lt=1)] = 0.95
    replay: Annotated[int, Field(ge=64)] = 100_000
    batch: Annotated[int, Field(ge=1)] = 64
    learning_starts: Annotated[int, Field(ge=1)] = 500  # decisions before the first update
    train_every: Annotated[int, Field(ge=1)] = 2  # decisions per gradient update
    target_every: Annotated[int, Field(ge=1)] = 250  # updates between target-network copies
    epsilon_pretrain: Annotated[
        list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=2, max_length=2)
    ] = [
        0.5,
        0.05,
    ]
    epsilon_finetune: Annotated[
        list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=2, max_length=2)
    ] = [
        0.2,
        0.05,
    ]
    epsilon_decay_fraction: Annotated[float, Field(gt=0, le=1)] = 0.5  # of each phase's decisions
    reward_scale: Positive = 1.0

    @property
    def train_regimes(self) -> list[str]:
        """The synthetic regimes the policy trains on (the real traces are kept for the evaluation)."""
        return [r for r in self.regimes if r != "trace"]

    @model_validator(mode="after")
    def _a_synthetic_regime_to_train_on(self) -> FinetuneParams:
        if not self.train_regimes:
            raise ValueError(
                "finetune.regimes needs a synthetic regime (constant, variable, burst) to train on"
            )
        return self

    @field_validator("levels_nm")
    @classmethod
    def _levels_include_zero(cls, values: list[float]) -> list[float]:
        if 0.0 not in values or sorted(values) != values:
            raise ValueError(f"levels must be increasing and include 0 (the baseline's action), got {values}")
        return values
