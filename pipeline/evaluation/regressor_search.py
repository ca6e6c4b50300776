"""The regressors, chosen first and by least squares alone: which feature set (the declared raw inputs, or the
rig's rigid kinematics of them) and which input and output taps a model reads, scored on validation rows.

A stepwise search, the order-selection practice of the field: MATLAB's `arxstruc`/`selstruc` solve an ARX
model by least squares for every order on estimation data and compare them on validation data (Ljung,
*System Identification*, 1999, §16.4), and only then fit a nonlinear model on the chosen regressors.
Least squares is one solve per candidate, so the grid costs seconds where the network search costs
minutes; the structures (`selection`: linear, network, linear+network) are then searched on the winner's
regressors, so a network is kept only where validation rows pay for it *beyond the best linear model*.

The same table gives the baselines at full strength, each chosen on the same validation rows:
`linear`, least squares on the raw inputs at the taps validation prefers, and `kinematic_fir`, least
squares on the rig's rigid forward kinematics (a tip model, joint angles in rad) or inverse kinematics (a
command model, a tip in m) of the tapped inputs: the kinematics `align` and `export` already use, which a
linear map of raw joint angles cannot represent.

Every candidate's rows are the same (episode, frame) keys as the model's, in the same order (their common
start is the longest memory of the grid), so its validation and test rows are the split's own indices;
nothing here reads a test row."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pipeline.errors import FlexidError
from pipeline.evaluation import baselines, scoring, selection
from pipeline.evaluation.splits import Split
from pipeline.lerobot_io.dataset import Dataset
from pipeline.nn import spec as specs
from pipeline.params import DerivedParams, ModelSpecParams, RigKinematicsParams, SearchParams

# the op a kinematic feature set applies to three input channels of one unit
KINEMATIC_OP = {"rad": "forward_kinematics", "m": "inverse_kinematics"}


def kinematic_op(spec: specs.Spec) -> tuple[str | None, str]:
    """The rigid-kinematics op for the model's inputs (FK of three joint angles, IK of a tip), or None and
    why it does not apply."""
    if spec.derived or not spec.raw_inputs:
        return None, "the model declares its own derived regressors"
    units = {c.unit for c in spec.inputs}
    if len(spec.inputs) != 3 or len({c.feature for c in spec.inputs}) != 1 or len(units) != 1:
        return None, "rigid kinematics read three channels of one feature in one unit"
    unit = units.pop()
    if unit not in KINEMATIC_OP:
        return None, f"inputs in {unit!r}: kinematics read joint angles (rad) or a tip position (m)"
    return KINEMATIC_OP[unit], f"rigid {KINEMATIC_OP[unit].replace('_', ' ')} of {spec.inputs[0].feature}"


def _label(feature_set: str, input_taps: list[int], output_taps: list[int]) -> str:
    out = f"{feature_set} taps {input_taps}"
    return f"{out} output taps {output_taps}" if output_taps else out


def candidate_models(
    model: ModelSpecParams,
    spec: specs.Spec,
    search: SearchParams,
    rig: RigKinematicsParams | None,
    max_memory: int,
) -> tuple[list[tuple[str, str, ModelSpecParams]], dict]:
    """(label, feature set, model params) per candidate in a fixed order (the declared model first: it wins
    ties), and a record of what was left out and why."""
    notes: dict = {}
    input_lists = [list(model.input_taps)] + [
        t for t in search.input_taps if list(t) != list(model.input_taps)
    ]
    output_lists = [list(model.output_taps)] + [
        t for t in search.output_taps if list(t) != list(model.output_taps)
    ]
    sets = [s for s in search.feature_sets]
    op, why = kinematic_op(spec)
    if "kinematic" in sets and (op is None or rig is None):
        notes["kinematic"] = f"not searched: {why if op is None else 'no rig section'}"
        sets.remove("kinematic")
    out = []
    for feature_set in sets:
        for inputs in input_lists:
            for outputs in output_lists:
                memory = max(inputs + outputs)
                if memory > max_memory:
                    notes.setdefault("left_out", []).append(
                        f"{_label(feature_set, inputs, outputs)}: memory {memory} frames > {max_memory}"
                    )
                    continue
                training = model.training if outputs else "series_parallel"
                update: dict = {"input_taps": inputs, "output_taps": outputs, "training": training}
                if feature_set == "kinematic":
                    name = "fk" if op == "forward_kinematics" else "ik"
                    derived = DerivedParams(name=name, op=op, of=[spec.inputs[0].feature], rig=rig)
                    update.update(raw_inputs=False, derived=[derived])
                out.append(
                    (_label(feature_set, inputs, outputs), feature_set, model.model_copy(update=update))
                )
    return out, notes


def candidate_variants(
    model: ModelSpecParams,
    spec: specs.Spec,
    aligned: Dataset,
    search: SearchParams,
    rig: RigKinematicsParams | None,
    template,
) -> tuple[list, dict]:
    """The grid's candidates as protocol Variants (rows still unset), each resolved against the dataset;
    `template` is the model's own Variant (its network and trainer travel with each candidate). A grid
    list longer than a tenth of the shortest episode (or than the declared memory) is left out."""
    shortest = min(len(e[spec.features[0]]) for e in aligned.episodes)
    models, notes = candidate_models(model, spec, search, rig, max(spec.memory, shortest // 10))
    out = []
    for label, feature_set, params in models:
        try:
            cand_spec = specs.resolve(params, aligned.features, aligned.provenance, aligned.root)
            episodes = specs.episodes_for(cand_spec, aligned.episodes)
        except FlexidError as error:  # e.g. a tip the rigid IK cannot reach: that candidate is refused
            notes.setdefault("refused", []).append(f"{label}: {error}")
            continue
        out.append(
            dataclasses.replace(
                template,
                label=f"{template.label} [{label}]",
                spec=cand_spec,
                episodes=episodes,
                rows=None,
                feature_set=feature_set,
                regressor_label=label,
                regressor_sets=[],
            )
        )
    return out, notes


def with_row_rule(variants: list) -> list:
    """The variants with one `row_rule` (`pipeline.nn.spec.Spec.row_rule`): rows from the longest memory
    among them, where every frame any of their taps reads is valid. Their rows are then the same keys by
    construction (raw and kinematic columns are valid on the same frames: rigid kinematics read no other
    frame), and the saved model's config.json says how to rebuild them."""
    rule = {
        "first_frame": max(v.spec.memory for v in variants),
        "valid_input_taps": sorted({k for v in variants for k in v.spec.input_taps}),
        "valid_output_taps": sorted({k for v in variants for k in v.spec.output_taps}),
        "why": "the frames every regressor candidate of the search can use: candidates compared on the same rows",
    }
    if len(variants) == 1:
        return list(variants)
    return [dataclasses.replace(v, spec=dataclasses.replace(v.spec, row_rule=rule)) for v in variants]


