"""A model specification by feature name: which dataset features (and channels) are inputs and outputs,
their units, the input taps and output taps, and the regression rows they give.

y(t) = f(u(t − k) for k in input_taps, y(t − k) for k in output_taps). Input taps [0] and no output taps is
the static map; more input taps a time-delay network; output taps a NARX. A forward and an inverse model
are two specifications over the same mechanism.

Beside the raw channels, u holds the model's derived regressors (`pipeline.nn.features`: filtered
velocity and acceleration, sign, abs, products, the rig's rigid kinematics), computed once per episode by
`episodes_for` from the recorded inputs, so every consumer of u and of the rows (LM, the linear baseline,
the anchors, free-run scoring, evaluate, export) sees them the same way. None is computed from an output,
so free-run needs no recomputation: past outputs enter through output taps alone.

Units come from the dataset's provenance (meta/flexid.json, per stream, where ingest wrote them); where it
has none, from flexid's feature naming convention (`CONVENTION_UNITS`: action and observation.state in rad,
observation.tip_position in m, ...), and the resolved specification says which source each unit came from.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import FlexidError
from pipeline.nn import features as derive
from pipeline.params import DerivedParams, ModelSpecParams, SignalParams

# flexid's data conventions (the design's contract between stages): every feature in SI units, by name
CONVENTION_UNITS = {
    "action": "rad",
    "observation.state": "rad",
    "observation.link_angle": "rad",
    "observation.strain": "strain",
    "observation.tip_position": "m",
    "observation.force": "N",
    "observation.torque": "N·m",
    "observation.delay": "s",
}


@dataclass(frozen=True)
class Column:
    feature: str
    index: int  # channel index inside the feature
    name: str
    unit: str
    unit_source: str


Key = tuple[str, int]  # a column of u's table: ("", i) the i-th raw input column, (name, j) a derived one


@dataclass(frozen=True)
class Derived:
    """A derived feature resolved against the model's input columns: its sources (keys of raw input
    columns or of earlier derived columns, per entry of `of`), its columns, and the frames it reads."""

    params: DerivedParams
    sources: list[list[Key]]
    columns: list[Column]
    reach: derive.Reach

    @property
    def name(self) -> str:
        return self.params.name

    def compute(self, sources: list[np.ndarray], fps: float | None, where: str) -> np.ndarray:
        p = self.params
        where = f"{where}: derived {p.name!r}"
        if p.op in ("velocity", "acceleration"):
            f = p.filter
            values, _ = derive.derivative(
                sources[0], 1 if p.op == "velocity" else 2, float(fps), f.cutoff_hz, f.order, f.phase
            )
            return values
        if p.op == "sign":
            return np.sign(sources[0])
        if p.op == "abs":
            return np.abs(sources[0])
        if p.op == "product":
            return derive.product(sources[0], sources[1], where)
        return derive.rigid_kinematics(sources[0], p.op, p.rig.link_lengths_m, p.rig.shoulder_height_m, where)

    def describe(self, fps: float | None) -> dict:
        p = self.params
        out: dict = {
            "name": p.name,
            "op": p.op,
            "of": list(p.of),
            "regressor": p.regressor,
            "columns": [f"{c.name} ({c.unit})" for c in self.columns],
            "reads_frames": {"before": self.reach.back, "after": self.reach.forward},
        }
        if p.filter is not None:
            f = p.filter
            causal = f.phase == "causal"
            out["filter"] = {
                **f.model_dump(),
                "method": (
                    f"Butterworth low-pass, order {f.order}, cut-off {f.cutoff_hz:g} Hz, run forward from rest "
                    "at the first sample (scipy.signal.lfilter), then a backward difference"
                    if causal
                    else f"Butterworth low-pass, order {f.order}, cut-off {f.cutoff_hz:g} Hz, forward and "
                    "backward (scipy.signal.filtfilt), then a central difference"
                ),
                "causal": causal,
                "settle_frames": derive.settle_frames(f.order, f.cutoff_hz, float(fps)),
                "note": (
                    "reads frames up to t only (usable in the loop); lags the true derivative by the filter's "
                    "group delay plus half a frame (velocity) or one frame (acceleration)"
                    if causal
                    else "reads future frames: offline identification only, not a model run in free-run or "
                    "in the loop"
                ),
            }
        if p.rig is not None:
            out["rig"] = p.rig.model_dump()
        return out


# units under which equal units do not make output = input a meaningful predictor (baselines.trivial)
UNITS_SAYING_NOTHING = frozenset({"unknown", "1"})


@dataclass
class Spec:
    """A model specification resolved against one dataset's features.

    `inputs` are the raw dataset channels the model reads; u, the matrix its input taps read, is those
    (when `raw_inputs`) followed by the columns of the derived features that are regressors
    (`regressor_columns`)."""

    name: str
    inputs: list[Column]
    outputs: list[Column]
    input_taps: list[int]
    output_taps: list[int]
    training: str = "series_parallel"
    features: list[str] = field(default_factory=list)
    derived: list[Derived] = field(default_factory=list)
    raw_inputs: bool = True
    fps: float | None = None
    # which frames give rows, where a search compared several regressor sets on the same rows (empty: every
    # frame with a full history): first_frame (the longest memory of the set) and the input/output taps
    # whose frames must all be valid (the union of the set's taps), so the saved model's rows are rebuilt
    # from its config alone (`rows`)
    row_rule: dict = field(default_factory=dict)

    @property
    def reach(self) -> derive.Reach:
        """Frames the derived regressors read before and after the frame they stand for."""
        out = derive.Reach()
        for d in self.derived:
            if d.params.regressor:
                out = out.union(d.reach)
        return out

    @property
    def memory(self) -> int:
        """Frames of history one row reads, derived features' included (the gap a contiguous split needs
        between its blocks; a zero-phase feature's look-ahead counts too)."""
        reach = self.reach
        return max(self.input_taps + self.output_taps) + reach.back + reach.forward

    @property
    def regressor_columns(self) -> list[Column]:
        """The columns of u, in order: the raw inputs (when `raw_inputs`), then each derived regressor's."""
        raw = list(self.inputs) if self.raw_inputs else []
        return raw + [c for d in self.derived if d.params.regressor for c in d.columns]

    def with_taps(self, input_taps: list[int], output_taps: list[int], training: str = "series_parallel"):
        """The same channels and derived features with other taps (a comparison variant's specification)."""
        return dataclasses.replace(
            self, input_taps=list(input_taps), output_taps=list(output_taps), training=training
        )

    @property
    def structure(self) -> str:
        if self.output_taps:
            return "NARX"
        return "static map" if self.input_taps == [0] else "time-delay network"

    @property
    def n_regressors(self) -> int:
        return len(self.regressor_columns) * len(self.input_taps) + len(self.outputs) * len(self.output_taps)

    def regressor_names(self) -> list[str]:
        names = [f"{c.feature}[{c.name}](t-{k})" for k in self.input_taps for c in self.regressor_columns]
        names += [f"{c.feature}[{c.name}](t-{k})" for k in self.output_taps for c in self.outputs]
        return names

    def architecture(self) -> dict:
        """What config.json needs beyond the columns and taps for `from_config` to rebuild the same rows."""
        rule = {"row_rule": dict(self.row_rule)} if self.row_rule else {}
        if not self.derived and self.raw_inputs:
            return rule  # raw taps only: config.json as before derived features existed
        return {
            "raw_inputs": self.raw_inputs,
            "derived": [d.params.model_dump() for d in self.derived],
            "fps": self.fps,
            **rule,
        }

    def describe(self) -> dict:
        return {
            "name": self.name,
            "structure": self.structure,
            "inputs": [_column_dict(c) for c in self.inputs],
            "outputs": [_column_dict(c) for c in self.outputs],
            "input_taps": self.input_taps,
            "output_taps": self.output_taps,
            "memory_frames": self.memory,
            "training": self.training,
            **(
                {"raw_inputs": self.raw_inputs, "derived": [d.describe(self.fps) for d in self.derived]}
                if self.derived
                else {}
            ),
            "regressors": self.regressor_names(),
        }

    def position_groups(self) -> dict[str, list[int]]:
        """Output columns grouped by feature where the unit is a length: their Euclidean error is reported."""
        groups: dict[str, list[int]] = {}
        for j, c in enumerate(self.outputs):
            if c.unit == "m":
                groups.setdefault(c.feature, []).append(j)
        return {k: v for k, v in groups.items() if len(v) > 1}

    def identity_columns(self) -> tuple[str, list[int]] | None:
        """The columns of one tap block of u that stand for the outputs one to one (same count and units),
        with their label: the raw inputs ("link = reference"), else the first derived regressor that does
        (the rigid forward kinematics of the command for a tip model). None where neither does, or where a
        unit is unknown."""
        blocks: list[tuple[str, list[Column]]] = [("input", list(self.inputs))] if self.raw_inputs else []
        blocks += [(d.name, d.columns) for d in self.derived if d.params.regressor]
        offset = 0
        for label, cols in blocks:
            # a unit nobody recorded ("unknown" on both sides) says nothing: volts are not metres; nor does
            # "1", which ingest records for a stream declared without a unit (and a dimensionless pump duty is
            # no tank level either)
            if len(cols) == len(self.outputs) and all(
                a.unit == b.unit not in UNITS_SAYING_NOTHING for a, b in zip(cols, self.outputs, strict=True)
            ):
                return label, list(range(offset, offset + len(cols)))
            offset += len(cols)
        return None

    def identity_baseline(self) -> bool:
        """Whether 'output = input (t)' is a meaningful trivial predictor: same channels count and units."""
        return self.identity_columns() is not None


