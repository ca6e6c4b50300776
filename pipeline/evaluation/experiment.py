"""The fit protocol for one model specification: the exported network on its own split with every
baseline beside it, the leave-one-episode-out headline (or, for one or two episodes, paired variants on the
one honest split), and the frame-random split as a labelled comparison.

The comparison variants (unaligned data, the static map, the seed's ten-layer network) share one set of
rows: the longest memory of any of them, and only frames every variant can use, so their differences are
paired on the same test rows. The exported model is built from its own specification alone (its rows do
not depend on which comparisons are switched on).

The exported model and every fold's model are the structure search's validation winner (`selection`,
nested: each fold searches on its own validation episode); the comparisons (unaligned, static map, the
frame-random split) compare data, taps or splits, not structures, and are fitted once with the model's own
`structure`; the seed's ten-layer network is its own fixed structure."""

from __future__ import annotations

import dataclasses
import logging
import time

from pipeline.errors import ParamsError
from pipeline.evaluation import folds, intervals, regressor_search, scoring, splits, verdicts
from pipeline.evaluation.protocol import (
    MODES,
    Variant,
    fit_on_split,
    input_range,
    network_summary,
    scored_variant,
    train,
)
from pipeline.lerobot_io.dataset import Dataset
from pipeline.nn import fitting
from pipeline.nn import spec as specs
from pipeline.parallel import SERIAL, Workers
from pipeline.params import MAX_LM_WEIGHTS, FitParams, ModelSpecParams, RigKinematicsParams

log = logging.getLogger("flexid.fit")


def comparison_variants(
    model: ModelSpecParams,
    spec: specs.Spec,
    aligned: Dataset,
    unaligned: Dataset | None,
    fit: FitParams,
    candidates: list[Variant] = (),
    notes: dict | None = None,
) -> list[Variant]:
    """The network and the comparisons `fit` switches on, on shared rows (the network's first; the
    regressor search's `candidates` on the same rows travel with it)."""
    network, lm_params = fit.effective()
    variants = [
        Variant(
            "network",
            spec,
            specs.episodes_for(spec, aligned.episodes),
            None,
            network,
            lm_params,
            model.structure,
        )
    ]
    if unaligned is not None:
        u_spec = specs.resolve(model, unaligned.features, unaligned.provenance, unaligned.root)
        variants.append(
            # a comparison of the data (what alignment buys), not of structures: the model's own structure,
            # fitted once per fold (the search's cost is spent on the reported model)
            Variant(
                "unaligned",
                u_spec,
                specs.episodes_for(u_spec, unaligned.episodes),
                None,
                network,
                lm_params,
                model.structure,
                False,
            )
        )
    static = spec.with_taps([0], [])
    if fit.compare_static and spec.structure != "static map":
        variants.append(
            Variant(
                "static_map", static, variants[0].episodes, None, network, lm_params, model.structure, False
            )
        )
    if fit.compare_seed_network and fit.preset == "default":
        seed_network, seed_lm = fit.model_copy(update={"preset": "seed"}).effective()
        capped = seed_lm.model_copy(update={"epochs": min(seed_lm.epochs, fit.seed_network_epochs)})
        # the seed's network as it was (no linear term, no search): a fixed comparison
        variants.append(
            Variant(
                "seed_network", static, variants[0].episodes, None, seed_network, capped, "network", False
            )
        )
    start = max(v.spec.memory for v in [*variants, *candidates])
    shared = regressor_search.shared_rows([*variants, *candidates], start)
    variants, candidates = shared[: len(variants)], shared[len(variants) :]
    variants[0] = dataclasses.replace(
        variants[0],
        regressor_label=f"raw taps {spec.input_taps}",
        regressor_sets=candidates,
        regressor_notes=dict(notes or {}),
    )
    return variants


