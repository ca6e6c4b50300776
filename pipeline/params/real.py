"""`real` (params.yaml): the public real recordings and the settings of their models."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator

from pipeline.params.base import Positive, Strict, Tap, split_fractions


class RealParams(Strict):
    """Stage `real`: the public real recordings (DaISy, KUKA KR300, TIAGo, SO-101) through ingest, align, fit."""

    root: Annotated[str, Field(min_length=1)] = "../shared/data/real"
    daisy_order: Annotated[int, Field(ge=1, le=20)] = 6  # NARX input and output taps 1..n (and the anchors')
    daisy_hidden: Annotated[list[Annotated[int, Field(ge=1, le=1024)]], Field(min_length=1)] = [4]
    daisy_epochs: Annotated[int, Field(ge=1)] = 500
    daisy_max_fail: Annotated[int, Field(ge=1)] = 50
    max_lag_s: Positive = 0.1  # KUKA delay window (the transmission's lag is a few ms)
    kuka_taps: Annotated[list[Tap], Field(min_length=1)] = [0, 5, 10, 20]  # frames at 250 Hz
    fractions: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.6, 0.2, 0.2]

    _fractions = field_validator("fractions")(split_fractions)