def _column_dict(c: Column) -> dict:
    return {
        "feature": c.feature,
        "channel": c.index,
        "name": c.name,
        "unit": c.unit,
        "unit_source": c.unit_source,
    }


def feature_units(provenance: dict) -> dict[str, str]:
    """Units per feature as ingest recorded them in meta/flexid.json (the first episode that names one)."""
    units: dict[str, str] = {}
    for episode in provenance.get("episodes", []):
        for feature, report in (episode.get("streams") or {}).items():
            if isinstance(report, dict) and report.get("unit") and feature not in units:
                units[feature] = str(report["unit"])
    for feature, unit in (provenance.get("units") or {}).items():
        units.setdefault(feature, str(unit))
    return units


def _channels(signal: SignalParams, info: dict, where: str) -> list[tuple[int, str]]:
    shape = info.get("shape") or [1]
    size = int(np.prod(shape))
    names = info.get("names")
    if isinstance(names, dict):  # LeRobot allows {"motors": [...]}
        names = next(iter(names.values()), None)
    names = [str(n) for n in names] if names and len(names) == size else [str(k) for k in range(size)]
    if signal.channels is None:
        return list(enumerate(names))
    chosen = []
    for ch in signal.channels:
        if isinstance(ch, int):
            if not 0 <= ch < size:
                raise FlexidError(
                    f"{where}: channel {ch} out of range for {signal.feature!r} ({size} channels)"
                )
            chosen.append((ch, names[ch]))
        elif ch in names:
            chosen.append((names.index(ch), ch))
        else:
            raise FlexidError(
                f"{where}: {signal.feature!r} has no channel named {ch!r}; its channels are {names}"
            )
    return chosen