def _regressor_candidates(
    model: ModelSpecParams,
    spec: specs.Spec,
    aligned: Dataset,
    fit: FitParams,
    rig: RigKinematicsParams | None,
) -> tuple[Variant, list[Variant], dict]:
    """The declared regressors' variant on `aligned` and the regressor search's candidates beside it."""
    network, lm_params = fit.effective()
    own = Variant(
        "network", spec, specs.episodes_for(spec, aligned.episodes), None, network, lm_params, model.structure
    )
    own = dataclasses.replace(own, regressor_label=f"raw taps {spec.input_taps}")
    candidates, notes = regressor_search.candidate_variants(model, spec, aligned, fit.search, rig, own)
    return own, candidates, notes


def run_model(
    model: ModelSpecParams,
    aligned: Dataset,
    unaligned: Dataset | None,
    fit: FitParams,
    seed: int,
    workers: Workers = SERIAL,
    rig: RigKinematicsParams | None = None,
    held: folds.HeldOutDelays | None = None,
) -> tuple[dict, tuple[fitting.Fitted, Variant, splits.Split]]:
    """fit.json's entry for one model, and the exported network with the variant whose regressors it reads
    (the regressor search's choice) and its split. `rig`: the geometry of the kinematic feature set; `held`:
    the delays each fold's rows are aligned with, estimated without its test episode (`folds.fold_variants`
    rebuilds a fold's variants from them, as these are built)."""
    _, lm_params = fit.effective()
    spec = specs.resolve(model, aligned.features, aligned.provenance, aligned.root)
    for candidate in fit.candidate_networks():
        weights = candidate.weights(spec.n_regressors, len(spec.outputs))
        if weights > MAX_LM_WEIGHTS:
            raise ParamsError(
                f"fit.models {model.name!r}: {spec.n_regressors} regressors, hidden {candidate.hidden} and "
                f"{len(spec.outputs)} outputs are {weights:,d} weights; Levenberg–Marquardt allows "
                f"{MAX_LM_WEIGHTS:,d}"
            )
    own, candidates, notes = _regressor_candidates(model, spec, aligned, fit, rig)
    variants = comparison_variants(model, spec, aligned, unaligned, fit, candidates, notes)

    def fold_variants_of(episodes: list[dict]) -> list[Variant]:
        """The same variants on a fold's re-aligned episodes (its delays estimated without its test one)."""
        fold_data = dataclasses.replace(aligned, episodes=episodes)
        _, fold_candidates, fold_notes = _regressor_candidates(model, spec, fold_data, fit, rig)
        return comparison_variants(model, spec, fold_data, unaligned, fit, fold_candidates, fold_notes)

    # the exported model's rows: from the grid's longest memory, on the keys every candidate has
    start = max(v.spec.memory for v in [own, *candidates])
    shared = regressor_search.shared_rows(regressor_search.with_row_rule([own, *candidates]), start)
    main = dataclasses.replace(shared[0], regressor_sets=shared[1:], regressor_notes=notes)
    lengths = [len(e.y) for e in main.episodes]
    split = splits.make(fit.split, main.rows, lengths, tuple(fit.fractions), spec.memory, seed)
    log.info(
        "%s (%s, declared %d regressors; %d regressor candidates): %s split, rows %s",
        spec.name,
        spec.structure,
        spec.n_regressors,
        len(main.regressor_sets),
        split.scheme,
        split.describe()["rows"],
    )
    started = time.perf_counter()
    fitted, entry = fit_on_split(main, split, fit, seed, f"fit {spec.name} ({split.scheme})", True)
    chosen = scored_variant(main, fitted)  # the regressors the search chose (the declared ones, or not)
    entry["range"] = {"test": input_range(fitted, chosen.rows.x[split.parts[2]])}
    # the wall time goes to the log, not to fit.json: a metrics file holds what the same params reproduce
    # (a time would change the file's bytes, and DVC's hash, from run to run and machine to machine)
    log.info(
        "%s: fitted in %.3f s (regressors: %s)",
        spec.name,
        time.perf_counter() - started,
        chosen.regressor_label or "declared",
    )
    if not entry["network"]["validation_stop_before_limit"]:
        entry["network"]["why_no_validation_stop"] = (
            f"stopped by '{fitted.result.stop_reason}' before the validation error rose {lm_params.max_fail} "
            "epochs in a row"
        )
    _log_test(spec.name, entry, spec)
    if fit.loeo and len(lengths) >= 3:
        entry["loeo"] = folds.loeo(variants, lengths, fit, seed, workers, held, fold_variants_of)
        entry["loeo"]["against_kinematic_fir"] = against_kinematic_fir(entry["loeo"], spec)
        entry["loeo"]["validation"] = validation_summary(entry["loeo"])
    elif fit.loeo:
        entry["loeo"] = {"refused": f"{len(lengths)} episode(s): leave-one-episode-out needs at least 3"}
        start = max(v.spec.memory for v in variants)
        shared = splits.make(fit.split, variants[0].rows, lengths, tuple(fit.fractions), start, seed)
        entry["paired"] = folds.paired_single(variants, shared, fit, seed)
    if fit.compare_random_split:
        entry["random_split"] = random_split(main, fit, seed)
    return entry, (fitted, chosen, split)


