"""Stage `fit`: the models `fit.models` names (by default the seed-001 forward model, commanded joint angles
→ tip position, and inverse model, desired tip → commands), each a specification by feature name: static
map, time-delay network or NARX, trained by Levenberg–Marquardt (and, for a NARX, optionally tuned on its
free-run error).

Every number is measured on rows the model never saw: by default a split by episode (or, for one or two
episodes, contiguous blocks separated by the model's memory), with a leave-one-episode-out headline (mean
and 95 % interval over folds). Beside every network, on the same rows: the trivial predictor, a linear
ARX/FIR with the same taps, and the anchors (SysIdentPy, N4SID). Comparisons (aligned vs unaligned, taps vs
static map, the seed's ten-layer network, the frame-random split) are paired on the same rows when asked."""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__, parallel
from pipeline.errors import FlexidError, ParamsError
from pipeline.fsutil import atomic_dirs, write_json
from pipeline.lerobot_io import reader
from pipeline.nn import baselines, data, evaluation, export, fitting, lm
from pipeline.nn import spec as specs
from pipeline.parallel import SERIAL, Workers
from pipeline.params import (
    MAX_LM_WEIGHTS,
    FitParams,
    LMParams,
    ModelSpecParams,
    NetworkParams,
    Params,
)

log = logging.getLogger("flexid.fit")


def lm_config(params: LMParams) -> lm.LMConfig:
    return lm.LMConfig(
        epochs=params.epochs,
        goal=params.goal,
        min_grad=params.min_grad,
        mu=params.mu,
        mu_dec=params.mu_dec,
        mu_inc=params.mu_inc,
        mu_max=params.mu_max,
        max_fail=params.max_fail,
        time_s=params.time_s,
        chunk_rows=params.chunk_rows,
    )


@dataclass
class Dataset:
    root: Path
    episodes: list[dict[str, np.ndarray]]
    features: dict
    provenance: dict

    @property
    def lengths(self) -> list[int]:
        return [len(next(iter(e.values()))) for e in self.episodes]


def load_dataset(root: Path, wanted: list[str]) -> Dataset:
    """The columns of `wanted` features (and their `_valid` flags), episode by episode."""
    dataset = reader.open_dataset(root)
    missing = [f for f in wanted if f not in dataset.features]
    if missing:
        available = sorted(k for k in dataset.features if not k.endswith("_valid"))
        raise FlexidError(f"{root}: feature(s) {missing} missing; the dataset has {available}")
    names = [k for k in dataset.features if k in wanted or k in {f"{w}_valid" for w in wanted}]
    cols = reader.columns(dataset, names)
    episodes = [{k: v[part] for k, v in cols.items()} for part in reader.episode_slices(dataset)]
    return Dataset(Path(root), episodes, dict(dataset.features), reader.provenance(root))


def _restrict(rows: specs.Rows, keys: set[tuple[int, int]]) -> specs.Rows:
    keep = np.array([(int(e), int(t)) in keys for e, t in zip(rows.episode, rows.t, strict=True)], bool)
    return specs.Rows(rows.x[keep], rows.y[keep], rows.episode[keep], rows.t[keep])


def _keys(rows: specs.Rows) -> set[tuple[int, int]]:
    return set(zip(rows.episode.tolist(), rows.t.tolist(), strict=True))


@dataclass
class Variant:
    """One model to fit on a split: a resolved specification, its episodes, rows, network and trainer."""

    label: str
    spec: specs.Spec
    episodes: list[specs.Episode]
    rows: specs.Rows
    network: NetworkParams
    lm: LMParams


def train(variant: Variant, split: data.Split, fit: FitParams, seed: int, desc: str) -> fitting.Fitted:
    bar = tqdm(total=variant.lm.epochs, desc=desc, unit="epoch", leave=False, mininterval=1.0)

    def progress(epoch, perf, val):
        bar.update(1)
        bar.set_postfix(mse=f"{perf:.2e}", val=f"{val:.2e}", refresh=False)

    fitted = fitting.fit(
        variant.rows.x,
        variant.rows.y,
        split.parts,
        variant.network.hidden,
        variant.network.activation,
        lm_config(variant.lm),
        seed,
        progress,
    )
    bar.close()
    if variant.spec.training == "free_run":
        fitted.free_run = fitting.tune_free_run(
            fitted.net, variant.spec, variant.episodes, split, fit.free_run, seed
        )
    return fitted