def resolve(params: ModelSpecParams, features: dict, provenance: dict, where: str | Path) -> Spec:
    """Check the specification against a dataset's features (meta/info.json) and attach names and units;
    resolve its derived features against the input channels (the frame rate from meta/flexid.json)."""
    units = feature_units(provenance)
    where = f"{where} (model {params.name!r})"
    if params.per_output != "joint":
        raise FlexidError(
            f"{where}: per_output {params.per_output!r} is several models: pipeline.nn.spec.expand makes them"
        )

    def columns(signals: list[SignalParams], role: str) -> list[Column]:
        out = []
        for signal in signals:
            if signal.feature not in features:
                available = sorted(k for k in features if not k.endswith("_valid") and "index" not in k)
                raise FlexidError(
                    f"{where}: {role} feature {signal.feature!r} is not in the dataset; it has {available}"
                )
            if signal.feature in units:
                unit, source = units[signal.feature], "meta/flexid.json"
            elif signal.feature in CONVENTION_UNITS:
                unit, source = (
                    CONVENTION_UNITS[signal.feature],
                    "flexid feature convention (SI by feature name, pipeline.nn.spec.CONVENTION_UNITS)",
                )
            else:
                unit, source = "unknown", "neither meta/flexid.json nor the feature convention names one"
            for index, name in _channels(signal, features[signal.feature], where):
                out.append(Column(signal.feature, index, name, unit, source))
        return out

    inputs, outputs = columns(params.inputs, "input"), columns(params.outputs, "output")
    used = list(dict.fromkeys([c.feature for c in inputs + outputs]))
    fps = provenance.get("fps")
    derived = resolve_derived(params.derived, inputs, None if fps is None else float(fps), where)
    return Spec(
        params.name,
        inputs,
        outputs,
        list(params.input_taps),
        list(params.output_taps),
        params.training,
        used,
        derived,
        params.raw_inputs,
        None if fps is None else float(fps),
    )


