"""Stage `evaluate`: apply a saved model (a folder `fit` wrote) to any dataset with the same features and
write its scores in the shape of fit.json's test entry: one-step and free-run, per output channel, with
the trivial and linear baselines (trained with the model, on its training rows) beside it, and a warning
with the count of rows whose inputs fall outside the training range (the model extrapolates there)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.errors import FlexidError, ParamsError
from pipeline.evaluation import protocol, scoring, splits
from pipeline.fsutil import write_json
from pipeline.lerobot_io.dataset import load_dataset
from pipeline.nn import export
from pipeline.nn import spec as specs
from pipeline.params import Params, load_params

log = logging.getLogger("flexid.evaluate")


def check_features(model_spec: specs.Spec, dataset, where: Path) -> None:
    """The dataset's channels and units must be the model's: a name or unit that differs is an error."""
    units = specs.feature_units(dataset.provenance)
    specs.check_rate(model_spec, dataset.provenance, where)
    for column in model_spec.inputs + model_spec.outputs:
        info = dataset.features[column.feature]
        names = info.get("names")
        if isinstance(names, dict):
            names = next(iter(names.values()), None)
        size = int(np.prod(info.get("shape") or [1]))
        if column.index >= size:
            raise FlexidError(
                f"{where}: {column.feature!r} has {size} channels; the model reads channel {column.index}"
            )
        if names and len(names) == size and str(names[column.index]) != column.name:
            raise FlexidError(
                f"{where}: {column.feature!r} channel {column.index} is {names[column.index]!r}; the model was "
                f"trained on {column.name!r}"
            )
        unit = units.get(column.feature, specs.CONVENTION_UNITS.get(column.feature))
        if unit is not None and column.unit not in ("unknown", unit):
            raise FlexidError(
                f"{where}: {column.feature!r} is in {unit}; the model was trained on {column.unit}"
            )


def evaluate(model_dir: Path, dataset_dir: Path, episodes: str | list[int] = "all") -> dict:
    net, config = export.load(model_dir)
    model_spec = specs.from_config(config)
    dataset = load_dataset(dataset_dir, model_spec.features)
    check_features(model_spec, dataset, dataset_dir)
    all_episodes = specs.episodes_for(model_spec, dataset.episodes)
    chosen = list(range(len(all_episodes))) if episodes == "all" else list(episodes)
    bad = [e for e in chosen if not 0 <= e < len(all_episodes)]
    if bad:
        raise FlexidError(f"{dataset_dir}: no episode {bad}; the dataset has {len(all_episodes)}")
    rows = specs.rows(model_spec, all_episodes)
    split = splits.held_out(rows, [len(e.y) for e in all_episodes], chosen)
    test = split.parts[2]
    variant = protocol.Variant("network", model_spec, all_episodes, rows, None, None)
    entry = protocol.score_saved(net, config.get("baselines"), variant, split)
    low, high = (bound.numpy() for bound in net.training_range())
    extrapolation = scoring.out_of_range(low, high, rows.x[test])
    if extrapolation["rows_outside"]:
        log.warning(
            "%s on %s: %d of %d rows have inputs outside the training range (%d of %d regressors): the "
            "model extrapolates there",
            model_dir,
            dataset_dir,
            extrapolation["rows_outside"],
            extrapolation["rows"],
            extrapolation["regressors_outside"],
            model_spec.n_regressors,
        )
    return {
        "model": str(model_dir),
        "trained_on": config.get("dataset", {}),
        "dataset": {"path": str(dataset_dir), "episodes": chosen, "rows": len(test)},
        "spec": model_spec.describe(),
        "test": entry,
        "range": {"test": extrapolation},
        "range_warning": bool(extrapolation["rows_outside"]),
    }


def run(
    params: Params | None, model_dir: Path, dataset_dir: Path, metrics_path: Path, episodes="all"
) -> dict:
    metrics = {"created_by": f"flexid {__version__} evaluate", **evaluate(model_dir, dataset_dir, episodes)}
    write_json(metrics_path, metrics)
    return metrics


def main(
    params_path: Path | None, model_dir: Path | None, dataset_dir: Path | None, metrics_path: Path
) -> dict:
    params = load_params(params_path) if params_path is not None and Path(params_path).is_file() else None
    settings = params.evaluate if params is not None else None
    if (model_dir is None or dataset_dir is None) and settings is None:
        raise ParamsError(f"{params_path}: no evaluate section; give --model and --dataset")
    model = Path(model_dir if model_dir is not None else settings.model)
    dataset = Path(dataset_dir if dataset_dir is not None else settings.dataset)
    episodes = settings.episodes if settings is not None else "all"
    return run(params, model, dataset, Path(metrics_path), episodes)
