"""Leave-one-episode-out folds and paired comparisons between variants on the same rows.

Fold k tests episode k and stops on the next one (`splits.loeo_folds`); every variant (aligned, unaligned,
static map, the seed's network) trains on the remaining episodes of the same shared rows, so a per-fold
difference between two variants is a paired comparison on the same test rows (`intervals`).

A fold's aligned rows come from delays estimated without its test episode (`HeldOutDelays`: align writes
them into the aligned dataset's metadata, `pipeline.align.held_out`): where they equal the delays the
aligned dataset applied, the fold reuses its rows; where they differ, the fold re-aligns the unaligned
episodes with them (`align.shift.realigned_episodes`, the frames align itself would have written)."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np

from pipeline import parallel
from pipeline.align import shift
from pipeline.errors import FlexidError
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
from pipeline.lerobot_io.dataset import Dataset
from pipeline.parallel import SERIAL, Workers
from pipeline.params import FitParams


@dataclasses.dataclass
class HeldOutDelays:
    """The aligned dataset's delays per left-out episode (`held_out_delays` in its metadata) and the
    unaligned episodes to re-align with them."""

    all_episodes_s: dict[str, list[float | None]]
    without_episode_s: list[dict[str, list[float | None]]]
    source: list[dict[str, np.ndarray]]
    dtypes: dict[str, str]
    fps: float

    @classmethod
    def of(cls, aligned: Dataset, source: Dataset | None) -> HeldOutDelays | None:
        """None where the aligned dataset carries no held-out delays; refused where `source` (the dataset
        align read) does not give back the aligned frames with the delays align applied: then it is not
        the dataset the aligned one was made from, and no fold could be re-aligned from it."""
        held = aligned.provenance.get("held_out_delays")
        if held is None:
            return None
        if source is None:
            raise FlexidError(
                f"{aligned.root}: its folds' delays were estimated without each test episode "
                "(held_out_delays); re-aligning a fold needs the unaligned dataset (fit --unaligned)"
            )
        out = cls(
            held["all_episodes_s"],
            held["without_episode_s"],
            source.episodes,
            {name: feature["dtype"] for name, feature in source.features.items()},
            float(aligned.provenance.get("fps", source.provenance.get("fps"))),
        )
        again = out.realigned(out.all_episodes_s)
        same = len(again) == len(aligned.episodes) and all(
            a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in b)
            for a, b in zip(again, aligned.episodes, strict=False)
        )
        if not same or len(out.without_episode_s) != len(aligned.episodes):
            raise FlexidError(
                f"{source.root}: advanced by the delays {aligned.root} applied, its episodes do not give back "
                "the aligned frames: not the dataset align read (point fit --unaligned at it)"
            )
        return out

    def realigned(self, delays: dict[str, list[float | None]]) -> list[dict[str, np.ndarray]]:
        return shift.realigned_episodes(self.source, self.dtypes, delays, self.fps)


def _largest_change_ms(a: dict, b: dict) -> float:
    pairs = [(x, y) for f in a for x, y in zip(a[f], b.get(f, []), strict=False)]
    return round(max((abs(x - y) * 1e3 for x, y in pairs if x is not None and y is not None), default=0.0), 3)


def fold_variants(
    variants: list[Variant],
    lengths: list[int],
    held: HeldOutDelays | None,
    test: list[int],
    rebuild: Callable[[list[dict[str, np.ndarray]]], list[Variant]] | None,
) -> tuple[list[Variant], list[int], dict]:
    """The fold's variants, episode lengths and delays' account: where the delays estimated without the
    test episode differ from those the aligned dataset applied, `rebuild` makes every variant again (as the
    stage made `variants`, on shared rows) from the unaligned episodes re-aligned with them; else the
    aligned dataset's variants as they are."""
    if held is None:
        return variants, lengths, {"rows": "the aligned dataset's (it carries no held-out delays)"}
    if len(test) != 1 or rebuild is None:
        raise FlexidError(f"held-out delays are per left-out episode and need a rebuild; fold tests {test}")
    delays = held.without_episode_s[test[0]]
    entry = {
        "estimated_without_episode": test[0],
        "largest_change_ms": _largest_change_ms(held.all_episodes_s, delays),
    }
    if delays == held.all_episodes_s:
        return variants, lengths, {**entry, "rows": "the aligned dataset's (its delays came out equal)"}
    fold = rebuild(held.realigned(delays))
    entry["rows"] = "re-aligned from the unaligned dataset with the delays estimated without the test episode"
    return fold, [len(e.y) for e in fold[0].episodes], entry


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


def _fold_task(fit: FitParams, seed: int, item: tuple) -> dict:
    variants, lengths, fold, delays = item
    return {**fold_scores(variants, lengths, fit, seed, fold), "delays": delays}


def loeo(
    variants: list[Variant],
    lengths: list[int],
    fit: FitParams,
    seed: int,
    workers: Workers = SERIAL,
    held: HeldOutDelays | None = None,
    rebuild: Callable[[list[dict[str, np.ndarray]]], list[Variant]] | None = None,
) -> dict:
    """The leave-one-episode-out headline: one fold per task on `workers` (each fold's variants, rows and
    episodes travel with it as arrays), summarised in fold order; each fold's aligned rows from the delays
    estimated without its test episode where `held` has them (`fold_variants`, `rebuild`: the variants
    made again from a fold's re-aligned episodes)."""
    folds = splits.loeo_folds(len(lengths), fit.loeo_max_folds)
    items = []
    for k, (val, test) in enumerate(folds):
        fold_vs, fold_lengths, delays = fold_variants(variants, lengths, held, test, rebuild)
        items.append((fold_vs, fold_lengths, (k, val, test), delays))
    per_fold = parallel.map_items(
        functools.partial(_fold_task, fit, seed),
        items,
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
        "delays": "each fold's aligned rows from delays estimated without its test episode (per_fold.delays)"
        if held is not None
        else "no held-out delays in the dataset's metadata: delays align applied (if it made the dataset) "
        "were estimated on every episode",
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