_REF = re.compile(r"^([^\[\]]+?)(?:\[([^\[\]]+)\])?$")


def _pick(
    ref: str, keyed: list[tuple[Key, Column]], channel: str | None, where: str
) -> list[tuple[Key, Column]]:
    if channel is None:
        return keyed
    chosen = [kc for kc in keyed if kc[1].name == channel or str(kc[1].index) == channel]
    if not chosen:
        raise FlexidError(f"{where}: {ref!r} names no channel; its channels are {[c.name for _, c in keyed]}")
    return chosen[:1]


def _derived_unit(op: str, units: list[str]) -> str:
    if op == "velocity":
        return f"{units[0]}/s"
    if op == "acceleration":
        return f"{units[0]}/s²"
    if op == "sign":
        return "1"
    if op == "product":
        return "·".join(units)
    return units[0]


def resolve_derived(
    items: list[DerivedParams], inputs: list[Column], fps: float | None, where: str
) -> list[Derived]:
    """Each derived feature's sources (as keys into u's table), columns, units and reach, in order."""
    table: dict[str, list[tuple[Key, Column]]] = {}
    for i, c in enumerate(inputs):
        table.setdefault(c.feature, []).append((("", i), c))
    reaches: dict[str, derive.Reach] = {}
    out: list[Derived] = []
    for d in items:
        here = f"{where}: derived {d.name!r}"
        picked, bases = [], []
        for ref in d.of:
            match = _REF.match(ref)
            base, channel = (match.group(1), match.group(2)) if match else (ref, None)
            bases.append(base)
            if base not in table:
                raise FlexidError(
                    f"{here}: {ref!r} is neither an input feature nor an earlier derived one; valid: {sorted(table)}"
                )
            picked.append(_pick(ref, table[base], channel, here))
        reach = derive.Reach()
        for base in bases:
            reach = reach.union(reaches.get(base, derive.Reach()))
        if d.filter is not None:
            if fps is None:
                raise FlexidError(f"{here}: a filtered derivative needs the dataset's fps (meta/flexid.json)")
            derive.check_cutoff(d.filter.cutoff_hz, fps, here)
            degree = 1 if d.op == "velocity" else 2
            f = d.filter
            reach = reach + derive.derivative_reach(degree, fps, f.cutoff_hz, f.order, f.phase)
        sources = [[key for key, _ in chosen] for chosen in picked]
        first = [c for _, c in picked[0]]
        feature = f"derived:{d.name}"
        if d.op in ("forward_kinematics", "inverse_kinematics"):
            if len(first) != 3:
                raise FlexidError(f"{here}: {d.op} reads 3 channels, {d.of[0]!r} gives {len(first)}")
            names, unit = (
                (["x", "y", "z"], "m") if d.op == "forward_kinematics" else (["q1", "q2", "q3"], "rad")
            )
            cols = [
                Column(feature, j, n, unit, f"rigid {d.op.replace('_', ' ')} of {d.of[0]}")
                for j, n in enumerate(names)
            ]
        elif d.op == "product":
            second = [c for _, c in picked[1]]
            if len(first) != len(second) and 1 not in (len(first), len(second)):
                raise FlexidError(
                    f"{here}: product of {len(first)} and {len(second)} channels: give equal counts or one channel"
                )
            pairs = [
                (first[j % len(first)], second[j % len(second)]) for j in range(max(len(first), len(second)))
            ]
            cols = [
                Column(
                    feature,
                    j,
                    f"{a.name}*{b.name}",
                    _derived_unit("product", [a.unit, b.unit]),
                    f"product of {d.of}",
                )
                for j, (a, b) in enumerate(pairs)
            ]
        else:
            cols = [
                Column(feature, j, c.name, _derived_unit(d.op, [c.unit]), f"{d.op} of {d.of[0]}")
                for j, c in enumerate(first)
            ]
        out.append(Derived(d, sources, cols, reach))
        table[d.name] = [((d.name, j), c) for j, c in enumerate(cols)]
        reaches[d.name] = reach
    return out


