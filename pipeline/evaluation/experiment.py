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

import numpy as np

from pipeline.errors import ParamsError
from pipeline.evaluation import folds, scoring, splits
from pipeline.evaluation.protocol import Variant, fit_on_split, input_range, network_summary, train
from pipeline.lerobot_io.dataset import Dataset
from pipeline.nn import fitting
from pipeline.nn import spec as specs
from pipeline.parallel import SERIAL, Workers
from pipeline.params import MAX_LM_WEIGHTS, FitParams, ModelSpecParams

log = logging.getLogger("flexid.fit")


def _restrict(rows: specs.Rows, keys: set[tuple[int, int]]) -> specs.Rows:
    keep = np.array([(int(e), int(t)) in keys for e, t in zip(rows.episode, rows.t, strict=True)], bool)
    return specs.Rows(rows.x[keep], rows.y[keep], rows.episode[keep], rows.t[keep])


def _keys(rows: specs.Rows) -> set[tuple[int, int]]:
    return set(zip(rows.episode.tolist(), rows.t.tolist(), strict=True))


def comparison_variants(
    model: ModelSpecParams, spec: specs.Spec, aligned: Dataset, unaligned: Dataset | None, fit: FitParams
) -> list[Variant]:
    """The network and the comparisons `fit` switches on, on shared rows (the network's first)."""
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
    start = max(v.spec.memory for v in variants)
    all_rows = [specs.rows(v.spec, v.episodes, start) for v in variants]
    keys = set.intersection(*(_keys(r) for r in all_rows))
    for v, r in zip(variants, all_rows, strict=True):
        v.rows = _restrict(r, keys)
    return variants


def run_model(
    model: ModelSpecParams,
    aligned: Dataset,
    unaligned: Dataset | None,
    fit: FitParams,
    seed: int,
    workers: Workers = SERIAL,
    held: folds.HeldOutDelays | None = None,
) -> tuple[dict, tuple[fitting.Fitted, Variant, splits.Split]]:
    """fit.json's entry for one model, and the exported network with its variant and split; `held`: the
    delays each fold's rows are aligned with, estimated without its test episode (`folds.fold_variants`)."""
    network, lm_params = fit.effective()
    spec = specs.resolve(model, aligned.features, aligned.provenance, aligned.root)
    for candidate in fit.candidate_networks():
        weights = candidate.weights(spec.n_regressors, len(spec.outputs))
        if weights > MAX_LM_WEIGHTS:
            raise ParamsError(
                f"fit.models {model.name!r}: {spec.n_regressors} regressors, hidden {candidate.hidden} and "
                f"{len(spec.outputs)} outputs are {weights:,d} weights; Levenberg–Marquardt allows "
                f"{MAX_LM_WEIGHTS:,d}"
            )
    variants = comparison_variants(model, spec, aligned, unaligned, fit)
    main = Variant(
        "network",
        spec,
        variants[0].episodes,
        specs.rows(spec, variants[0].episodes),
        network,
        lm_params,
        model.structure,
    )
    lengths = [len(e.y) for e in main.episodes]
    split = splits.make(fit.split, main.rows, lengths, tuple(fit.fractions), spec.memory, seed)
    log.info(
        "%s (%s, %d regressors): %s split, rows %s",
        spec.name,
        spec.structure,
        spec.n_regressors,
        split.scheme,
        split.describe()["rows"],
    )
    started = time.perf_counter()
    fitted, entry = fit_on_split(main, split, fit, seed, f"fit {spec.name} ({split.scheme})", True)
    entry["range"] = {"test": input_range(fitted, main.rows.x[split.parts[2]])}
    # the wall time goes to the log, not to fit.json: a metrics file holds what the same params reproduce
    # (a time would change the file's bytes, and DVC's hash, from run to run and machine to machine)
    log.info("%s: fitted in %.3f s", spec.name, time.perf_counter() - started)
    if not entry["network"]["validation_stop_before_limit"]:
        entry["network"]["why_no_validation_stop"] = (
            f"stopped by '{fitted.result.stop_reason}' before the validation error rose {lm_params.max_fail} "
            "epochs in a row"
        )
    _log_test(spec.name, entry, spec)
    if fit.loeo and len(lengths) >= 3:
        entry["loeo"] = folds.loeo(variants, lengths, fit, seed, workers, held)
    elif fit.loeo:
        entry["loeo"] = {"refused": f"{len(lengths)} episode(s): leave-one-episode-out needs at least 3"}
        start = max(v.spec.memory for v in variants)
        shared = splits.make(fit.split, variants[0].rows, lengths, tuple(fit.fractions), start, seed)
        entry["paired"] = folds.paired_single(variants, shared, fit, seed)
    if fit.compare_random_split:
        entry["random_split"] = random_split(main, fit, seed)
    return entry, (fitted, main, split)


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
