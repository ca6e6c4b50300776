"""`evaluate` (params.yaml): a saved model on another dataset."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from pipeline.params.base import Strict


class EvaluateParams(Strict):
    """`flexid evaluate`: a saved model on another dataset with the same features."""

    model: Annotated[str, Field(min_length=1)] = "models/forward"
    dataset: Annotated[str, Field(min_length=1)] = "datasets/flexarm-aligned"
    # which episodes to score: all (a dataset the model never saw) or the trained model's test episodes
    episodes: Literal["all"] | list[Annotated[int, Field(ge=0)]] = "all"