def expand(params: ModelSpecParams, features: dict) -> list[ModelSpecParams]:
    """A model with per_output separate or axis as one model per output channel, named `<name>.<channel>`
    (joint: the model itself). axis: output channel j reads channel j of every input feature only (each
    input feature selects as many channels as there are outputs), and its derived features follow."""
    if params.per_output == "joint":
        return [params]
    where = f"fit.models {params.name!r}"
    outputs = [
        (s.feature, name)
        for s in params.outputs
        for _, name in _channels(s, features.get(s.feature, {}), where)
    ]
    per_input = [
        [name for _, name in _channels(s, features.get(s.feature, {}), where)] for s in params.inputs
    ]
    if params.per_output == "axis":
        for s, names in zip(params.inputs, per_input, strict=True):
            if len(names) != len(outputs):
                raise FlexidError(
                    f"{where}: per_output axis pairs output channel j with input channel j; {s.feature!r} "
                    f"selects {len(names)} channels for {len(outputs)} output channels"
                )
    models = []
    for j, (feature, name) in enumerate(outputs):
        update: dict = {
            "name": f"{params.name}.{name}",
            "outputs": [SignalParams(feature=feature, channels=[name])],
            "per_output": "joint",
        }
        if params.per_output == "axis":
            update["inputs"] = [
                SignalParams(feature=s.feature, channels=[names[j]])
                for s, names in zip(params.inputs, per_input, strict=True)
            ]
        models.append(params.model_copy(update=update))
    return models


def check_rate(spec: Spec, provenance: dict, where: str | Path) -> None:
    """A saved model's filtered derivatives hold its training frame rate (their cut-off and difference are
    per frame): a dataset at another rate would give other features, so it is refused."""
    if spec.fps is None or not any(d.params.filter is not None for d in spec.derived):
        return
    fps = provenance.get("fps")
    if fps is None or abs(float(fps) - spec.fps) > 1e-9 * spec.fps:
        raise FlexidError(
            f"{where}: the model's derived derivatives were computed at {spec.fps:g} frames/s; the dataset is at "
            f"{fps} frames/s (resample it, or refit)"
        )


def from_config(config: dict) -> Spec:
    """The specification a saved model was trained with (its config.json)."""
    arch = config["architecture"]

    def cols(items):
        return [
            Column(c["feature"], int(c["channel"]), c["name"], c["unit"], c.get("unit_source", ""))
            for c in items
        ]

    inputs, outputs = cols(arch["input_columns"]), cols(arch["output_columns"])
    name = config.get("name", config.get("kind", "model"))
    fps = arch.get("fps")
    items = [DerivedParams.model_validate(d) for d in arch.get("derived", [])]
    return Spec(
        name,
        inputs,
        outputs,
        list(arch["taps"]),
        list(arch.get("output_taps", [])),
        config.get("training", "series_parallel"),
        list(dict.fromkeys([c.feature for c in inputs + outputs])),
        resolve_derived(items, inputs, fps, f"model {name!r} (config.json)"),
        bool(arch.get("raw_inputs", True)),
        fps,
        dict(arch.get("row_rule", {})),
    )


# ---- episodes and rows --------------------------------------------------------------------------------


@dataclass
class Episode:
    """One episode's input and output columns, and the frames where each side is valid."""

    u: np.ndarray  # (T, n_inputs)
    y: np.ndarray  # (T, n_outputs)
    u_valid: np.ndarray  # (T,) bool
    y_valid: np.ndarray  # (T,) bool


def _matrix(episode: dict[str, np.ndarray], cols: list[Column]) -> np.ndarray:
    return np.column_stack(
        [
            np.asarray(episode[c.feature], dtype=np.float64).reshape(len(episode[c.feature]), -1)[:, c.index]
            for c in cols
        ]
    )


def _valid(episode: dict[str, np.ndarray], cols: list[Column], length: int) -> np.ndarray:
    ok = np.ones(length, bool)
    for feature in dict.fromkeys(c.feature for c in cols):
        flag = episode.get(f"{feature}_valid")
        if flag is not None:
            ok &= np.asarray(flag).reshape(-1).astype(bool)
    return ok


