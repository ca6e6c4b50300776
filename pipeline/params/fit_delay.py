"""`fit_delay` (params.yaml): the delay estimator's sessions and splits, baselines' grids, GRU and bound."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from pipeline.params.base import NonNegative, Strict
from pipeline.params.teleop import SyntheticRegime, TraceName


class FitDelayParams(Strict):
    """The delay estimator: continuous sessions of the link (the teleop section's channel); every estimator
    fitted on the training sessions, every choice (window, α, slope, base, model, the bound's step size) made
    on the validation sessions, and only then scored on the test sessions and the test traces."""

    regimes: list[SyntheticRegime] = ["constant", "variable", "burst"]
    session_s: Annotated[float, Field(gt=1.0, le=3600)] = 60.0  # one synthetic session (a station's run)
    train_sessions: Annotated[int, Field(ge=1, le=1000)] = 4  # per synthetic regime
    validation_sessions: Annotated[int, Field(ge=1, le=1000)] = 2  # per synthetic regime, fresh seeds
    test_sessions: Annotated[int, Field(ge=1, le=1000)] = 6  # per synthetic regime, fresh seeds
    train_traces: list[TraceName] = ["005", "006", "023"]
    test_traces: list[TraceName] = ["003", "010", "036"]
    trace_session_s: Annotated[float, Field(gt=1.0, le=36000)] = 120.0  # at most; a short trace is shared out
    # a training trace is also replayed at these speeds (round trips × factor; `episodes.build` says why)
    trace_time_scales: Annotated[list[Annotated[float, Field(gt=0, le=10)]], Field(min_length=1)] = [
        1.0,
        0.1,
        0.01,
    ]
    train_sessions_per_trace: Annotated[int, Field(ge=1, le=1000)] = 4
    validation_sessions_per_trace: Annotated[int, Field(ge=1, le=1000)] = 2  # interleaved with training ones
    test_sessions_per_trace: Annotated[int, Field(ge=1, le=1000)] = 16
    # a test trace too short for test_sessions_per_trace sessions of trace_session_s gets as many as fit,
    # and at least this many equal shares (036's 245 s: four of 57 s, not sixteen of 14 s)
    short_test_trace_sessions: Annotated[int, Field(ge=1, le=1000)] = 4
    warmup_s: NonNegative = 1.0  # link time before scoring starts (every estimator has seen samples)
    block_s: Annotated[float, Field(gt=0, le=3600)] = (
        5.0  # bootstrap blocks (contiguous seconds of a session)
    )
    hidden: Annotated[int, Field(ge=1, le=1024)] = 16
    epochs: Annotated[int, Field(ge=1, le=10000)] = 8
    lr: Annotated[float, Field(gt=0, le=10)] = 1e-2
    batch_chunks: Annotated[int, Field(ge=1, le=65536)] = 128  # 1 s chunks per gradient step
    seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] = [0, 1, 2]
    srtt_alphas: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [
        0.03125,
        0.0625,
        0.125,
        0.25,
        0.5,
        1.0,
    ]
    median_windows_s: Annotated[list[Annotated[float, Field(gt=0, le=3600)]], Field(min_length=1)] = [
        0.1,
        2.0,
        30.0,
        120.0,
    ]
    rls_orders: Annotated[list[Annotated[int, Field(ge=1, le=20)]], Field(min_length=1)] = [1, 3]
    rls_forgettings: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [0.99, 0.999]
    # the tracked estimator's experts (`pipeline.delay.tracking`): lines over the sliding median with these
    # slopes, and the lagged line over samples seen these fractions of a round trip ago
    tracked_slopes: Annotated[list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=1)] = [
        0.1,
        0.2,
        0.3,
        0.5,
    ]
    lag_fractions: Annotated[list[Annotated[float, Field(ge=0, le=10)]], Field(min_length=1)] = [
        0.0,
        0.25,
        0.5,
        0.75,
        1.0,
        1.5,
    ]
    lag_rows_per_network: Annotated[int, Field(ge=10, le=1000000)] = 6000  # rows of its L1 fit per network
    # the marginal model's window: the replies of the last this many seconds (`pipeline.delay.marginal`)
    marginal_window_s: Annotated[float, Field(gt=0, le=3600)] = 30.0
    bound_miss_rate: Annotated[float, Field(gt=0, lt=0.5)] = 0.05  # the upper bound's target: 95 % coverage
    aci_gammas: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [0.005, 0.02]
    # the resolution a round trip is read to (the traces hold whole ms): coverage is the probability the
    # round trip lies under the bound given its reading (`pipeline.delay.conformal`)
    bound_resolution_s: Annotated[float, Field(ge=0, le=1)] = 1e-3
    aci_window_s: Annotated[float, Field(gt=0, le=3600)] = 30.0  # the scores the quantile is taken over
    bootstrap: Annotated[int, Field(ge=10, le=100000)] = 400

    @model_validator(mode="after")
    def _disjoint_traces(self) -> FitDelayParams:
        shared = set(self.train_traces) & set(self.test_traces)
        if shared:
            raise ValueError(
                f"train_traces and test_traces must not share a trace (split by trace): {sorted(shared)}"
            )
        if self.test_traces and not self.train_traces:
            raise ValueError(
                "test_traces need train_traces (the estimators are fitted and chosen on training traces)"
            )
        return self