def assess(variant: Variant, split: data.Split, predict: evaluation.Predictor) -> dict:
    """One-step and free-run scores of a predictor at the split's test rows."""
    test = split.parts[2]
    y = variant.rows.y[test]
    one = predict(variant.rows.x[test])
    free = evaluation.free_run(variant.spec, predict, variant.episodes, split, variant.rows)
    return {
        "one_step": evaluation.scores(variant.spec, y, one),
        "free_run": evaluation.scores(variant.spec, y, free),
    }


def network_summary(fitted: fitting.Fitted, epochs: int) -> dict:
    out = {
        "hidden": fitted.hidden,
        "activation": fitted.activation,
        "parameters": sum(p.numel() for p in fitted.net.core.parameters()),
        "trainer": "Levenberg–Marquardt (series-parallel: measured past outputs as inputs)",
        "stop_reason": fitted.result.stop_reason,
        "epochs": fitted.result.epochs,
        "epoch_limit": epochs,
        "best_epoch": fitted.result.best_epoch,
        "validation_stop_before_limit": fitted.result.stop_reason.startswith("validation stop"),
    }
    if fitted.free_run is not None:
        out["free_run_tuning"] = fitted.free_run
    return out


def losses(entry: dict) -> list[str]:
    """Where the network's test score is worse than a baseline's, per mode (the metric: the headline)."""
    notes = []
    net = entry["network"]
    others = {"linear": entry["linear"], "trivial": entry["trivial"]}
    others.update({k: v for k, v in entry.get("anchors", {}).items() if "one_step" in v})
    for mode in ("one_step", "free_run"):
        mine = evaluation.headline(net[mode])
        for name, other in others.items():
            theirs = evaluation.headline(other[mode])
            if mine is None and theirs is not None:
                notes.append(f"{mode}: the network diverged where {name} did not")
            elif mine is not None and theirs is not None and theirs < mine:
                notes.append(f"{mode}: {name} {theirs:.4g} < network {mine:.4g}")
    return notes


def score_all(
    variant: Variant, split: data.Split, fitted: fitting.Fitted, anchors, with_anchors: bool
) -> dict:
    entry = {"network": assess(variant, split, evaluation.network_predictor(fitted.net))}
    entry["linear"] = {"method": "least squares on the same regressors (ARX/FIR)"}
    entry["linear"].update(assess(variant, split, baselines.linear(variant.rows, split)))
    rule, trivial = baselines.trivial(variant.spec, variant.rows, split)
    entry["trivial"] = {"rule": rule, **assess(variant, split, trivial)}
    if with_anchors:
        entry["anchors"] = baselines.anchors_for(variant.spec, variant.episodes, variant.rows, split, anchors)
    entry["network_loses_to"] = losses(entry)
    return entry


def _range(fitted: fitting.Fitted, x: np.ndarray) -> dict:
    scaler = fitted.net.x_scaler
    low = scaler.low.numpy()
    return evaluation.out_of_range(low, low + scaler.span.numpy(), x)


def _headline(entry: dict, mode: str = "free_run") -> float | None:
    return evaluation.headline(entry["network"][mode])


