"""KUKA KR300 reference → link, one model per axis, chosen on validation (issue 22).

One trajectory, split into contiguous blocks (`splits.blocks`: train, validation, test, each later block
past a gap of the model's memory). The three moving axes are nearly collinear within it (r ≈ −0.99), so a
model that mixes axes extrapolates badly; each axis gets its own model of its own reference
(`specs.expand`, per_output: axis). Most test rows lie outside the training block's range, where a model
without unit gain drifts. Per axis, the candidates:

- "link = reference": the link follows its reference, u(t) (no parameter);
- FIR: least squares on the reference taps and a bias (`baselines.linear`);
- "link = reference" plus deviations: least squares on the target y − u(t) of some of three terms
  (`DEVIATION_TERMS`), so that the empty correction IS "link = reference": a gain on u(t) (a deflection
  proportional to the angle: a compliant drive under a load that grows with it), the lags u(t−k) − u(t)
  (the servo's lag and filter) and an offset (all three span the FIR itself);
- flexid's model (`protocol.train`: linear, network and linear+network, searched on the validation block).

The choice starts from "link = reference" and keeps a deviation only where the validation block pays for it
(`stepwise`): a forward stepwise order search (as `arxstruc`/`selstruc` compare orders on validation data;
Ljung, *System Identification*, 1999, §16.4) whose moves are one more term or the FIR itself (the
baseline at full strength is a candidate: a winner it is, the choice is "at" it), taking the lowest
validation RMSE among the moves whose paired block-bootstrap interval of that model's RMSE minus the
current one's, on the validation block, lies below zero; flexid's searched model is the last deviation,
over the current choice (the FIR included), kept on the same condition. Each step's options and every
candidate's paired validation difference against "link = reference" and the FIR (`validation_table`)
are recorded. The plain
lowest-validation choice is recorded beside it (`lowest_validation`). Why not the lowest validation RMSE
alone: with one trajectory, the blocks see different motion (the test block is the arm settling at its home
pose), and a term that improves the validation block by less than its own uncertainty is a fit to that
block's conditions: on A2 the offset lowers the validation RMSE by 0.10 mrad with an interval that straddles
zero, and costs 0.37 mrad on the test block (`blocks` in each axis's entry: link − reference's mean per
block). Every candidate's test score is reported beside the choice, and the verdict compares the chosen
model with the best baseline (of "link = reference" and the FIR) on the test block, with a paired
block-bootstrap interval of the RMSE difference; the intervals against each of the two are listed too."""

from __future__ import annotations

import itertools

import numpy as np

from pipeline.evaluation import baselines, intervals, protocol, scoring, splits, verdicts
from pipeline.lerobot_io.dataset import Dataset
from pipeline.nn import spec as specs
from pipeline.params import FitParams, ModelSpecParams

BOOTSTRAP_BLOCKS = 10  # contiguous blocks of the test rows resampled for the paired interval
BOOTSTRAP_RESAMPLES = 2000


# the deviations from "link = reference" a candidate may add, each by least squares on y − u(t)
DEVIATION_TERMS = ("gain", "lag taps", "offset")


def deviation_design(x: np.ndarray, zero: int, terms: tuple[str, ...]) -> np.ndarray:
    """The columns of `terms`: gain u(t), lag taps u(t−k) − u(t) (every other tap), offset 1."""
    others = [k for k in range(x.shape[1]) if k != zero]
    columns = {
        "gain": x[:, [zero]],
        "lag taps": x[:, others] - x[:, [zero]],
        "offset": np.ones((len(x), 1)),
    }
    return np.column_stack([columns[t] for t in terms])


def deviation_theta(x: np.ndarray, y: np.ndarray, zero: int, terms: tuple[str, ...]) -> np.ndarray:
    """Least squares of y − u(t) on the deviation `terms` (`deviation_design`)."""
    theta, *_ = np.linalg.lstsq(deviation_design(x, zero, terms), y - x[:, [zero]], rcond=None)
    return theta


