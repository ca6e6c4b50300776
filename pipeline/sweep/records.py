"""Sweep records in the shape of `dvc exp show --json`, and the comparison table of either.

Why DVC's own classes: a Tune trial is recorded as DVC records an experiment (`ExpState`, `SerializableExp`,
`ExpRange`, `ExpExecutor` from `dvc.repo.experiments.serialize`, dumped as `dvc exp show --json` dumps them),
and the table is DVC's own (`dvc.repo.experiments.show.tabulate` and the renderer of `dvc exp show`), so a
Tune sweep and a DVC queue are compared by one code path, column for column. The shape (DVC 3.67.1):

    [{"rev": BASELINE, "name": ..., "data": {"rev", "timestamp", "params": {FILE: {"data": {...}}},
      "metrics": {FILE: {"data": {...}}}, "deps": {}, "outs": {}, "meta": {}}, "error": null,
      "experiments": [{"revs": [{"rev", "name", "data": {...}, "error": null | {"msg", "type"},
                                 "experiments": null}],
                       "executor": {"state": "success" | "failed", "name", "local": {...}}, "name": ...}]}]

What flexid adds to DVC's table: its default columns (only the parameters that differ between rows, and
the metrics that `--metrics` selects: by default each model's held-out headline), so that a fit.json of
thousands of numbers gives a table a person reads.
"""

from __future__ import annotations

import hashlib
import json
import re
from datetime import datetime
from pathlib import Path
from typing import Any

from pipeline.errors import FlexidError
from pipeline.sweep import DEFAULT_METRICS

FIXED_COLUMNS = ("Experiment", "rev", "typ", "Created", "parent", "State", "Executor")


def params_rev(params_file: Path) -> str:
    """A trial's rev: the sha1 of its parameter file (40 hex digits, as a git rev), so that two trials with
    the same parameters have the same rev."""
    return hashlib.sha1(Path(params_file).read_bytes()).hexdigest()


def dvc_metrics(values: Any, path: str) -> Any:
    """A metrics file's content as `dvc exp show` reports it: numbers, strings and mappings of them (DVC
    drops lists, e.g. an interval's [low, high], and nulls), by DVC's own reader."""
    from dvc.repo.metrics.show import _extract_metrics

    return _extract_metrics(values, path)


def experiment(
    rev: str,
    name: str,
    params: dict[str, dict],
    metrics: dict[str, dict],
    timestamp: datetime,
    error: tuple[str, str] | None = None,
):
    """One trial as DVC's `ExpState` (params and metrics keyed by file, each `{"data": {...}}`, the metrics
    as DVC reads them: `dvc_metrics`)."""
    from dvc.repo.experiments.serialize import ExpState, SerializableError, SerializableExp

    data = SerializableExp(
        rev=rev,
        timestamp=timestamp,
        params={path: {"data": values} for path, values in params.items()},
        metrics={path: {"data": dvc_metrics(values, path)} for path, values in metrics.items()},
    )
    failure = SerializableError(msg=error[1], type=error[0]) if error else None
    return ExpState(rev=rev, name=name, data=data, error=failure)


def sweep_record(baseline, trials: list[tuple[Any, str, str | None, int]]) -> list[dict]:
    """The sweep as `dvc exp show --json` prints it: `baseline` (an ExpState: the repository's parameters
    and metrics) with each trial `(ExpState, folder, task id, return code)` as one experiment of it."""
    from dvc.repo.experiments.serialize import ExpExecutor, ExpRange, LocalExpExecutor

    ranges = [
        ExpRange(
            revs=[state],
            executor=ExpExecutor(
                state="failed" if state.error else "success",
                name="ray-tune",
                local=LocalExpExecutor(root=folder, task_id=task_id, returncode=returncode),
            ),
            name=state.name,
        )
        for state, folder, task_id, returncode in trials
    ]
    baseline.experiments = ranges
    return [json.loads(json.dumps(baseline.dumpd(), default=_iso))]


