"""`evaluate` (params.yaml): saved models on another dataset."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from pipeline.params.base import Strict

ModelFolder = Annotated[str, Field(min_length=1)]


class EvaluateParams(Strict):
    """`flexid evaluate`: saved models on a dataset with the same features."""

    # one model folder, or several scored on the same dataset in one call (one start-up, one read)
    model: ModelFolder | Annotated[list[ModelFolder], Field(min_length=1)] = "models/forward"
    dataset: Annotated[str, Field(min_length=1)] = "datasets/flexarm-aligned"
    # which episodes to score: all (a dataset the model never saw) or the trained model's test episodes
    episodes: Literal["all"] | list[Annotated[int, Field(ge=0)]] = "all"
    # a dataset the model was trained on (its config's dataset sha256), on rows it trained or validated on:
    # `refuse` (the default: such a score is no test), or `label` (scored, under `seen`, never `test`)
    seen: Literal["refuse", "label"] = "refuse"