def deviation_predictor(theta: np.ndarray, zero: int, terms: tuple[str, ...]) -> scoring.Predictor:
    def predict(x: np.ndarray) -> np.ndarray:
        return x[:, [zero]] + deviation_design(x, zero, terms) @ theta

    return predict


def deviation_candidates(n_taps: int) -> list[tuple[str, ...]]:
    """Every subset of `DEVIATION_TERMS` (the empty one and the full one included), in a fixed order;
    without other taps than 0 there are no lag terms."""
    terms = [t for t in DEVIATION_TERMS if t != "lag taps" or n_taps > 1]
    return [c for r in range(len(terms) + 1) for c in itertools.combinations(terms, r)]


def stepwise(
    y: np.ndarray, predicted: dict[tuple[str, ...], np.ndarray], network: np.ndarray | None, seed: int
) -> tuple[tuple[str, ...] | str, list[dict]]:
    """The forward stepwise choice on the validation rows `y`: from no term ("link = reference"), move to
    one of the options (the current term set plus one more term, or the FIR: every term at once, the
    baseline at full strength, a move of its own so that a FIR paid for as a whole is not refused for want
    of a paid first term) whose paired block-bootstrap interval of (its RMSE − the current one's) lies below
    zero, the lowest validation RMSE among them (a lower option whose interval straddles zero blocks no
    paid one); stop where none is paid. Then flexid's model (`network`), a deviation over the current
    choice (the FIR included), kept on the same condition. `predicted`: the validation predictions by term
    set, every subset present. Returns the chosen term set (or "network") and every step taken or refused,
    each with the options it weighed (the validation table of that step)."""

    def rmse(p: np.ndarray) -> float:
        return float(np.sqrt(np.mean((y - p) ** 2)))

    fir = tuple(DEVIATION_TERMS)
    current: tuple[str, ...] = ()
    steps = []
    while True:
        grown = [tuple(t for t in DEVIATION_TERMS if t in {*current, extra}) for extra in DEVIATION_TERMS]
        options = list(dict.fromkeys(t for t in [*grown, fir] if t != current and t in predicted))
        if not options:
            break
        pairs = {
            terms: paired_test_interval(y, predicted[terms], predicted[current], seed) for terms in options
        }
        table = [
            {"to": list(terms), "validation_rmse": rmse(predicted[terms]), **_interval(pairs[terms])}
            for terms in options
        ]
        paid = [terms for terms in options if pairs[terms]["ci95"][1] < 0]
        best = min(paid or options, key=lambda terms: rmse(predicted[terms]))
        steps.append({"from": list(current), "to": list(best), **_step(pairs[best]), "options": table})
        if not paid:
            break
        current = best
    if network is None:
        return current, steps
    pair = paired_test_interval(y, network, predicted[current], seed)
    steps.append({"from": list(current), "to": "flexid model", **_step(pair)})
    return ("network" if pair["ci95"][1] < 0 else current), steps


def _interval(pair: dict) -> dict:
    """A paired validation difference as the metrics state it; `paid`: its interval lies below zero."""
    return {
        "validation_rmse_difference": pair["difference"],
        "ci95": pair["ci95"],
        "paid": pair["ci95"][1] < 0,
    }


def _step(pair: dict) -> dict:
    interval = _interval(pair)
    return {**interval, "kept": interval.pop("paid")}


def _name(terms: tuple[str, ...]) -> str:
    if not terms:
        return "link = reference"
    if set(terms) == set(DEVIATION_TERMS):
        return "FIR"  # the full set spans the FIR's regressors: the same least-squares fit
    return "reference + " + " + ".join(terms)


