"""`real` (params.yaml): the public real recordings and the settings of their models."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator

from pipeline.params.base import Positive, Strict, Tap, split_fractions
from pipeline.params.fit import FitParams


class RealParams(Strict):
    """Stage `real`: the public real recordings (DaISy, KUKA KR300, TIAGo, SO-101) through ingest, align, fit."""

    root: Annotated[str, Field(min_length=1)] = "../shared/data/real"
    # the model's input and output taps 1..n, n chosen among these on the estimation half's validation part
    daisy_orders: Annotated[list[Annotated[int, Field(ge=1, le=20)]], Field(min_length=1)] = [6, 8, 10]
    # free_run: the series-parallel fit refined on its simulation error, kept where validation pays for it
    daisy_training: Literal["series_parallel", "free_run"] = "series_parallel"
    daisy_hidden: Annotated[list[Annotated[int, Field(ge=1, le=1024)]], Field(min_length=1)] = [4]
    daisy_epochs: Annotated[int, Field(ge=1)] = 500
    daisy_max_fail: Annotated[int, Field(ge=1)] = 50
    # the structure search's seeds per network structure in this stage (fit.search's structures and λ):
    # the stage fits every order of three recordings, so it keeps to one initialisation by default
    search_initialisations: Annotated[int, Field(ge=1, le=20)] = 1
    # the structures DaISy's and the RLC circuit's searches try (the network alone rarely wins where the
    # linear+network structure, started from the linear solution, is also tried)
    search_structures: Annotated[
        list[Literal["linear", "network", "linear+network"]], Field(min_length=1, max_length=3)
    ] = ["linear", "linear+network"]
    # the RLC circuit: NARX taps 1..n on (V_C, I_L), n chosen on the identification record's validation part
    rlc_orders: Annotated[list[Annotated[int, Field(ge=1, le=10)]], Field(min_length=1)] = [1]
    rlc_hidden: Annotated[list[Annotated[int, Field(ge=1, le=256)]], Field(min_length=1)] = [16]
    rlc_epochs: Annotated[int, Field(ge=1)] = 100
    rlc_n4sid_orders: Annotated[list[Annotated[int, Field(ge=1, le=20)]], Field(min_length=1)] = [2, 3, 4]
    max_lag_s: Positive = 0.1  # KUKA delay window (the transmission's lag is a few ms)
    kuka_taps: Annotated[list[Tap], Field(min_length=1)] = [0, 5, 10, 20]  # frames at 250 Hz
    fractions: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.6, 0.2, 0.2]

    _fractions = field_validator("fractions")(split_fractions)

    def searched(self, fit: FitParams, hidden: list[int]) -> FitParams:
        """`fit` with the structure search this stage runs on a recording: one hidden list, the stage's
        initialisations and structures (fit.search's λ kept)."""
        search = fit.search.model_copy(
            update={
                "hidden": [hidden],
                "initialisations": self.search_initialisations,
                "structures": list(self.search_structures),
            }
        )
        return fit.model_copy(update={"search": search})
