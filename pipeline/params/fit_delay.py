"""`fit_delay` (params.yaml): the delay estimator's episodes, baselines' grids and GRU."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from pipeline.params.base import NonNegative, Strict
from pipeline.params.teleop import SyntheticRegime, TraceName


class FitDelayParams(Strict):
    """The delay estimator: episodes of the link (the teleop section's channel), baselines tuned on the
    training episodes, the GRU trained on the same, all scored on held-out episodes and held-out traces."""

    regimes: list[SyntheticRegime] = ["constant", "variable", "burst"]
    train_episodes: Annotated[int, Field(ge=1, le=10000)] = 16  # per synthetic regime
    test_episodes: Annotated[int, Field(ge=2, le=10000)] = 24  # per synthetic regime, fresh seeds
    train_traces: list[TraceName] = ["005", "006", "023"]
    test_traces: list[TraceName] = ["003", "010", "036"]
    episodes_per_trace: Annotated[int, Field(ge=2, le=10000)] = 24  # test traces: non-overlapping windows
    train_episodes_per_trace: Annotated[int, Field(ge=1, le=10000)] = 16  # training traces: the same
    warmup_s: NonNegative = 1.0  # link time before scoring starts (every estimator has seen samples)
    hidden: Annotated[int, Field(ge=1, le=1024)] = 16
    epochs: Annotated[int, Field(ge=1, le=10000)] = 20
    lr: Annotated[float, Field(gt=0, le=10)] = 1e-2
    batch_episodes: Annotated[int, Field(ge=1, le=65536)] = 32
    seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] = [0, 1, 2]
    srtt_alphas: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [
        0.03125,
        0.0625,
        0.125,
        0.25,
        0.5,
        1.0,
    ]
    median_windows: Annotated[list[Annotated[int, Field(ge=1, le=10001)]], Field(min_length=1)] = [
        15,
        127,
        1023,
    ]
    rls_orders: Annotated[list[Annotated[int, Field(ge=1, le=20)]], Field(min_length=1)] = [1, 3]
    rls_forgettings: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [0.99, 0.999]
    bootstrap: Annotated[int, Field(ge=10, le=100000)] = 400

    @model_validator(mode="after")
    def _disjoint_traces(self) -> FitDelayParams:
        if any(w % 2 == 0 for w in self.median_windows):
            raise ValueError(
                f"median_windows must be odd (a median of an odd count), got {self.median_windows}"
            )
        shared = set(self.train_traces) & set(self.test_traces)
        if shared:
            raise ValueError(
                f"train_traces and test_traces must not share a trace (split by trace): {sorted(shared)}"
            )
        if self.test_traces and not self.train_traces:
            raise ValueError(
                "test_traces need train_traces (baselines and the GRU are tuned on training traces)"
            )
        return self