def _u(spec: Spec, raw: np.ndarray, raw_valid: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """u (the raw inputs when `raw_inputs`, then the derived regressors) and the frames where it is valid."""
    if not spec.derived:
        return raw, raw_valid
    table: dict[Key, np.ndarray] = {("", i): raw[:, i] for i in range(raw.shape[1])}
    parts = [raw] if spec.raw_inputs else []
    valid = raw_valid.copy()
    for d in spec.derived:
        sources = [np.column_stack([table[key] for key in keys]) for keys in d.sources]
        values = d.compute(sources, spec.fps, where)
        for j in range(values.shape[1]):
            table[(d.name, j)] = values[:, j]
        if d.params.regressor:
            parts.append(values)
            valid &= derive.valid_after(raw_valid, d.reach)
    return np.column_stack(parts), valid


def input_columns(spec: Spec, raw: np.ndarray, where: str) -> np.ndarray:
    """u at frames of raw inputs (T, len(spec.inputs)) that are all valid: the raw inputs (when
    `raw_inputs`) and the derived regressors, as the rows were built. Only for derived features that read
    no neighbouring frame (kinematics, sign, abs, products): a filtered derivative needs the whole series,
    so a caller with single frames is refused."""
    reach = spec.reach
    if reach.back or reach.forward:
        raise FlexidError(
            f"{where}: the derived regressors read {reach.back} frame(s) before and {reach.forward} after "
            "each frame (filtered derivatives): their columns need the whole series, not single frames"
        )
    u, _ = _u(spec, np.asarray(raw, dtype=np.float64), np.ones(len(raw), bool), where)
    return u


def episodes_for(spec: Spec, episodes: list[dict[str, np.ndarray]]) -> list[Episode]:
    out = []
    for index, e in enumerate(episodes):
        length = len(e[spec.features[0]])
        u, u_valid = _u(
            spec,
            _matrix(e, spec.inputs),
            _valid(e, spec.inputs, length),
            f"model {spec.name!r} episode {index}",
        )
        out.append(Episode(u, _matrix(e, spec.outputs), u_valid, _valid(e, spec.outputs, length)))
    return out


def regressors(spec: Spec, u: np.ndarray, y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rows [u(t − k) for k in input_taps] + [y(t − k) for k in output_taps], one per time index in t."""
    parts = [u[t - k] for k in spec.input_taps] + [y[t - k] for k in spec.output_taps]
    return np.concatenate(parts, axis=1)


@dataclass
class Rows:
    x: np.ndarray
    y: np.ndarray
    episode: np.ndarray  # episode index of each row
    t: np.ndarray  # frame index of each row inside its episode


def rows(spec: Spec, episodes: list[Episode], start: int | None = None) -> Rows:
    """Every row with a full history whose target frame, tapped input frames and tapped output frames are
    all valid: an inverse model never reads a tapped input from a frame the tracker lost.

    `start` (at least the model's memory) lets models of different memory share the same rows; a
    specification's `row_rule` (a regressor search's shared rows) starts later and checks more taps."""
    first = spec.memory if start is None else max(start, spec.memory)
    rule = spec.row_rule
    first = max(first, int(rule.get("first_frame", 0)))
    valid_input_taps = sorted(set(spec.input_taps) | set(rule.get("valid_input_taps", [])))
    valid_output_taps = sorted(set(spec.output_taps) | set(rule.get("valid_output_taps", [])))
    xs, ys, which, times = [], [], [], []
    for index, e in enumerate(episodes):
        t = np.arange(first, len(e.y))
        if len(t) == 0:
            continue
        keep = e.y_valid[t].copy()
        for k in valid_input_taps:
            keep &= e.u_valid[t - k]
        for k in valid_output_taps:
            keep &= e.y_valid[t - k]
        t = t[keep]
        xs.append(regressors(spec, e.u, e.y, t))
        ys.append(e.y[t])
        which.append(np.full(len(t), index))
        times.append(t)
    if not xs:
        raise FlexidError(
            f"model {spec.name!r}: no episode is longer than the model's memory ({first} frames)"
        )
    return Rows(np.vstack(xs), np.vstack(ys), np.concatenate(which), np.concatenate(times))
