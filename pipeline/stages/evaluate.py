"""Stage `evaluate`: apply saved models (folders `fit` wrote) to any dataset with the same features and
write their scores in the shape of fit.json's test entry: one-step and free-run, per output channel, with
the trivial and linear baselines (trained with the model, on its training rows) beside it, and a warning
with the count of rows whose inputs fall outside the training range (the model extrapolates there).

A score is called `test` only on rows the model never saw: rows it trained or validated on (its own
dataset, or one made from the same recordings: `pipeline.evaluation.overlap`) are refused, or with
`evaluate.seen: label` scored under `seen`. Several models are scored in one call (one start-up)."""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.errors import FlexidError, ParamsError
from pipeline.evaluation import overlap as seen_rows
from pipeline.evaluation import protocol, scoring, splits
from pipeline.fsutil import write_json
from pipeline.lerobot_io.dataset import Dataset, load_dataset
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


def view(dataset: Dataset, features: list[str]) -> Dataset:
    """The columns of `features` (and their `_valid` flags) of a dataset read once for several models."""
    keep = set(features) | {f"{f}_valid" for f in features}
    episodes = [{k: v for k, v in episode.items() if k in keep} for episode in dataset.episodes]
    return Dataset(dataset.root, episodes, dataset.features, dataset.provenance)


def evaluate(
    model_dir: Path,
    dataset_dir: Path,
    episodes: str | list[int] = "all",
    seen: str = "refuse",
    loaded: tuple | None = None,
    dataset: Dataset | None = None,
    dataset_sha256: Callable[[], str] | None = None,
) -> dict:
    """One model's scores on `dataset_dir`; `loaded` (export.load's net and config) and `dataset` (the
    dataset read with at least the model's features) where the caller has them already."""
    net, config = loaded if loaded is not None else export.load(model_dir)
    model_spec = specs.from_config(config)
    if dataset is None:
        dataset = load_dataset(dataset_dir, model_spec.features)
    dataset = view(dataset, model_spec.features)
    check_features(model_spec, dataset, dataset_dir)
    all_episodes = specs.episodes_for(model_spec, dataset.episodes)
    chosen = list(range(len(all_episodes))) if episodes == "all" else list(episodes)
    bad = [e for e in chosen if not 0 <= e < len(all_episodes)]
    if bad:
        raise FlexidError(f"{dataset_dir}: no episode {bad}; the dataset has {len(all_episodes)}")
    overlap = seen_rows.seen_episodes(config, dataset_dir, dataset.provenance, chosen, dataset_sha256)
    if overlap is not None and seen == "refuse":
        raise FlexidError(
            f"{dataset_dir}: for {model_dir} this is {overlap['dataset']}, and episodes {overlap['episodes']} "
            f"are rows it trained or validated on ({overlap['why']}): a score there is not a test. Point "
            "evaluate.dataset at a recording the model never saw, choose other evaluate.episodes, or set "
            "evaluate.seen: label to score it as `seen`"
        )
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
    # the scores' key says what they are: `test` only on rows the model never saw
    scored_on = "test" if overlap is None else "seen"
    if overlap is not None:
        log.warning(
            "%s on %s: scored on rows it trained or validated on (%s): labelled `seen`, not a test",
            model_dir,
            dataset_dir,
            overlap["why"],
        )
    result = {
        "model": str(model_dir),
        "trained_on": config.get("dataset", {}),
        "dataset": {"path": str(dataset_dir), "episodes": chosen, "rows": len(test)},
        "spec": model_spec.describe(),
        scored_on: entry,
        "range": {scored_on: extrapolation},
        "range_warning": bool(extrapolation["rows_outside"]),
    }
    if overlap is not None:
        result["overlap"] = overlap
    return result


def run(
    params: Params | None,
    model_dirs: Path | list[Path],
    dataset_dir: Path,
    metrics_path: Path,
    episodes="all",
    seen: str = "refuse",
) -> dict:
    """One model: its scores, in fit.json's test-entry shape. Several: `models`, one such entry per
    folder, all on the same dataset, in one process (one start-up); the dataset is read once, with the
    features every model names, and each model scores its own features' view of it."""
    folders = [Path(model_dirs)] if isinstance(model_dirs, str | Path) else [Path(m) for m in model_dirs]
    loaded = [export.load(folder) for folder in folders]
    wanted = list(dict.fromkeys(f for _, config in loaded for f in specs.from_config(config).features))
    dataset = load_dataset(dataset_dir, wanted)
    sha256 = functools.cache(functools.partial(export.dataset_hash, dataset_dir))  # hashed once, if at all
    scored = [
        evaluate(folder, dataset_dir, episodes, seen, model, dataset, sha256)
        for folder, model in zip(folders, loaded, strict=True)
    ]
    created = {"created_by": f"flexid {__version__} evaluate"}
    if len(scored) == 1:
        metrics = {**created, **scored[0]}
    else:
        names = [str(folder) for folder in folders]
        if len(set(names)) != len(names):
            raise ParamsError(f"evaluate: a model folder is named twice: {names}")
        metrics = {**created, "dataset": str(dataset_dir), "models": dict(zip(names, scored, strict=True))}
    write_json(metrics_path, metrics)
    return metrics


def main(
    params_path: Path | None, model_dirs: list[Path] | None, dataset_dir: Path | None, metrics_path: Path
) -> dict:
    params = load_params(params_path) if params_path is not None and Path(params_path).is_file() else None
    settings = params.evaluate if params is not None else None
    if (model_dirs is None or dataset_dir is None) and settings is None:
        raise ParamsError(f"{params_path}: no evaluate section; give --model and --dataset")
    if model_dirs is None:
        model_dirs = [settings.model] if isinstance(settings.model, str) else list(settings.model)
    dataset = Path(dataset_dir if dataset_dir is not None else settings.dataset)
    episodes = settings.episodes if settings is not None else "all"
    seen = settings.seen if settings is not None else "refuse"
    return run(params, [Path(m) for m in model_dirs], dataset, Path(metrics_path), episodes, seen)
