"""A model specification by feature name: which dataset features (and channels) are inputs and outputs,
their units, the input taps and output taps, and the regression rows they give.

y(t) = f(u(t − k) for k in input_taps, y(t − k) for k in output_taps). Input taps [0] and no output taps is
the static map; more input taps a time-delay network; output taps a NARX. A forward and an inverse model
are two specifications over the same mechanism.

Units come from the dataset's provenance (meta/flexid.json, per stream, where ingest wrote them); where it
has none, from the feature naming convention of DESIGN.md (action and observation.state in rad,
observation.tip_position in m, ...), and the resolved specification says which source each unit came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import FlexidError
from pipeline.params import ModelSpecParams, SignalParams

# DESIGN.md's data conventions: every feature in SI units, by name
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


@dataclass
class Spec:
    """A model specification resolved against one dataset's features."""

    name: str
    inputs: list[Column]
    outputs: list[Column]
    input_taps: list[int]
    output_taps: list[int]
    training: str = "series_parallel"
    features: list[str] = field(default_factory=list)

    @property
    def memory(self) -> int:
        """Frames of history one row reads (the gap a contiguous split needs between its blocks)."""
        return max(self.input_taps + self.output_taps)

    @property
    def structure(self) -> str:
        if self.output_taps:
            return "NARX"
        return "static map" if self.input_taps == [0] else "time-delay network"

    @property
    def n_regressors(self) -> int:
        return len(self.inputs) * len(self.input_taps) + len(self.outputs) * len(self.output_taps)

    def regressor_names(self) -> list[str]:
        names = [f"{c.feature}[{c.name}](t-{k})" for k in self.input_taps for c in self.inputs]
        names += [f"{c.feature}[{c.name}](t-{k})" for k in self.output_taps for c in self.outputs]
        return names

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
            "regressors": self.regressor_names(),
        }

    def position_groups(self) -> dict[str, list[int]]:
        """Output columns grouped by feature where the unit is a length: their Euclidean error is reported."""
        groups: dict[str, list[int]] = {}
        for j, c in enumerate(self.outputs):
            if c.unit == "m":
                groups.setdefault(c.feature, []).append(j)
        return {k: v for k, v in groups.items() if len(v) > 1}

    def identity_baseline(self) -> bool:
        """Whether 'output = input (t)' is a meaningful trivial predictor: same channels count and units."""
        return len(self.inputs) == len(self.outputs) and all(
            a.unit == b.unit for a, b in zip(self.inputs, self.outputs, strict=True)
        )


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
    """Check the specification against a dataset's features (meta/info.json) and attach names and units."""
    units = feature_units(provenance)
    where = f"{where} (model {params.name!r})"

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
                unit, source = CONVENTION_UNITS[signal.feature], "DESIGN.md feature convention (SI)"
            else:
                unit, source = "unknown", "neither meta/flexid.json nor the feature convention names one"
            for index, name in _channels(signal, features[signal.feature], where):
                out.append(Column(signal.feature, index, name, unit, source))
        return out

    inputs, outputs = columns(params.inputs, "input"), columns(params.outputs, "output")
    used = list(dict.fromkeys([c.feature for c in inputs + outputs]))
    return Spec(
        params.name, inputs, outputs, list(params.input_taps), list(params.output_taps), params.training, used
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
    return Spec(
        config.get("name", config.get("kind", "model")),
        inputs,
        outputs,
        list(arch["taps"]),
        list(arch.get("output_taps", [])),
        config.get("training", "series_parallel"),
        list(dict.fromkeys([c.feature for c in inputs + outputs])),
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


def episodes_for(spec: Spec, episodes: list[dict[str, np.ndarray]]) -> list[Episode]:
    out = []
    for e in episodes:
        length = len(e[spec.features[0]])
        out.append(
            Episode(
                _matrix(e, spec.inputs),
                _matrix(e, spec.outputs),
                _valid(e, spec.inputs, length),
                _valid(e, spec.outputs, length),
            )
        )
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

    `start` (at least the model's memory) lets models of different memory share the same rows."""
    first = spec.memory if start is None else max(start, spec.memory)
    xs, ys, which, times = [], [], [], []
    for index, e in enumerate(episodes):
        t = np.arange(first, len(e.y))
        if len(t) == 0:
            continue
        keep = e.y_valid[t].copy()
        for k in spec.input_taps:
            keep &= e.u_valid[t - k]
        for k in spec.output_taps:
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