def run_model(
    model: ModelSpecParams,
    aligned: Dataset,
    unaligned: Dataset | None,
    fit: FitParams,
    seed: int,
    workers: Workers = SERIAL,
) -> tuple[dict, tuple]:
    network, lm_params = fit.effective()
    spec = specs.resolve(model, aligned.features, aligned.provenance, aligned.root)
    weights = network.weights(spec.n_regressors, len(spec.outputs))
    if weights > MAX_LM_WEIGHTS:
        raise ParamsError(
            f"fit.models {model.name!r}: {spec.n_regressors} regressors, hidden {network.hidden} and "
            f"{len(spec.outputs)} outputs are {weights:,d} weights; Levenberg–Marquardt allows {MAX_LM_WEIGHTS:,d}"
        )
    variants = [
        Variant("network", spec, specs.episodes_for(spec, aligned.episodes), None, network, lm_params)
    ]
    if unaligned is not None:
        u_spec = specs.resolve(model, unaligned.features, unaligned.provenance, unaligned.root)
        variants.append(
            Variant(
                "unaligned", u_spec, specs.episodes_for(u_spec, unaligned.episodes), None, network, lm_params
            )
        )
    if fit.compare_static and spec.structure != "static map":
        static = specs.Spec(spec.name, spec.inputs, spec.outputs, [0], [], "series_parallel", spec.features)
        variants.append(Variant("static_map", static, variants[0].episodes, None, network, lm_params))
    if fit.compare_seed_network and fit.preset == "default":
        seed_network, seed_lm = fit.model_copy(update={"preset": "seed"}).effective()
        capped = seed_lm.model_copy(update={"epochs": min(seed_lm.epochs, fit.seed_network_epochs)})
        static = specs.Spec(spec.name, spec.inputs, spec.outputs, [0], [], "series_parallel", spec.features)
        variants.append(Variant("seed_network", static, variants[0].episodes, None, seed_network, capped))
    # the same rows for every variant: the longest memory, and only frames every variant can use
    start = max(v.spec.memory for v in variants)
    all_rows = [specs.rows(v.spec, v.episodes, start) for v in variants]
    keys = set.intersection(*(_keys(r) for r in all_rows))
    for v, r in zip(variants, all_rows, strict=True):
        v.rows = _restrict(r, keys)
    # the exported model depends on its own specification only, never on which comparisons are switched on
    main = Variant(
        "network", spec, variants[0].episodes, specs.rows(spec, variants[0].episodes), network, lm_params
    )
    lengths = [len(e.y) for e in main.episodes]
    split = data.make(fit.split, main.rows, lengths, tuple(fit.fractions), spec.memory, seed)
    log.info(
        "%s (%s, %d regressors): %s split, rows %s",
        spec.name,
        spec.structure,
        spec.n_regressors,
        split.scheme,
        split.describe()["rows"],
    )
    started = time.perf_counter()
    fitted = train(main, split, fit, seed, f"fit {spec.name} ({split.scheme})")
    entry: dict = {
        "spec": spec.describe(),
        "split": split.describe(),
        "network": network_summary(fitted, lm_params.epochs),
        "test": score_all(main, split, fitted, fit.anchors, True),
        "range": {"test": _range(fitted, main.rows.x[split.parts[2]])},
    }
    # the wall time goes to the log, not to fit.json: a metrics file holds what the same params reproduce
    # (a time would change the file's bytes, and DVC's hash, from run to run and machine to machine)
    log.info("%s: fitted in %.3f s", spec.name, time.perf_counter() - started)
    if not entry["network"]["validation_stop_before_limit"]:
        entry["network"]["why_no_validation_stop"] = (
            f"stopped by '{fitted.result.stop_reason}' before the validation error rose {lm_params.max_fail} "
            "epochs in a row"
        )
    if entry["range"]["test"]["rows_outside"]:
        log.warning(
            "%s: %d of %d test rows have inputs outside the training range: the model extrapolates there",
            spec.name,
            entry["range"]["test"]["rows_outside"],
            entry["range"]["test"]["rows"],
        )
    log.info(
        "%s: test free-run %s (network) vs %s (linear) vs %s (trivial)",
        spec.name,
        _headline(entry["test"]),
        evaluation.headline(entry["test"]["linear"]["free_run"]),
        evaluation.headline(entry["test"]["trivial"]["free_run"]),
    )
    if fit.loeo and len(lengths) >= 3:
        entry["loeo"] = loeo(variants, lengths, fit, seed, workers)
    elif fit.loeo:
        entry["loeo"] = {"refused": f"{len(lengths)} episode(s): leave-one-episode-out needs at least 3"}
        shared = data.make(fit.split, variants[0].rows, lengths, tuple(fit.fractions), start, seed)
        entry["paired"] = paired_single(variants, shared, fit, seed)
    if fit.compare_random_split:
        leaky = data.random_frames(main.rows, tuple(fit.fractions), seed)
        leaky_fit = train(main, leaky, fit, seed, f"fit {spec.name} (frame-random)")
        test = leaky.parts[2]
        entry["random_split"] = {
            "label": data.LEAK_LABEL,
            "split": leaky.describe(),
            "network": network_summary(leaky_fit, lm_params.epochs),
            "one_step": evaluation.scores(
                spec, main.rows.y[test], evaluation.network_predictor(leaky_fit.net)(main.rows.x[test])
            ),
        }
    return entry, (fitted, main, split)


