"""`align` (params.yaml): the delay estimator's window, bootstrap and refusals, and the lead sweep."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import Field, field_validator, model_validator

from pipeline.params.base import Positive, Strict, split_fractions


class LeadSweepParams(Strict):
    """A grid of leads that does not presuppose the answer: `range_s` every `step_s`, plus the seed's
    candidates (`include_s`)."""

    range_s: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.6]
    step_s: Annotated[float, Field(gt=0, le=1)] = 0.01
    include_s: list[float] = [0.28, 0.29, 0.30]  # the seed's candidates
    poly_degree: Annotated[int, Field(ge=1, le=5)] = 3
    split: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.7, 0.15, 0.15]
    bootstrap: Annotated[int, Field(ge=20, le=100000)] = (
        1000  # replicates for the best-vs-neighbour intervals
    )

    _fractions = field_validator("split")(split_fractions)

    @field_validator("range_s")
    @classmethod
    def _range(cls, value: list[float]) -> list[float]:
        if not 0 <= value[0] < value[1] <= 5.0:
            raise ValueError(f"needs 0 <= low < high <= 5 s, got {value}")
        return value

    @model_validator(mode="after")
    def _grid_size(self) -> LeadSweepParams:
        if (self.range_s[1] - self.range_s[0]) / self.step_s > 2000:
            raise ValueError(f"range_s {self.range_s} every {self.step_s} s is over 2000 leads")
        return self

    def leads_s(self) -> list[float]:
        count = int(np.floor((self.range_s[1] - self.range_s[0]) / self.step_s + 1e-9)) + 1
        grid = self.range_s[0] + self.step_s * np.arange(count)
        return sorted({round(float(v), 6) for v in grid} | {round(float(v), 6) for v in self.include_s})


class AlignParams(Strict):
    repo_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")] = "flexid/flexarm-aligned"
    reference: str = "action"  # what was commanded
    joint_response: str = "observation.state"  # what each joint's sensor saw, channel by channel
    tip_response: str | None = "observation.tip_position"  # the tracked tip, against the rigid FK of commands
    max_lag_s: Positive = 1.0
    min_lag_s: float = -0.1  # room below zero so that a zero delay is not at the window's edge
    min_peak_corr: Annotated[float, Field(gt=0, le=1)] = 0.5
    max_ci_s: Positive = 0.05
    ambiguity_ratio: Annotated[float, Field(gt=0, le=1)] = 0.9
    # whiten both series by the reference's AR fit (Box–Jenkins): a sharper peak for coloured signals; through
    # a slow lag the whitened correlation is the impulse response, whose peak is low (a lag of 1/Kv = 0.29 s
    # at 100 Hz peaks near 0.13), so it is then refused by min_peak_corr
    prewhiten: bool = False
    ar_order: Annotated[int, Field(ge=1, le=64)] = 8
    bootstrap: Annotated[int, Field(ge=20, le=10000)] = 200
    block_s: Positive = 1.0
    clock_offset_max_s: Positive = 0.1
    # sub-window consistency check: estimate on this many equal parts of the records (fewer if a part would
    # hold under five bootstrap blocks, never fewer than the halves) and flag a joint whose parts disagree
    # with the whole beyond the bootstrap interval as non-stationary, widening its interval; 0 turns it off
    consistency_windows: Annotated[int, Field(ge=0, le=20)] = 4
    # per episode, the delays estimated again without it, written into the aligned dataset's metadata: what
    # fit's leave-one-episode-out fold that tests the episode applies (its test episode then never informs
    # the delays it is aligned with); one more estimate per episode (about a second each on the rig)
    held_out_delays: bool = True
    lead_sweep: LeadSweepParams = LeadSweepParams()

    @field_validator("consistency_windows")
    @classmethod
    def _windows(cls, value: int) -> int:
        if value == 1:
            raise ValueError("one window is the whole record: use 0 (off) or at least 2")
        return value

    @model_validator(mode="after")
    def _window(self) -> AlignParams:
        if self.min_lag_s >= self.max_lag_s:
            raise ValueError(f"min_lag_s {self.min_lag_s} must be below max_lag_s {self.max_lag_s}")
        return self
