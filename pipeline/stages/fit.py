"""Stage `fit`: the seed-001 forward model (commanded joint angles → tip position) and inverse model
(desired tip position → motor commands), trained by Levenberg–Marquardt on the aligned dataset, measured
beside the same fits on the unaligned dataset (what alignment buys), on both split schemes, and beside the
seed's ten-layer network."""

from __future__ import annotations

import functools
import logging
import operator
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__
from pipeline.errors import FlexidError, ParamsError
from pipeline.fsutil import atomic_dirs, write_json
from pipeline.lerobot_io import reader
from pipeline.nn import data, export, fitting, lm
from pipeline.params import FitParams, LMParams, Params, load_params

log = logging.getLogger("flexid.fit")

STATE, ACTION, TIP = "observation.state", "action", "observation.tip_position"
UNITS = {"forward": ("mm", 1e3), "inverse": ("mrad", 1e3)}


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


def load_episodes(root: Path) -> tuple[list[dict[str, np.ndarray]], dict]:
    dataset = reader.open_dataset(root)
    for feature in (ACTION, TIP):
        if feature not in dataset.features:
            raise FlexidError(
                f"{root}: feature {feature!r} missing; the fit stage needs commands and the tracked tip"
            )
    names = [k for k in dataset.features if k in (ACTION, STATE, TIP, f"{TIP}_valid")]
    cols = reader.columns(dataset, names)
    episodes = [{k: v[part] for k, v in cols.items()} for part in reader.episode_slices(dataset)]
    return episodes, dataset.features


def problem(kind: str, dual: bool) -> tuple[list[str], list[str]]:
    if kind == "forward":
        return [ACTION], [TIP]
    return ([TIP, STATE] if dual else [TIP]), [ACTION]


def one_fit(episodes, kind, fit: FitParams, network, lm_params, scheme, seed):
    inputs, outputs = problem(kind, fit.dual_input_inverse)
    x, y, episode = data.rows(
        episodes, inputs, outputs, network.taps, f"{TIP}_valid" if f"{TIP}_valid" in episodes[0] else None
    )
    parts = data.split(len(x), tuple(fit.fractions), scheme, episode, seed)
    bar = tqdm(
        total=lm_params.epochs, desc=f"fit {kind} ({scheme})", unit="epoch", leave=False, mininterval=1.0
    )

    def progress(epoch, perf, val):
        bar.update(1)
        bar.set_postfix(mse=f"{perf:.2e}", val=f"{val:.2e}", refresh=False)

    start = time.perf_counter()
    fitted = fitting.fit(
        x, y, parts, network.hidden, network.activation, lm_config(lm_params), seed, progress
    )
    bar.close()
    unit, scale = UNITS[kind]
    summary = {
        "inputs": inputs,
        "outputs": outputs,
        "rows": {"train": len(parts[0]), "val": len(parts[1]), "test": len(parts[2])},
        "hidden": fitted.hidden,
        "taps": network.taps,
        "parameters": sum(p.numel() for p in fitted.net.core.parameters()),
        "stop_reason": fitted.result.stop_reason,
        "epochs": fitted.result.epochs,
        "best_epoch": fitted.result.best_epoch,
    }
    for split_name, mse in fitted.mse.items():
        summary[f"{split_name}_mse"] = float(np.mean(mse)) if mse else None
        summary[f"{split_name}_rmse_{unit}"] = float(np.sqrt(np.mean(mse)) * scale) if mse else None
    log.info(
        "%s %s %s: test RMSE %.3f %s (%s after %d epochs, %.1f s)",
        kind,
        scheme,
        fitted.hidden,
        summary[f"test_rmse_{unit}"],
        unit,
        fitted.result.stop_reason,
        fitted.result.epochs,
        time.perf_counter() - start,
    )
    return fitted, summary, (x, y, parts)