def shared_rows(variants: list, start: int) -> list:
    """The variants with rows on the keys every one of them has (from frame `start`; each in episode and
    frame order, so one split's indices are the same rows in all): a candidate's taps may reach a frame the
    tracker lost, and a comparison between candidates is only fair on the same rows."""
    all_rows = [specs.rows(v.spec, v.episodes, start) for v in variants]
    keys = set.intersection(*(set(zip(r.episode.tolist(), r.t.tolist(), strict=True)) for r in all_rows))
    out = []
    for v, r in zip(variants, all_rows, strict=True):
        keep = np.array([k in keys for k in zip(r.episode.tolist(), r.t.tolist(), strict=True)], bool)
        out.append(dataclasses.replace(v, rows=specs.Rows(r.x[keep], r.y[keep], r.episode[keep], r.t[keep])))
    return out


@dataclass
class Choice:
    """The regressor search on one split: the overall validation winner, the winner per feature set (whose
    least squares is that set's baseline), and the table."""

    chosen: object
    best: dict[str, object]
    record: dict


def validation_score(variant, split: Split) -> float | None:
    """Least squares on the split's training rows, its headline on the validation rows (free run where
    the candidate has output taps), with the divergence rule; None where it diverged."""
    val_split = selection.validation_split(split, variant.rows, variant.spec.memory)
    predict = baselines.linear(variant.rows, split)
    y = variant.rows.y[val_split.parts[2]]
    if variant.spec.output_taps and split.scheme != "random":
        y_hat = scoring.free_run(variant.spec, predict, variant.episodes, val_split, variant.rows)
    else:
        y_hat = predict(variant.rows.x[val_split.parts[2]])
    return scoring.headline(scoring.scores(variant.spec, y, y_hat))


def choose(variant, split: Split) -> Choice | None:
    """Every candidate of `variant.regressor_sets` scored on the split's validation rows; None where the
    variant has no candidates or the split no validation rows."""
    candidates = variant.regressor_sets
    if not candidates or len(split.parts[1]) == 0:
        return None
    table = []
    best: dict[str, tuple[float, object]] = {}
    for c in candidates:
        score = validation_score(c, split)
        table.append({"regressors": c.regressor_label, "feature_set": c.feature_set, "validation": score})
        key = np.inf if score is None else score
        if c.feature_set not in best or key < best[c.feature_set][0]:
            best[c.feature_set] = (key, c)
    chosen = min(best.values(), key=lambda kv: kv[0])[1]
    record = {
        "method": "least squares per feature set x taps on the training rows, scored on the validation rows "
        "(free run with output taps, else one step; the headline, divergence rule applied); the structures "
        "are then searched on the winner's regressors",
        "chosen": chosen.regressor_label,
        "best_per_feature_set": {k: v[1].regressor_label for k, v in best.items()},
        "table": table,
        **variant.regressor_notes,
    }
    return Choice(chosen, {k: v[1] for k, v in best.items()}, record)