def _iso(value):
    if isinstance(value, datetime):
        return value.isoformat()
    raise TypeError(f"{type(value).__name__} is not JSON")


def _state(entry: dict, where: str):
    from dvc.repo.experiments.serialize import (
        ExpDep,
        ExpExecutor,
        ExpOut,
        ExpRange,
        ExpState,
        LocalExpExecutor,
        SerializableError,
        SerializableExp,
    )

    if not isinstance(entry, dict) or "rev" not in entry:
        raise FlexidError(f"{where}: not an experiment (no 'rev'): {str(entry)[:80]}")
    data = entry.get("data")
    if data is not None:
        if not isinstance(data, dict) or not isinstance(data.get("params", {}), dict):
            raise FlexidError(f"{where}.data: expected {{'rev', 'params', 'metrics', ...}}")
        stamp = data.get("timestamp")
        data = SerializableExp(
            rev=str(data.get("rev", entry["rev"])),
            timestamp=datetime.fromisoformat(stamp) if isinstance(stamp, str) else None,
            params=dict(data.get("params") or {}),
            metrics=dict(data.get("metrics") or {}),
            deps={k: ExpDep(**v) for k, v in (data.get("deps") or {}).items()},
            outs={k: ExpOut(**v) for k, v in (data.get("outs") or {}).items()},
            meta=dict(data.get("meta") or {}),
        )
    error = entry.get("error")
    error = (
        SerializableError(msg=str(error.get("msg", "")), type=str(error.get("type", ""))) if error else None
    )
    ranges = None
    if entry.get("experiments"):
        ranges = []
        for i, exp in enumerate(entry["experiments"]):
            if not isinstance(exp, dict) or not isinstance(exp.get("revs"), list):
                raise FlexidError(f"{where}.experiments[{i}]: expected {{'revs': [...], 'executor', 'name'}}")
            executor = exp.get("executor")
            if executor:
                local = executor.get("local")
                executor = ExpExecutor(
                    state=executor.get("state"),
                    name=executor.get("name"),
                    local=LocalExpExecutor(**local) if local else None,
                )
            revs = [_state(r, f"{where}.experiments[{i}].revs[{j}]") for j, r in enumerate(exp["revs"])]
            ranges.append(ExpRange(revs=revs, executor=executor, name=exp.get("name")))
    return ExpState(rev=entry["rev"], name=entry.get("name"), data=data, error=error, experiments=ranges)


def load(path: Path | str, text: str | None = None) -> list:
    """A sweep record or the output of `dvc exp show --json` (`-`: read `text`, e.g. stdin) as DVC's
    ExpStates; FlexidError naming the file for anything else."""
    where = str(path)
    if text is None:
        if not Path(path).is_file():
            raise FlexidError(f"{path}: not found")
        text = Path(path).read_text(encoding="utf-8")
    try:
        entries = json.loads(text)
    except json.JSONDecodeError as error:
        raise FlexidError(f"{where}: not JSON ({error.msg} at line {error.lineno})") from None
    if not isinstance(entries, list):
        raise FlexidError(
            f"{where}: expected a list of baselines (`dvc exp show --json` or a flexid sweep record), got "
            f"{type(entries).__name__}"
        )
    try:
        return [_state(entry, f"{where}[{i}]") for i, entry in enumerate(entries)]
    except Exception as error:
        if isinstance(error, FlexidError):
            raise
        raise FlexidError(f"{where}: not in the shape of `dvc exp show --json`: {error}") from None


def _by_index(value):
    """Lists of mappings as mappings keyed by index, so that DVC's column names read as `-S` keys
    (`fit.models.0.input_taps`) instead of one column holding the whole list."""
    if isinstance(value, dict):
        return {k: _by_index(v) for k, v in value.items()}
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return {str(i): _by_index(v) for i, v in enumerate(value)}
    return value


