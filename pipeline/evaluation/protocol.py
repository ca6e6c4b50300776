"""One model on one split: train it (the structure search of `selection`: least squares, Levenberg–
Marquardt, and for a NARX the simulation-error refinement, chosen on validation rows), score it
one step ahead and in free run on the split's test rows, and score the baselines beside it on the same rows
(the trivial predictor, the least-squares ARX/FIR on the same regressors, the anchors).

Nothing here reads a test row before scoring: the network's scaler and weights come from the training
rows (`fitting.fit`), its early stop from the validation rows, the linear model and the trivial rule's
mean from the training rows, the anchors from the split's training stretches."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from pipeline.evaluation import baselines, regressor_search, scoring, selection, verdicts
from pipeline.evaluation.splits import Split
from pipeline.nn import fitting, lm
from pipeline.nn import spec as specs
from pipeline.params import AnchorParams, FitParams, LMParams, NetworkParams

MODES = verdicts.MODES


def lm_config(params: LMParams) -> lm.LMConfig:
    """The trainer's settings from the params' `lm` section."""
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
class Variant:
    """One model to fit on a split: a resolved specification, its episodes, rows, network and trainer, its
    own structure (`fit.models[].structure`) and whether the structure search applies to it (not to the
    seed's ten-layer network, a fixed comparison)."""

    label: str
    spec: specs.Spec
    episodes: list[specs.Episode]
    rows: specs.Rows
    network: NetworkParams | None
    lm: LMParams | None
    structure: str = "linear+network"
    searched: bool = True
    # the regressor search (`regressor_search`): this variant's feature set and taps label, and the
    # candidates (feature sets x taps, on this variant's rows) its training chooses among
    feature_set: str = "raw"
    regressor_label: str = ""
    regressor_sets: list[Variant] = field(default_factory=list)
    regressor_notes: dict = field(default_factory=dict)


def train(variant: Variant, split: Split, fit: FitParams, seed: int, desc: str) -> fitting.Fitted:
    """The variant's model on the split's training rows: the structure search's validation winner
    (`selection.select`: every candidate trained on the training rows, stopped and scored on the
    validation rows), or, for a variant outside the search, its own network. Where the variant carries
    regressor candidates (`regressor_search`), the regressors are chosen first, by least squares on the
    same validation rows, and the structures searched on the winner's rows (`Fitted.regressors`)."""
    choice = regressor_search.choose(variant, split) if variant.searched else None
    if choice is not None:
        variant = choice.chosen
    if variant.searched:
        structures = list(fit.search.structures) or [variant.structure]
        hidden = [n.hidden for n in fit.candidate_networks()]
        initialisations = fit.search.initialisations
        regularisation = list(fit.search.regularisation)
    else:
        structures, hidden, initialisations = [variant.structure], [variant.network.hidden], 1
        # the seed's network as it was trained (no penalty); the other fixed comparisons: the search's first λ
        regularisation = [0.0 if variant.label == "seed_network" else fit.search.regularisation[0]]

    def progress_factory(candidate: selection.Candidate):
        if candidate.structure == "linear":
            return None
        bar = tqdm(
            total=variant.lm.epochs,
            desc=f"{desc} {candidate.label()}",
            unit="epoch",
            leave=False,
            mininterval=1.0,
        )

        def progress(epoch, perf, val):
            bar.update(1)
            bar.set_postfix(mse=f"{perf:.2e}", val=f"{val:.2e}", refresh=False)
            if epoch >= variant.lm.epochs:
                bar.close()

        return progress

    fitted = selection.select(
        variant,
        split,
        structures,
        hidden,
        variant.network.activation,
        initialisations,
        lm_config(variant.lm),
        fit.free_run,
        seed,
        progress_factory,
        regularisation,
    )
    if choice is not None:
        fitted.regressors = choice
        fitted.selection["regressors"] = choice.record
    return fitted


def scored_variant(variant: Variant, fitted: fitting.Fitted) -> Variant:
    """The variant whose rows `fitted` reads: the regressor search's winner where one ran, else `variant`."""
    return variant if fitted.regressors is None else fitted.regressors.chosen


def linear_baselines(variant: Variant, fitted: fitting.Fitted) -> dict[str, tuple[Variant, str]]:
    """The least-squares baselines and what they are: `linear` on the raw inputs (the taps validation
    chose where the regressor search ran, else the model's own regressors) and, where the search had the
    rig's kinematics, `kinematic_fir` on them (taps chosen on the same validation rows)."""
    choice = fitted.regressors
    if choice is None:
        return {"linear": (variant, "least squares on the same regressors (ARX/FIR)")}
    raw = choice.best.get("raw", variant)
    out = {
        "linear": (
            raw,
            f"least squares on the raw inputs (ARX/FIR), {raw.regressor_label} chosen on validation",
        )
    }
    if "kinematic" in choice.best:
        kin = choice.best["kinematic"]
        what = kin.spec.derived[0].columns[0].unit_source
        out["kinematic_fir"] = (
            kin,
            f"least squares on the {what} (FIR), {kin.regressor_label} chosen on validation",
        )
    return out


def score_linear_baselines(variant: Variant, split: Split, fitted: fitting.Fitted) -> dict[str, dict]:
    """Each of `linear_baselines` fitted on the split's training rows and scored at its test rows."""
    out = {}
    for name, (base, method) in linear_baselines(variant, fitted).items():
        out[name] = {"method": method, **assess(base, split, baselines.linear(base.rows, split))}
    return out


def assess(variant: Variant, split: Split, predict: scoring.Predictor) -> dict:
    """One-step and free-run scores of a predictor at the split's test rows."""
    test = split.parts[2]
    y = variant.rows.y[test]
    one = predict(variant.rows.x[test])
    free = scoring.free_run(variant.spec, predict, variant.episodes, split, variant.rows)
    return {
        "one_step": scoring.scores(variant.spec, y, one),
        "free_run": scoring.scores(variant.spec, y, free),
    }


def network_summary(fitted: fitting.Fitted, epochs: int) -> dict:
    """What was trained (the chosen structure) and why it stopped (a validation stop, or which limit)."""
    out = {
        "structure": fitted.structure,
        "hidden": fitted.hidden,
        "activation": fitted.activation,
        "parameters": sum(p.numel() for p in fitted.net.core.parameters()),
        "trainer": "none: the identity 'output = input', weights fixed (kept on validation)"
        if fitted.result.stop_reason.startswith("identity")
        else "least squares (closed form)"
        if fitted.structure == "linear"
        else "Levenberg–Marquardt (series-parallel: measured past outputs as inputs), from the linear solution"
        if fitted.structure == "linear+network"
        else "Levenberg–Marquardt (series-parallel: measured past outputs as inputs), random start",
        "stop_reason": fitted.result.stop_reason,
        "epochs": fitted.result.epochs,
        "epoch_limit": epochs,
        "best_epoch": fitted.result.best_epoch,
        "validation_stop_before_limit": fitted.result.stop_reason.startswith("validation stop"),
    }
    if fitted.free_run is not None:
        out["simulation_error_training"] = fitted.free_run
    if fitted.selection is not None:
        out["selection"] = fitted.selection
    return out


def input_range(fitted: fitting.Fitted, x: np.ndarray) -> dict:
    """Rows of `x` outside the model's training range (the training rows' [min, max])."""
    low, high = fitted.net.training_range()
    return scoring.out_of_range(low.numpy(), high.numpy(), x)


def score_all(
    variant: Variant,
    split: Split,
    fitted: fitting.Fitted,
    anchors: AnchorParams,
    with_anchors: bool,
) -> dict:
    """The network and every baseline on the split's test rows, and where the network loses."""
    entry = {"network": assess(scored_variant(variant, fitted), split, scoring.network_predictor(fitted.net))}
    entry.update(score_linear_baselines(variant, split, fitted))
    rule, trivial = baselines.trivial(variant.spec, variant.rows, split)
    entry["trivial"] = {"rule": rule, **assess(variant, split, trivial)}
    if with_anchors:
        entry["anchors"] = baselines.anchors_for(variant.spec, variant.episodes, variant.rows, split, anchors)
    entry["network_loses_to"] = verdicts.losses(entry)
    return entry


def fit_on_split(
    variant: Variant, split: Split, fit: FitParams, seed: int, desc: str, with_anchors: bool
) -> tuple[fitting.Fitted, dict]:
    """Train the variant on the split and score it with its baselines: the trained network, and its
    specification, split, training summary and test scores."""
    fitted = train(variant, split, fit, seed, desc)
    return fitted, {
        "spec": scored_variant(variant, fitted).spec.describe(),
        "split": split.describe(),
        "network": network_summary(fitted, variant.lm.epochs),
        "test": score_all(variant, split, fitted, fit.anchors, with_anchors),
    }


def score_saved(
    net,
    saved_baselines: dict | None,
    variant: Variant,
    split: Split,
) -> dict:
    """A saved model and the baselines trained with it (their coefficients and training mean travel in its
    config) on the split's test rows: nothing is refitted on the rows being scored."""
    entry: dict = {"network": assess(variant, split, scoring.network_predictor(net))}
    if saved_baselines:
        theta = np.asarray(saved_baselines["linear_theta"])
        entry["linear"] = {"method": "least squares on the model's training rows (ARX/FIR, same regressors)"}
        entry["linear"].update(assess(variant, split, baselines.linear_predictor(theta)))
        mean = np.asarray(saved_baselines["train_output_mean"])
        rule, trivial = baselines.trivial_rule(variant.spec, mean)
        entry["trivial"] = {"rule": rule, **assess(variant, split, trivial)}
        entry["network_loses_to"] = verdicts.losses(entry)
    return entry
