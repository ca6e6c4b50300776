"""The structure search: which model the fit reports and exports, chosen on validation rows, never on test.

Candidates (`fit.search`): each structure (`linear`: y₀ + Lᵀφ by least squares; `network`: the seed's
sigmoid network alone; `linear+network`: y = y₀ + Lᵀφ + N(φ), started from the linear solution) × each
hidden-layer list × each λ of the network term's weight penalty × `initialisations` seeds (params seed + 0,
1, …; the linear structure has one solution and is fitted once). Each is trained on the split's training rows and stopped on its validation rows
(`fitting.fit`); a NARX with `training: free_run` is also refined on its simulation error
(`fitting.simulation_error_fit`) and keeps the refinement only where the validation free-run error is lower.
Every candidate is scored on the validation rows by the stage's headline (Euclidean RMS in mm for a
position, else the mean RMSE), in free run (for a model without output taps that is the one-step
prediction), with the divergence rule (`scoring.DIVERGENCE_MULTIPLE`): a candidate that runs away scores as
diverged and is never chosen. The lowest validation score wins; ties (within `TIE_RELATIVE`) go to the earlier candidate, and the
linear structure comes first, so a network is kept only where the validation rows pay for it (Ljung,
*System Identification*, 1999, §16.4: structures compared on validation data; MATLAB's `arxstruc`/`selstruc`
do the same for orders). The table of every candidate and the spread over initialisations per structure are
recorded.

Nested, not once. The search runs inside every training of the protocol (`protocol.train`): the exported
split searches on its validation episodes, and each leave-one-episode-out fold searches again on its own
validation episode. A search run once on the exported split's validation episodes and reused in the folds
would have looked at episodes that some folds then test (fold k tests episode k, and the exported split
validates on two of the folds' test episodes), so the LOEO interval would no longer be a held-out estimate of
the whole procedure (Cawley and Talbot, JMLR 2010: selection outside the resampling biases the estimate
optimistically). The cost is the search's fits per fold: with the defaults (three structures, one hidden list,
three initialisations) seven fits of which one is a least-squares solve, for the reported model only: the
comparisons (unaligned data, static map, frame-random split) fit the model's own structure once. Measured on
the simulated rig (forward and inverse, five folds, two Ray workers): 721 s wall on the shared 2-core
machine at a load average of 10 (the main process's own CPU: 94 s; the folds ran in the workers);
`search.initialisations` and `loeo_max_folds` are the levers.

Before the structures, the regressors (`regressor_search`, in `protocol.train`): feature set and taps by
least squares on the same validation rows; the candidates here are then fitted on the winner's rows.

The same validation rows also stop Levenberg–Marquardt (as trainlm does); the test rows are read by no step
here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.evaluation import scoring
from pipeline.evaluation.splits import Split
from pipeline.nn import fitting, lm

# a later candidate must beat the best so far by more than this fraction of its validation error to replace
# it: closer is a tie, which the earlier (simpler) candidate wins. A linear+network whose network term did
# not move from zero scores the linear model's error to the 6th digit; no validation set resolves that (the
# standard error of an RMSE over n rows is about RMSE/sqrt(2n): 0.01 % needs n of 50 million)
TIE_RELATIVE = 1e-4

log = logging.getLogger("flexid.fit")
# (model, reason) already logged in this process: a skip repeats for every candidate of every fold
_SKIPS_LOGGED: set[tuple[str, str]] = set()


def _log_skip(model: str, why: str) -> None:
    """Say once per model and reason that `training: free_run` was not done, and why (else only fit.json's
    `simulation_error` says it, and a user reads the fit as refined on its free-run error)."""
    if (model, why) not in _SKIPS_LOGGED:
        _SKIPS_LOGGED.add((model, why))
        log.warning(
            "%s: training: free_run refinement skipped (%s); the series-parallel fit is kept "
            "(fit.json: simulation_error)",
            model,
            why,
        )


@dataclass(frozen=True)
class Candidate:
    structure: str
    hidden: tuple[int, ...]
    activation: str
    initialisation: int  # seed offset from the params seed
    regularisation: float = 0.0  # λ on the network term's weights

    def label(self) -> str:
        if self.structure == "linear":
            return "linear"
        return f"{self.group()} init {self.initialisation}"

    def group(self) -> str:
        if self.structure == "linear":
            return "linear"
        return f"{self.structure} {list(self.hidden)} lambda {self.regularisation:g}"


def candidates(
    structures: list[str],
    hidden: list[list[int]],
    activation: str,
    initialisations: int,
    regularisation: list[float] = (0.0,),
) -> list[Candidate]:
    """The search's candidates in a fixed order: linear first (it wins ties), then each network structure
    × hidden list × λ × initialisation."""
    out = []
    for structure in sorted(structures, key=lambda s: s != "linear"):
        if structure == "linear":
            out.append(Candidate("linear", (), activation, 0))
            continue
        for h in hidden:
            for lam in regularisation:
                out.extend(Candidate(structure, tuple(h), activation, k, lam) for k in range(initialisations))
    return out


def validation_split(split: Split, rows, memory: int) -> Split:
    """The split with its validation rows in the test slot and their stretches as free-run segments (per
    episode, from `memory` frames before its first validation row to its last), so that the one free-run
    simulation and scoring code scores validation rows. A validation stretch starts from measured outputs of
    validation frames only (the blocks split's gap keeps them off training frames)."""
    val = split.parts[1]
    segments = []
    for e in np.unique(rows.episode[val]):
        t = rows.t[val][rows.episode[val] == e]
        segments.append((int(e), max(0, int(t.min()) - memory), int(t.max()) + 1))
    return Split(
        split.scheme,
        [split.parts[0], val, val],
        segments,
        split.episodes,
        f"validation rows of: {split.label}",
        split.train_segments,
    )


def _val_segments(val_split: Split) -> list[tuple[int, int, int]]:
    return list(val_split.segments)


def validation_scores(variant, val_split: Split, fitted: fitting.Fitted) -> dict[str, float | None]:
    """The headline (mm or the outputs' unit) of `fitted` on the validation rows, one-step and free run,
    with the divergence rule; None where it diverged."""
    y = variant.rows.y[val_split.parts[2]]
    predict = scoring.network_predictor(fitted.net)
    one = predict(variant.rows.x[val_split.parts[2]])
    out = {"one_step": scoring.headline(scoring.scores(variant.spec, y, one))}
    if variant.spec.output_taps and val_split.scheme != "random":
        free = scoring.free_run(variant.spec, predict, variant.episodes, val_split, variant.rows)
        out["free_run"] = scoring.headline(scoring.scores(variant.spec, y, free))
    else:
        out["free_run"] = out["one_step"]
    return out


def _key(score: float | None) -> float:
    return np.inf if score is None else score


def _fit_candidate(
    variant,
    split: Split,
    val_split: Split,
    candidate: Candidate,
    config: lm.LMConfig,
    free_run,
    seed: int,
    progress,
) -> tuple[fitting.Fitted, dict, dict[str, Any]]:
    fitted = fitting.fit(
        variant.rows.x,
        variant.rows.y,
        split.parts,
        list(candidate.hidden),
        candidate.activation,
        config,
        seed + candidate.initialisation,
        progress,
        candidate.structure,
        candidate.regularisation,
    )
    scores = validation_scores(variant, val_split, fitted)
    row: dict[str, Any] = {
        "candidate": candidate.label(),
        "group": candidate.group(),
        "structure": candidate.structure,
        "hidden": list(candidate.hidden),
        "regularisation": candidate.regularisation,
        "seed": seed + candidate.initialisation,
        "stop_reason": fitted.result.stop_reason,
        "epochs": fitted.result.epochs,
        "validation": scores,
    }
    if variant.spec.training == "free_run" and variant.spec.output_taps and split.scheme != "random":
        sim_config = lm.LMConfig(
            **{**config.__dict__, "epochs": free_run.epochs, "max_fail": free_run.max_fail}
        )
        refined, record = fitting.simulation_error_fit(
            fitted,
            variant.spec,
            variant.episodes,
            split.train_segments,
            _val_segments(val_split),
            free_run.horizon_frames,
            sim_config,
        )
        if refined is None:
            _log_skip(variant.spec.name, record["skipped"])
        else:
            refined_scores = validation_scores(variant, val_split, refined)
            record["validation"] = refined_scores
            record["kept"] = _key(refined_scores["free_run"]) < _key(scores["free_run"])
            if record["kept"]:
                fitted, scores = refined, refined_scores
        fitted.free_run = record
        row["simulation_error"] = record
        row["validation"] = scores
    return fitted, scores, row


def _spread(table: list[dict], mode: str) -> dict:
    """Per structure (and hidden list): the validation scores over its initialisations."""
    groups: dict[str, list[float | None]] = {}
    for row in table:
        groups.setdefault(row["group"], []).append(row["validation"][mode])
    out = {}
    for group, values in groups.items():
        finite = [v for v in values if v is not None]
        out[group] = {
            "initialisations": len(values),
            "diverged": len(values) - len(finite),
            "min": min(finite) if finite else None,
            "median": float(np.median(finite)) if finite else None,
            "max": max(finite) if finite else None,
        }
    return out


def select(
    variant,
    split: Split,
    structures: list[str],
    hidden: list[list[int]],
    activation: str,
    initialisations: int,
    config: lm.LMConfig,
    free_run,
    seed: int,
    progress_factory=None,
    regularisation: list[float] = (0.0,),
) -> fitting.Fitted:
    """Fit every candidate on `split`'s training rows and return the one with the lowest validation score,
    with the search's record (`Fitted.selection`). Without validation rows nothing can be compared: the
    first structure alone is fitted (its record says so)."""
    pool = candidates(structures, hidden, activation, initialisations, regularisation)
    if len(split.parts[1]) == 0:
        pool = pool[:1]
    val_split = validation_split(split, variant.rows, variant.spec.memory)
    mode = "free_run"
    best: tuple[float, fitting.Fitted, dict] | None = None
    table = []
    for candidate in pool:
        progress = progress_factory(candidate) if progress_factory is not None else None
        fitted, scores, row = _fit_candidate(
            variant, split, val_split, candidate, config, free_run, seed, progress
        )
        table.append(row)
        if best is None or _key(scores[mode]) < best[0] * (1 - TIE_RELATIVE):
            best = (_key(scores[mode]), fitted, row)
    assert best is not None  # the pool is never empty
    _, chosen, row = best
    gate = None
    if len(split.parts[1]) and identity_applies(variant.spec):
        chosen, row, gate = _identity_gate(variant, split, val_split, chosen, row, seed)
        table.insert(0, gate.pop("row"))
    chosen.selection = {
        "scored_on": "validation rows of the split (never its test rows)"
        if len(split.parts[1])
        else "no validation rows: the first structure, not searched",
        "metric": f"{mode} headline: Euclidean RMS (mm) for position outputs, else the mean RMSE "
        "(outputs' units), divergence rule applied; lower is better",
        "chosen": row["candidate"],
        # the score it was chosen on: what a sweep over settings the search does not cover compares
        "validation": row["validation"][mode],
        "structure": row["structure"],
        "hidden": row["hidden"],
        "regularisation": row["regularisation"],
        "seed": row["seed"],
        "table": table,
        "spread_over_initialisations": _spread([r for r in table if r["structure"] != "identity"], mode),
    }
    if gate is not None:
        chosen.selection["identity_gate"] = gate
    return chosen


def identity_applies(spec) -> bool:
    """Whether "output = input" (or a derived block such as rigid FK) is a model of these outputs: same
    count and known, equal units (`Spec.identity_columns`), and no first output tap (there the trivial
    model is the last output, and a NARX's own structure holds it)."""
    return spec.identity_columns() is not None and 1 not in spec.output_taps


def _identity_gate(variant, split: Split, val_split: Split, winner, row: dict, seed: int):
    """The search starts from the identity where it applies: the structure search's winner is kept only
    where its validation rows pay for the deviation, i.e. the paired block-bootstrap interval of (winner's
    validation RMSE − the identity's) lies below zero (`intervals.paired_block_rmse`); otherwise the
    identity is the model. The same rule foldalign's KUKA protocol applies (`kuka.stepwise`), here inside
    every training, so each fold decides on its own validation episode."""
    from pipeline.evaluation import intervals

    label, columns = variant.spec.identity_columns()
    k = variant.spec.input_taps.index(min(variant.spec.input_taps))
    width = len(variant.spec.regressor_columns)
    identity = fitting.identity(
        variant.rows.x, variant.rows.y, split.parts, [k * width + j for j in columns], seed
    )
    scores = validation_scores(variant, val_split, identity)
    val = val_split.parts[2]
    y = variant.rows.y[val]

    def predictions(fitted: fitting.Fitted) -> np.ndarray:
        predict = scoring.network_predictor(fitted.net)
        if variant.spec.output_taps:
            return scoring.free_run(variant.spec, predict, variant.episodes, val_split, variant.rows)
        return predict(variant.rows.x[val])

    what = "input u" if label == "input" else f"derived {label}"
    identity_row = {
        "candidate": f"identity (output = {what}(t-{min(variant.spec.input_taps)}))",
        "group": "identity",
        "structure": "identity",
        "hidden": [],
        "regularisation": 0.0,
        "seed": seed,
        "stop_reason": identity.result.stop_reason,
        "epochs": 0,
        "validation": scores,
    }
    winner_y = predictions(winner)
    if not np.all(np.isfinite(winner_y)):
        pair = {"difference": None, "ci95": [np.inf, np.inf], "note": "the winner diverged on validation"}
    else:
        pair = intervals.paired_block_rmse(y, winner_y, predictions(identity), seed)
    kept = pair["ci95"][1] < 0
    gate = {
        "rule": "the search's winner is kept only where the paired block-bootstrap interval of its validation "
        "RMSE minus the identity's lies below zero; otherwise the identity is the model",
        "identity": identity_row["candidate"],
        "winner": row["candidate"],
        "paired_rmse_difference": pair,
        "kept": bool(kept),
        "row": identity_row,
    }
    if kept:
        return winner, row, gate
    identity.structure = "linear"  # saved as the linear map it is (weights fixed, not fitted)
    return identity, identity_row, gate