def fold_scores(
    variants: list[Variant],
    lengths: list[int],
    fit: FitParams,
    seed: int,
    fold: tuple[int, list[int], list[int]],
) -> dict:
    """One leave-one-episode-out fold (a task of its own): every variant trained on the episodes that are
    neither `val` nor `test`, stopped on `val`, scored on `test`.

    Its random choices are seeded from `seed` alone (fitting.seeded before every training, as for the
    exported model), never from a generator shared across folds: a fold's result depends on which episodes it
    holds out and on the params, not on which worker ran it or what ran there before. Every fold starts its
    network from the same initial weights, as it did when the folds ran in one loop, so the default numbers
    are the ones the serial stage gave (and the comparison between folds is one of held-out data only)."""
    k, val, test = fold
    row: dict = {"val": val, "test": test}
    for v in variants:
        split = data.by_episode(v.rows, lengths, val, test)
        fitted = train(v, split, fit, seed, f"fold {k} {v.label}")
        scored = {"network": assess(v, split, evaluation.network_predictor(fitted.net))}
        if v.label == "network":
            scored["linear"] = assess(v, split, baselines.linear(v.rows, split))
            scored["trivial"] = assess(v, split, baselines.trivial(v.spec, v.rows, split)[1])
        row[v.label] = {
            name: {mode: evaluation.headline(s[mode]) for mode in ("one_step", "free_run")}
            for name, s in scored.items()
        }
        row[v.label]["stop_reason"] = fitted.result.stop_reason
        row[v.label]["epochs"] = fitted.result.epochs
        row[v.label]["test_rows_outside_range"] = _range(fitted, v.rows.x[split.parts[2]])["rows_outside"]
    return row


def _intervals(per_fold: list[dict], labels: list[str]) -> tuple[dict, dict]:
    summary: dict = {}
    for mode in ("one_step", "free_run"):
        summary[mode] = {"network": evaluation.interval([f["network"]["network"][mode] for f in per_fold])}
        for name in ("linear", "trivial"):
            summary[mode][name] = evaluation.interval([f["network"][name][mode] for f in per_fold])
        for label in labels[1:]:
            summary[mode][label] = evaluation.interval([f[label]["network"][mode] for f in per_fold])
    paired: dict = {}
    for mode in ("one_step", "free_run"):
        mine = [f["network"]["network"][mode] for f in per_fold]
        comparisons = {
            f"network_minus_{n}": [f["network"][n][mode] for f in per_fold] for n in ("linear", "trivial")
        }
        comparisons.update(
            {f"network_minus_{label}": [f[label]["network"][mode] for f in per_fold] for label in labels[1:]}
        )
        paired[mode] = {}
        for name, other in comparisons.items():
            diffs = [a - b for a, b in zip(mine, other, strict=True) if a is not None and b is not None]
            paired[mode][name] = evaluation.interval(diffs)
    stops = [f["network"]["stop_reason"] for f in per_fold]
    summary["validation_stops"] = (
        f"{sum(s.startswith('validation stop') for s in stops)} of {len(stops)} folds"
    )
    return summary, paired


def loeo(
    variants: list[Variant], lengths: list[int], fit: FitParams, seed: int, workers: Workers = SERIAL
) -> dict:
    """The leave-one-episode-out headline: one fold per task on `workers` (each fold's variants, rows and
    episodes travel with it as arrays), summarised in fold order."""
    folds = data.loeo_folds(len(lengths), fit.loeo_max_folds)
    per_fold = parallel.map_items(
        functools.partial(fold_scores, variants, lengths, fit, seed),
        [(k, val, test) for k, (val, test) in enumerate(folds)],
        workers,
        desc=f"{variants[0].spec.name}: leave-one-episode-out",
        names=[
            f"{variants[0].spec.name} fold {k} (test episode {test})" for k, (_, test) in enumerate(folds)
        ],
        unit="fold",
    )
    summary, paired = _intervals(per_fold, [v.label for v in variants])
    return {
        "metric": "free-run and one-step test error per fold: Euclidean RMS (mm) for position outputs, else "
        "the mean RMSE over channels (outputs' units); lower is better",
        "folds": len(folds),
        "summary": summary,
        "paired_differences": {
            "note": "per fold, network minus the other on the same test rows; an interval below zero: the "
            "network (aligned, with its taps) is better",
            **paired,
        },
        "per_fold": per_fold,
    }


def paired_single(variants: list[Variant], split: data.Split, fit: FitParams, seed: int) -> dict:
    """Without enough episodes for folds: every variant on the one honest split, on the same rows (a single
    split has no interval: the differences are one draw)."""
    if len(variants) < 2:
        return {}
    out: dict = {}
    for v in variants:
        fitted = train(v, split, fit, seed, f"fit {v.label}")
        out[v.label] = assess(v, split, evaluation.network_predictor(fitted.net))
    out["differences"] = {
        mode: {
            f"network_minus_{v.label}": _difference(out["network"][mode], out[v.label][mode])
            for v in variants[1:]
        }
        for mode in ("one_step", "free_run")
    }
    return out


def _difference(a: dict, b: dict) -> float | None:
    x, y = evaluation.headline(a), evaluation.headline(b)
    return None if x is None or y is None else x - y