def _indexed(state):
    from dataclasses import replace

    data = state.data
    if data is not None:
        params = {
            path: {**result, "data": _by_index(result.get("data"))} for path, result in data.params.items()
        }
        data = replace(data, params=params)
    ranges = None
    if state.experiments:
        ranges = [replace(r, revs=[_indexed(s) for s in r.revs]) for r in state.experiments]
    return replace(state, data=data, experiments=ranges)


def table(states: list, metrics: str = DEFAULT_METRICS, all_params: bool = False, precision: int = 5):
    """DVC's experiment table (`dvc.compare.TabularData`, built by `dvc exp show`'s own `tabulate`) with
    the metrics columns whose name matches `metrics` and, unless `all_params`, only the parameters that
    differ between rows; deps columns are dropped (a Tune trial does not hash its inputs)."""
    from dvc.repo.experiments.show import tabulate

    td, headers = tabulate([_indexed(s) for s in states], precision=precision, fill_value="-")
    pattern = re.compile(metrics)
    drop = [h for h in headers["metrics"] if not pattern.search(h.split(":", 1)[-1])]
    drop += list(headers["deps"])
    if not all_params:
        drop += [h for h in headers["params"] if len({str(v) for v in td.column(h)}) <= 1]
    td.drop(*drop)
    kept = {
        "metrics": [h for h in headers["metrics"] if h not in drop],
        "params": [h for h in headers["params"] if h not in drop],
        "deps": [],
    }
    return td, kept


def render(
    states: list, metrics: str = DEFAULT_METRICS, all_params: bool = False, fmt: str = "table"
) -> None:
    """Print the table as `dvc exp show` prints it (`fmt`: table, md or csv)."""
    from dvc.commands.experiments.show import show_experiments
    from dvc.ui import ui

    ui.enable()  # dvc's console prints nothing until its CLI enables it
    td, headers = table(states, metrics, all_params, precision=None if fmt == "csv" else 5)
    show_experiments(td, headers, pager=False, csv=fmt == "csv", markdown=fmt == "md")


# the validation score fit.json records per model (pipeline.evaluation.experiment.validation_summary)
VALIDATION_KEY = ("loeo", "validation", "mean")


def _flat_states(states: list):
    """Every experiment state (baselines and their experiments' revisions), in table order."""
    for state in states:
        yield state
        for exp_range in state.experiments or []:
            yield from exp_range.revs


def chosen_on_validation(states: list) -> list[str]:
    """Per fitted model, the experiment with the lowest validation score (`loeo.validation.mean` in
    fit.json: each fold's chosen model on its own validation episode), as a sentence: the choice a sweep
    may make. Picking on the test columns would be a choice made on test data; experiments without the key
    (fit.json before it existed, or loeo off) are named as not comparable."""
    scores: dict[str, dict[str, float]] = {}
    missing: dict[str, list[str]] = {}
    for state in _flat_states(states):
        name = state.name or state.rev
        if state.data is None:
            continue
        for result in state.data.metrics.values():
            for model, entry in ((result.get("data") or {}).get("models") or {}).items():
                value = entry
                for key in VALIDATION_KEY:
                    value = value.get(key) if isinstance(value, dict) else None
                if isinstance(value, int | float):
                    scores.setdefault(model, {})[name] = float(value)
                else:
                    missing.setdefault(model, []).append(name)
    lines = []
    for model in sorted(set(scores) | set(missing)):
        found = scores.get(model, {})
        key = f"models.{model}.{'.'.join(VALIDATION_KEY)}"
        if found:
            best = min(found, key=lambda k: found[k])
            line = f"{model}: lowest validation error {found[best]:.5g} ({key}) in {best}"
        else:
            line = f"{model}: no experiment records {key}"
        if missing.get(model):
            line += f"; without it (not comparable): {', '.join(dict.fromkeys(missing[model]))}"
        lines.append(line)
    return lines