def run(
    params: Params,
    aligned_dir: Path,
    unaligned_dir: Path,
    models_dir: Path,
    metrics_path: Path,
    plots_dir: Path,
) -> dict:
    if params.fit is None:
        raise ParamsError("params: the fit section is missing")
    fit = params.fit
    network, lm_params = fit.effective()
    aligned, features = load_episodes(aligned_dir)
    provenance = reader.provenance(aligned_dir)
    metrics: dict = {
        "preset": fit.preset,
        "network": network.model_dump(),
        "lm": lm_params.model_dump(),
        "exported_split": fit.split,
        "models": {},
    }
    exported = {}
    curves = {}
    seed_network, seed_lm = fit.model_copy(update={"preset": "seed"}).effective()
    unaligned = load_episodes(unaligned_dir)[0] if fit.compare_unaligned else None
    for kind in ("forward", "inverse"):
        entry: dict = {"aligned": {}}
        for scheme in ("random", "contiguous"):
            fitted, summary, arrays = one_fit(aligned, kind, fit, network, lm_params, scheme, params.seed)
            entry["aligned"][scheme] = summary
            if scheme == fit.split:
                exported[kind] = (fitted, summary, arrays)
                curves[kind] = fitted.result.history
        if fit.compare_unaligned:
            entry["unaligned"] = {
                fit.split: one_fit(unaligned, kind, fit, network, lm_params, fit.split, params.seed)[1]
            }
        if fit.compare_static and network.taps != [0]:
            static = network.model_copy(update={"taps": [0]})
            entry["static_map"] = one_fit(aligned, kind, fit, static, lm_params, fit.split, params.seed)[1]
        if fit.compare_seed_network and fit.preset == "default":
            # the seed's ten-layer network with the seed's own trainlm settings, inputs as the seed's (no taps)
            static = seed_network.model_copy(update={"taps": [0]})
            capped = seed_lm.model_copy(update={"epochs": min(seed_lm.epochs, fit.seed_network_epochs)})
            _, seed_summary, _ = one_fit(aligned, kind, fit, static, capped, fit.split, params.seed)
            seed_summary["epochs_capped_at"] = capped.epochs
            entry["seed_network"] = seed_summary
        metrics["models"][kind] = entry

    delays = provenance.get("advanced_by_s", {})
    dataset_sha = export.dataset_hash(aligned_dir)
    configs = {}
    for kind, (fitted, _, _) in exported.items():
        inputs, outputs = problem(kind, fit.dual_input_inverse)
        config = {
            "kind": kind,
            "created_by": f"flexid {__version__} fit",
            "architecture": {
                "type": "mlp",
                "hidden": fitted.hidden,
                "activation": fitted.activation,
                "output": "linear",
                "inputs": inputs,
                "input_names": functools.reduce(
                    operator.iadd, (list(features[f]["names"]) for f in inputs), []
                ),
                "outputs": outputs,
                "output_names": functools.reduce(
                    operator.iadd, (list(features[f]["names"]) for f in outputs), []
                ),
                "taps": network.taps,
                "n_inputs": int(fitted.net.x_scaler.low.numel()),
                "n_outputs": int(fitted.net.y_scaler.low.numel()),
            },
            "scaling": "inputs and outputs mapped to [-1, 1] by the training rows' min/max (buffers x_scaler, y_scaler)",
            "units": {
                "inputs": "rad" if kind == "forward" else "m",
                "outputs": "m" if kind == "forward" else "rad",
            },
            "delays_s": delays,
            "dataset": {
                "path": str(aligned_dir),
                "repo_id": provenance.get("repo_id"),
                "sha256": dataset_sha,
            },
            "trainer": {"name": "Levenberg–Marquardt (trainlm)", **lm_params.model_dump()},
            "split": {"scheme": fit.split, "fractions": fit.fractions, "seed": params.seed},
            "stop_reason": fitted.result.stop_reason,
        }
        configs[kind] = config
    # both models are replaced together (never a new forward beside an old inverse)
    with atomic_dirs([models_dir / kind for kind in exported], stage="fit") as folders:
        for folder, (kind, (fitted, summary, _)) in zip(folders, exported.items(), strict=True):
            export.write_folder(folder, fitted.net, configs[kind], summary)
    write_json(metrics_path, metrics)
    from pipeline.report import plots

    plots.training_curves(plots_dir / "fit_training.png", curves)
    plots.fit_predictions(plots_dir / "fit_predictions.png", {k: (v[0], v[2]) for k, v in exported.items()})
    return metrics


def main(
    params_path: Path,
    aligned_dir: Path,
    unaligned_dir: Path,
    models_dir: Path,
    metrics_path: Path,
    plots_dir: Path,
) -> dict:
    return run(
        load_params(params_path),
        Path(aligned_dir),
        Path(unaligned_dir),
        Path(models_dir),
        Path(metrics_path),
        Path(plots_dir),
    )
