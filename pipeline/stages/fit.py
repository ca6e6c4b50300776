"""Stage `fit`: the models `fit.models` names (by default the seed-001 forward model, commanded joint angles
→ tip position, and inverse model, desired tip → commands), each a specification by feature name: static
map, time-delay network or NARX, each y = y₀ + Lᵀφ + N(φ) on the regressors the regressor search chose
by least squares on validation rows (`pipeline.evaluation.regressor_search`: the declared inputs or the
rig's rigid kinematics of them, at the taps of `fit.search`), with the terms the structure search chose on
validation rows (`pipeline.evaluation.selection`: linear by least squares, the network alone, or both by
Levenberg–Marquardt from the linear solution; for a NARX with `training: free_run` also refined on its
simulation error). The exported model is the validation winner, a linear one included.

Every number is measured on rows the model never saw: by default a split by episode (or, for one or two
episodes, contiguous blocks separated by the model's memory), with a leave-one-episode-out headline (mean
and 95 % interval over folds). Beside every network, on the same rows: the trivial predictor, a linear
ARX/FIR on the raw inputs and one on the rig's kinematics (each at the taps validation chose), and the
anchors (SysIdentPy, N4SID). Comparisons (aligned vs unaligned, taps vs
static map, the seed's ten-layer network, the frame-random split) are paired on the same rows when asked.
The protocol is `pipeline.evaluation` (`experiment.run_model`); this module reads the params, calls it,
and writes the models, fit.json and the plots."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline import __version__
from pipeline.errors import FlexidError, ParamsError
from pipeline.evaluation import baselines, experiment, folds
from pipeline.evaluation.protocol import Variant
from pipeline.evaluation.splits import Split
from pipeline.fsutil import atomic_dirs, write_json
from pipeline.lerobot_io.dataset import Dataset, load_dataset
from pipeline.nn import export, fitting
from pipeline.nn import spec as specs
from pipeline.parallel import SERIAL, Workers
from pipeline.params import FitParams, Params, RigKinematicsParams

log = logging.getLogger("flexid.fit")


def model_config(
    fitted: fitting.Fitted, main: Variant, split: Split, fit: FitParams, params: Params, aligned: Dataset
) -> dict:
    """config.json of an exported model: its architecture, units, delays, dataset, trainer, split, and the
    baselines trained on its rows (so `flexid evaluate` can score them beside it)."""
    spec = main.spec
    network, lm_params = fit.effective()
    return {
        "name": spec.name,
        "kind": spec.name,
        "created_by": f"flexid {__version__} fit",
        "architecture": {
            "type": "mlp",
            "structure": spec.structure,
            # y = y0 + L'phi + N(phi): which terms the validation search chose (pipeline.nn.models)
            "terms": fitted.structure,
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
            "n_inputs": spec.n_regressors,
            "n_outputs": len(spec.outputs),
            **spec.architecture(),  # derived regressors, raw_inputs, fps: what from_config rebuilds rows from
        },
        "regressor_layout": "one row = [u(t-k) for k in taps] + [y(t-k) for k in output_taps], each block all "
        "input (output) columns in order; the module maps a raw row to raw outputs y(t)",
        "scaling": "regressors and outputs standardised by the training rows' mean and std (buffers x_scaler, "
        "y_scaler); x_low/x_high: the training rows' range",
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
        "selection": {k: v for k, v in (fitted.selection or {}).items() if k != "table"},
        # the baselines trained on the same rows, so that `flexid evaluate` can show them beside the model
        "baselines": {
            "linear_theta": baselines.linear_theta(main.rows, split).tolist(),
            "train_output_mean": main.rows.y[split.parts[0]].mean(axis=0).tolist(),
        },
    }


def _unaligned(unaligned_dir: Path, wanted: list[str], aligned: Dataset) -> Dataset:
    """The dataset before align, for the aligned-vs-unaligned comparison (`fit.compare_unaligned`): the same
    recordings, so the same episodes. Anything else is refused with the key that turns the comparison off."""
    hint = "point --unaligned at the dataset align read, or set fit.compare_unaligned: false"
    try:
        unaligned = load_dataset(unaligned_dir, wanted)
    except FlexidError as error:
        raise FlexidError(f"{error} (the unaligned comparison reads it: {hint})") from error
    if len(unaligned.episodes) != len(aligned.episodes):
        raise FlexidError(
            f"{unaligned_dir}: {len(unaligned.episodes)} episode(s) against {len(aligned.episodes)} in "
            f"{aligned.root}: not the recordings the aligned dataset was made from ({hint})"
        )
    return unaligned


def rig_geometry(params: Params) -> RigKinematicsParams | None:
    """The rigid geometry of the regressor search's kinematic feature set: the `rig` section's, the one
    align and export use (None without a rig: the kinematic set is then not searched)."""
    if params.rig is None:
        return None
    return RigKinematicsParams(
        link_lengths_m=[link.length_m for link in params.rig.links],
        shoulder_height_m=params.rig.shoulder_height_m,
    )


def outputs(params: Params, models_dir: Path, **_) -> dict[str, Path]:
    """The model folders this run replaces, by the key naming each (the CLI locks them before any work)."""
    if params.fit is None:  # run() refuses it, with the section's name
        return {}
    return {f"fit.models[{i}].name": Path(models_dir) / m.name for i, m in enumerate(params.fit.models)}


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
    # the dataset align read: the unaligned comparison, and the frames a fold re-aligns with the delays
    # align estimated without its test episode (held_out_delays in the aligned dataset's metadata)
    needs_source = fit.compare_unaligned or (fit.loeo and "held_out_delays" in aligned.provenance)
    source = _unaligned(unaligned_dir, wanted, aligned) if needs_source else None
    unaligned = source if fit.compare_unaligned else None
    held = folds.HeldOutDelays.of(aligned, source) if fit.loeo else None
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
    # per_output separate/axis: one model per output channel (pipeline.nn.spec.expand), each fitted alone
    for model in [m for declared in fit.models for m in specs.expand(declared, aligned.features)]:
        entry, (fitted, main, split) = experiment.run_model(
            model, aligned, unaligned, fit, params.seed, workers, rig_geometry(params), held
        )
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