def validation_summary(loeo: dict) -> dict:
    """The folds' validation scores of their chosen models (each fold's search winner on its own validation
    episode): the number a sweep compares settings on, since picking the best of several runs by their test
    error would be a choice made on test data."""
    values = [f["network"].get("validation") for f in loeo["per_fold"]]
    return {
        "metric": "per fold, the chosen model's free-run headline on the fold's validation episode (the score "
        "its search chose it on); compare settings on this, never on the test columns",
        "per_fold": values,
        **intervals.interval(values),
    }


def against_kinematic_fir(loeo: dict, spec: specs.Spec) -> dict:
    """The chosen model against the least-squares FIR on the rig's rigid kinematics of its tapped inputs,
    per mode: the paired interval of their per-fold differences (the same folds and test rows) and the
    sentence; or why there is none (no rig, inputs that are not joint angles or a tip)."""
    paired = loeo["paired_differences"]
    if "network_minus_kinematic_fir" not in paired[MODES[0]]:
        return {
            "refused": "no kinematic FIR: the regressor search had no kinematic feature set for this model"
        }
    unit = "mm" if spec.position_groups() else "/".join(dict.fromkeys(c.unit for c in spec.outputs))
    out = {}
    for mode in MODES:
        pair = paired[mode]["network_minus_kinematic_fir"]
        out[mode] = {
            "paired_difference": pair,
            "verdict": verdicts.paired_verdict("chosen model", "kinematic FIR", pair, unit),
        }
    return out


def _log_test(name: str, entry: dict, spec: specs.Spec) -> None:
    outside = entry["range"]["test"]
    if outside["rows_outside"]:
        log.warning(
            "%s: %d of %d test rows have inputs outside the training range: the model extrapolates there",
            name,
            outside["rows_outside"],
            outside["rows"],
        )
    test = entry["test"]
    # the headline's unit: Euclidean RMS in mm for a position, else the mean RMSE in the outputs' unit
    unit = "mm" if spec.position_groups() else "/".join(dict.fromkeys(c.unit for c in spec.outputs))
    log.info(
        "%s: test free-run %s %s (%s, chosen on validation) vs %s (linear) vs %s (trivial)",
        name,
        scoring.headline(test["network"]["free_run"]),
        unit,
        entry["network"].get("selection", {}).get("chosen", entry["network"]["structure"]),
        *(scoring.headline(test[k]["free_run"]) for k in ("linear", "trivial")),
    )


def random_split(main: Variant, fit: FitParams, seed: int) -> dict:
    """The seed's frame-random split, as a labelled comparison (it leaks: neighbouring frames of one
    trajectory land in train and test)."""
    leaky = splits.random_frames(main.rows, tuple(fit.fractions), seed)
    # a labelled comparison of splits: the model's own structure, fitted once (no search)
    fixed = dataclasses.replace(main, searched=False)
    leaky_fit = train(fixed, leaky, fit, seed, f"fit {main.spec.name} (frame-random)")
    test = leaky.parts[2]
    predicted = scoring.network_predictor(leaky_fit.net)(main.rows.x[test])
    return {
        "label": splits.LEAK_LABEL,
        "split": leaky.describe(),
        "network": network_summary(leaky_fit, main.lm.epochs),
        "one_step": scoring.scores(main.spec, main.rows.y[test], predicted),
    }
