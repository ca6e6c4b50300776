"""KUKA KR300 reference → link, one model per axis, chosen on validation (issue 22).

One trajectory, split into contiguous blocks (`splits.blocks`: train, validation, test, each later block
past a gap of the model's memory). The three moving axes are nearly collinear within it (r ≈ −0.99), so a
model that mixes axes extrapolates badly; each axis gets its own model of its own reference
(`specs.expand`, per_output: axis). Most test rows lie outside the training block's range, where a model
without unit gain drifts. Per axis, the candidates:

- "link = reference": the link follows its reference, u(t) (no parameter);
- FIR: least squares on the reference taps and a bias (`baselines.linear`);
- reference + FIR of its deviations: link(t) = u(t) + Σₖ bₖ (u(t−k) − u(t)) + c, least squares; the unit
  static gain of the drive is built in (the reference's own level passes through), so outside the training
  range it extrapolates like "link = reference" and adds only the lag and the filter the taps resolve;
- flexid's model (`protocol.train`: linear, network and linear+network, searched on the validation block).

The candidate with the lowest validation RMSE is the axis's model; every candidate's test score is reported
beside it, and the verdict compares the chosen model with the best baseline (of "link = reference" and the
FIR) on the test block, with a paired block-bootstrap interval of the RMSE difference."""

from __future__ import annotations

import itertools

import numpy as np

from pipeline.evaluation import baselines, intervals, protocol, scoring, splits, verdicts
from pipeline.lerobot_io.dataset import Dataset
from pipeline.nn import spec as specs
from pipeline.params import FitParams, ModelSpecParams

BOOTSTRAP_BLOCKS = 10  # contiguous blocks of the test rows resampled for the paired interval
BOOTSTRAP_RESAMPLES = 2000


def deviation_theta(x: np.ndarray, y: np.ndarray, zero: int) -> np.ndarray:
    """Least squares of y − u(t) on the deviations u(t−k) − u(t) (the other taps) and a bias."""
    others = [k for k in range(x.shape[1]) if k != zero]
    design = np.column_stack([x[:, others] - x[:, [zero]], np.ones(len(x))])
    theta, *_ = np.linalg.lstsq(design, y - x[:, [zero]], rcond=None)
    return theta


def deviation_predictor(theta: np.ndarray, zero: int) -> scoring.Predictor:
    def predict(x: np.ndarray) -> np.ndarray:
        others = [k for k in range(x.shape[1]) if k != zero]
        return x[:, [zero]] + (x[:, others] - x[:, [zero]]) @ theta[:-1] + theta[-1]

    return predict


def _rmse(score: dict) -> float | None:
    return scoring.headline(score)


def paired_test_interval(
    y: np.ndarray, mine: np.ndarray, theirs: np.ndarray, seed: int, blocks: int = BOOTSTRAP_BLOCKS
) -> dict:
    """RMSE(mine) − RMSE(theirs) on the test rows and its 95 % percentile interval from resampling
    `blocks` contiguous blocks of rows (a moving-block bootstrap with fixed blocks: rows within a block are
    correlated in time; Künsch 1989), both models on the same draws (paired)."""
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
        "reference + FIR of its deviations": deviation_predictor(
            deviation_theta(rows.x[train], rows.y[train], zero), zero
        ),
        f"flexid model ({fitted.structure})": scoring.network_predictor(fitted.net),
    }
    val, test = split.parts[1], split.parts[2]
    validation = {
        name: _rmse(scoring.scores(spec, rows.y[val], predict(rows.x[val])))
        for name, predict in predictors.items()
    }
    chosen = verdicts.lowest(validation)
    tested = {
        name: protocol.assess(variant, split, predict)["one_step"] for name, predict in predictors.items()
    }
    baseline_names = ["link = reference", "FIR"]
    best = verdicts.lowest({name: _rmse(tested[name]) for name in baseline_names})
    y = rows.y[test]
    pair = paired_test_interval(y, predictors[chosen](rows.x[test]), predictors[best](rows.x[test]), seed)
    unit = spec.outputs[0].unit
    return {
        "spec": spec.describe(),
        "split": split.describe(),
        "search": fitted.selection,
        "validation_rmse": validation,
        "chosen": chosen,
        "chosen_on": "lowest RMSE on the validation block (the test block is read by no choice)",
        "test": tested,
        "test_rmse": {name: _rmse(s) for name, s in tested.items()},
        "best_baseline": best,
        "paired_difference": pair,
        "verdict": _sentence(f"the chosen model ({chosen})", best, pair, unit),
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