def model_config(
    fitted: fitting.Fitted, main: Variant, split: data.Split, fit: FitParams, params: Params, aligned: Dataset
) -> dict:
    spec = main.spec
    network, lm_params = fit.effective()
    return {
        "name": spec.name,
        "kind": spec.name,
        "created_by": f"flexid {__version__} fit",
        "architecture": {
            "type": "mlp",
            "structure": spec.structure,
            "hidden": fitted.hidden,
            "activation": fitted.activation,
            "output": "linear",
            "inputs": list(dict.fromkeys(c.feature for c in spec.inputs)),
            "input_names": [c.name for c in spec.inputs],
            "input_columns": [specs._column_dict(c) for c in spec.inputs],
            "outputs": list(dict.fromkeys(c.feature for c in spec.outputs)),
            "output_names": [c.name for c in spec.outputs],
            "output_columns": [specs._column_dict(c) for c in spec.outputs],
            "taps": spec.input_taps,
            "output_taps": spec.output_taps,
            "regressors": spec.regressor_names(),
            "n_inputs": int(fitted.net.x_scaler.low.numel()),
            "n_outputs": int(fitted.net.y_scaler.low.numel()),
        },
        "regressor_layout": "one row = [u(t-k) for k in taps] + [y(t-k) for k in output_taps], each block all "
        "input (output) columns in order; the module maps a raw row to raw outputs y(t)",
        "scaling": "inputs and outputs mapped to [-1, 1] by the training rows' min/max (buffers x_scaler, y_scaler)",
        "units": {
            "inputs": {c.feature: c.unit for c in spec.inputs},
            "outputs": {c.feature: c.unit for c in spec.outputs},
        },
        "training": spec.training,
        "delays_s": aligned.provenance.get("advanced_by_s", {}),
        "dataset": {
            "path": str(aligned.root),
            "repo_id": aligned.provenance.get("repo_id"),
            "sha256": export.dataset_hash(aligned.root),
        },
        "trainer": {"name": "Levenberg–Marquardt (trainlm)", **lm_params.model_dump()},
        "network_params": network.model_dump(),
        "split": {**split.describe(), "fractions": fit.fractions, "seed": params.seed},
        "stop_reason": fitted.result.stop_reason,
        # the baselines trained on the same rows, so that `flexid evaluate` can show them beside the model
        "baselines": {
            "linear_theta": baselines.linear_theta(main.rows, split).tolist(),
            "train_output_mean": main.rows.y[split.parts[0]].mean(axis=0).tolist(),
        },
    }


def run(
    params: Params,
    aligned_dir: Path,
    unaligned_dir: Path,
    models_dir: Path,
    metrics_path: Path,
    plots_dir: Path,
    workers: Workers = SERIAL,
) -> dict:
    if params.fit is None:
        raise ParamsError("params: the fit section is missing")
    fit = params.fit
    wanted = list(dict.fromkeys(s.feature for m in fit.models for s in m.inputs + m.outputs))
    aligned = load_dataset(aligned_dir, wanted)
    unaligned = load_dataset(unaligned_dir, wanted) if fit.compare_unaligned else None
    network, lm_params = fit.effective()
    metrics: dict = {
        "preset": fit.preset,
        "network": network.model_dump(),
        "lm": lm_params.model_dump(),
        "dataset": {"path": str(aligned_dir), "episodes": len(aligned.episodes), "frames": aligned.lengths},
        "exported_split": fit.split,
        "models": {},
    }
    exported = {}
    configs = {}
    for model in fit.models:
        entry, (fitted, main, split) = run_model(model, aligned, unaligned, fit, params.seed, workers)
        metrics["models"][model.name] = entry
        exported[model.name] = (fitted, main, split)
        configs[model.name] = model_config(fitted, main, split, fit, params, aligned)
    # every model is replaced together (never a new forward beside an old inverse)
    with atomic_dirs([models_dir / name for name in exported], stage="fit") as folders:
        for folder, (name, (fitted, _, _)) in zip(folders, exported.items(), strict=True):
            entry = metrics["models"][name]
            summary = {k: entry[k] for k in ("spec", "split", "network", "test", "range")}
            export.write_folder(folder, fitted.net, configs[name], summary)
    write_json(metrics_path, metrics)
    from pipeline.report import fit_plots, plots

    plots.training_curves(
        plots_dir / "fit_training.png", {k: v[0].result.history for k, v in exported.items()}
    )
    fit_plots.predictions(plots_dir / "fit_predictions.png", exported)
    return metrics