def block_statistics(rows: specs.Rows, split: splits.Split, zero: int) -> dict:
    """Per block, the reference's range and link − reference's mean and standard deviation: the data a
    choice of deviation terms rests on (read by no choice)."""
    out = {}
    for name, part in zip(("train", "validation", "test"), split.parts, strict=True):
        reference = rows.x[part, zero]
        gap = rows.y[part, 0] - reference
        out[name] = {
            "reference_range": [round(float(reference.min()), 6), round(float(reference.max()), 6)],
            "link_minus_reference_mean": round(float(gap.mean()), 7),
            "link_minus_reference_std": round(float(gap.std()), 7),
        }
    return out


def _rmse(score: dict) -> float | None:
    return scoring.headline(score)


def paired_test_interval(
    y: np.ndarray, mine: np.ndarray, theirs: np.ndarray, seed: int, blocks: int = BOOTSTRAP_BLOCKS
) -> dict:
    """RMSE(mine) − RMSE(theirs) on the rows `y` (the test block, or the validation block for a choice) and
    its 95 % percentile interval from resampling `blocks` contiguous blocks of rows (a moving-block bootstrap
    with fixed blocks: rows within a block are correlated in time; Künsch 1989), both models on the same
    draws (paired)."""
    edges = np.linspace(0, len(y), blocks + 1).astype(int)
    sq_mine = [np.sum((y[a:b] - mine[a:b]) ** 2) for a, b in itertools.pairwise(edges)]
    sq_theirs = [np.sum((y[a:b] - theirs[a:b]) ** 2) for a, b in itertools.pairwise(edges)]
    counts = np.diff(edges) * y.shape[1]
    sq_mine, sq_theirs = np.asarray(sq_mine), np.asarray(sq_theirs)

    def difference(pick: np.ndarray) -> float:
        n = counts[pick].sum()
        return float(np.sqrt(sq_mine[pick].sum() / n) - np.sqrt(sq_theirs[pick].sum() / n))

    point = difference(np.arange(blocks))
    ci = intervals.bootstrap_groups(
        blocks, {"d": difference}, np.random.default_rng(seed), BOOTSTRAP_RESAMPLES
    )["d"]
    return {"difference": point, "ci95": ci, "blocks": blocks, "resamples": BOOTSTRAP_RESAMPLES}


def _sentence(model: str, baseline: str, pair: dict, unit: str) -> str:
    d, (lo, hi) = pair["difference"], pair["ci95"]
    span = f"{d:+.3g} {unit} (95 % block-bootstrap interval [{lo:+.3g}, {hi:+.3g}])"
    if hi < 0:
        return f"{model} beats {baseline}: RMSE difference {span}"
    if lo > 0:
        return f"{model} loses to {baseline}: RMSE difference {span}"
    if d == 0 and lo == 0 and hi == 0:
        return f"{model} is {baseline}: the same predictions"
    return f"{model} and {baseline} do not differ on the test block: RMSE difference {span}"


