"""Leave-one-episode-out folds and paired comparisons between variants on the same rows.

Fold k tests episode k and stops on the next one (`splits.loeo_folds`); every variant (aligned, unaligned,
static map, the seed's network) trains on the remaining episodes of the same shared rows, so a per-fold
difference between two variants is a paired comparison on the same test rows (`intervals`)."""

from __future__ import annotations

import functools

from pipeline import parallel
from pipeline.evaluation import baselines, intervals, scoring, splits, verdicts
from pipeline.evaluation.protocol import (
    MODES,
    Variant,
    assess,
    input_range,
    score_linear_baselines,
    scored_variant,
    train,
)
from pipeline.parallel import SERIAL, Workers
from pipeline.params import FitParams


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
        split = splits.by_episode(v.rows, lengths, val, test)
        fitted = train(v, split, fit, seed, f"fold {k} {v.label}")
        chosen = scored_variant(v, fitted)  # the regressors its search chose on this fold's val
        scored = {"network": assess(chosen, split, scoring.network_predictor(fitted.net))}
        if v.label == "network":
            # linear (raw taps) and kinematic FIR, their taps chosen on this fold's val, on its test rows
            scored.update(score_linear_baselines(v, split, fitted))
            scored["trivial"] = assess(v, split, baselines.trivial(v.spec, v.rows, split)[1])
        row[v.label] = {
            name: {mode: scoring.headline(s[mode]) for mode in MODES} for name, s in scored.items()
        }
        row[v.label]["chosen"] = (fitted.selection or {}).get(
            "chosen", fitted.structure
        )  # on this fold's val
        row[v.label]["regressors"] = chosen.regressor_label or "declared"
        row[v.label]["validation"] = (fitted.selection or {}).get("validation")  # what it was chosen on
        row[v.label]["stop_reason"] = fitted.result.stop_reason
        row[v.label]["epochs"] = fitted.result.epochs
        row[v.label]["test_rows_outside_range"] = input_range(fitted, chosen.rows.x[split.parts[2]])[
            "rows_outside"
        ]
    return row


def summarise(per_fold: list[dict], labels: list[str]) -> tuple[dict, dict]:
    """Per mode: the interval of each model's fold errors, and of the network's paired differences to the
    baselines and to the other variants (`labels[0]` is the network)."""
    summary: dict = {}
    paired: dict = {}
    for mode in MODES:
        mine = [f["network"]["network"][mode] for f in per_fold]
        names = [n for n in ("linear", "kinematic_fir", "trivial") if n in per_fold[0]["network"]]
        others = {n: [f["network"][n][mode] for f in per_fold] for n in names}
        others.update({label: [f[label]["network"][mode] for f in per_fold] for label in labels[1:]})
        summary[mode] = {"network": intervals.interval(mine)}
        summary[mode].update({name: intervals.interval(values) for name, values in others.items()})
        paired[mode] = {
            f"network_minus_{name}": intervals.paired_interval(mine, values)
            for name, values in others.items()
        }
        summary[mode]["against_best_baseline"] = verdicts.against_best_baseline(
            summary[mode], paired[mode], names
        )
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
    folds = splits.loeo_folds(len(lengths), fit.loeo_max_folds)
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
    summary, paired = summarise(per_fold, [v.label for v in variants])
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


def paired_single(variants: list[Variant], split: splits.Split, fit: FitParams, seed: int) -> dict:
    """Without enough episodes for folds: every variant on the one honest split, on the same rows (a single
    split has no interval: the differences are one draw)."""
    if len(variants) < 2:
        return {}
    out: dict = {}
    for v in variants:
        fitted = train(v, split, fit, seed, f"fit {v.label}")
        out[v.label] = assess(v, split, scoring.network_predictor(fitted.net))
    out["differences"] = {
        mode: {
            f"network_minus_{v.label}": intervals.difference(
                scoring.headline(out["network"][mode]), scoring.headline(out[v.label][mode])
            )
            for v in variants[1:]
        }
        for mode in MODES
    }
    return out