def axis_model(
    model: ModelSpecParams,
    dataset: Dataset,
    fractions: tuple[float, float, float],
    fit: FitParams,
    seed: int,
    desc: str,
) -> dict:
    """One axis: every candidate on the same blocks, the validation winner, and its verdict."""
    spec = specs.resolve(model, dataset.features, dataset.provenance, dataset.root)
    if 0 not in spec.input_taps:
        raise ValueError(f"{spec.name}: 'link = reference' needs input tap 0 (taps {spec.input_taps})")
    zero = spec.input_taps.index(0)
    episodes = specs.episodes_for(spec, dataset.episodes)
    rows = specs.rows(spec, episodes)
    split = splits.blocks(rows, [len(e.y) for e in episodes], fractions, spec.memory)
    network, lm_params = fit.effective()
    variant = protocol.Variant("network", spec, episodes, rows, network, lm_params)
    train = split.parts[0]
    fitted = protocol.train(variant, split, fit, seed, desc)
    predictors = {
        "link = reference": lambda x: x[:, [zero]],
        "FIR": baselines.linear(rows, split),
    }
    by_terms = {(): predictors["link = reference"]}
    for terms in deviation_candidates(len(spec.input_taps))[1:]:
        theta = deviation_theta(rows.x[train], rows.y[train], zero, terms)
        by_terms[terms] = (
            predictors["FIR"] if _name(terms) == "FIR" else deviation_predictor(theta, zero, terms)
        )
        predictors.setdefault(_name(terms), by_terms[terms])
    flexid = f"flexid model ({fitted.structure})"
    predictors[flexid] = scoring.network_predictor(fitted.net)
    val, test = split.parts[1], split.parts[2]
    validation = {
        name: _rmse(scoring.scores(spec, rows.y[val], predict(rows.x[val])))
        for name, predict in predictors.items()
    }
    on_validation = {name: predict(rows.x[val]) for name, predict in predictors.items()}
    terms, steps = stepwise(
        rows.y[val],
        {t: predict(rows.x[val]) for t, predict in by_terms.items()},
        on_validation[flexid],
        seed,
    )
    # every candidate on the validation block against "link = reference" and the FIR, paired (what the
    # choice saw; the steps hold the intervals each move was decided on)
    validation_table = {
        name: {
            "validation_rmse": validation[name],
            **{
                f"minus_{key}": _interval(paired_test_interval(rows.y[val], p, on_validation[ref], seed))
                for key, ref in (("link_equals_reference", "link = reference"), ("fir", "FIR"))
            },
        }
        for name, p in on_validation.items()
    }
    chosen = flexid if terms == "network" else _name(terms)
    tested = {
        name: protocol.assess(variant, split, predict)["one_step"] for name, predict in predictors.items()
    }
    baseline_names = ["link = reference", "FIR"]
    best = verdicts.lowest({name: _rmse(tested[name]) for name in baseline_names})
    y = rows.y[test]
    mine = predictors[chosen](rows.x[test])
    against = {
        name: paired_test_interval(y, mine, predictors[name](rows.x[test]), seed) for name in baseline_names
    }
    pair = against[best]
    unit = spec.outputs[0].unit
    return {
        "spec": spec.describe(),
        "split": split.describe(),
        "search": fitted.selection,
        "validation_rmse": validation,
        "chosen": chosen,
        "chosen_on": "forward stepwise from 'link = reference' on the validation block: a term (then flexid's "
        "model) is kept only where the paired block-bootstrap interval of the validation RMSE difference lies "
        "below zero (the test block is read by no choice)",
        "selection_steps": steps,
        "validation_table": validation_table,
        "lowest_validation": verdicts.lowest(validation),
        "test": tested,
        "test_rmse": {name: _rmse(s) for name, s in tested.items()},
        # the level each candidate lands at on the test block, where the reference is nearly still: the
        # verdicts there are decided mostly by it (against blocks.test.link_minus_reference_mean)
        "test_mean_error": {
            name: round(float(np.mean(predict(rows.x[test]) - rows.y[test])), 7)
            for name, predict in predictors.items()
        },
        "best_baseline": best,
        "paired_difference": pair,
        "verdict": _sentence(f"the chosen model ({chosen})", best, pair, unit),
        "paired_differences": {
            "note": "chosen minus each baseline on the test block (RMSE, the output's unit), paired",
            **against,
        },
        "verdicts": {
            name: _sentence(f"the chosen model ({chosen})", name, p, unit) for name, p in against.items()
        },
        "blocks": block_statistics(rows, split, zero),
        "range_coverage": protocol.input_range(fitted, rows.x[test]),
    }


def per_axis(
    model: ModelSpecParams,
    dataset: Dataset,
    fractions: tuple[float, float, float],
    fit: FitParams,
    seed: int,
    desc: str,
) -> dict:
    """`axis_model` for every output channel of `model` (per_output: axis)."""
    models = specs.expand(model.model_copy(update={"per_output": "axis"}), dataset.features)
    out = {
        m.name.split(".")[-1]: axis_model(m, dataset, fractions, fit, seed, f"{desc} {m.name}")
        for m in models
    }
    verdicts = {axis: entry["verdict"] for axis, entry in out.items()}
    return {"axes": out, "verdicts": verdicts}
